"""The reload control key: a real ``perception serve`` swaps its model when asked, refuses what
it may not load, and keeps the old model when the new one fails.

Real processes and Zenoh on loopback: capture replay → serve (tracked mode, 2 workers, the
folder watch off, so that only the key can start a swap) → the test's hub; the requests are
sent by the real ``perception reload`` command.
"""

from __future__ import annotations

import itertools
import json
import re
import shutil
import signal
import subprocess
from pathlib import Path
from typing import Any

import pytest
from wheelchair_perception.plumbing.children import perception_argv, unbuffered_env
from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.control import ReloadReply
from wheelchair_perception.schemas.wire import decode
from wheelchair_perception.service.daemon.control import ReloadRefusedError, resolve_model_dir
from wheelchair_perception.service.daemon.swap import model_id

from tests.helpers import (
    REPO,
    WORKER_START_S,
    Listener,
    start_capture,
    start_serve,
    stop,
    wait_for,
    wait_ready,
)

#: The client's wait: a new model's workers start within the harness's bound for a start.
RELOAD_TIMEOUT_S = 2 * WORKER_START_S


def _reload(hub: Listener, *extra: str) -> tuple[int, dict[str, Any] | None, str]:
    """Run ``perception reload --json EXTRA`` on the hub: (exit status, reply, stderr)."""
    r = subprocess.run(
        perception_argv(
            "reload", "--connect", hub.endpoint, "--json", "--timeout", str(RELOAD_TIMEOUT_S)
        )
        + list(extra),
        cwd=REPO,
        env=unbuffered_env(),
        capture_output=True,
        text=True,
        timeout=RELOAD_TIMEOUT_S + 60,
    )
    reply = json.loads(r.stdout) if r.stdout.strip() else None
    return r.returncode, reply, r.stderr


def _model_copy(src: Path, dst: Path, tag: str) -> Path:
    """A copy of a model with a different manifest (so a different model id)."""
    shutil.copytree(src, dst)
    (dst / "manifest.json").write_text((dst / "manifest.json").read_text() + "\n" * len(tag))
    return dst


def _events(log: Path, event: str) -> list[str]:
    return re.findall(rf"event={event}\b[^\n]*", log.read_text())


def _errors(hub: Listener) -> dict[str, int]:
    with hub.lock:
        return dict(hub.metrics[-1].errors) if hub.metrics else {}


def _more_sets(hub: Listener, n: int, what: str) -> None:
    with hub.lock:
        start = len(hub.sets)
    wait_for(lambda: len(hub.sets) >= start + n, 60, what)


def test_reload_by_the_control_key(
    room_model: Path, room_recording: Path, hub: Listener, tmp_path: Path
) -> None:
    root = tmp_path / "models"
    root.mkdir()
    model_dir = root / "room"
    shutil.copytree(room_model, model_dir)
    v2 = _model_copy(room_model, root / "v2", "v2")
    broken = _model_copy(room_model, root / "broken", "b")
    (broken / "bof.npz").write_bytes(b"not a model")
    outside = _model_copy(room_model, tmp_path / "outside", "o")
    config = {
        "workers": 2,
        "max_age_ms": 2000,
        "metrics_period_s": 0.5,
        "watch_model": False,
        "reload_root": str(root),
    }
    serve = start_serve(model_dir, hub, tmp_path, config=config)
    log = tmp_path / "serve.log"
    capture = None
    try:
        wait_ready(hub, 2, serve, log)
        capture = start_capture(room_recording, hub, tmp_path / "capture.log", "--loop")
        wait_for(lambda: len(hub.sets) >= 10, 90, "DetectionSets before the reload")

        # 1. A good model under the root, by its relative name: switched, then answered.
        code, reply, err = _reload(hub, "--model", "v2", "--by", "test")
        assert code == 0, (err, log.read_text()[-3000:])
        assert reply is not None and reply["ok"] and reply["error"] is None
        assert reply["model_id"] == model_id(v2) and reply["switched_ns"] > 0
        assert _events(log, "model_swapped") and "by='test'" in log.read_text()
        _more_sets(hub, 10, "DetectionSets after the reload")

        # 2. A model that fails to load: the old one (v2) keeps running, the reply says why.
        code, reply, err = _reload(hub, "--model", str(broken))
        assert code == 1, err
        assert reply is not None and not reply["ok"] and reply["switched_ns"] is None
        assert "failed to load" in reply["error"] and reply["model_id"] == model_id(v2)
        wait_for(lambda: _errors(hub).get("model_reload", 0) == 1, 10, "model_reload in Metrics")
        _more_sets(hub, 10, "DetectionSets after the failed reload")

        # 3. Folders outside the root (absolute, or by '..'), and a folder that is not a model:
        # refused at once, counted, nothing started.
        for bad, why in (
            (str(outside), "outside the allowed root"),
            ("../outside", "outside the allowed root"),
            ("missing", "not a folder"),
        ):
            code, reply, err = _reload(hub, "--model", bad)
            assert code == 1, err
            assert reply is not None and why in reply["error"], reply
            assert reply["model_id"] == model_id(v2)
        wait_for(lambda: _errors(hub).get("reload_refused", 0) == 3, 10, "reload_refused")

        # 4. A payload that is not a ReloadRequest is answered with the decoder's error; a
        # wildcard query that only intersects the key starts nothing and gets no reload reply.
        replies = list(hub.session.get(keys.control_reload(), payload=b"\xc1", timeout=10))
        got = decode(bytes(replies[0].ok.payload.to_bytes()), ReloadReply)
        assert not got.ok and got.error and "msgpack" in got.error
        wild = list(hub.session.get("wheelchair/jiaolong/perception/control/*", timeout=2))
        assert [r for r in wild if r.ok] == []

        # 5. No request: the service's own folder (now v2) is loaded again.
        code, reply, err = _reload(hub)
        assert code == 0 and reply is not None and reply["model_id"] == model_id(v2), err
        assert len(_events(log, "model_swapped")) == 2

        assert serve.poll() is None, log.read_text()[-3000:]
        with hub.lock:
            seqs = [s.seq for s in hub.sets]
        assert all(b > a for a, b in itertools.pairwise(seqs)), seqs
        errors = _errors(hub)
        assert errors.get("worker_died", 0) == 0, errors
        assert errors.get("reload_wire", 0) == 1, errors
    finally:
        if capture is not None:
            stop(capture, signal.SIGINT)
        assert stop(serve, signal.SIGINT) == 0, log.read_text()[-3000:]


# ----------------------------------------------------------------------------- the path check


@pytest.fixture
def tree(tmp_path: Path) -> dict[str, Path]:
    root = tmp_path / "root"
    for name in ("own", "other"):
        (root / name).mkdir(parents=True)
        (root / name / "manifest.json").write_text("{}")
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "manifest.json").write_text("{}")
    (root / "link").symlink_to(tmp_path / "out")
    (root / "empty").mkdir()
    return {"root": root, "own": root / "own", "other": root / "other", "out": tmp_path / "out"}


def test_resolve_model_dir_allows_only_the_root(tree: dict[str, Path]) -> None:
    root, own = tree["root"], tree["own"]
    assert resolve_model_dir(None, own, root) == own.resolve()
    assert resolve_model_dir("other", own, root) == tree["other"].resolve()
    assert resolve_model_dir(str(tree["other"]), own, root) == tree["other"].resolve()
    for bad, why in (
        (str(tree["out"]), "outside the allowed root"),
        ("../out", "outside the allowed root"),
        ("link", "outside the allowed root"),  # a symbolic link out of the root
        ("empty", "no manifest.json"),
        ("nothing", "not a folder"),
    ):
        with pytest.raises(ReloadRefusedError, match=why):
            resolve_model_dir(bad, own, root)


def test_without_a_root_only_the_own_folder(tree: dict[str, Path]) -> None:
    own = tree["own"]
    assert resolve_model_dir(None, own, None) == own.resolve()
    assert resolve_model_dir(str(own), own, None) == own.resolve()
    with pytest.raises(ReloadRefusedError, match="no reload_root is configured"):
        resolve_model_dir(str(tree["other"]), own, None)
