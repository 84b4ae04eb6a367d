"""``perception bench 3d``: accuracy and time of the 3D stage on synthetic ground truth."""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from wheelchair_perception.plumbing.cliopts import CommandParser, add_log_arg
from wheelchair_perception.plumbing.logs import setup_logging
from wheelchair_perception.schemas.frames import CameraIntrinsics, CameraMount
from wheelchair_perception.service.vision3d.errors import GeometryError
from wheelchair_perception.service.vision3d.extraction_config import ExtractionConfig
from wheelchair_perception.service.vision3d.geometry import BoxEstimate, Footprint
from wheelchair_perception.service.vision3d.locate import (
    FrameArrays,
    LocateConfig,
    prepare_frame,
)
from wheelchair_perception.service.vision3d.transforms import (
    DOWN_AXIS,
    GROUND_AXES,
)

from . import room3d as bench_room
from . import vision3d_clutter as bench_clutter
from .vision3d_report import (
    LABELS,
    OPEN3D_DISTANCES,
    OPEN3D_YAWS,
    RESULTS_MD,
    _plots,
    _print_summary,
    _section,
    summarize,
    write_results_md,
)

log = logging.getLogger(__name__)


def _driver() -> tuple[Callable[..., Any], type, Callable[..., Any]]:
    """(single_object_scene, Renderer, KinectNoise) from drivers.synthetic.

    Raises:
        ImportError: the synthetic driver is not available.
    """
    from ..drivers.synthetic.noise import KinectNoise
    from ..drivers.synthetic.render import Renderer
    from ..drivers.synthetic.single import single_object_scene

    return single_object_scene, Renderer, KinectNoise


@dataclass(frozen=True)
class Case:
    """One benchmark scene."""

    label: str
    distance_m: float
    yaw_deg: float
    occlusion: float
    seed: int
    sweep: str
    params: tuple[tuple[str, Any], ...] = ()


def yaw_error_deg(est: float, gt: float, size_lw: tuple[float, float]) -> float:
    """Yaw error modulo 180°, or modulo 90° when length and width differ by < 10%."""
    mod = 90.0 if abs(size_lw[0] - size_lw[1]) < 0.1 * max(size_lw) else 180.0
    d = (est - gt) % mod
    return float(min(d, mod - d))


def _fp_box(fp: Footprint, y_top: float, y_bot: float) -> tuple[np.ndarray, np.ndarray]:
    """(size lwh, centre level) of a footprint with heights."""
    c = np.zeros(3)
    c[GROUND_AXES[0]], c[GROUND_AXES[1]] = fp.centre_xz
    c[DOWN_AXIS] = 0.5 * (y_top + y_bot)
    return np.array([fp.length_m, fp.width_m, y_bot - y_top]), c


def _errors(
    size: np.ndarray, centre_cam: np.ndarray, yaw: float, dist: float, gt: Any
) -> dict[str, float]:
    gt_size = np.asarray(gt.size_lwh, dtype=np.float64)
    e = np.abs(np.asarray(size) - gt_size)
    return {
        "size_l": float(e[0]),
        "size_w": float(e[1]),
        "size_h": float(e[2]),
        "center": float(np.linalg.norm(np.asarray(centre_cam) - np.asarray(gt.center_cam))),
        "yaw": yaw_error_deg(yaw, float(gt.yaw_deg), (float(gt_size[0]), float(gt_size[1]))),
        "distance": float(abs(dist - float(gt.distance_m))),
    }


def _thesis_errors(box: BoxEstimate, level: Any, gt: Any) -> dict[str, float] | None:
    fp = box.thesis
    if fp is None:
        return None
    y = box.corners_level[:, DOWN_AXIS]
    size, c_level = _fp_box(fp, float(y.min()), float(y.max()))
    corners = np.empty((8, 3))
    for i, yy in enumerate((float(y.max()), float(y.min()))):
        corners[4 * i : 4 * i + 4, GROUND_AXES[0]] = fp.corners_xz[:, 0]
        corners[4 * i : 4 * i + 4, GROUND_AXES[1]] = fp.corners_xz[:, 1]
        corners[4 * i : 4 * i + 4, DOWN_AXIS] = yy
    dist = float(np.linalg.norm(corners, axis=1).min())
    c_cam = level.to_camera(c_level[None])[0]
    return _errors(size, c_cam, fp.yaw_deg, dist, gt)


def perturb_quad(quad: np.ndarray, fraction: float, rng: np.random.Generator) -> np.ndarray:
    """Move each corner by up to ±fraction of the quad's diagonal along u and v."""
    q = np.asarray(quad, dtype=np.float64)
    diag = float(np.linalg.norm(q[2] - q[0]))
    return q + rng.uniform(-fraction * diag, fraction * diag, size=q.shape)


def _affordance_row(det: Any, gt: Any, probe_m: float) -> dict[str, Any]:
    aff = gt.affordance or {}
    out: dict[str, Any] = {}
    if det.door is not None:
        out.update(
            opening_m=det.door.opening_width_m,
            opening_gt_m=aff.get("passage_width_m", aff.get("opening_width_m")),
            leaf_open_deg=aff.get("leaf_open_deg"),
            passable=det.door.passable,
        )
    if det.desk is not None:
        out.update(
            knee_height_m=det.desk.knee_height_m,
            knee_height_gt_m=aff.get("knee_height_m"),
            knee_width_m=det.desk.knee_width_m,
            knee_width_gt_m=aff.get("knee_width_m"),
            dockable=det.desk.dockable,
        )
    if det.bed is not None:
        out.update(
            free_side=det.bed.free_side,
            free_side_gt=aff.get("free_side"),
            free_space_m=det.bed.free_space_m,
            free_space_gt_m=min(float(aff.get("free_space_m", 0.0)), probe_m),
        )
    return out


def _in_view(gt: Any, intr: CameraIntrinsics) -> bool:
    px = np.asarray(gt.projected_corners_px)
    return bool(
        gt.in_front
        and np.all(px[:, 0] >= 0)
        and np.all(px[:, 0] <= intr.width - 1)
        and np.all(px[:, 1] >= 0)
        and np.all(px[:, 1] <= intr.height - 1)
    )


def run_case(
    case: Case,
    *,
    methods: Iterable[str],
    noises: Iterable[bool],
    perturb: Iterable[bool],
    config: LocateConfig,
    open3d_filter: Callable[[Case, bool, bool], bool] | None = None,
) -> list[dict[str, Any]]:
    """Render one scene (with and without noise) and run the 3D stage on its object.

    Returns:
        One row per (noise, corner variant, method): errors of the reported and the thesis
        estimate, stage timings, affordances, or the failure reason.
    """
    single_object_scene, Renderer, KinectNoise = _driver()
    intr = CameraIntrinsics.kinect_v1()
    mount = CameraMount()
    scene = single_object_scene(
        case.label,
        case.distance_m,
        case.yaw_deg,
        occlusion=case.occlusion,
        seed=case.seed,
        mount=mount,
        intrinsics=intr,
        **dict(case.params),
    )
    rows: list[dict[str, Any]] = []
    for noisy in noises:
        renderer = Renderer(
            scene,
            intrinsics=intr,
            mount=mount,
            noise=KinectNoise() if noisy else None,
            seed=case.seed,
        )
        res = renderer.render((0.0, 0.0, 0.0))
        gt = res.object(case.label)
        if gt is None:
            continue
        prepared = prepare_frame(FrameArrays(res.depth, intr, mount), config=config)
        # The 2D evidence production gives the 3D stage: keypoints on the object's pixels.
        seeds = bench_clutter.seeds_from_truth(res.color, res.instance_ids, gt.instance_id, None)
        rng = np.random.default_rng([case.seed, 7])
        for pert in perturb:
            quad = perturb_quad(gt.corners_px, 0.02, rng) if pert else np.asarray(gt.corners_px)
            det2d = {"label": case.label, "score": 1.0, "corners_px": quad,
                     "seeds_px": seeds.tolist()}  # fmt: skip
            for method in methods:
                if method == "open3d" and open3d_filter and not open3d_filter(case, noisy, pert):
                    continue
                located, wall_ms, cpu_ms = bench_clutter.timed_locate(
                    prepared, det2d, config, method
                )
                det = located.detection
                row: dict[str, Any] = {
                    "label": case.label,
                    "sweep": case.sweep,
                    "distance_m": case.distance_m,
                    "gt_distance_m": float(gt.distance_m),
                    "yaw_deg": case.yaw_deg,
                    "occlusion": case.occlusion,
                    "visible_fraction": float(gt.visible_fraction),
                    "noise": noisy,
                    "perturbed": pert,
                    "method": method,
                    "in_view": _in_view(gt, intr),
                    "seed": case.seed,
                    "ms": wall_ms,
                    "cpu_ms": cpu_ms,
                    "timings_ms": located.timings_ms,
                    "n_points": det.n_points,
                    "reason": det.reason,
                }
                if det.size_m is not None and located.box is not None:
                    box = located.box
                    assert det.center_m is not None and det.yaw_deg is not None
                    assert det.distance_m is not None
                    row["errors"] = _errors(
                        np.asarray(det.size_m),
                        np.asarray(det.center_m),
                        det.yaw_deg,
                        det.distance_m,
                        gt,
                    )
                    try:
                        row["thesis_errors"] = _thesis_errors(box, prepared.level, gt)
                    except GeometryError:
                        row["thesis_errors"] = None
                    row["size_m"] = list(det.size_m)
                    row["gt_size_m"] = list(gt.size_lwh)
                    row.update(_affordance_row(det, gt, config.affordances.probe_m))
                rows.append(row)
    return rows


def cases(quick: bool) -> list[Case]:
    """The sweep: distance × yaw (no occlusion), occlusion, and the open-door affordance."""
    out: list[Case] = []
    if quick:
        dists, yaws = [2.0], [-40.0, 25.0]
        occ_d, occ_y, occ_f = [2.0], [30.0], [0.3]
        door_d = [2.0]
    else:
        dists = [1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 4.5]
        yaws = [-60.0, -30.0, 0.0, 30.0, 60.0]
        occ_d, occ_y, occ_f = [1.5, 2.5, 3.5], [-30.0, 30.0], [0.1, 0.25, 0.5]
        door_d = [1.5, 2.0, 2.5, 3.0, 3.5]
    seed = 0
    for label in LABELS:
        for d in dists:
            for y in yaws:
                seed += 1
                out.append(Case(label, d, y, 0.0, seed, "distance_yaw"))
        for d in occ_d:
            for y in occ_y:
                for f in occ_f:
                    seed += 1
                    out.append(Case(label, d, y, f, seed, "occlusion"))
    for d in door_d:
        for y in (-20.0, 0.0, 20.0) if not quick else (0.0,):
            seed += 1
            out.append(Case("door", d, y, 0.0, seed, "door_open", (("open_angle_deg", 90.0),)))
    return out


def _one_core() -> None:
    """One thread for every library, so that per-stage times are one core's."""
    import cv2

    cv2.setNumThreads(1)
    try:
        from threadpoolctl import threadpool_limits

        threadpool_limits(1)
    except ImportError:  # pragma: no cover
        pass
    try:
        import open3d as o3d

        o3d.utility.set_max_threads(1)
    except (ImportError, AttributeError):  # pragma: no cover
        pass


def main(argv: list[str] | None = None) -> int:
    """``perception bench 3d --out DIR [--quick]``."""
    ap = CommandParser(prog="perception bench 3d", description=__doc__)
    ap.add_argument("--out", type=Path, required=True, help="output folder (JSON + PNG)")
    ap.add_argument("--quick", action="store_true", help="bounded smoke run (< 60 s)")
    ap.add_argument("--no-open3d", action="store_true", help="skip the Open3D (thesis) path")
    ap.add_argument(
        "--sweeps",
        default="single,room,clutter",
        help="comma-separated: 'single' (one object per scene), 'room' (the synthetic room "
        "along its paths and random poses) and/or 'clutter' (objects 0.8-3 m before shelves, "
        "furniture, plants and people, fitted Kinect artefacts, GT and grown quads); default all",
    )
    ap.add_argument(
        "--model",
        type=Path,
        default=None,
        help="trained 2D model directory for the room sweep's '2D model' quads (default: the "
        "one cached in --out, trained there on first use; --quick never trains)",
    )
    ap.add_argument(
        "--results-md",
        type=Path,
        default=None,
        help="write the table into this RESULTS.md (default: docs/RESULTS.md for a "
        "full run, none for --quick)",
    )
    ap.add_argument(
        "--summarize",
        type=Path,
        default=None,
        metavar="BENCH_JSON",
        help="re-summarize the rows of an earlier bench_3d.json (no rendering)",
    )
    add_log_arg(ap, daemon=False)
    args = ap.parse_args(argv)
    setup_logging(args.log_level, fmt="%(levelname)s %(name)s %(message)s")
    if args.summarize is not None:
        return _resummarize(args.summarize, args.out, args.results_md)
    try:
        _driver()
    except ImportError as exc:
        print(
            f"perception bench 3d: error: drivers.synthetic is not importable ({exc})",
            file=sys.stderr,
        )
        return 2
    from tqdm import tqdm

    _one_core()
    t0 = time.perf_counter()
    config = LocateConfig(extraction=ExtractionConfig())
    all_cases = cases(args.quick)
    methods = ["image"] if args.no_open3d else ["image", "open3d"]

    def o3d_filter(case: Case, noisy: bool, pert: bool) -> bool:
        # The Open3D path costs ~0.1-0.4 s per object: run it on the main grid only.
        if args.quick:
            return noisy and not pert and case.sweep == "distance_yaw"
        return (
            case.sweep == "distance_yaw"
            and not pert
            and case.distance_m in OPEN3D_DISTANCES
            and case.yaw_deg in OPEN3D_YAWS
        )

    sweeps = {w.strip() for w in str(args.sweeps).split(",") if w.strip()}
    if not sweeps <= {"single", "room", "clutter"}:
        print(f"perception bench 3d: error: --sweeps {args.sweeps}: expected single, room, clutter",
              file=sys.stderr)  # fmt: skip
        return 2
    if "single" not in sweeps:
        all_cases = []
    rows: list[dict[str, Any]] = []
    for case in tqdm(all_cases, desc="bench 3d", unit="scene", file=sys.stderr):
        try:
            rows += run_case(
                case,
                methods=methods,
                noises=(True, False),
                perturb=(False, True),
                config=config,
                open3d_filter=o3d_filter,
            )
        except ValueError as exc:  # e.g. too close for that class
            log.warning("event=case_skipped case=%s error=%s", case, exc)
    args.out.mkdir(parents=True, exist_ok=True)
    room_rows: list[dict[str, Any]] = []
    room_meta: dict[str, Any] = {}
    if "room" in sweeps:
        room_rows, room_meta = _room_sweep(args, config, methods)
    clutter_rows: list[dict[str, Any]] = []
    if "clutter" in sweeps:
        clutter_rows = bench_clutter.clutter_rows(
            bench_clutter.clutter_cases(args.quick),
            config=config,
            errors=_errors,
            in_view=_in_view,
            progress=lambda it: tqdm(it, desc="bench 3d clutter", unit="scene", file=sys.stderr),
            noises=("fitted",) if args.quick else ("fitted", "original"),
            open3d="open3d" in methods and not args.quick,
        )
    elapsed = time.perf_counter() - t0
    summary = summarize(rows)
    summary["room"] = bench_room.summarize_room(room_rows)
    summary["clutter"] = bench_clutter.summarize_clutter(clutter_rows)
    cmd = "perception bench 3d --out " + str(args.out) + (" --quick" if args.quick else "")
    if args.sweeps != "single,room,clutter":
        cmd += f" --sweeps {args.sweeps}"
    meta = {
        **room_meta,
        "command": cmd,
        "quick": bool(args.quick),
        "n_cases": len(all_cases),
        "n_rows": len(rows),
        "elapsed_s": elapsed,
        "machine": (
            f"{platform.machine()}, {os.cpu_count()} cpus, Python {platform.python_version()}"
        ),
        "config": config.model_dump(mode="json"),
        "load_avg": " ".join(f"{x:.1f}" for x in os.getloadavg()),
    }
    (args.out / "bench_3d.json").write_text(
        json.dumps(
            {"meta": meta, "summary": summary, "rows": rows, "room_rows": room_rows,
             "clutter_rows": clutter_rows},
            indent=1,
            default=float,
        ),
        encoding="utf-8",
    )  # fmt: skip
    pngs = _plots(rows, args.out) if rows else []
    for png in (bench_room.room_plot(room_rows, args.out),
                bench_clutter.time_area_plot(clutter_rows, args.out)):  # fmt: skip
        if png is not None:
            pngs.append(png)
    md_path = args.results_md if args.results_md else (None if args.quick else RESULTS_MD)
    if md_path is not None:
        # Each sweep rewrites only its own part: a clutter-only run leaves the other tables.
        if rows or room_rows:
            write_results_md(_section(summary, meta), md_path)
        if clutter_rows:
            bench_clutter.write_clutter_md(
                bench_clutter.clutter_markdown(summary["clutter"], meta), md_path
            )
        docs = md_path.parent
        for p in pngs:
            if p.parent.resolve() != docs.resolve():
                (docs / p.name).write_bytes(p.read_bytes())
    _print_summary(summary, elapsed)
    return 0


def _room_sweep(
    args: argparse.Namespace, config: LocateConfig, methods: list[str]
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """The clutter sweep (bench.room3d) with the 2D model when there is one."""
    from tqdm import tqdm
    from wheelchair_perception.service.pipeline import Pipeline

    mdir = bench_room.model_dir(args.out, args.model, train=not args.quick)
    detector = None
    if mdir is not None:
        try:
            detector = Pipeline.from_model(mdir)
        except Exception as exc:  # a broken model directory: the sweep goes on without it
            log.warning("event=bench_model_unreadable path=%s error=%r", mdir, str(exc))
            mdir = None
    frames = bench_room.room_frames(args.quick)
    rows = bench_room.room_rows(
        frames,
        config=config,
        errors=_errors,
        perturb=perturb_quad,
        detector=detector,
        methods=methods,
        open3d_every=0 if args.quick else 8,
        progress=lambda it: tqdm(it, desc="bench 3d room", unit="frame", file=sys.stderr),
    )
    meta = {
        "room_frames": len(frames),
        "room_random": sum(f.path == "random" for f in frames),
        "room_model": str(mdir) if mdir is not None else None,
    }
    return rows, meta


def _resummarize(src: Path, out_dir: Path, md_path: Path | None) -> int:
    """Summary, plots and RESULTS.md section again from the rows of an earlier run."""
    try:
        data = json.loads(src.read_text(encoding="utf-8"))
        rows, meta = data["rows"], data["meta"]
    except (OSError, ValueError, KeyError) as exc:
        print(f"perception bench 3d: error: --summarize {src}: {exc}", file=sys.stderr)
        return 2
    room_rows = data.get("room_rows", [])
    clutter_rows = data.get("clutter_rows", [])
    summary = summarize(rows)
    summary["room"] = bench_room.summarize_room(room_rows)
    summary["clutter"] = bench_clutter.summarize_clutter(clutter_rows)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "bench_3d.json").write_text(
        json.dumps(
            {"meta": meta, "summary": summary, "rows": rows, "room_rows": room_rows,
             "clutter_rows": clutter_rows},
            indent=1,
            default=float,
        ),
        encoding="utf-8",
    )  # fmt: skip
    pngs = _plots(rows, out_dir) if rows else []
    for png in (bench_room.room_plot(room_rows, out_dir),
                bench_clutter.time_area_plot(clutter_rows, out_dir)):  # fmt: skip
        if png is not None:
            pngs.append(png)
    if md_path is not None:
        if rows or room_rows:
            write_results_md(_section(summary, meta), md_path)
        if clutter_rows:
            bench_clutter.write_clutter_md(
                bench_clutter.clutter_markdown(summary["clutter"], meta), md_path
            )
        for p in pngs:
            if p.parent.resolve() != md_path.parent.resolve():
                (md_path.parent / p.name).write_bytes(p.read_bytes())
    _print_summary(summary, float(meta.get("elapsed_s", 0.0)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
