"""``perception bench memory``: the per-process table, its roles and the smaps grouping."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from wheelchair_perception.bench.memory import group_of, measure_tree, smaps_by_group, table
from wheelchair_perception.service.daemon.handles import worker_context

pytestmark = pytest.mark.skipif(not Path("/proc/self/smaps").exists(), reason="Linux procfs")


def _wait(conn: object) -> None:
    conn.recv_bytes()  # type: ignore[attr-defined]


def test_group_of_names_the_libraries() -> None:
    assert group_of("/x/site-packages/numpy/core/_multiarray_umath.so") == "numpy"
    assert group_of("/x/site-packages/cv2/cv2.abi3.so") == "cv2"
    assert group_of("/x/site-packages/open3d/cpu/pybind.so") == "open3d"
    assert group_of("/x/site-packages/sklearn/svm/_liblinear.so") == "sklearn"
    assert group_of("/x/site-packages/zenoh/zenoh.abi3.so") == "zenoh"
    assert group_of("[heap]") == "anon"
    assert group_of("") == "anon"
    assert group_of("/models/m/detector.npy", "/models/m") == "model files"
    assert group_of("/usr/lib/libfoo.so") == "other files"


def test_smaps_by_group_sees_an_array_as_anonymous_memory() -> None:
    before = smaps_by_group(os.getpid())["anon"]["uss_mb"]
    a = np.ones(64 * 2**20 // 8)  # 64 MiB, touched
    after = smaps_by_group(os.getpid())["anon"]["uss_mb"]
    assert after - before > 50, (before, after)
    del a


def test_measure_tree_names_forkserver_workers_and_sums(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("PERCEPTION_WORKER_START", "forkserver")
    ctx = worker_context()
    parent, child = ctx.Pipe()
    proc = ctx.Process(target=_wait, args=(child,), daemon=True)
    proc.start()
    try:
        m = measure_tree(os.getpid())
        roles = {r["pid"]: r["role"] for r in m["processes"]}
        assert roles[os.getpid()] == "parent"
        assert roles[proc.pid] == "worker"
        assert "forkserver (parent)" in roles.values()
        assert m["pss_sum_mb"] == pytest.approx(sum(r["pss_mb"] for r in m["processes"]))
        assert m["rss_sum_mb"] >= m["pss_sum_mb"] >= m["uss_sum_mb"] > 0
        text = table(m)
        assert f"worker{'':<16}{proc.pid:>8}" in text
        json.dumps(m)  # what memory.json holds
    finally:
        parent.send_bytes(b"")
        proc.join(10)


def test_worker_start_method_knob() -> None:
    code = (
        "from wheelchair_perception.service.daemon.handles import worker_context;"
        "print(worker_context().get_start_method())"
    )
    env = {k: v for k, v in os.environ.items() if k != "PERCEPTION_WORKER_START"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.stdout.strip() == "spawn"
    env["PERCEPTION_WORKER_START"] = "forkserver"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.stdout.strip() == "forkserver"
    env["PERCEPTION_WORKER_START"] = "fork"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.returncode != 0 and "expected forkserver or spawn" in out.stderr


def test_main_reads_a_running_process_and_writes_json(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from wheelchair_perception.bench.memory import main

    assert main(["--out", str(tmp_path), "--pid", str(os.getpid()), "--samples", "1"]) == 0
    m = json.loads((tmp_path / "memory.json").read_text())
    assert m["processes"][0]["pid"] == os.getpid() and m["pss_sum_mb"] > 0
    assert "PSS by library" in capsys.readouterr().out


def test_main_refuses_a_pid_that_does_not_exist(tmp_path: Path) -> None:
    from wheelchair_perception.bench.memory import main

    with pytest.raises(SystemExit) as exc:
        main(["--out", str(tmp_path), "--pid", "999999999"])
    assert exc.value.code == 2


def test_bench_memory_reads_a_real_daemon(
    room_model: Path, room_recording: Path, tmp_path: Path
) -> None:
    """Smoke: serve + 30 Hz replay started, every process read, roles from the tree."""
    from wheelchair_perception.bench.memory import main

    args = ["--out", str(tmp_path), "--model", str(room_model), "--recording", str(room_recording)]
    assert main([*args, "--settle", "4", "--samples", "1"]) == 0
    m = json.loads((tmp_path / "memory.json").read_text())
    roles = sorted(r["role"] for r in m["processes"] if r["role"] != "resource tracker")
    assert roles == ["3D helper", "3D helper", "parent", "worker", "worker"], roles
    assert all("open3d" not in r["by_group"] for r in m["processes"])  # default backend
    assert m["rss_sum_mb"] >= m["pss_sum_mb"] > 0
