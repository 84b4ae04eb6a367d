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
from wheelchair_perception.schemas.frames import CameraIntrinsics, CameraMount
from wheelchair_perception.service.vision3d.errors import GeometryError
from wheelchair_perception.service.vision3d.extraction_config import ExtractionConfig
from wheelchair_perception.service.vision3d.geometry import BoxEstimate, Footprint
from wheelchair_perception.service.vision3d.locate import (
    FrameArrays,
    LocateConfig,
    locate_object_full,
    prepare_frame,
)
from wheelchair_perception.service.vision3d.transforms import (
    DOWN_AXIS,
    GROUND_AXES,
    kinect_sigma_z_m,
)

from . import room3d as bench_room

log = logging.getLogger(__name__)

LABELS = ("desk", "door", "bed", "cabinet", "box")
BEGIN, END = "<!-- BEGIN 3D -->", "<!-- END 3D -->"
RESULTS_MD = Path("docs/RESULTS.md")
#: The Open3D path costs 0.1-3 s per object: it runs on this sub-grid of the sweep only.
OPEN3D_DISTANCES = (1.5, 2.5, 3.5)
OPEN3D_YAWS = (-30.0, 30.0)
METRICS = ("size_l", "size_w", "size_h", "center", "yaw", "distance")


def _driver() -> tuple[Callable[..., Any], type, Callable[..., Any]]:
    """(single_object_scene, Renderer, KinectNoise) from drivers.synthetic.

    Raises:
        ImportError: the synthetic driver is not available.
    """
    from ..drivers.synthetic.noise import KinectNoise
    from ..drivers.synthetic.render import Renderer
    from ..drivers.synthetic.scene import single_object_scene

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
        rng = np.random.default_rng([case.seed, 7])
        for pert in perturb:
            quad = perturb_quad(gt.corners_px, 0.02, rng) if pert else np.asarray(gt.corners_px)
            det2d = {"label": case.label, "score": 1.0, "corners_px": quad}
            for method in methods:
                if method == "open3d" and open3d_filter and not open3d_filter(case, noisy, pert):
                    continue
                cfg = config.model_copy(
                    update={"extraction": config.extraction.model_copy(update={"method": method})}
                )
                t0, c0 = time.perf_counter(), time.process_time()
                located = locate_object_full(prepared, det2d, config=cfg)
                wall_ms = (time.perf_counter() - t0) * 1e3
                cpu_ms = (time.process_time() - c0) * 1e3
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
                    row.update(_affordance_row(det, gt, cfg.affordances.probe_m))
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


def _stats(values: list[float]) -> dict[str, float]:
    if not values:
        return {"n": 0}
    a = np.asarray(values, dtype=np.float64)
    return {
        "n": int(a.size),
        "median": float(np.median(a)),
        "mean": float(a.mean()),
        "std": float(a.std()),
        "p90": float(np.percentile(a, 90)),
        "max": float(a.max()),
    }


def summarize(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Statistics per (method, noise, corners, range band) and per class, and stage timings."""
    out: dict[str, Any] = {"groups": {}, "by_class": {}, "timings": {}, "failures": {}}

    def band(r: dict[str, Any]) -> str:
        return "le3m" if r["gt_distance_m"] <= 3.0 + 1e-6 else "3to4.5m"

    def add(
        key: str, sel: list[dict[str, Any]], target: dict[str, Any], est: str = "errors"
    ) -> None:
        ok = [r for r in sel if r.get(est)]
        target[key] = {
            "n_cases": len(sel),
            "n_boxes": len(ok),
            **{m: _stats([r[est][m] for r in ok]) for m in METRICS},
            "distance_tolerance_pass": (
                float(np.mean([r[est]["distance"] <= 0.01 + 0.01 * r["gt_distance_m"] for r in ok]))
                if ok
                else None
            ),
        }

    geo = [r for r in rows if r["sweep"] in ("distance_yaw", "occlusion")]
    for method in sorted({r["method"] for r in geo}):
        for noisy in (True, False):
            for pert in (False, True):
                for b in ("le3m", "3to4.5m"):
                    for view in ("all", "in_view"):
                        sel = [
                            r
                            for r in geo
                            if r["method"] == method
                            and r["noise"] == noisy
                            and r["perturbed"] == pert
                            and band(r) == b
                            and r["sweep"] == "distance_yaw"
                            and (view == "all" or r["in_view"])
                        ]
                        if not sel:
                            continue
                        depth = "noise" if noisy else "clean"
                        quad = "pert2%" if pert else "gt"
                        key = f"{method}|{depth}|{quad}|{b}|{view}"
                        add(key, sel, out["groups"])
                        if method == "image":
                            add(key + "|thesis", sel, out["groups"], "thesis_errors")
                grid = [
                    r
                    for r in geo
                    if r["method"] == method
                    and r["noise"] == noisy
                    and not r["perturbed"]
                    and r["sweep"] == "distance_yaw"
                    and r["distance_m"] in OPEN3D_DISTANCES
                    and r["yaw_deg"] in OPEN3D_YAWS
                ]
                if grid:
                    tag = "noise" if noisy else "clean"
                    add(f"{method}|{tag}|gt|open3d-grid", grid, out["groups"])
                sel = [
                    r
                    for r in geo
                    if r["method"] == method
                    and r["noise"] == noisy
                    and not r["perturbed"]
                    and r["sweep"] == "occlusion"
                ]
                if sel:
                    add(
                        f"{method}|{'noise' if noisy else 'clean'}|gt|occlusion", sel, out["groups"]
                    )
    for label in LABELS:
        sel = [
            r
            for r in geo
            if r["label"] == label
            and r["method"] == "image"
            and r["noise"]
            and not r["perturbed"]
            and r["sweep"] == "distance_yaw"
            and band(r) == "le3m"
        ]
        if sel:
            add(label, sel, out["by_class"])
    for method in sorted({r["method"] for r in rows}):
        sel = [r for r in rows if r["method"] == method and r["noise"] and not r["reason"]]
        stages: dict[str, list[float]] = {}
        for r in sel:
            for k, v in r["timings_ms"].items():
                stages.setdefault(k, []).append(v)
        out["timings"][method] = {
            "per_object_ms": _stats([r["ms"] for r in sel]),
            "per_object_cpu_ms": _stats([r.get("cpu_ms", r["ms"]) for r in sel]),
            "stages_ms": {k: _stats(v) for k, v in sorted(stages.items())},
        }
        reasons: dict[str, int] = {}
        for r in rows:
            if r["method"] == method and r["reason"]:
                key = str(r["reason"]).split(":")[0]
                reasons[key] = reasons.get(key, 0) + 1
        out["failures"][method] = reasons
    aff: dict[str, Any] = {}
    doors = [
        r
        for r in rows
        if r["sweep"] == "door_open"
        and r["method"] == "image"
        and r["noise"]
        and not r["perturbed"]
        and "opening_m" in r
    ]
    if doors:
        aff["door_open_opening_error_m"] = _stats(
            [abs(r["opening_m"] - r["opening_gt_m"]) for r in doors]
        )
        aff["door_open_passable_rate"] = float(np.mean([r["passable"] for r in doors]))
    closed = [
        r
        for r in rows
        if r["label"] == "door"
        and r["sweep"] == "distance_yaw"
        and r["method"] == "image"
        and r["noise"]
        and not r["perturbed"]
        and "opening_m" in r
    ]
    if closed:
        aff["door_closed_reported_passable_rate"] = float(np.mean([r["passable"] for r in closed]))
    desks = [
        r
        for r in rows
        if r["label"] == "desk"
        and r["method"] == "image"
        and r["noise"]
        and not r["perturbed"]
        and r["sweep"] == "distance_yaw"
        and "knee_height_m" in r
        and r["gt_distance_m"] <= 3.0
    ]
    if desks:
        aff["desk_knee_height_error_m"] = _stats(
            [abs(r["knee_height_m"] - r["knee_height_gt_m"]) for r in desks]
        )
        aff["desk_knee_width_error_m"] = _stats(
            [abs(r["knee_width_m"] - r["knee_width_gt_m"]) for r in desks]
        )
    beds = [
        r
        for r in rows
        if r["label"] == "bed"
        and r["method"] == "image"
        and r["noise"]
        and not r["perturbed"]
        and r["sweep"] == "distance_yaw"
        and "free_side" in r
        and r["gt_distance_m"] <= 3.0
    ]
    if beds:
        aff["bed_free_side_accuracy"] = float(
            np.mean([r["free_side"] == r["free_side_gt"] for r in beds])
        )
        aff["bed_free_space_error_m"] = _stats(
            [abs(r["free_space_m"] - r["free_space_gt_m"]) for r in beds]
        )
    out["affordances"] = aff
    return out


def _plots(rows: list[dict[str, Any]], out_dir: Path) -> list[Path]:
    """Error against distance (shape of the thesis's Fig 6.10) and time per stage (6.14-6.15)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths: list[Path] = []
    geo = [
        r for r in rows if r["sweep"] == "distance_yaw" and r.get("errors") and not r["perturbed"]
    ]
    fig, axes = plt.subplots(1, 4, figsize=(17, 4))
    panels = [
        ("size (max of l, w, h)", None, "cm", 100.0),
        ("center", "center", "cm", 100.0),
        ("yaw", "yaw", "deg", 1.0),
        ("distance", "distance", "cm", 100.0),
    ]
    for ax, (title, key, unit, scale) in zip(axes, panels, strict=True):
        for method, noisy, style in (
            ("image", True, "-o"),
            ("image", False, "--o"),
            ("open3d", True, "-s"),
            ("open3d", False, "--s"),
        ):
            sel = [r for r in geo if r["method"] == method and r["noise"] == noisy]
            if not sel:
                continue
            ds = sorted({r["distance_m"] for r in sel})
            med = []
            for d in ds:
                vals = [
                    (
                        max(r["errors"]["size_l"], r["errors"]["size_w"], r["errors"]["size_h"])
                        if key is None
                        else r["errors"][key]
                    )
                    for r in sel
                    if r["distance_m"] == d
                ]
                med.append(float(np.median(vals)) * scale)
            ax.plot(ds, med, style, label=f"{method} {'noise' if noisy else 'clean'}", ms=4)
        if unit == "cm":
            z = np.linspace(1.0, 4.5, 50)
            ax.plot(z, kinect_sigma_z_m(z) * 100.0, ":", color="grey", label="Kinect σz(z)")
        ax.set_title(f"median {title} error")
        ax.set_xlabel("distance to nearest corner, m")
        ax.set_ylabel(unit)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    p = out_dir / "results_3d_error_vs_distance.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)

    fig, ax = plt.subplots(figsize=(9, 4))
    methods = sorted({r["method"] for r in rows})
    stages = [
        "crop",
        "passthrough",
        "downsample",
        "normals",
        "plane",
        "outliers",
        "cluster",
        "select",
        "to_level",
    ]
    width = 0.8 / max(1, len(methods))
    for i, m in enumerate(methods):
        sel = [r for r in rows if r["method"] == m and r["noise"] and not r["reason"]]
        vals = [
            float(np.mean([r["timings_ms"].get(f"extract.{s}", 0.0) for r in sel])) if sel else 0.0
            for s in stages
        ]
        vals.append(
            float(np.mean([r["timings_ms"].get("geometry", 0.0) for r in sel])) if sel else 0.0
        )
        vals.append(
            float(np.mean([r["timings_ms"].get("affordance", 0.0) for r in sel])) if sel else 0.0
        )
        x = np.arange(len(vals)) + i * width
        ax.bar(x, vals, width, label=m)
    ax.set_xticks(np.arange(len(stages) + 2) + width * (len(methods) - 1) / 2)
    ax.set_xticklabels([*stages, "geometry", "affordance"], rotation=30)
    ax.set_yscale("log")
    ax.set_ylabel("mean ms per object (one core)")
    ax.set_title("3D stage: time per stage per object")
    ax.legend()
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    p = out_dir / "results_3d_stage_times.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)
    return paths


def _fmt(s: dict[str, Any], key: str, scale: float, digits: int = 1) -> str:
    st = s.get(key, {})
    if not st or not st.get("n"):
        return "–"
    vals = (st["median"], st["mean"], st["std"], st["max"])
    return " / ".join(f"{v * scale:.{digits}f}" for v in vals)


def markdown(summary: dict[str, Any], meta: dict[str, Any]) -> str:
    """The docs/RESULTS.md section."""
    lines = [
        "## 3D stage (size, pose, distance)",
        "",
        f"`{meta['command']}` — {meta['n_rows']} runs on {meta['n_cases']} synthetic scenes "
        f"(drivers.synthetic, Kinect v1 640×480, mount 1.0 m / 10° down), 2D input = the "
        "ground-truth quad (or perturbed by ±2% of its diagonal), one core "
        f"({meta['machine']}), {meta['elapsed_s']:.0f} s.",
        "",
        "Errors: median / mean / σ / max. Size in cm per dimension (l, w, h), centre in cm, yaw "
        "in degrees (mod 180°, mod 90° for near-square footprints), distance to the nearest "
        "corner in cm. 'dist ok' = share within 1 cm + 1% of the distance.",
        "",
        "| method | depth | 2D quad | range | n (boxes) | l cm | w cm | h cm | centre cm | yaw ° "
        "| distance cm | dist ok |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for key, s in summary["groups"].items():
        parts = key.split("|")
        if parts[-1] == "thesis":
            parts = parts[:-1]
            parts[0] += " (thesis footprint)"
        if len(parts) == 5 and parts[4] == "in_view":
            parts[3] += " in view"
        elif len(parts) == 5:
            parts[3] += " all"
        ok = s.get("distance_tolerance_pass")
        lines.append(
            f"| {parts[0]} | {parts[1]} | {parts[2]} | {parts[3]} "
            f"| {s['n_cases']} ({s['n_boxes']}) "
            f"| {_fmt(s, 'size_l', 100)} | {_fmt(s, 'size_w', 100)} | {_fmt(s, 'size_h', 100)} "
            f"| {_fmt(s, 'center', 100)} | {_fmt(s, 'yaw', 1)} | {_fmt(s, 'distance', 100)} "
            f"| {'–' if ok is None else f'{ok:.0%}'} |"
        )
    lines += [
        "",
        "Per class (image path, noise, ground-truth quad, ≤ 3 m, all):",
        "",
        "| class | n (boxes) | l cm | w cm | h cm | centre cm | yaw ° | distance cm |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for label, s in summary["by_class"].items():
        lines.append(
            f"| {label} | {s['n_cases']} ({s['n_boxes']}) | {_fmt(s, 'size_l', 100)} "
            f"| {_fmt(s, 'size_w', 100)} | {_fmt(s, 'size_h', 100)} | {_fmt(s, 'center', 100)} "
            f"| {_fmt(s, 'yaw', 1)} | {_fmt(s, 'distance', 100)} |"
        )
    lines += [
        "",
        "Time per object, one thread in every library (noisy depth; ms, median / mean / σ / max)."
        " CPU = the process CPU time; wall = elapsed, inflated when the machine is shared "
        f"(load average {meta.get('load_avg', '?')} at the end of the run). Stage columns: "
        "mean wall ms.",
        "",
        "| method | per object CPU | per object wall | "
        + " | ".join(
            [
                "crop",
                "passthrough",
                "downsample",
                "normals",
                "plane",
                "outliers",
                "cluster",
                "select",
                "geometry",
                "affordance",
            ]
        )
        + " |",
        "|---|---|---|" + "---|" * 10,
    ]
    for m, t in summary["timings"].items():
        st = t["stages_ms"]

        def g(k: str, st: dict[str, Any] = st) -> str:
            v = st.get(k)
            return f"{v['mean']:.2f}" if v else "–"

        po = t["per_object_ms"]
        pc = t.get("per_object_cpu_ms", po)
        nan = float("nan")
        lines.append(
            f"| {m} | {pc.get('median', nan):.1f} / {pc.get('mean', nan):.1f} / "
            f"{pc.get('std', nan):.1f} / {pc.get('max', nan):.1f} "
            f"| {po.get('median', nan):.1f} / {po.get('mean', nan):.1f} / "
            f"{po.get('std', nan):.1f} / {po.get('max', nan):.1f} | "
            + " | ".join(
                g(f"extract.{k}")
                for k in [
                    "crop",
                    "passthrough",
                    "downsample",
                    "normals",
                    "plane",
                    "outliers",
                    "cluster",
                    "select",
                ]
            )
            + f" | {g('geometry')} | {g('affordance')} |"
        )
    lines += [
        "",
        "Stage columns are means in ms.",
        "",
        "Failures (no box) by reason: "
        + "; ".join(f"{m}: {r or 'none'}" for m, r in summary["failures"].items()),
        "",
    ]
    if summary.get("affordances"):
        lines += ["Affordances (image path, noise, ≤ 3 m where noted): ", ""]
        for k, v in summary["affordances"].items():
            if isinstance(v, dict):
                nan = float("nan")
                lines.append(
                    f"- {k}: median {v.get('median', nan):.3f}, mean {v.get('mean', nan):.3f}, "
                    f"max {v.get('max', nan):.3f} (n {v.get('n')})"
                )
            else:
                lines.append(f"- {k}: {v:.2f}")
        lines.append("")
    lines += [
        "The thesis's Table 6.2 (geometric error μ 2.39 mm, σ 1.67, max 8.64) measured the "
        "Euclidean error of a single reference point on a few real objects close to the sensor; "
        "this benchmark measures every box dimension, the centre, the yaw and the nearest-corner "
        "distance over 1–4.5 m, yaws ±60°, occlusion and a perturbed 2D quad — a much harder "
        "test, so its figures are not comparable one to one.",
        "",
        "![error vs distance](results_3d_error_vs_distance.png)",
        "![time per stage](results_3d_stage_times.png)",
    ]
    return "\n".join(lines)


def write_results_md(section: str, path: Path = RESULTS_MD) -> None:
    """Replace only the text between the 3D markers (create the file with them if missing)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    text = path.read_text(encoding="utf-8") if path.exists() else f"{BEGIN}\n{END}\n"
    if BEGIN not in text or END not in text:
        text = text.rstrip("\n") + f"\n\n{BEGIN}\n{END}\n"
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    path.write_text(f"{head}{BEGIN}\n{section}\n{END}{tail}", encoding="utf-8")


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
    ap = argparse.ArgumentParser(prog="perception bench 3d", description=__doc__)
    ap.add_argument("--out", type=Path, required=True, help="output folder (JSON + PNG)")
    ap.add_argument("--quick", action="store_true", help="bounded smoke run (< 60 s)")
    ap.add_argument("--no-open3d", action="store_true", help="skip the Open3D (thesis) path")
    ap.add_argument(
        "--sweeps",
        default="single,room",
        help="comma-separated: 'single' (one object per scene) and/or 'room' (clutter: the "
        "synthetic room along its paths and random poses); default both",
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
    ap.add_argument("--log-level", default="WARNING")
    args = ap.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(levelname)s %(name)s %(message)s")
    if args.summarize is not None:
        return _resummarize(args.summarize, args.out, args.results_md)
    try:
        _driver()
    except ImportError as exc:
        print(f"perception bench 3d: drivers.synthetic is not importable ({exc})", file=sys.stderr)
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
    if not sweeps <= {"single", "room"}:
        print(f"perception bench 3d: --sweeps {args.sweeps}: expected single and/or room",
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
    elapsed = time.perf_counter() - t0
    summary = summarize(rows)
    summary["room"] = bench_room.summarize_room(room_rows)
    cmd = "perception bench 3d --out " + str(args.out) + (" --quick" if args.quick else "")
    if args.sweeps != "single,room":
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
            {"meta": meta, "summary": summary, "rows": rows, "room_rows": room_rows},
            indent=1,
            default=float,
        ),
        encoding="utf-8",
    )
    pngs = _plots(rows, args.out) if rows else []
    room_png = bench_room.room_plot(room_rows, args.out)
    if room_png is not None:
        pngs.append(room_png)
    md_path = args.results_md if args.results_md else (None if args.quick else RESULTS_MD)
    if md_path is not None:
        write_results_md(_section(summary, meta), md_path)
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


def _section(summary: dict[str, Any], meta: dict[str, Any]) -> str:
    """The whole 3D section: the single-object tables, then the room's."""
    parts = []
    if summary.get("groups"):
        parts.append(markdown(summary, meta))
    room = summary.get("room") or {}
    if room.get("groups"):
        parts.append(bench_room.room_markdown(room, meta))
    return "\n\n".join(parts)


def _resummarize(src: Path, out_dir: Path, md_path: Path | None) -> int:
    """Summary, plots and RESULTS.md section again from the rows of an earlier run."""
    try:
        data = json.loads(src.read_text(encoding="utf-8"))
        rows, meta = data["rows"], data["meta"]
    except (OSError, ValueError, KeyError) as exc:
        print(f"perception bench 3d: --summarize {src}: {exc}", file=sys.stderr)
        return 2
    room_rows = data.get("room_rows", [])
    summary = summarize(rows)
    summary["room"] = bench_room.summarize_room(room_rows)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "bench_3d.json").write_text(
        json.dumps(
            {"meta": meta, "summary": summary, "rows": rows, "room_rows": room_rows},
            indent=1,
            default=float,
        ),
        encoding="utf-8",
    )
    pngs = _plots(rows, out_dir) if rows else []
    room_png = bench_room.room_plot(room_rows, out_dir)
    if room_png is not None:
        pngs.append(room_png)
    if md_path is not None:
        write_results_md(_section(summary, meta), md_path)
        for p in pngs:
            if p.parent.resolve() != md_path.parent.resolve():
                (md_path.parent / p.name).write_bytes(p.read_bytes())
    _print_summary(summary, float(meta.get("elapsed_s", 0.0)))
    return 0


def _print_summary(summary: dict[str, Any], elapsed: float) -> None:
    for key, s in summary["groups"].items():
        if not key.endswith(("in_view", "occlusion", "open3d-grid")) and "|thesis" not in key:
            continue
        med = {m: s[m].get("median") for m in METRICS if s[m].get("n")}
        txt = " ".join(
            f"{m}={v * (1 if m == 'yaw' else 100):.2f}" for m, v in med.items() if v is not None
        )
        print(f"{key:45s} n={s['n_cases']:4d} boxes={s['n_boxes']:4d} median {txt}")
    for m, t in summary["timings"].items():
        po = t["per_object_ms"]
        pc = t.get("per_object_cpu_ms", po)
        if po.get("n"):
            print(
                f"time {m}: per object CPU median {pc['median']:.1f} ms mean {pc['mean']:.1f} ms;"
                f" wall median {po['median']:.1f} ms mean {po['mean']:.1f} ms"
            )
    room = summary.get("room") or {}
    for key, s in room.get("groups", {}).items():
        med = {m: s[m].get("median") for m in METRICS if s[m].get("n")}
        txt = " ".join(
            f"{m}={v * (1 if m == 'yaw' else 100):.2f}" for m, v in med.items() if v is not None
        )
        print(f"room {key:40s} n={s['n_cases']:4d} boxes={s['n_boxes']:4d} median {txt}")
    for m, t in room.get("timings", {}).items():
        pc = t.get("per_object_cpu_ms", {})
        if pc.get("n"):
            print(f"room time {m}: per object CPU median {pc['median']:.1f} ms mean "
                  f"{pc['mean']:.1f} ms")  # fmt: skip
    print(f"elapsed {elapsed:.0f} s")


if __name__ == "__main__":
    sys.exit(main())
