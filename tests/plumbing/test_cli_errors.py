"""Every command given an unusable Zenoh option: one line ``perception <command>: error: …``.

Real ``perception`` processes (``python -m …cli``), started together: each imports its
whole stack, which takes seconds on a loaded machine.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from tests.helpers import REPO, free_port

# Generous: a bound on a process that imports OpenCV / Open3D on a loaded 2-core machine, not a
# performance figure (each exits as soon as it parses its options and builds the config).
EXIT_TIMEOUT_S = 120.0


def _commands(tmp: Path) -> dict[str, list[str]]:
    model = tmp / "model"  # serve checks that the model directory exists before Zenoh
    model.mkdir()
    return {
        "serve": ["serve", "--model", str(model)],
        "controller": ["controller"],
        "dashboard": ["dashboard", "--port", "0"],
        "echo": ["echo"],
        "capture": ["capture", "synthetic"],
        "record": ["record", str(tmp / "rec")],
        "query": ["query"],
        "router": ["router"],
    }


def _run_all(argvs: dict[str, list[str]]) -> dict[str, subprocess.CompletedProcess[str]]:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    procs = {
        name: subprocess.Popen(
            [sys.executable, "-m", "wheelchair_perception.cli", *argv],
            cwd=REPO,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for name, argv in argvs.items()
    }
    done = {}
    try:
        for name, proc in procs.items():
            out, err = proc.communicate(timeout=EXIT_TIMEOUT_S)
            done[name] = subprocess.CompletedProcess(proc.args, proc.returncode, out, err)
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    return done


def test_a_missing_zenoh_config_is_one_line_and_exit_2(tmp_path: Path) -> None:
    missing = tmp_path / "nowhere" / "zenoh.json5"
    argvs = {
        name: [*argv, "--zenoh-config", str(missing)] for name, argv in _commands(tmp_path).items()
    }
    results = _run_all(argvs)
    for name, r in results.items():
        expected = f"perception {name}: error: zenoh config {missing} does not exist"
        assert "Traceback" not in r.stderr, f"{name}:\n{r.stderr}"
        assert r.stderr.strip().splitlines() == [expected], f"{name}:\n{r.stderr}"
        assert r.returncode == 2, f"{name}: rc {r.returncode}"
    assert not (tmp_path / "rec").exists(), "record made its folder before failing"


def test_bad_endpoints_and_a_refused_session_are_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.json5"
    bad.write_text('{ mode: "peer", nope ')
    results = _run_all(
        {
            "bad-file": ["echo", "--zenoh-config", str(bad)],
            "bad-connect": ["query", "--connect", "nowhere"],
            # A client with no router to reach: Zenoh refuses to open.
            "refused": ["echo", "--mode", "client", "--connect", f"tcp/127.0.0.1:{free_port()}"],
        }
    )
    for name, (cmd, start, rc) in {
        "bad-file": ("echo", f"perception echo: error: zenoh config {bad}: ", 2),
        "bad-connect": ("query", "perception query: error: --connect nowhere: Endpoints must", 2),
        "refused": ("echo", "perception echo: error: cannot open the Zenoh session: ", 1),
    }.items():
        r = results[name]
        lines = r.stderr.strip().splitlines()
        assert "Traceback" not in r.stderr, f"{name}:\n{r.stderr}"
        assert len(lines) == 1 and lines[0].startswith(start), f"{name} ({cmd}):\n{r.stderr}"
        assert r.returncode == rc, f"{name}: rc {r.returncode}"
