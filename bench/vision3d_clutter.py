"""The clutter set of ``perception bench 3d``: objects in clutter, Kinect artefacts, grown quads.

Each case renders one object (drivers.synthetic.clutter.clutter_scene: shelves, furniture,
plants, people, a wall 0.3-1 m behind) and the same object without the clutter (the same
single-object scene with the same wall gap), both with ``KinectNoise.fitted_to_real()``, and
runs the 3D stage on two quads: the ground-truth one and the ground truth grown 30 % on each
side (what a real training photo's margin does). Each 2D input carries ``seeds_px``: the
keypoints the 2D module's feature extractor (service.vision2d.features, RootSIFT by default)
finds on the rendered colour image that fall on the object's visible pixels (the instance
image) — what the homography inliers are in production.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from wheelchair_perception.schemas.frames import CameraIntrinsics, CameraMount
from wheelchair_perception.service.vision2d.features import FeatureConfig, extract_features
from wheelchair_perception.service.vision3d.locate import (
    FrameArrays,
    LocateConfig,
    locate_object_full,
    prepare_frame,
)

from .results_md import write_block
from .stats import describe

log = logging.getLogger(__name__)

BEGIN, END = "<!-- BEGIN 3D CLUTTER -->", "<!-- END 3D CLUTTER -->"
CLUTTER_LABELS = ("desk", "cabinet", "box", "bed", "door")
#: Size error above which a box counts as including background, metres.
BIG_ERROR_M = 0.10
GROW = 0.30


def timed_locate(
    prepared: Any, det2d: dict[str, Any], config: LocateConfig, method: str
) -> tuple[Any, float, float]:
    """`locate_object_full` on one extraction path: (result, wall ms, CPU ms of this thread)."""
    cfg = config.model_copy(
        update={"extraction": config.extraction.model_copy(update={"method": method})}
    )
    t0, c0 = time.perf_counter(), time.process_time()
    located = locate_object_full(prepared, det2d, config=cfg)
    return located, (time.perf_counter() - t0) * 1e3, (time.process_time() - c0) * 1e3


@dataclass(frozen=True)
class ClutterCase:
    """One clutter scene: object, distance (nearest corner), yaw, seed, camera tilt (degrees)."""

    label: str
    distance_m: float
    yaw_deg: float
    seed: int
    tilt_deg: float = 10.0


#: Camera tilt for the frame-filling cases: at the default 10° a camera 1 m high sees the floor
#: only from 1.6 m on, so every object nearer than that is cut by the image's lower border.
NEAR_TILT_DEG = 30.0


def clutter_cases(quick: bool) -> list[ClutterCase]:
    """Objects 0.8-3 m, two yaws each; the frame-filling ones (0.8-1.5 m) seen 30° down."""
    if quick:
        return [
            ClutterCase("cabinet", 1.2, 20.0, 901, NEAR_TILT_DEG),
            ClutterCase("desk", 2.5, -30.0, 902),
        ]
    out, seed = [], 900
    for label in CLUTTER_LABELS:
        for d in (0.8, 1.0, 1.25, 1.5, 2.0, 2.5, 3.0):
            for y in (-30.0, 20.0):
                seed += 1
                out.append(ClutterCase(label, d, y, seed, NEAR_TILT_DEG if d <= 1.5 else 10.0))
    return out


def grow_quad(quad: np.ndarray, fraction: float = GROW) -> np.ndarray:
    """A quad grown by `fraction` of its width and height on each side (about its centre).

    Args:
        quad: (4, 2) corners TL, TR, BR, BL, pixels.
        fraction: growth per side (0.3: a margin of 30 % of the width left and right and of
            the height above and below).
    """
    q = np.asarray(quad, np.float64)
    c = q.mean(axis=0)
    span = q.max(axis=0) - q.min(axis=0)
    scale = (span + 2.0 * fraction * span) / np.maximum(span, 1e-9)
    return c + (q - c) * scale


def seeds_from_truth(
    color: np.ndarray, instance_ids: np.ndarray, instance_id: int, config: FeatureConfig | None
) -> np.ndarray:
    """(N, 2) float [u, v] keypoints of the 2D feature extractor on the object's visible pixels."""
    feats = extract_features(color, config)
    if len(feats) == 0:
        return np.zeros((0, 2))
    h, w = instance_ids.shape
    uv = np.rint(feats.xy).astype(int)
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    uv, xy = uv[ok], feats.xy[ok]
    on = instance_ids[uv[:, 1], uv[:, 0]] == instance_id
    return np.asarray(xy[on], np.float64)


def _scenes(case: ClutterCase, mount: CameraMount, intr: CameraIntrinsics) -> list[Any]:
    from ..drivers.synthetic.clutter import clutter_scene
    from ..drivers.synthetic.single import single_object_scene

    cl = clutter_scene(
        case.label, case.distance_m, case.yaw_deg, seed=case.seed, mount=mount, intrinsics=intr
    )
    gap = cl.metadata["wall_gap_m"]
    plain = single_object_scene(
        case.label,
        case.distance_m,
        case.yaw_deg,
        seed=case.seed,
        mount=mount,
        intrinsics=intr,
        back_wall_gap_m=gap,
    )
    return [(True, cl, gap), (False, plain, gap)]


def run_clutter_case(
    case: ClutterCase,
    *,
    config: LocateConfig,
    errors: Callable[..., dict[str, float]],
    in_view: Callable[[Any, CameraIntrinsics], bool],
    features: FeatureConfig | None = None,
    noises: tuple[str, ...] = ("fitted",),
    open3d: bool = False,
) -> list[dict[str, Any]]:
    """Rows of one case: (clutter, no clutter) × noise × (ground-truth quad, grown 30 %).

    noises: 'fitted' (KinectNoise.fitted_to_real()) and/or 'original' (KinectNoise()).
    open3d: also run the Open3D (thesis) path on the fitted, grown-quad input of objects wholly
        in view (it costs 0.1-3 s an object).
    """
    from ..drivers.synthetic.noise import KinectNoise
    from ..drivers.synthetic.render import Renderer

    intr, mount = CameraIntrinsics.kinect_v1(), CameraMount(tilt_deg=case.tilt_deg)
    models = {"fitted": KinectNoise.fitted_to_real(), "original": KinectNoise()}
    rows: list[dict[str, Any]] = []
    for (cluttered, scene, gap), noise in (
        (sc, n) for sc in _scenes(case, mount, intr) for n in noises
    ):
        res = Renderer(
            scene, intrinsics=intr, mount=mount, noise=models[noise], seed=case.seed
        ).render((0.0, 0.0, 0.0))
        gt = res.object(case.label)
        if gt is None:
            continue
        seeds = seeds_from_truth(res.color, res.instance_ids, gt.instance_id, features)
        prepared = prepare_frame(FrameArrays(res.depth, intr, mount), config=config)
        o3d_ok = open3d and noise == "fitted" and in_view(gt, intr)
        for quad_name, quad, method in (
            ("gt", np.asarray(gt.corners_px), "image"),
            ("grown30", grow_quad(gt.corners_px), "image"),
            *((("grown30", grow_quad(gt.corners_px), "open3d"),) if o3d_ok else ()),
        ):
            det2d = {
                "label": case.label,
                "score": 1.0,
                "corners_px": quad,
                "seeds_px": seeds.tolist(),
            }
            located, wall_ms, cpu_ms = timed_locate(prepared, det2d, config, method)
            det = located.detection
            row: dict[str, Any] = {
                "sweep": "clutter",
                "label": case.label,
                "clutter": cluttered,
                "noise": noise,
                "quad": quad_name,
                "distance_m": case.distance_m,
                "gt_distance_m": float(gt.distance_m),
                "yaw_deg": case.yaw_deg,
                "tilt_deg": case.tilt_deg,
                "seed": case.seed,
                "method": method,
                "wall_gap_m": float(gap),
                "visible_fraction": float(gt.visible_fraction),
                "visible_px": int(gt.visible_px),
                "in_view": in_view(gt, intr),
                "n_seeds": int(seeds.shape[0]),
                "ms": wall_ms,
                "cpu_ms": cpu_ms,
                "timings_ms": located.timings_ms,
                "n_points": det.n_points,
                "reason": det.reason,
            }
            if det.size_m is not None and det.center_m is not None and det.yaw_deg is not None:
                assert det.distance_m is not None
                row["errors"] = errors(
                    np.asarray(det.size_m),
                    np.asarray(det.center_m),
                    det.yaw_deg,
                    det.distance_m,
                    gt,
                )
                row["size_m"], row["gt_size_m"] = list(det.size_m), list(gt.size_lwh)
            rows.append(row)
    return rows


def clutter_rows(
    cases: Iterable[ClutterCase],
    *,
    config: LocateConfig,
    errors: Callable[..., dict[str, float]],
    in_view: Callable[[Any, CameraIntrinsics], bool],
    progress: Callable[[Iterable[ClutterCase]], Iterable[ClutterCase]] = lambda x: x,
    noises: tuple[str, ...] = ("fitted",),
    open3d: bool = False,
) -> list[dict[str, Any]]:
    """Every case's rows (a case the scene builder refuses, e.g. too close, is skipped)."""
    rows: list[dict[str, Any]] = []
    for case in progress(list(cases)):
        try:
            rows += run_clutter_case(
                case, config=config, errors=errors, in_view=in_view, noises=noises, open3d=open3d
            )
        except ValueError as exc:
            log.warning("event=clutter_case_skipped case=%s error=%s", case, exc)
    return rows


# --------------------------------------------------------------------------------------------
# Summary, table, plot
# --------------------------------------------------------------------------------------------


def _band(r: dict[str, Any]) -> str:
    return "0.8-1.5m" if r["gt_distance_m"] <= 1.5 + 1e-6 else "1.5-3m"


def _group(sel: list[dict[str, Any]]) -> dict[str, Any]:
    ok = [r for r in sel if r.get("errors")]
    sizes = ("size_l", "size_w", "size_h")
    big = [r for r in ok if max(r["errors"][k] for k in sizes) > BIG_ERROR_M]
    return {
        "n_cases": len(sel),
        "n_boxes": len(ok),
        **{
            m: describe([r["errors"][m] for r in ok], ("median", "mean", "p90", "max"))
            for m in (*sizes, "center", "yaw")
        },
        "big_error_share": len(big) / len(ok) if ok else None,
        "seeds_median": float(np.median([r["n_seeds"] for r in sel])),
        "cpu_ms": describe([r["cpu_ms"] for r in sel], ("median", "p90", "max")),
    }


def summarize_clutter(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Per (clutter, quad, range band, view): size / centre / yaw medians, big errors, failures.

    View: 'in_view' = every box corner projects inside the image (the whole object is seen),
    'all' = also objects cut by the image border, whose visible part is all the 3D stage can
    measure (a frame-filling object at 0.8-1.5 m often is).
    """
    o3d = [r for r in rows if r.get("method", "image") == "open3d"]
    rows = [r for r in rows if r.get("method", "image") == "image"]
    original = [r for r in rows if r.get("noise") == "original"]
    rows = [r for r in rows if r.get("noise", "fitted") == "fitted"]
    groups: dict[str, Any] = {}
    for view in ("in_view", "all"):
        for cl in (True, False):
            for quad in ("gt", "grown30"):
                for band in ("0.8-1.5m", "1.5-3m"):
                    sel = [
                        r
                        for r in rows
                        if r["clutter"] == cl
                        and r["quad"] == quad
                        and _band(r) == band
                        and (view == "all" or r["in_view"])
                    ]
                    if sel:
                        key = f"{'clutter' if cl else 'plain'}|{quad}|{band}|{view}"
                        groups[key] = _group(sel)
    reasons: dict[str, int] = {}
    for r in rows:
        if r["reason"]:
            key = str(r["reason"]).split(":")[0]
            reasons[key] = reasons.get(key, 0) + 1
    big = [
        {k: r[k] for k in ("label", "distance_m", "yaw_deg", "clutter", "quad", "size_m",
                           "gt_size_m")}
        for r in rows
        if r["in_view"] and r.get("errors")
        and max(r["errors"][k] for k in ("size_l", "size_w", "size_h")) > BIG_ERROR_M
    ]  # fmt: skip
    # The same cases with the original Kinect model: what the fitted artefacts cost.
    groups_original = {}
    for cl in (True, False):
        for quad in ("gt", "grown30"):
            sel = [r for r in original if r["clutter"] == cl and r["quad"] == quad and r["in_view"]]
            if sel:
                groups_original[f"{'clutter' if cl else 'plain'}|{quad}|0.8-3m|in_view"] = _group(
                    sel
                )
    groups_open3d = {}
    for cl in (True, False):
        sel = [r for r in o3d if r["clutter"] == cl]
        if sel:
            groups_open3d[f"{'clutter' if cl else 'plain'}|grown30|0.8-3m|in_view"] = _group(sel)
    return {
        "groups": groups,
        "groups_original": groups_original,
        "groups_open3d": groups_open3d,
        "failures": reasons,
        "n_rows": len(rows) + len(original) + len(o3d),
        "big_in_view": big,
    }


def _m(s: dict[str, Any], key: str, scale: float) -> str:
    st = s.get(key) or {}
    return "–" if not st.get("n") else f"{st['median'] * scale:.1f}"


def _table_row(key: str, s: dict[str, Any]) -> str:
    """One row of the clutter table for the group `key` (scene|quad|band|view)."""
    scene, quad, band, view = key.split("|")
    band += " in view" if view == "in_view" else " all"
    big = s["big_error_share"]
    cpu = s["cpu_ms"]
    return (
        f"| {scene} | {'grown 30 %' if quad == 'grown30' else 'ground truth'} | {band} "
        f"| {s['n_cases']} ({s['n_boxes']}) | {_m(s, 'size_l', 100)} | {_m(s, 'size_w', 100)} "
        f"| {_m(s, 'size_h', 100)} | {_m(s, 'center', 100)} | {_m(s, 'yaw', 1)} "
        f"| {'–' if big is None else f'{big:.0%}'} | {s['seeds_median']:.0f} "
        f"| {cpu.get('median', float('nan')):.1f} / {cpu.get('p90', float('nan')):.1f} |"
    )


def clutter_markdown(summary: dict[str, Any], meta: dict[str, Any]) -> str:
    """The clutter section of docs/RESULTS.md: clutter and no clutter side by side."""
    lines = [
        "### In clutter: objects before shelves, furniture, plants and people (issue 14)",
        "",
        f"`{meta.get('command', 'perception bench 3d')}` — {summary['n_rows']} runs: each "
        "object (desk, cabinet, box, bed, door; nearest corner 0.8–3 m, frame-filling at "
        "0.8–1.5 m, seen from 1 m high at 30° down so that they are whole in the image, the "
        "others at 10°; yaw −30°/20°) rendered in a clutter scene (`clutter_scene`: shelves with "
        "boxes, sideboard, bench, plants, people, a wall 0.3–1 m behind) and without the clutter "
        "(the same object and wall), both with the Kinect artefacts fitted to the real frames "
        "(`KinectNoise.fitted_to_real()`). 2D input: the ground-truth quad, or grown 30 % on "
        "each side; every input carries `seeds_px` (RootSIFT keypoints on the object's visible "
        "pixels). Image path, one core. Medians: size l / w / h and centre in cm, yaw in °; "
        f"'> 10 cm' = share of boxes with a size error above {BIG_ERROR_M * 100:.0f} cm (the box "
        "took in background); CPU ms per object median / p90. 'in view': the whole object is "
        "in the image; 'all' adds objects cut by the image border (sizes then compare the "
        "visible part with the whole object).",
        "",
        "| scene | 2D quad | range | n (boxes) | l | w | h | centre | yaw | > 10 cm | seeds "
        "| CPU ms |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    header = len(lines) - 2
    for key, s in summary["groups"].items():
        lines.append(_table_row(key, s))
    if summary.get("groups_original"):
        lines += [
            "",
            "The same cases in view with the original Kinect model (`KinectNoise()`, no dark, "
            "specular or registration artefacts), to tell the artefacts' cost from the "
            "clutter's:",
            "",
            lines[header],
            lines[header + 1],
        ]
        for key, s in summary["groups_original"].items():
            lines.append(_table_row(key, s))
    if summary.get("groups_open3d"):
        lines += [
            "",
            "The Open3D (thesis) path on the same fitted, grown-quad inputs of objects in view:",
            "",
            lines[header],
            lines[header + 1],
        ]
        for key, s in summary["groups_open3d"].items():
            lines.append(_table_row(key, s))
    big = summary.get("big_in_view") or []
    if big:
        lines += ["", "Boxes in view with a size error above 10 cm (estimate vs truth, m):", ""]
        for b in big:
            est = " × ".join(f"{v:.2f}" for v in b["size_m"])
            gt = " × ".join(f"{v:.2f}" for v in b["gt_size_m"])
            lines.append(
                f"- {b['label']} at {b['distance_m']} m, yaw {b['yaw_deg']:g}°, "
                f"{'clutter' if b['clutter'] else 'no clutter'}, "
                f"{'grown 30 %' if b['quad'] == 'grown30' else 'GT'} quad: {est} vs {gt}"
            )
    fails = summary["failures"]
    lines += [
        "",
        "Failures (no box) by reason: "
        + ("; ".join(f"{k}: {v}" for k, v in fails.items()) or "none")
        + ".",
        "",
        "![time per object against its area](results_3d_time_vs_area.png)",
    ]
    return "\n".join(lines)


def time_area_plot(rows: list[dict[str, Any]], out_dir: Path) -> Path | None:
    """CPU ms per object against the object's visible area in pixels (clutter and plain)."""
    if not rows:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [
        r
        for r in rows
        if r.get("noise", "fitted") == "fitted" and r.get("method", "image") == "image"
    ]
    fig, ax = plt.subplots(figsize=(7, 4))
    for cl, quad, style in (
        (True, "grown30", "o"),
        (False, "grown30", "s"),
        (True, "gt", "x"),
        (False, "gt", "+"),
    ):
        sel = [r for r in rows if r["clutter"] == cl and r["quad"] == quad]
        if sel:
            ax.scatter(
                [r["visible_px"] for r in sel],
                [r["cpu_ms"] for r in sel],
                marker=style,
                s=18,
                label=f"{'clutter' if cl else 'no clutter'}, "
                f"{'grown 30 %' if quad == 'grown30' else 'GT quad'}",
            )
    ax.axvline(0.6 * 640 * 480, ls=":", color="grey", label="60 % of 640×480")
    ax.set_xlabel("object's visible area, pixels")
    ax.set_ylabel("3D stage CPU ms per object (one core)")
    ax.set_title("3D stage time against object area")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    p = out_dir / "results_3d_time_vs_area.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p


def write_clutter_md(section: str, path: Path) -> None:
    """Replace only the text between the 3D CLUTTER markers (append them after the 3D ones)."""
    write_block(path, BEGIN, END, section, after="<!-- END 3D -->")
