"""``perception bench enroll --swap``: the model swap's targets under 30 Hz input (issue 18).

The cabinet pass of ``perception bench enroll`` (``bench/enroll_pass.py``) is written as a
recording and replayed in a loop at 30 Hz (preloaded) into a real ``perception serve`` (tracked
mode, 2 workers) that runs the base model, which does not know the cabinet. Two runs, the same
window each, back to back:

- **swap**: a third of the way into the window the bench asks for the model with the cabinet
  enrolled on the control key (``…/perception/control/reload``, the real queryable), and waits
  for the reply (its ``switched_ns``);
- **baselines**: the same window without a request, once with the base model, once with the
  enrolled one (which tracks the cabinet: more work a frame), so that the swap run's losses are
  compared with what the same window loses without a swap (the base model's rate until the
  switch, the enrolled model's after it).

Figures, from the DetectionSets this process receives and the service's Metrics: frames not
published (``seq`` gaps), out-of-order sets, the slot's drops and the stale count, each run and
the swap's extra over the baseline (target 0); the first detection of the new class after the
switch (target ≤ 1 s, by the service's own clock: ``published_ns − switched_ns``), and that none
came before it. The swap's candidate loads while the old workers run, so on a loaded machine its
CPU is taken from them: the figures say what this machine does, with its load average.

``--quick`` (tests): the 3 s pass into the 2-photo model, a 10 s window (60 s without).
"""

from __future__ import annotations

import itertools
import json
import os
import signal
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

from wheelchair_perception.plumbing.children import perception_argv, stop_child
from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.control import ReloadReply, ReloadRequest
from wheelchair_perception.schemas.detections import DetectionSet, Metrics
from wheelchair_perception.schemas.wire import decode

RATE_HZ = 30.0
WORKERS = 2
#: The swap's target: the first detection of the new class this soon after the switch, s.
FIRST_DETECTION_TARGET_S = 1.0
#: Bounds of one run's waits, s (a serve start under load: tests/helpers.py WORKER_START_S).
START_S = 120.0
RELOAD_S = 200.0
#: The swap run goes on after the switch until the new class is published, at most this, s.
AFTER_SWITCH_MAX_S = 30.0


def prepare(out: Path, quick: bool) -> tuple[Path, Path, str]:
    """The models (``root/base``, ``root/enrolled``) and the pass's recording, written once.

    Returns:
        (the models' root, the recording folder, the new class's label).
    """
    from threadpoolctl import threadpool_limits
    from wheelchair_perception.clients.tools.record import RecordingWriter
    from wheelchair_perception.service.enroll import enroll
    from wheelchair_perception.service.vision2d.store import save_model

    from .enroll import DISTANCE_M, LABEL, base_model
    from .enroll_pass import PassRenderer, object_scene, orbit

    seconds, rate = (3.0, 8.0) if quick else (10.0, 15.0)
    root = out / "models"
    recording = out / "recording"
    if (root / "enrolled" / "manifest.json").exists() and (recording / "rgb.txt").exists():
        return root, recording, LABEL
    renderer = PassRenderer(object_scene(LABEL), seed=1)
    frames = [
        renderer.render(p, i)[0]
        for i, p in enumerate(orbit(seconds, rate, 45.0, 15.0, DISTANCE_M[LABEL]))
    ]
    writer = RecordingWriter(recording)
    t0 = time.time_ns()
    for i, f in enumerate(frames):
        # The pass's own spacing: replayed at --rate 30 it plays faster, which only makes the
        # tracker's work harder.
        writer.add_frame(f.model_copy(update={"seq": i, "stamp_ns": t0 + int(i * 1e9 / rate)}))
    writer.close()
    base = base_model(quick)
    with threadpool_limits(limits=1):
        enrolled, _ = enroll(frames, LABEL, base=base, source="bench:swap-pass")
    save_model(base, root / "base", force=True)
    save_model(enrolled, root / "enrolled", force=True)
    return root, recording, LABEL


class _Inbox:
    """This process's subscriber: every DetectionSet and Metrics of the service."""

    def __init__(self, session: Any) -> None:
        self.sets: list[DetectionSet] = []
        self.metrics: list[Metrics] = []
        self.lock = threading.Lock()
        self.subs = [
            session.declare_subscriber(keys.detections(), self._on_set),
            session.declare_subscriber(keys.metrics(), self._on_metrics),
        ]

    def _on_set(self, sample: Any) -> None:
        ds = decode(bytes(sample.payload.to_bytes()), DetectionSet)
        with self.lock:
            self.sets.append(ds)

    def _on_metrics(self, sample: Any) -> None:
        m = decode(bytes(sample.payload.to_bytes()), Metrics)
        with self.lock:
            self.metrics.append(m)

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()


def _wait_workers(session: Any, serve: subprocess.Popen[bytes]) -> None:
    deadline = time.monotonic() + START_S
    want = {"serve", *(f"serve-worker-{i}" for i in range(WORKERS))}
    while time.monotonic() < deadline:
        if serve.poll() is not None:
            raise RuntimeError(f"perception serve exited with {serve.returncode}")
        names = {
            str(r.ok.key_expr).rsplit("/", 1)[-1]
            for r in session.liveliness().get(keys.alive(), timeout=0.5)
            if r.ok
        }
        if want <= names:
            return
        time.sleep(0.2)
    raise RuntimeError(f"the service's workers were not ready within {START_S:g} s")


def _reload(session: Any, result: dict[str, Any]) -> None:
    """The control-key request (a thread): the reply and when it came."""
    from wheelchair_perception.clients.tools.reload import ask

    result["asked_ns"] = time.time_ns()
    replies = ask(session, keys.DEFAULT_ROBOT, ReloadRequest(model_dir="enrolled"), RELOAD_S)
    result["answered_ns"] = time.time_ns()
    for r in replies:
        if r.ok is not None:
            result["reply"] = decode(bytes(r.ok.payload.to_bytes()), ReloadReply)
            return


def _after_switch(inbox: _Inbox, result: dict[str, Any], min_s: float) -> None:
    """Go on after the reply: at least ``min_s``, and until the new class is first published
    after the switch (at most ``AFTER_SWITCH_MAX_S``), so a slow swap still gets its figure."""
    from .enroll import LABEL

    reply: ReloadReply | None = result.get("reply")
    t_end_min = time.monotonic() + min_s
    t_end_max = time.monotonic() + max(min_s, AFTER_SWITCH_MAX_S)
    sw = reply.switched_ns if reply is not None and reply.ok else None

    def seen() -> bool:
        with inbox.lock:
            return any(
                (ds.published_ns or 0) >= (sw or 0) and any(d.label == LABEL for d in ds.detections)
                for ds in inbox.sets
            )

    while time.monotonic() < t_end_max:
        if time.monotonic() >= t_end_min and (sw is None or seen()):
            return
        time.sleep(0.2)


def one_run(
    root: Path,
    recording: Path,
    window_s: float,
    swap_at_s: float | None,
    log_path: Path,
    *,
    model: str = "base",
    serve_config: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """One run: serve on ``root/<model>``, 30 Hz in, the window; a reload at ``swap_at_s``."""
    import zenoh
    from wheelchair_perception.plumbing.bus import zenoh_config

    from .demo import free_port

    hub, serve_ep = (f"tcp/127.0.0.1:{free_port()}" for _ in range(2))
    config = root.parent / "serve.json"
    config.write_text(
        json.dumps(
            {
                "watch_model": False,
                "reload_root": str(root),
                "max_age_ms": 1000,
                **(serve_config or {}),
            }
        )
    )
    session = zenoh.open(zenoh_config(listen=[hub]))
    inbox = _Inbox(session)
    common = ["--log-level", "INFO"]
    with open(log_path, "wb") as log_file:
        serve = subprocess.Popen(
            perception_argv(
                "serve", "--model", str(root / model), "--workers", str(WORKERS),
                "--config", str(config), "--connect", hub, "--listen", serve_ep, *common,
            ),
            stdout=log_file,
            stderr=subprocess.STDOUT,
        )  # fmt: skip
    capture = None
    result: dict[str, Any] = {}
    try:
        _wait_workers(session, serve)
        capture = subprocess.Popen(
            perception_argv(
                "capture", "replay", str(recording), "--rate", str(RATE_HZ), "--loop",
                "--preload", "--connect", serve_ep, "--log-level", "WARNING",
            )
        )  # fmt: skip
        deadline = time.monotonic() + START_S
        while not inbox.sets and time.monotonic() < deadline:
            time.sleep(0.2)
        if not inbox.sets:
            raise RuntimeError("no DetectionSet arrived: the capture or the service failed")
        time.sleep(3.0)  # warm-up: first recognitions, caches
        with inbox.lock:
            inbox.sets.clear()
            m0 = inbox.metrics[-1]
        t0 = time.monotonic()
        result["t0_ns"] = time.time_ns()
        thread = None
        if swap_at_s is not None:
            time.sleep(swap_at_s)
            thread = threading.Thread(target=_reload, args=(session, result), daemon=True)
            thread.start()
        while time.monotonic() - t0 < window_s:
            time.sleep(0.2)
        if thread is not None:
            thread.join(RELOAD_S)
            _after_switch(inbox, result, min_s=window_s / 3)
        elapsed = time.monotonic() - t0
        time.sleep(1.5)  # the last Metrics of the window
        with inbox.lock:
            sets = list(inbox.sets)
            m1 = inbox.metrics[-1]
    finally:
        if capture is not None:
            stop_child(capture, signals=(signal.SIGINT,), timeout_s=15, kill_timeout_s=2)
        stop_child(serve, signals=(signal.SIGINT,), timeout_s=20, kill_timeout_s=2)
        inbox.close()
        session.close()
    return _figures(sets, m0, m1, elapsed, result)


def _figures(
    sets: list[DetectionSet], m0: Metrics, m1: Metrics, elapsed: float, result: dict[str, Any]
) -> dict[str, Any]:
    from .enroll import LABEL

    seqs = [ds.seq for ds in sets]
    doc: dict[str, Any] = {
        "window_s": round(elapsed, 2),
        "frames_in": m1.frames_in - m0.frames_in,
        "published": len(sets),
        "seq_missing": int(sum(max(0, b - a - 1) for a, b in itertools.pairwise(seqs))),
        "out_of_order": int(sum(1 for a, b in itertools.pairwise(seqs) if b <= a)),
        "dropped": m1.dropped - m0.dropped,
        "stale": m1.stale - m0.stale,
        "errors": {k: v - m0.errors.get(k, 0) for k, v in m1.errors.items()},
        "t0_ns": result["t0_ns"],  # the window's start, wall clock
    }
    if "asked_ns" not in result:
        return doc
    reply: ReloadReply | None = result.get("reply")
    doc["reply"] = None if reply is None else reply.model_dump(mode="json")
    doc["request_to_reply_s"] = round((result["answered_ns"] - result["asked_ns"]) / 1e9, 2)
    if reply is None or not reply.ok or reply.switched_ns is None:
        doc["first_detection_s"] = None
        return doc
    sw = reply.switched_ns

    def has(ds: DetectionSet) -> bool:
        return any(d.label == LABEL for d in ds.detections)

    before = [ds for ds in sets if ds.published_ns is not None and ds.published_ns < sw]
    after = [ds for ds in sets if ds.published_ns is not None and ds.published_ns >= sw]
    first = next((ds for ds in after if has(ds)), None)
    doc["new_class_before_switch"] = sum(1 for ds in before if has(ds))
    doc["missing_by_phase"] = _missing_by_phase(sets, result["asked_ns"], sw)
    doc["sets_after_switch"] = len(after)
    doc["first_detection_s"] = (
        None if first is None else round((first.published_ns or sw) / 1e9 - sw / 1e9, 3)
    )
    # Of the sets after the switch, the share with the new class (is it held, once found?).
    doc["new_class_share_after"] = round(sum(map(has, after)) / max(1, len(after)), 3)
    doc.update(_sizes_after(after))
    return doc


def _sizes_after(after: list[DetectionSet]) -> dict[str, Any]:
    """The new class's boxes through the service (carried ones included) against the truth:
    the share within 2 cm on every side, and the signed median error (l, w, h)."""
    import numpy as np

    from .enroll import LABEL
    from .enroll_eval import size_figures
    from .enroll_pass import object_scene

    truth = np.asarray(object_scene(LABEL).objects[0].box.size_lwh, float)
    errs = [
        np.asarray(d.size_m, float) - truth
        for ds in after
        for d in ds.detections
        if d.label == LABEL and d.size_m is not None
    ]
    if not errs:
        return {"new_class_boxes": 0}
    fig = size_figures(errs)
    return {
        "new_class_boxes": len(errs),
        "new_class_size_within_2cm": fig["within_2cm"],
        "new_class_size_error_signed_median_m": fig["signed_median_m"],
    }


def _missing_by_phase(sets: list[DetectionSet], asked_ns: int, switched_ns: int) -> dict[str, int]:
    """Frames missing before the request, while the new workers load, and after the switch (a
    gap is counted where the set after it was published)."""
    out = {"before_request": 0, "loading": 0, "after_switch": 0}
    for a, b in itertools.pairwise(sets):
        gap = max(0, b.seq - a.seq - 1)
        t = b.published_ns or 0
        phase = (
            "before_request" if t < asked_ns else "loading" if t < switched_ns else "after_switch"
        )
        out[phase] += gap
    return out


def run(out: Path, quick: bool) -> dict[str, Any]:
    """The three runs (swap, then each model alone over the same window); the JSON document."""
    root, recording, label = prepare(out, quick)
    window = 10.0 if quick else 60.0
    swap_at = window / 3
    swap = one_run(root, recording, window, swap_at, out / "serve-swap.log")
    # The baselines' window is the swap run's (a slow swap lengthens it).
    w = swap["window_s"]
    base = one_run(root, recording, w, None, out / "serve-base.log")
    enrolled = one_run(root, recording, w, None, out / "serve-enrolled.log", model="enrolled")
    first = swap.get("first_detection_s")
    # What the same window loses without a swap: the base model's rate until the switch, the
    # enrolled model's after it (it tracks one object more: more work a frame).
    t_sw = w
    reply = swap.get("reply") or {}
    if reply.get("switched_ns"):
        t_sw = min(w, max(0.0, (reply["switched_ns"] - swap["t0_ns"]) / 1e9))
    expected = base["seq_missing"] * t_sw / w + enrolled["seq_missing"] * (w - t_sw) / w
    extra_missing = round(swap["seq_missing"] - expected, 1)
    return {
        "benchmark": "enroll-swap",
        "quick": quick,
        "rate_hz": RATE_HZ,
        "workers": WORKERS,
        "new_class": label,
        "swap_at_s": swap_at,
        "switch_at_s": round(t_sw, 2),
        "load_average": [round(x, 2) for x in os.getloadavg()],
        "cpu_count": os.cpu_count(),
        "swap": swap,
        "baseline": base,
        "baseline_enrolled": enrolled,
        "expected_missing": round(expected, 1),
        "extra_missing": extra_missing,
        "extra_out_of_order": swap["out_of_order"],
        "targets": {
            "no_extra_loss": extra_missing <= 0 and swap["out_of_order"] == 0,
            "first_detection_within_1s": first is not None and first <= FIRST_DETECTION_TARGET_S,
        },
    }


def report(doc: dict[str, Any]) -> str:
    """Plain-text figures."""
    s, b = doc["swap"], doc["baseline"]
    lines = [
        f"model swap under {doc['rate_hz']:g} Hz input ({doc['workers']} workers, tracked; "
        f"load average {doc['load_average']}, {doc['cpu_count']} cores)",
        f"{'':12}{'window s':>9}{'in':>6}{'pub':>6}{'missing':>9}{'disorder':>9}"
        f"{'dropped':>9}{'stale':>7}",
    ]
    for name, r in (("swap", s), ("base only", b), ("enrolled", doc["baseline_enrolled"])):
        lines.append(
            f"{name:12}{r['window_s']:>9.1f}{r['frames_in']:>6}{r['published']:>6}"
            f"{r['seq_missing']:>9}{r['out_of_order']:>9}{r['dropped']:>9}{r['stale']:>7}"
        )
    reply = s.get("reply") or {}
    lines += [
        f"switch {doc['switch_at_s']} s into the window; without a swap the same window would "
        f"miss {doc['expected_missing']} (base rate before, enrolled after)",
        f"extra frames missing with the swap: {doc['extra_missing']} (target 0); "
        f"out of order: {s['out_of_order']}",
        f"reload: ok={reply.get('ok')} model={reply.get('model_id')} error={reply.get('error')}; "
        f"request to reply {s.get('request_to_reply_s')} s",
        f"missing by phase: {s.get('missing_by_phase')}",
        f"first '{doc['new_class']}' detection after the switch: {s.get('first_detection_s')} s "
        f"(target <= {FIRST_DETECTION_TARGET_S:g} s); before it: "
        f"{s.get('new_class_before_switch')}; share of sets after: "
        f"{s.get('new_class_share_after')}; its boxes ({s.get('new_class_boxes')}) within "
        f"2 cm of the truth on every side: {s.get('new_class_size_within_2cm')} (signed median "
        f"{s.get('new_class_size_error_signed_median_m')} m)",
    ]
    return "\n".join(lines)


def main_swap(out: Path, quick: bool) -> int:
    """``perception bench enroll --swap``: run, print, write ``enroll_swap.json``."""
    out.mkdir(parents=True, exist_ok=True)
    doc = run(out / ("enroll_swap-quick" if quick else "enroll_swap"), quick)
    path = out / "enroll_swap.json"
    path.write_text(json.dumps(doc, indent=2) + "\n")
    print(report(doc))
    print(f"\nwrote {path}")
    return 0
