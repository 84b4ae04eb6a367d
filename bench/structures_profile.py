"""Where ``perception bench structures`` spends its detector time: CPU per stage.

Each frame's detector runs with a `StageClock` (thread CPU time, `time.thread_time`, one
thread for every library: `bench.vision3d._one_core`): the level cloud, the wall fits, the
doorway search, the closed-door profiles, the desks, the horizontal surfaces and the beds,
each exclusive of the stages inside it, then the fusion with the 2D module (`fuse`, here of
each geometric detection with an appearance copy of itself: the cost when the 2D module sees
every structure too). 'other' is the rest of the frame's thread CPU time (Detection building
outside the detectors, the clock itself).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from wheelchair_perception.schemas.detections import Detection
from wheelchair_perception.service.structures.fusion import fuse
from wheelchair_perception.service.structures.stages import STAGES, StageClock
from wheelchair_perception.service.vision3d.locate import PreparedFrame

#: The breakdown's rows, in order ('total' is the frame's thread CPU time).
ROWS = (*STAGES, "fusion", "other", "total")


class ProfiledDetector:
    """`detect_structures` on the prepared frame with its per-stage CPU time.

    Called as a bench `Detector` (it never sees the truth); after each call `last_stages_ms`
    holds that frame's milliseconds per row of `ROWS`.
    """

    def __init__(self, chair: Any) -> None:
        self.chair = chair
        self.last_stages_ms: dict[str, float] | None = None

    def __call__(self, prepared: PreparedFrame, _truth: dict[str, Any]) -> list[Detection]:
        """The frame's geometric detections."""
        from wheelchair_perception.service.structures import detect_structures

        clock = StageClock()
        self.last_stages_ms = None
        t0 = time.thread_time()
        dets = detect_structures(prepared, chair=self.chair, clock=clock)
        with clock.stage("fusion"):
            fuse([d.model_copy(update={"source": "appearance"}) for d in dets], dets)
        total = (time.thread_time() - t0) * 1e3
        ms = {k: clock.ms.get(k, 0.0) for k in (*STAGES, "fusion")}
        ms["other"] = max(0.0, total - sum(ms.values()))
        ms["total"] = total
        self.last_stages_ms = ms
        return dets


def stage_summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Median, p95 and mean CPU ms per stage over the synthetic frames that have a breakdown
    (the real frames are left out, as in the time figures): {stage: {n, median, p95, mean,
    share}}, share being the stage's part of the mean total."""
    got = [r["stage_cpu_ms"] for r in rows if r.get("stage_cpu_ms") and r.get("kind") != "real"]
    if not got:
        return {}
    out: dict[str, Any] = {}
    mean_total = float(np.mean([g["total"] for g in got])) or 1.0
    for k in ROWS:
        v = np.asarray([g.get(k, 0.0) for g in got], dtype=np.float64)
        out[k] = {
            "n": int(v.size),
            "median": float(np.median(v)),
            "p95": float(np.percentile(v, 95)),
            "mean": float(v.mean()),
            "share": float(v.mean() / mean_total),
        }
    return out


def stage_table(stages: dict[str, Any]) -> str:
    """The breakdown as a markdown table ('' without one)."""
    if not stages:
        return ""
    lines = [
        "| stage (thread CPU, one core) | median ms | p95 ms | mean ms | share of the mean |",
        "|---|---|---|---|---|",
    ]
    for k in ROWS:
        s = stages[k]
        lines.append(
            f"| {k} | {s['median']:.2f} | {s['p95']:.2f} | {s['mean']:.2f} | {s['share']:.0%} |"
        )
    n = stages["total"]["n"]
    lines.append("")
    lines.append(
        f"Per-stage CPU time over {n} synthetic frames (each stage exclusive of those inside "
        "it; a column's medians do not add up to the total's). 'fusion': `fuse` of each "
        "detection with an appearance copy of itself; 'other': Detection building outside "
        "the detectors."
    )
    return "\n".join(lines)
