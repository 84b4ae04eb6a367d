"""``perception bench structures``: doorways, desks and beds found by their geometry (issue 15).

Every frame is rendered by the synthetic driver with the Kinect artefacts fitted to the real
frames (``KinectNoise.fitted_to_real()``) and carries its ground truth; the structure detectors
(``service.structures.detect_structures``) run on its prepared depth alone, timed per frame
(wall and CPU, one thread for every library) and per stage (thread CPU: the level cloud, wall
fits, doorway search, closed-door profiles, desks, horizontal surfaces, beds, fusion; see
`structures_profile`), against the issue's budget of 15 ms a frame on one core.

Sets (`structure_sets`):

- ``door``: doorways open (leaf 90°), ajar (25-60°) and closed (0°), 0.8-1.0 m wide, seen on
  approaches (frames at decreasing distance: 5.5 … 1.0, 0.8 m) centred, off to a side and turned
  ±15°. Measured at 1.0-3.5 m; 0.8 m and 4-5.5 m count for the found rate only.
- ``desk``: desks with and without a pedestal, tops 0.65-0.90 m high, at 1.0-3.5 m.
- ``bed``: beds under the printed cover and a plain sheet, mattress tops 0.4-0.7 m, against
  the left or right wall or free-standing, at 1.0-3.5 m, centred or offset toward the free
  side. Free side and width truth: `drivers.synthetic.truth.bed_free_width` (floor seen free).
- ``negative``: frames with no doorway, desk or bed in view: clutter scenes around a cabinet
  or a box, a flat wall filling the view, the room facing its bare walls, people standing, and
  the real frames of tests/data/real.
- ``tilt``: 0.9 m doors (open, ajar, closed; centred, offset, turned) and desks (with and
  without a pedestal; centred, offset) approached at camera tilts 0, 5, 10, 15 and 20° down
  (1 m high): detection rate against tilt and distance, and where the door's top leaves the
  view.

Conventions (shared with the detectors): a door's state is 'closed' below 5° of leaf angle,
'open' from 80°, 'ajar' between; its clear width truth is the swung leaf's `passage_width_m`
for 'open' / 'ajar' and the frame's inner width `opening_width_m` for 'closed'. A structure
counts as detected when a Detection of its label has its centre within max(0.3 m, 15 % of
the distance) of the truth centre, on the ground plane of the chair's base frame.
"""

from __future__ import annotations

import json
import logging
import math
import os
import platform
import sys
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np
from wheelchair_perception.plumbing.cliopts import (
    CommandParser,
    RawDescriptionHelpFormatter,
    add_log_arg,
)
from wheelchair_perception.plumbing.logs import setup_logging
from wheelchair_perception.schemas.detections import Detection
from wheelchair_perception.schemas.frames import CameraMount
from wheelchair_perception.service.vision3d.locate import PreparedFrame

from .structures_sets import (
    CHAIR,
    LABELS,
    MEASURED,
    TILTS_DEG,
    Approach,
    BenchFrame,
    bench_frames,
    door_state,
    ground_xy,
    structure_sets,
)
from .vision3d import _one_core as one_core  # one thread for every library

log = logging.getLogger(__name__)

__all__ = [
    "CHAIR",
    "LABELS",
    "MEASURED",
    "TILTS_DEG",
    "Approach",
    "BenchFrame",
    "Detector",
    "bench_frames",
    "door_state",
    "evaluate",
    "run_bench",
    "score_frame",
    "structure_sets",
]

#: detector(prepared, truth) -> Detections; the real one ignores the truth (a test's oracle
#: reads it, proving the scoring).
Detector = Callable[[PreparedFrame, dict[str, Any]], list[Detection]]


def tolerance_m(distance_m: float) -> float:
    """Centre tolerance of a detection: max(0.3 m, 15 % of the distance)."""
    return max(0.3, 0.15 * distance_m)


# --------------------------------------------------------------------------------------------
# Detection and scoring
# --------------------------------------------------------------------------------------------


def _det_ground_xy(det: Detection, mount: CameraMount | None) -> np.ndarray | None:
    if det.base_position_m is not None:
        return np.asarray(det.base_position_m[:2], np.float64)
    if det.center_m is not None and mount is not None:
        return ground_xy(np.asarray([det.center_m]), mount)[0]
    return None


def _affordance_scores(label: str, det: Detection, truth: dict[str, Any]) -> dict[str, Any]:
    """Estimate minus truth of each scored field (None where the detector gave none)."""
    out: dict[str, Any] = {}

    def err(a: float | None, b: float | None) -> float | None:
        return None if a is None or b is None else float(a) - float(b)

    if label == "door" and det.door is not None:
        t, d = truth["door"], det.door
        out.update(
            state=d.state,
            width_err=err(d.opening_width_m, t["clear_width_m"]),
            height_reported=d.opening_height_m is not None,
            height_err=err(d.opening_height_m, t["opening_height_m"])
            if t["head_in_view"]
            else None,
            passable=d.passable,
            reason=d.reason,
        )
    elif label == "desk" and det.desk is not None:
        t, k = truth["desk"], det.desk
        out.update(
            top_err=err(k.top_height_m, t["top_height_m"]),
            knee_h_err=err(k.knee_height_m, t["knee_height_m"]),
            knee_w_err=err(k.knee_width_m, t["knee_width_m"]),
            knee_d_err=err(k.knee_depth_m, t["knee_depth_m"]),
            dockable=k.dockable,
        )
    elif label == "bed" and det.bed is not None:
        t, b = truth["bed"], det.bed
        same = b.free_side == t["free_side"] and b.free_side in ("left", "right")
        out.update(
            top_err=err(b.top_height_m, t["top_height_m"]),
            free_side=b.free_side,
            free_err=err(b.free_space_m, t["free_space_m"]) if same else None,
            accostable=b.accostable,
        )
    return out


def _brief(det: Detection, mount: CameraMount | None) -> dict[str, Any]:
    xy = _det_ground_xy(det, mount)
    return {
        "label": det.label,
        "xy": None if xy is None else [round(float(v), 3) for v in xy],
        "size_m": None if det.size_m is None else [round(float(v), 3) for v in det.size_m],
    }


def score_frame(frame: BenchFrame, dets: list[Detection]) -> dict[str, Any]:
    """The frame's row: detected or not, the matched detection's errors, false detections."""
    rec = dict(frame.truth)
    geo = [d for d in dets if d.label in LABELS and d.source in ("geometry", "both")]
    mount = frame.prepared.mount
    truth = rec.get("truth")
    matched: Detection | None = None
    if rec["label"] is not None and truth is not None:
        t_xy = np.asarray(truth["center_base"][:2])
        tol = tolerance_m(truth["centre_ground_m"])
        best = math.inf
        for d in geo:
            xy = _det_ground_xy(d, mount)
            if d.label != rec["label"] or xy is None:
                continue
            e = float(np.linalg.norm(xy - t_xy))
            if e < best:
                best, cand = e, d
        if best <= tol:
            matched = cand
            rec["centre_err_m"] = best
            rec.update(_affordance_scores(rec["label"], matched, truth))
        rec["tolerance_m"] = tol
    rec["detected"] = matched is not None
    false = [d for d in geo if d is not matched]
    rec["false_labels"] = [d.label for d in false]
    rec["false"] = [_brief(d, mount) for d in false]  # where, for diagnosis
    rec["n_dets"] = len(geo)
    return rec


def real_detector() -> Detector:
    """`detect_structures` on the prepared frame (it never sees the truth), with its CPU time
    per stage (`structures_profile.ProfiledDetector`)."""
    from .structures_profile import ProfiledDetector

    return ProfiledDetector(CHAIR)


def evaluate(frames: Iterable[BenchFrame], detector: Detector) -> list[dict[str, Any]]:
    """Run the detector on every frame (timed: wall and this process's CPU) and score it;
    a detector that keeps `last_stages_ms` (the real one) adds its per-stage CPU time."""
    rows = []
    for fr in frames:
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            dets = detector(fr.prepared, fr.truth)
            error = None
        except Exception as exc:  # a crash on one frame is a figure, not the end of the run
            log.exception("event=detector_failed approach=%s", fr.truth.get("approach"))
            dets, error = [], f"{type(exc).__name__}: {exc}"
        wall, cpu = (time.perf_counter() - t0) * 1e3, (time.process_time() - c0) * 1e3
        row = score_frame(fr, dets)
        row.update(ms=wall, cpu_ms=cpu, error=error)
        stages = getattr(detector, "last_stages_ms", None)
        if stages is not None and error is None:
            row["stage_cpu_ms"] = dict(stages)
        rows.append(row)
    return rows


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------


def run_bench(
    out: Path,
    *,
    quick: bool,
    detector: Detector | None = None,
    frames: Iterable[BenchFrame] | None = None,
    results_md: Path | None = None,
    sets: Iterable[str] = ("door", "desk", "bed", "negative", "tilt"),
    command: str = "perception bench structures",
) -> dict[str, Any]:
    """Render (unless `frames` are given), detect, score, then write the JSON, plots and table.

    Returns:
        The summary (also in `out`/bench_structures.json).
    """
    from tqdm import tqdm

    t0 = time.perf_counter()
    one_core()
    if frames is None:
        frames = bench_frames(
            structure_sets(quick, sets),
            progress=lambda a: tqdm(a, desc="bench structures", unit="approach", file=sys.stderr),
        )
    rows = evaluate(frames, detector or real_detector())
    meta = {
        "command": command,
        "quick": quick,
        "elapsed_s": time.perf_counter() - t0,
        "n_frames": len(rows),
        "machine": f"{platform.machine()}, {os.cpu_count()} cpus, "
        f"Python {platform.python_version()}",
        "load_avg": " ".join(f"{x:.1f}" for x in os.getloadavg()),
        "chair_required_width_m": CHAIR.required_width_m,
    }
    return write_outputs(rows, meta, out, results_md)


def write_outputs(
    rows: list[dict[str, Any]], meta: dict[str, Any], out: Path, results_md: Path | None
) -> dict[str, Any]:
    """Summary, JSON, plots, the printed tables and (if asked) the RESULTS.md block."""
    from . import structures_profile as profile
    from . import structures_report as report
    from .structures_plots import plots

    summary = report.summarize(rows)
    summary["time"]["stages_cpu_ms"] = profile.stage_summary(rows)
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_structures.json").write_text(
        json.dumps({"meta": meta, "summary": summary, "rows": rows}, indent=1, default=float),
        encoding="utf-8",
    )
    pngs = plots(rows, out)
    stages = profile.stage_table(summary["time"]["stages_cpu_ms"])
    if results_md is not None:
        md = report.markdown(summary, meta)
        if stages:  # after the time line, before the tilt section
            md = md.replace("\n### Camera tilt", f"\n{stages}\n\n### Camera tilt", 1)
        report.write_md(md, results_md)
        for p in pngs:
            if p.parent.resolve() != results_md.parent.resolve():
                (results_md.parent / p.name).write_bytes(p.read_bytes())
    print(report.table(summary, meta))
    print()
    if stages:
        print(stages)
        print()
    print(report.tilt_table(summary))
    return summary


def main(argv: list[str] | None = None) -> int:
    """``perception bench structures --out DIR [--quick]``."""
    ap = CommandParser(
        prog="perception bench structures",
        description=__doc__,
        formatter_class=RawDescriptionHelpFormatter,
    )
    ap.add_argument("--out", type=Path, required=True, help="output folder (JSON + PNG)")
    ap.add_argument("--quick", action="store_true", help="small bounded subset (< 60 s)")
    ap.add_argument(
        "--sets",
        default="door,desk,bed,negative,tilt",
        help="comma-separated subset of door, desk, bed, negative, tilt (default: all of them)",
    )
    ap.add_argument(
        "--results-md",
        type=Path,
        default=None,
        help="write the structures block into this RESULTS.md (default: "
        "docs/RESULTS.md for a full run of every set, none for --quick)",
    )
    ap.add_argument(
        "--summarize",
        type=Path,
        default=None,
        metavar="BENCH_JSON",
        help="summarize the rows of an earlier bench_structures.json again (no rendering)",
    )
    add_log_arg(ap, daemon=False)
    args = ap.parse_args(argv)
    setup_logging(args.log_level, fmt="%(levelname)s %(name)s %(message)s")
    if args.summarize is not None:
        try:
            data = json.loads(args.summarize.read_text(encoding="utf-8"))
            rows, meta = data["rows"], data["meta"]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            print(f"perception bench structures: error: --summarize {args.summarize}: {exc}",
                  file=sys.stderr)  # fmt: skip
            return 2
        write_outputs(rows, meta, args.out, args.results_md)
        return 0
    sets = [s.strip() for s in str(args.sets).split(",") if s.strip()]
    bad = sorted(set(sets) - {"door", "desk", "bed", "negative", "tilt"})
    if bad or not sets:
        print(
            f"perception bench structures: error: --sets {args.sets}: expected door, desk, "
            "bed, negative, tilt",
            file=sys.stderr,
        )
        return 2
    try:
        from ..drivers.synthetic import render  # noqa: F401
    except ImportError as exc:
        print(
            f"perception bench structures: error: drivers.synthetic is not importable ({exc})",
            file=sys.stderr,
        )
        return 2
    md = args.results_md
    if md is None and not args.quick and len(sets) == 5:
        md = Path("docs/RESULTS.md")
    cmd = f"perception bench structures --out {args.out}" + (" --quick" if args.quick else "")
    if len(sets) < 5:
        cmd += f" --sets {','.join(sets)}"
    run_bench(args.out, quick=args.quick, results_md=md, sets=sets, command=cmd)
    return 0


if __name__ == "__main__":
    sys.exit(main())
