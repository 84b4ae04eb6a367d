"""A new model in a running service's folder: swapped in by fresh workers, a broken one refused.

Real processes and Zenoh on loopback: capture replay → serve (tracked mode, 2 workers) → the
test's hub. The model folder is replaced the way `perception enroll`/`train` replace it (a
complete folder renamed into place).
"""

from __future__ import annotations

import itertools
import os
import re
import shutil
import signal
from pathlib import Path

from tests.helpers import Listener, start_capture, start_serve, stop, wait_for, wait_ready


def _replace(model_dir: Path, new: Path) -> None:
    """Rename a complete model folder into place (the old one aside, then removed)."""
    aside = model_dir.with_name(model_dir.name + ".old")
    os.replace(model_dir, aside)
    os.replace(new, model_dir)
    shutil.rmtree(aside)


def _events(log: Path, event: str) -> list[str]:
    return re.findall(rf"event={event}\b[^\n]*", log.read_text())


def test_model_swap_and_a_broken_model(
    room_model: Path, room_recording: Path, hub: Listener, tmp_path: Path
) -> None:
    model_dir = tmp_path / "model"
    shutil.copytree(room_model, model_dir)
    config = {"workers": 2, "max_age_ms": 2000, "metrics_period_s": 0.5}
    serve = start_serve(model_dir, hub, tmp_path, config=config)
    log = tmp_path / "serve.log"
    capture = None
    try:
        wait_ready(hub, 2, serve, log)
        capture = start_capture(room_recording, hub, tmp_path / "capture.log", "--loop")
        wait_for(lambda: len(hub.sets) >= 10, 90, "DetectionSets before the swap")

        # 1. A good model (the same arrays, a new manifest: a new folder) is swapped in.
        new = tmp_path / "new"
        shutil.copytree(room_model, new)
        (new / "manifest.json").write_text((new / "manifest.json").read_text() + "\n")
        _replace(model_dir, new)
        wait_for(lambda: _events(log, "model_swapped"), 120, "the model swap")
        with hub.lock:
            n_at_swap = len(hub.sets)
        wait_for(lambda: len(hub.sets) >= n_at_swap + 10, 60, "DetectionSets after the swap")
        assert _events(log, "model_worker_swapped")

        # 2. A broken model (an array that does not match its checksum) is refused.
        broken = tmp_path / "broken"
        shutil.copytree(room_model, broken)
        (broken / "bof.npz").write_bytes(b"not a model")
        _replace(model_dir, broken)
        wait_for(lambda: _events(log, "model_reload_failed"), 120, "the refused model")

        def reload_errors() -> int:
            with hub.lock:
                return max((m.errors.get("model_reload", 0) for m in hub.metrics), default=0)

        wait_for(lambda: reload_errors() >= 1, 10, "model_reload in Metrics")
        with hub.lock:
            n_at_failure = len(hub.sets)
        wait_for(lambda: len(hub.sets) >= n_at_failure + 10, 60, "DetectionSets after it")
        assert serve.poll() is None, log.read_text()[-3000:]
        # Published in order throughout, and no worker lost on the way.
        with hub.lock:
            seqs = [s.seq for s in hub.sets]
            errors = dict(hub.metrics[-1].errors)
        assert all(b > a for a, b in itertools.pairwise(seqs)), seqs
        assert errors.get("worker_died", 0) == 0, errors
        assert errors.get("model_reload", 0) == 1, errors
    finally:
        if capture is not None:
            stop(capture, signal.SIGINT)
        assert stop(serve, signal.SIGINT) == 0, log.read_text()[-3000:]
