"""The installs: the hash-pinned locks against pyproject.toml, and the chair's lean install.

The chair installs ``requirements.lock`` (no ``bench`` extra: no matplotlib, no scikit-image).
Building such a venv takes minutes, so these tests run the product in a child process in which
those packages cannot be imported (a ``sys.meta_path`` blocker put in by a ``sitecustomize`` on
``PYTHONPATH``, which every process the child starts inherits, serve's workers included): every
product module imports, ``perception`` answers, ``serve`` checks its config and turns frames into
detections, and what needs the extra says so in one line.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import textwrap
from dataclasses import dataclass
from importlib.metadata import version as dist_version
from pathlib import Path

import pytest
import tomllib
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from wheelchair_perception.plumbing.children import perception_argv, stop_child

from tests.helpers import WORKER_START_S, Listener, wait_for, wait_ready
from wheelchair_perception.cli import COMMANDS

REPO = Path(__file__).resolve().parent.parent
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())
#: Top-level modules of the bench extra's distributions (matplotlib, scikit-image).
BLOCKED = ("matplotlib", "mpl_toolkits", "pylab", "skimage")
#: Dev tools that must stay out of the chair's lock.
DEV_ONLY = ("pytest", "ruff", "mypy", "playwright", "hypothesis", "import-linter", "uv")

BLOCKER = """\
import importlib.abc, importlib.util, sys

BLOCKED = {blocked!r}


class _NotInstalled(importlib.abc.MetaPathFinder):
    # As if the bench extra were not installed: import fails, find_spec answers None.
    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] in BLOCKED:
            raise ModuleNotFoundError(f"No module named {{name!r}} (blocked)", name=name)
        return None


_find_spec = importlib.util.find_spec


def _find_spec_blocked(name, package=None):
    if name.partition(".")[0] in BLOCKED:
        return None
    return _find_spec(name, package)


sys.meta_path.insert(0, _NotInstalled())
importlib.util.find_spec = _find_spec_blocked
"""


# ------------------------------------------------------------------------------------- locks
@dataclass(frozen=True)
class Pin:
    """One entry of a lock: ``name==version ; marker`` with its hashes."""

    version: str
    marker: str
    hashes: tuple[str, ...]


def read_lock(path: Path) -> dict[str, Pin]:
    """The pins of a requirements lock, by canonical name."""
    text = re.sub(r"\\\n", " ", path.read_text())
    pins: dict[str, Pin] = {}
    for line in text.splitlines():
        if not line or line[0] in "# -":
            continue
        m = re.match(r"([A-Za-z0-9_.-]+)==(\S+)\s*(?:;\s*(.*?))?\s*(--hash=.*)?$", line)
        assert m, f"{path.name}: not a hash-pinned entry: {line[:120]!r}"
        hashes = tuple(re.findall(r"--hash=sha256:([0-9a-f]{64})", m.group(4) or ""))
        pins[canonicalize_name(m.group(1))] = Pin(m.group(2), m.group(3) or "", hashes)
    return pins


def _requirements(*groups: str) -> list[Requirement]:
    """pyproject's requirements: "runtime", "build" or an extra's name (ourselves left out)."""
    project = PYPROJECT["project"]
    out: list[str] = []
    for g in groups:
        if g == "runtime":
            out += project["dependencies"]
        elif g == "build":
            out += PYPROJECT["build-system"]["requires"]
        else:
            out += project["optional-dependencies"][g]
    reqs = [Requirement(r) for r in out]
    return [r for r in reqs if canonicalize_name(r.name) != "wheelchair-perception"]


def _check_pins(lock: dict[str, Pin], reqs: list[Requirement], name: str) -> None:
    for req in reqs:
        pin = lock.get(canonicalize_name(req.name))
        assert pin is not None, f"{name} lacks {req} (run `make lock`)"
        assert req.specifier.contains(pin.version, prereleases=True), (
            f"{name} pins {req.name}=={pin.version}, outside {req} (run `make lock`)"
        )


def test_the_locks_pin_every_requirement_with_hashes() -> None:
    runtime = read_lock(REPO / "requirements.lock")
    dev = read_lock(REPO / "requirements-dev.lock")
    _check_pins(runtime, _requirements("runtime", "build"), "requirements.lock")
    _check_pins(dev, _requirements("runtime", "bench", "dev"), "requirements-dev.lock")
    for lock_name, lock in (("requirements.lock", runtime), ("requirements-dev.lock", dev)):
        unhashed = [n for n, p in lock.items() if not p.hashes]
        assert not unhashed, f"{lock_name}: no hash for {unhashed}"
    # The chair's lock: no bench extra, no dev tools, and the very versions the tests ran.
    bench = {canonicalize_name(r.name) for r in _requirements("bench")}
    assert bench and not bench & runtime.keys(), bench & runtime.keys()
    assert not {canonicalize_name(n) for n in DEV_ONLY} & runtime.keys()
    differ = {
        n: (p.version, dev[n].version if n in dev else None)
        for n, p in runtime.items()
        if n not in dev or dev[n].version != p.version
    }
    assert not differ, f"requirements.lock and requirements-dev.lock disagree: {differ}"
    # Upper bounds where a major (0.x: a minor) version breaks us.
    for name in ("numpy", "opencv-contrib-python-headless", "open3d", "pydantic", "eclipse-zenoh"):
        (req,) = [r for r in _requirements("runtime") if r.name == name]
        assert any(s.operator == "<" for s in req.specifier), f"{name} has no upper bound"


def test_install_sh_installs_the_lock_then_the_package_alone(tmp_path: Path) -> None:
    """deploy/install.sh's venv steps (its dry run): the hash-checked lock, then --no-deps."""
    root = tmp_path / "root"
    argv = ["bash", str(REPO / "deploy/install.sh"), "--dry-run", "--root", str(root)]
    r = subprocess.run(
        [*argv, "--python", sys.executable],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    pips = [ln[2:].split() for ln in r.stdout.splitlines() if " -m pip " in ln]
    venv_py, src = f"{root}/opt/wheelchair/venv/bin/python", f"{root}/opt/wheelchair/src"
    assert [c[0] for c in pips] == [venv_py, venv_py], pips
    lock, package = pips
    assert "--require-hashes" in lock and lock[-2:] == ["-r", f"{src}/requirements.lock"], lock
    assert "--no-deps" in package and package[-1] == src, package
    assert (REPO / "requirements.lock").is_file()


# ----------------------------------------------------------------------------- lean install
@pytest.fixture(scope="module")
def lean_env(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    """The environment of a child process without the bench extra (and unbuffered)."""
    site = tmp_path_factory.mktemp("lean")
    (site / "sitecustomize.py").write_text(BLOCKER.format(blocked=BLOCKED))
    path = os.pathsep.join(p for p in (str(site), os.environ.get("PYTHONPATH", "")) if p)
    return {**os.environ, "PYTHONPATH": path, "PYTHONUNBUFFERED": "1"}


def _lean(
    env: dict[str, str], *args: str, cwd: Path = REPO, timeout_s: float = 120
) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        list(args), cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout_s
    )


def _product_packages() -> list[str]:
    """Every package of the install but bench/ (from pyproject's explicit package list)."""
    pkgs = PYPROJECT["tool"]["setuptools"]["packages"]
    return [p for p in pkgs if not p.startswith("wheelchair_perception.bench")]


def test_every_product_module_imports_without_the_bench_extra(lean_env: dict[str, str]) -> None:
    probe = textwrap.dedent(
        f"""
        import importlib, importlib.util, pkgutil, sys
        for name in {BLOCKED!r}:
            try:
                importlib.import_module(name)
            except ModuleNotFoundError:
                pass
            else:
                raise SystemExit(f"the blocker let {{name}} through")
            assert importlib.util.find_spec(name) is None, name
        done = []
        for pkg in {_product_packages()!r}:
            mod = importlib.import_module(pkg)
            done.append(pkg)
            for info in pkgutil.iter_modules(mod.__path__, pkg + "."):
                if not info.ispkg and not info.name.endswith(".__main__"):
                    importlib.import_module(info.name)
                    done.append(info.name)
        leaked = sorted(m for m in sys.modules if m.partition(".")[0] in {BLOCKED!r})
        assert not leaked, leaked
        print(len(done), "modules")
        """
    )
    r = _lean(lean_env, sys.executable, "-c", probe, timeout_s=240)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-4000:]
    count = int(r.stdout.split()[0])
    assert count >= 60, r.stdout  # the whole product, not a few packages


def test_the_cli_answers_without_the_bench_extra(lean_env: dict[str, str], tmp_path: Path) -> None:
    r = _lean(lean_env, *perception_argv("--help"))
    assert r.returncode == 0, r.stderr
    listed = {ln.split()[0] for ln in r.stdout.split("commands:")[1].splitlines() if ln.strip()}
    assert set(COMMANDS) <= listed, set(COMMANDS) - listed
    assert "perception --version" in r.stdout
    r = _lean(lean_env, *perception_argv("--version"))
    assert (r.returncode, r.stdout) == (0, f"perception {dist_version('wheelchair-perception')}\n")
    for cmd in ("serve", "capture", "controller", "echo", "record", "certs", "router"):
        r = _lean(lean_env, *perception_argv(cmd, "--help"))
        assert r.returncode == 0, (cmd, r.stderr[-2000:])
    # serve's config check: a bad field is refused naming it (the exit status and the message's
    # shape are the CLI's business, tested with it), a good config without its model exits 2.
    (tmp_path / "bad.json").write_text('{"workers": 0}')
    r = _lean(lean_env, *perception_argv("serve", "--config", str(tmp_path / "bad.json")))
    assert r.returncode in (1, 2) and "workers" in r.stderr, r.stderr[-2000:]
    assert "Traceback" not in r.stderr
    (tmp_path / "serve.json").write_text('{"workers": 1, "max_age_ms": 2000}')
    missing = tmp_path / "no-model"
    r = _lean(
        lean_env,
        *perception_argv(
            "serve", "--config", str(tmp_path / "serve.json"), "--model", str(missing)
        ),
    )
    assert r.returncode == 2 and f"model directory {missing} not found" in r.stderr, r.stderr
    # What needs the extra names it, in one line.
    r = _lean(
        lean_env,
        *perception_argv(
            "capture", "synthetic", "--record", str(tmp_path / "rec"), "--frames", "1"
        ),
    )
    assert r.returncode == 2, r.stderr[-2000:]
    errors = [ln for ln in r.stderr.splitlines() if ln.startswith("perception capture: error:")]
    assert len(errors) == 1 and "scikit-image" in errors[0], r.stderr
    assert "wheelchair-perception[bench]" in errors[0] and "Traceback" not in r.stderr


def test_what_needs_the_bench_extra_says_so_in_one_line(
    lean_env: dict[str, str], tmp_path: Path
) -> None:
    """The benchmarks and the simulator on the chair's install: exit 2, one line, the extra."""
    for args in (("bench", "2d", "--quick"), ("sim", "door")):
        r = _lean(lean_env, *perception_argv(*args, "--out", str(tmp_path / args[0])))
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1, (args, r.stderr[-3000:])
        assert lines[0].startswith(f"perception {args[0]}: error: needs the bench extra (")
        assert "wheelchair-perception[bench]" in lines[0]


def test_serve_turns_frames_into_detections_without_the_bench_extra(
    lean_env: dict[str, str],
    room_model: Path,
    room_recording: Path,
    hub: Listener,
    tmp_path: Path,
) -> None:
    """The chair's processes (capture replay, serve and its worker) with no bench extra."""
    (tmp_path / "serve.json").write_text('{"workers": 1, "max_age_ms": 2000}')
    procs: list[subprocess.Popen[bytes]] = []
    logs = {name: tmp_path / f"{name}.log" for name in ("serve", "capture")}
    try:
        for name, args in (
            (
                "serve",
                ("serve", "--model", str(room_model), "--config", str(tmp_path / "serve.json")),
            ),
            ("capture", ("capture", "replay", str(room_recording), "--rate", "10", "--loop")),
        ):
            with logs[name].open("wb") as out:
                procs.append(
                    subprocess.Popen(
                        perception_argv(*args, "--connect", hub.endpoint),
                        cwd=REPO,
                        env=lean_env,
                        stdout=out,
                        stderr=subprocess.STDOUT,
                    )
                )
            if name == "serve":
                wait_ready(hub, 1, procs[0], logs["serve"])
        wait_for(
            lambda: sum(len(s.detections) for s in hub.sets) >= 3,
            WORKER_START_S,
            "detections from the lean serve",
        )
        for proc, name in zip(reversed(procs), ("capture", "serve"), strict=True):
            code = stop_child(proc, signals=(signal.SIGINT,), timeout_s=30)
            assert code == 0, (name, code, logs[name].read_text()[-3000:])
    finally:
        for proc in procs:
            stop_child(proc, signals=(signal.SIGKILL,), timeout_s=10)
    for name, log in logs.items():
        text = log.read_text()
        assert "Traceback" not in text and "blocked" not in text, (name, text[-3000:])
    assert {d.label for s in hub.sets for d in s.detections} & {"desk", "door", "bed"}
