# Quick start: `make demo`, then `make test`. Both set everything up on first use.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# Debian packages: libusb for `import open3d`, OpenNI2 (+ its Dummy device) for the capture
# driver, Chromium for the dashboard's browser tests, iproute2 for network-namespace tests,
# systemd for `systemd-analyze verify` of the units, openssl for `perception certs`.
DEB_PACKAGES := libusb-1.0-0 libgl1 libgomp1 libopenni2-0 libopenni2-dev chromium iproute2 systemd \
  openssl
SYSDEPS := $(VENV)/.sysdeps
# Hash-pinned locks (make lock): the chair's runtime (deploy/install.sh) and everything
# `make test` / `make demo` need (runtime + bench extra + dev tools).
LOCK := requirements.lock
DEV_LOCK := requirements-dev.lock

.PHONY: typing-tree lock demo test test-all test-loaded lint bench format schemas clean

$(SYSDEPS):
	@missing=""; for p in $(DEB_PACKAGES); do \
	  dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages:$$missing"; \
	  if [ "$$(id -u)" = 0 ]; then SUDO=""; else SUDO="sudo"; fi; \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing; \
	fi
	@mkdir -p $(VENV) && touch $@

# The venv installs the hash-checked lock (the runtime, the bench extra and the dev tools), then
# the project itself editable without resolving anything; `pip check` fails on a lock that no
# longer satisfies pyproject.toml (run `make lock`).
$(STAMP): pyproject.toml $(DEV_LOCK) | $(SYSDEPS)
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --require-hashes -r $(DEV_LOCK)
	$(BIN)/python -m pip install -q --no-deps --no-build-isolation -e .
	$(BIN)/python -m pip check
	@touch $@

# Refresh the locks from pyproject.toml with uv (`uv pip compile`): universal (every OS and
# architecture, Python >= $(LOCK_PYTHON)), a hash for every artefact. Pins already in a lock are
# kept unless pyproject.toml rules them out; `make lock UPGRADE=1` moves everything to the newest
# allowed, `make lock UPGRADE=numpy` one package. The runtime lock is constrained by the dev lock
# (the chair runs the versions the tests ran) and also pins the build backend ([build-system]
# requires), which deploy/install.sh builds the package with.
LOCK_PYTHON := 3.11
UPGRADE ?=
LOCK_FLAGS := --universal --python-version $(LOCK_PYTHON) --generate-hashes \
  --custom-compile-command 'make lock' --quiet \
  $(if $(filter 1,$(UPGRADE)),--upgrade,$(if $(UPGRADE),--upgrade-package $(UPGRADE)))
lock: $(STAMP)
	$(BIN)/uv pip compile $(LOCK_FLAGS) pyproject.toml --extra dev -o $(DEV_LOCK)
	$(BIN)/python -c 'import tomllib; print("\n".join(tomllib.load(open("pyproject.toml", "rb"))["build-system"]["requires"]))' \
	  | $(BIN)/uv pip compile $(LOCK_FLAGS) pyproject.toml - -c $(DEV_LOCK) -o $(LOCK)

demo: $(STAMP)
	$(BIN)/perception demo

test: $(STAMP)
	$(BIN)/python -m pytest

test-all: $(STAMP)
	$(BIN)/python -m pytest -m ''

# `make test` beside LOAD_PROCS CPU-bound processes (the 2-core machine at load average 3-4
# where tests that assumed a quiet machine failed); they are stopped however the run ends. Each
# runs in its own session, as other work on the machine does: LOAD_SAME_SESSION=1 puts them in
# this one, where the niced recognizers get ~1 % of a core. See tests/README.md.
LOAD_PROCS ?= 2
LOAD_MAX_S ?= 7200
LOAD_SAME_SESSION ?=
test-loaded: $(STAMP)
	@pids=""; \
	for i in $$(seq $(LOAD_PROCS)); do \
	  $(if $(LOAD_SAME_SESSION),,setsid )timeout $(LOAD_MAX_S) sh -c 'while :; do :; done' & \
	  pids="$$pids $$!"; \
	done; \
	trap 'kill $$pids 2>/dev/null' EXIT INT TERM; \
	echo "test-loaded: $(LOAD_PROCS) CPU-bound processes (pids$$pids), load $$(cut -d' ' -f1-3 /proc/loadavg)"; \
	$(MAKE) --no-print-directory test; rc=$$?; \
	echo "test-loaded: load at the end $$(cut -d' ' -f1-3 /proc/loadavg)"; \
	exit $$rc

# mypy and import-linter see the package as installed (one import root over the folders)
# through a tree of symlinks mirroring pyproject's package-dir.
TYPING_TREE := .typing/wheelchair_perception
typing-tree:
	@mkdir -p $(TYPING_TREE)
	@for d in schemas plumbing drivers service clients bench deploy; do ln -sfn ../../$$d $(TYPING_TREE)/$$d; done
	@for f in wheelchair_perception/*.py; do ln -sfn ../../$$f $(TYPING_TREE)/$$(basename $$f); done

lint: $(STAMP) typing-tree
	$(BIN)/ruff check wheelchair_perception schemas plumbing service drivers clients bench tests
	$(BIN)/mypy
	cd .typing && ../$(BIN)/lint-imports ../pyproject.toml

format: $(STAMP)
	$(BIN)/ruff format wheelchair_perception schemas plumbing service drivers clients bench tests

schemas: $(STAMP)
	$(BIN)/perception schemas

bench: $(STAMP)
	$(BIN)/perception bench 2d --out out/bench2d
	$(BIN)/perception bench 3d --out out/bench3d
	$(BIN)/perception bench pipeline --out out/benchpipeline

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache .typing
