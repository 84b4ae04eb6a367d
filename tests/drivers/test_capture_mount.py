"""A live camera is never published without its mount unless asked (issue 12, point 2)."""

from __future__ import annotations

import shlex
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def _perception(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "wheelchair_perception.cli", *args],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
    )


def test_live_capture_without_mount_is_refused() -> None:
    r = _perception("capture", "openni2", "--connect", "tcp/127.0.0.1:9")
    assert r.returncode == 2
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("perception capture openni2: error:"), r.stderr
    assert "--mount" in err[0] and "Traceback" not in r.stderr


def test_unreadable_mount_is_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "mount.json"
    bad.write_text('{"tilt_deg": 400}')
    r = _perception("capture", "openni2", "--mount", str(bad), "--connect", "tcp/127.0.0.1:9")
    assert r.returncode == 2
    assert r.stderr.startswith("perception capture openni2: error: --mount"), r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "tilt_deg" in r.stderr
    assert "Traceback" not in r.stderr


def test_installed_capture_unit_passes_the_mount_file() -> None:
    env = (REPO / "deploy" / "systemd" / "perception.env").read_text().splitlines()
    capture = next(x.split("=", 1)[1] for x in env if x.startswith("WHEELCHAIR_CAPTURE="))
    words = shlex.split(capture)
    assert words[0] == "openni2"
    assert words[words.index("--mount") + 1] == "/etc/wheelchair/mount.json"
    install = (REPO / "deploy" / "install.sh").read_text()
    assert 'write_json_if_missing "$ETC/mount.json"' in install


def test_capture_of_a_missing_recording_is_a_usage_error(tmp_path: Path) -> None:
    r = _perception("capture", "replay", str(tmp_path / "nothing"), "--connect", "tcp/127.0.0.1:9")
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith("perception capture: error: recording")
    assert "Traceback" not in r.stderr
