"""Tracked-mode seeds in clutter: the tracker's generic corners against the carried inliers.

``python -m wheelchair_perception.bench.tracked_seeds [--cases quick|default|full] --out DIR``

For each clutter case of ``perception bench 3d`` (drivers.synthetic.clutter: shelves,
furniture, plants, people, a wall 0.3-1 m behind; ``KinectNoise.fitted_to_real()``), the
chair drives slowly towards the object (1.5 cm and 0.4° a frame, 30 Hz) for ``--frames``
frames. The recognition of frame 0 (the ground-truth quadrilateral grown 30 % on each side,
as a training photo's margin grows it, and the 2D feature extractor's keypoints on the
object's visible pixels, at most 200, as the recognizer process sends its inliers) reaches
the tracker ``--lag`` frames later, as it does in the service. In each later frame, two
trackers give the 3D stage its seeds:

- ``generic``: the tracker's corner points over the whole quadrilateral (what ``as_dicts``
  gave before: ``QuadTrackerConfig(max_seeds=0)`` and every tracked point);
- ``inliers``: the recognition's inliers carried by the tracker (``as_dicts`` now; at most
  ``QuadTrackerConfig.max_seeds`` of them, ``--also-max-seeds N ...`` adds trackers carrying
  at most N, ``inliers@N``);

and, for reference, ``fresh``: what a recognition of that very frame would give (the frame's
ground-truth quadrilateral grown 30 % and its keypoints on the object), as ``bench 3d`` does.

Per frame and tracker: the seeds, the share of them off the object (the renderer's instance
ids at the seed pixels), the 3D stage's reason and size / centre errors against the ground
truth, and the tracker's step time (wall ms, every object's points; noisy on a loaded
machine). Prints a summary and writes ``tracked_seeds.json`` (rows and summary).
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from wheelchair_perception.schemas.frames import CameraIntrinsics, CameraMount
from wheelchair_perception.service.vision2d.quadtrack import (
    QuadTracker,
    QuadTrackerConfig,
    as_dicts,
)
from wheelchair_perception.service.vision3d.locate import (
    FrameArrays,
    LocateConfig,
    locate_object_full,
    prepare_frame,
)

from .stats import describe
from .vision3d import _errors, _in_view
from .vision3d_clutter import (
    BIG_ERROR_M,
    CLUTTER_LABELS,
    NEAR_TILT_DEG,
    ClutterCase,
    clutter_cases,
    grow_quad,
    seeds_from_truth,
)

#: Inliers the recognizer process sends per detection (service.daemon.workers.MAX_SEEDS).
MAX_SEEDS = 200
STEP_M, STEP_DEG = 0.015, 0.4


def cases(which: str) -> list[ClutterCase]:
    """'quick' (2), 'default' (5 labels × 4 distances, one yaw each) or 'full' (bench 3d's)."""
    if which == "quick":
        return clutter_cases(True)
    if which == "full":
        return clutter_cases(False)
    out, seed = [], 1900
    for label in CLUTTER_LABELS:
        for i, d in enumerate((1.0, 1.5, 2.0, 3.0)):
            seed += 1
            yaw = -30.0 if i % 2 else 20.0
            out.append(ClutterCase(label, d, yaw, seed, NEAR_TILT_DEG if d <= 1.5 else 10.0))
    return out


def _cap(seeds: np.ndarray) -> np.ndarray:
    """At most MAX_SEEDS of the seeds, evenly taken (as the recognizer process sends them)."""
    if len(seeds) <= MAX_SEEDS:
        return seeds
    return seeds[np.linspace(0, len(seeds) - 1, MAX_SEEDS).astype(np.int64)]


def _off_object(seeds: np.ndarray, instance_ids: np.ndarray, instance_id: int) -> float | None:
    """Share of the seeds (full-size px) whose pixel is not the object's; None without seeds."""
    if len(seeds) == 0:
        return None
    h, w = instance_ids.shape
    uv = np.rint(seeds).astype(np.int64)
    uv[:, 0] = np.clip(uv[:, 0], 0, w - 1)
    uv[:, 1] = np.clip(uv[:, 1], 0, h - 1)
    return float(np.mean(instance_ids[uv[:, 1], uv[:, 0]] != instance_id))


def run_case(
    case: ClutterCase,
    frames: int,
    lag: int,
    config: LocateConfig,
    also_max_seeds: tuple[int, ...] = (),
) -> list[dict[str, Any]]:
    """Rows of one case: (frame, tracker) for every frame after the recognition arrived
    (`also_max_seeds`: more trackers carrying at most that many inliers, ``inliers@N``)."""
    from ..drivers.synthetic.clutter import clutter_scene
    from ..drivers.synthetic.noise import KinectNoise
    from ..drivers.synthetic.render import Renderer

    intr, mount = CameraIntrinsics.kinect_v1(), CameraMount(tilt_deg=case.tilt_deg)
    scene = clutter_scene(
        case.label, case.distance_m, case.yaw_deg, seed=case.seed, mount=mount, intrinsics=intr
    )
    renderer = Renderer(
        scene, intrinsics=intr, mount=mount, noise=KinectNoise.fitted_to_real(), seed=case.seed
    )
    shots = [
        renderer.render((STEP_M * k, 0.0, math.radians(STEP_DEG * k)), frame_index=k)
        for k in range(frames)
    ]
    gt0 = shots[0].object(case.label)
    if gt0 is None:
        return []
    seeds0 = _cap(seeds_from_truth(shots[0].color, shots[0].instance_ids, gt0.instance_id, None))
    rec = {
        "label": case.label,
        "score": 1.0,
        "corners_px": grow_quad(gt0.corners_px),
        "inliers": len(seeds0),
        "seeds_px": seeds0.tolist(),
    }
    trackers = {
        "generic": QuadTracker(QuadTrackerConfig(max_seeds=0)),
        "inliers": QuadTracker(),
        **{f"inliers@{n}": QuadTracker(QuadTrackerConfig(max_seeds=n)) for n in also_max_seeds},
    }
    rows: list[dict[str, Any]] = []
    for k, shot in enumerate(shots):
        gt = shot.object(case.label)
        inputs: dict[str, dict[str, Any] | None] = {}
        step_ms: dict[str, float] = {}
        for name, tracker in trackers.items():
            t0 = time.perf_counter()
            tracks = tracker.step(k, shot.color)
            step_ms[name] = (time.perf_counter() - t0) * 1e3
            if k == lag:
                tracker.recognized(0, [rec])
                tracks = list(tracker.tracks)
            d2 = as_dicts(tracks[:1], tracker.config.scale)[0] if tracks else None
            if d2 is not None and name == "generic":  # before: every tracked point a seed
                d2["seeds_px"] = (tracks[0].pts / tracker.config.scale).tolist()
            inputs[name] = d2
        if k < lag or gt is None:
            continue
        fresh = seeds_from_truth(shot.color, shot.instance_ids, gt.instance_id, None)
        inputs["fresh"] = {"label": case.label, "score": 1.0,
                           "corners_px": grow_quad(gt.corners_px),
                           "seeds_px": _cap(fresh).tolist()}  # fmt: skip
        prepared = prepare_frame(FrameArrays(shot.depth, intr, mount), config=config)
        for name, d2 in inputs.items():
            row: dict[str, Any] = {
                "label": case.label,
                "distance_m": case.distance_m,
                "yaw_deg": case.yaw_deg,
                "seed": case.seed,
                "frame": k,
                "tracker": name,
                "in_view": _in_view(gt, intr),
                "n_seeds0": len(seeds0),
                "tracked": d2 is not None,
                "step_ms": step_ms.get(name),
            }
            rows.append(row)
            if d2 is not None:
                row.update(_measure(prepared, d2, config, shot.instance_ids, gt))
    return rows


def _measure(
    prepared: Any, d2: dict[str, Any], config: LocateConfig, instance_ids: np.ndarray, gt: Any
) -> dict[str, Any]:
    """One 2D input's seeds (count, share off the object) and 3D result (reason, errors)."""
    seeds = np.asarray(d2["seeds_px"], np.float64).reshape(-1, 2)
    out: dict[str, Any] = {
        "n_seeds": len(seeds),
        "off_object": _off_object(seeds, instance_ids, gt.instance_id),
    }
    det = locate_object_full(prepared, d2, config=config).detection
    out["reason"] = None if det.reason is None else det.reason.split(":")[0]
    if det.size_m is not None and det.center_m is not None and det.yaw_deg is not None:
        assert det.distance_m is not None
        out["errors"] = _errors(
            np.asarray(det.size_m), np.asarray(det.center_m), det.yaw_deg, det.distance_m, gt
        )
    return out


def summarize(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Per tracker: seeds, off-object share, boxes, reasons, size / centre error statistics."""
    out: dict[str, Any] = {}
    names = list(dict.fromkeys(r["tracker"] for r in rows))
    for name, view in itertools.product(names, ("all", "in_view")):
        sel = [r for r in rows if r["tracker"] == name and (view == "all" or r["in_view"])]
        live = [r for r in sel if r["tracked"]]
        off = [r["off_object"] for r in live if r.get("off_object") is not None]
        ok = [r for r in live if r.get("errors")]
        size = [max(r["errors"][m] for m in ("size_l", "size_w", "size_h")) for r in ok]
        reasons: dict[str, int] = {}
        for r in live:
            if r.get("reason"):
                reasons[r["reason"]] = reasons.get(r["reason"], 0) + 1
        out[f"{name}|{view}"] = {
            "frames": len(sel),
            "tracked": len(live),
            "boxes": len(ok),
            "seeds": describe([r["n_seeds"] for r in live], ("median", "min")),
            "off_object": describe(off, ("median", "mean", "p90", "max")),
            "size_max_err_m": describe(size, ("median", "p90", "max")),
            "center_err_m": describe([r["errors"]["center"] for r in ok], ("median", "p90")),
            "big_error_share": (sum(s > BIG_ERROR_M for s in size) / len(size)) if size else None,
            "reasons": reasons,
            "step_ms": describe(
                [r["step_ms"] for r in live if r.get("step_ms") is not None], ("median", "p90")
            ),
        }
    return out


def _fmt(v: Any) -> str:
    return "-" if v is None else (f"{v:.3f}" if isinstance(v, float) else str(v))


def main(argv: list[str] | None = None) -> int:
    """Run the cases, print the summary, write ``tracked_seeds.json`` under ``--out``."""
    ap = argparse.ArgumentParser(prog="python -m wheelchair_perception.bench.tracked_seeds")
    ap.add_argument("--cases", choices=["quick", "default", "full"], default="default")
    ap.add_argument("--frames", type=int, default=10, help="frames per case (30 Hz)")
    ap.add_argument("--lag", type=int, default=3, help="frames the recognition arrives late")
    ap.add_argument(
        "--also-max-seeds",
        type=int,
        nargs="*",
        default=[],
        help="more trackers carrying at most N inliers each (cost against evidence)",
    )
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    if not 0 <= args.lag < args.frames:
        print("tracked_seeds: error: --lag must be below --frames", file=sys.stderr)
        return 2
    config = LocateConfig()
    rows: list[dict[str, Any]] = []
    for case in cases(args.cases):
        try:
            rows += run_case(case, args.frames, args.lag, config, tuple(args.also_max_seeds))
        except ValueError as exc:  # the scene builder refuses a case (too close)
            print(f"skipped {case}: {exc}", file=sys.stderr)
    summary = summarize(rows)
    for name, s in summary.items():
        print(
            f"{name:16s} frames={s['frames']} tracked={s['tracked']} boxes={s['boxes']} "
            f"seeds_median={_fmt(s['seeds'].get('median'))} "
            f"off_object median={_fmt(s['off_object'].get('median'))} "
            f"mean={_fmt(s['off_object'].get('mean'))} p90={_fmt(s['off_object'].get('p90'))} "
            f"size_err median={_fmt(s['size_max_err_m'].get('median'))} "
            f"p90={_fmt(s['size_max_err_m'].get('p90'))} "
            f"max={_fmt(s['size_max_err_m'].get('max'))} "
            f"centre median={_fmt(s['center_err_m'].get('median'))} "
            f">10cm={_fmt(s['big_error_share'])} reasons={s['reasons']} "
            f"step_ms median={_fmt(s['step_ms'].get('median'))}"
        )
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "tracked_seeds.json"
    path.write_text(json.dumps({"args": vars(args) | {"out": str(args.out)}, "summary": summary,
                                "rows": rows}, indent=1, default=float))  # fmt: skip
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
