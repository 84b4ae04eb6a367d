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

.PHONY: demo test test-all lint bench format schemas clean

$(SYSDEPS):
	@missing=""; for p in $(DEB_PACKAGES); do \
	  dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages:$$missing"; \
	  if [ "$$(id -u)" = 0 ]; then SUDO=""; else SUDO="sudo"; fi; \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing; \
	fi
	@mkdir -p $(VENV) && touch $@

$(STAMP): pyproject.toml | $(SYSDEPS)
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev]'
	@touch $@

demo: $(STAMP)
	$(BIN)/perception demo

test: $(STAMP)
	$(BIN)/python -m pytest

test-all: $(STAMP)
	$(BIN)/python -m pytest -m ''

lint: $(STAMP)
	$(BIN)/ruff check schemas service drivers clients tests
	$(BIN)/mypy

format: $(STAMP)
	$(BIN)/ruff format schemas service drivers clients tests

schemas: $(STAMP)
	$(BIN)/perception schemas

bench: $(STAMP)
	$(BIN)/perception bench 2d --out out/bench2d
	$(BIN)/perception bench 3d --out out/bench3d
	$(BIN)/perception bench pipeline --out out/benchpipeline

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
