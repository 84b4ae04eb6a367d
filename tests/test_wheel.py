"""A regular (non-editable) install: one import root, package data from the wheel, no repo."""

from __future__ import annotations

import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


def _run(cmd: list[str | Path], cwd: Path, **kw: object) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(c) for c in cmd], cwd=cwd, capture_output=True, text=True, timeout=300, **kw
    )


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A fresh venv with the wheel installed (dependencies from this environment)."""
    tmp = tmp_path_factory.mktemp("wheel")
    dist = tmp / "dist"
    r = _run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            dist,
            REPO,
        ],
        cwd=tmp,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    (whl,) = dist.glob("*.whl")
    tops = {n.split("/")[0] for n in zipfile.ZipFile(whl).namelist()}
    assert tops == {"wheelchair_perception", whl.name.split("-")[0] + "-0.1.0.dist-info"} or all(
        t.startswith("wheelchair_perception") for t in tops
    ), tops
    venv = tmp / "venv"
    r = _run([sys.executable, "-m", "venv", "--without-pip", venv], cwd=tmp)
    assert r.returncode == 0, r.stderr
    site = Path(sysconfig.get_path("purelib", vars={"base": str(venv), "platbase": str(venv)}))
    # The dependencies (Open3D, OpenCV, …) come from this environment: a directory added by a
    # .pth file is searched, but its own .pth files (our editable install's finder) are not.
    deps = [p for p in sys.path if p.endswith("site-packages")]
    (site / "deps.pth").write_text("\n".join(deps) + "\n")
    r = _run(
        [
            sys.executable,
            "-m",
            "pip",
            "--python",
            venv / "bin" / "python",
            "install",
            "-q",
            "--no-deps",
            "--no-index",
            "--ignore-installed",
            whl,
        ],
        cwd=tmp,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    return venv


def test_cli_runs_from_the_wheel(installed: Path, tmp_path: Path) -> None:
    perception = installed / "bin" / "perception"
    for args in (["--help"], ["demo", "--help"], ["serve", "--help"], ["schemas", "--check"]):
        r = _run([perception, *args], cwd=tmp_path)
        assert r.returncode == 0, (args, r.stdout[-500:], r.stderr[-2000:])


def test_one_import_root_and_package_data(installed: Path, tmp_path: Path) -> None:
    py = installed / "bin" / "python"
    for name in ("service", "schemas", "drivers", "clients", "plumbing", "bench"):
        r = _run([py, "-c", f"import {name}"], cwd=tmp_path)
        assert r.returncode != 0 and "No module named" in r.stderr, (name, r.stderr)
    probe = (
        "import wheelchair_perception.service.daemon.serve as w, pathlib\n"
        "from wheelchair_perception.plumbing.bus import DEFAULT_CONFIG\n"
        "from wheelchair_perception.schemas.export import JSON_DIR\n"
        "from importlib.resources import files\n"
        f"assert pathlib.Path(w.__file__).is_relative_to({str(installed)!r}), w.__file__\n"
        "assert DEFAULT_CONFIG.is_file(), DEFAULT_CONFIG\n"
        "assert (JSON_DIR / 'DetectionSet.json').is_file()\n"
        "static = files('wheelchair_perception.clients') / 'dashboard' / 'static'\n"
        "assert (static / 'index.html').is_file()\n"
        "assert (files('wheelchair_perception.deploy') / 'systemd/wheelchair-perception.service')"
        ".is_file()\n"
        "assert (files('wheelchair_perception.deploy') / 'systemd/enroll/"
        "wheelchair-dashboard-enroll.conf').is_file()\n"
    )
    r = _run([py, "-c", probe], cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]


def test_smoke_tests_pass_against_the_wheel(installed: Path, tmp_path: Path) -> None:
    """The wire-contract tests, importing the installed package (not the source tree)."""
    r = _run(
        [
            installed / "bin" / "python",
            "-m",
            "pytest",
            "-q",
            "-p",
            "no:cacheprovider",
            "--import-mode=importlib",
            "--rootdir",
            tmp_path,
            "-c",
            "/dev/null",
            REPO / "tests" / "schemas",
        ],
        cwd=tmp_path,
    )
    assert r.returncode == 0, r.stdout[-3000:]
    assert " passed" in r.stdout
