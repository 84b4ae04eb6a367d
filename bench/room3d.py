"""The clutter part of ``perception bench 3d``: objects of the synthetic room, three 2D inputs."""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from wheelchair_perception.service.vision3d.locate import (
    LocateConfig,
    locate_object_full,
    prepare_frame,
)

from .stats import describe

log = logging.getLogger(__name__)

LABELS = ("desk", "door", "bed", "cabinet", "box")
PATHS = ("room_tour", "drive_to_door", "drive_to_desk")
#: 2D inputs: the ground-truth quad, the same perturbed by ±10% of its diagonal, the 2D model's.
QUADS = ("gt", "pert10", "model")
PERTURB_FRACTION = 0.10
#: An object is fully in view when every box corner projects into the image and at least this
#: fraction of its pixels is not hidden by another object.
FULL_VIEW_FRACTION = 0.9
MAX_RANGE_M = 4.5
METRICS = ("size_l", "size_w", "size_h", "center", "yaw", "distance")
#: The recipe of the bench's own 2D model (the same training views as the demo's).
MODEL_RECIPE = {"views": "synthetic-v1", "labels": list(LABELS), "descriptor": "sift"}
#: Room bounds the random chair poses keep to (x, y, world metres) and the chair's clearance.
ROOM_X_M = (0.45, 5.55)
ROOM_Y_M = (-2.05, 2.05)
CHAIR_CLEARANCE_M = 0.5


@dataclass(frozen=True)
class RoomFrame:
    """One chair pose of the room sweep."""

    path: str
    index: int
    pose: tuple[float, float, float]


def _synthetic() -> Any:
    """The drivers.synthetic package (imported by name: an optional dependency of the bench)."""
    from ..drivers import synthetic

    return synthetic


def random_poses(scene: Any, n: int, seed: int = 0) -> list[tuple[float, float, float]]:
    """Chair poses inside the room, each looking at one of its objects from 1.5-4.5 m.

    The target cycles through the objects; the chair stands within ±70° of the target's front
    normal (any side for the box), clear of every object by CHAIR_CLEARANCE_M, and looks at
    the target's centre within ±12°.

    Args:
        scene: the synthetic `room` scene.
        n: number of poses.
        seed: random seed.

    Returns:
        n poses (x_m, y_m, yaw_rad).
    """
    rng = np.random.default_rng([seed, 31])
    objs = [o for o in scene.objects if o.label in LABELS]
    out: list[tuple[float, float, float]] = []
    tries = 0
    while len(out) < n and tries < 200 * max(n, 1):
        tries += 1
        target = objs[len(out) % len(objs)]
        cx, cy = target.box.center_m[0], target.box.center_m[1]
        yaw = target.box.yaw_rad
        front = math.atan2(-math.cos(yaw), math.sin(yaw))  # local -y in the world
        spread = math.pi if target.label == "box" else math.radians(70.0)
        phi = front + rng.uniform(-spread, spread)
        d = rng.uniform(1.5, 4.5)
        x, y = cx + d * math.cos(phi), cy + d * math.sin(phi)
        if not (ROOM_X_M[0] <= x <= ROOM_X_M[1] and ROOM_Y_M[0] <= y <= ROOM_Y_M[1]):
            continue
        clear = True
        for o in scene.objects:
            c = np.asarray(o.box.center_m[:2])
            t = o.box.yaw_rad
            rel = np.array([[math.cos(t), math.sin(t)], [-math.sin(t), math.cos(t)]]) @ (
                np.array([x, y]) - c
            )
            half = np.asarray(o.box.size_lwh[:2]) / 2 + CHAIR_CLEARANCE_M
            if np.all(np.abs(rel) < half):
                clear = False
                break
        if not clear:
            continue
        heading = math.atan2(cy - y, cx - x) + math.radians(rng.uniform(-12.0, 12.0))
        out.append((float(x), float(y), float(heading)))
    return out


def room_frames(quick: bool, n_random: int | None = None, n_path: int = 300) -> list[RoomFrame]:
    """The chair poses of the sweep: every k-th frame of the three paths, then random poses."""
    syn = _synthetic()
    stride = 50 if quick else 6
    out: list[RoomFrame] = []
    for path in PATHS:
        poses = syn.camera_path(path, n_path)
        out += [RoomFrame(path, i, tuple(poses[i])) for i in range(0, n_path, stride)]
    scene = syn.build_scene("room")
    n_rand = (6 if quick else 48) if n_random is None else n_random
    out += [RoomFrame("random", i, p) for i, p in enumerate(random_poses(scene, n_rand))]
    return out


def model_dir(out_dir: Path, model: Path | None, *, train: bool) -> Path | None:
    """The 2D model for the 'model' quads: `model`, else one cached in `out_dir`, else trained.

    Training renders the synthetic training views (drivers.synthetic.write_training_views)
    and runs ``perception train`` on them once; the result is kept in
    `out_dir/model-synthetic-<digest>`. Returns None when there is none and `train` is False
    or training fails.
    """
    if model is not None:
        return model
    from .demo import recipe_digest, train_views

    digest = recipe_digest(MODEL_RECIPE)
    cached = out_dir / f"model-synthetic-{digest}"
    if (cached / "manifest.json").exists():
        return cached
    if not train:
        return None
    try:
        views = out_dir / f"views-synthetic-{digest}"
        if not (views / "views.json").exists():
            _synthetic().write_training_views(views, labels=LABELS)
        rc = train_views(views, cached, str(MODEL_RECIPE["descriptor"]))
    except Exception as exc:  # the bench goes on without the model's quads
        log.warning("event=bench_model_failed error=%s detail=%r", type(exc).__name__, str(exc))
        return None
    return cached if rc == 0 and (cached / "manifest.json").exists() else None


def _in_view(gt: Any, width: int, height: int) -> bool:
    px = np.asarray(gt.projected_corners_px)
    return bool(
        gt.in_front
        and np.all(px[:, 0] >= 0)
        and np.all(px[:, 0] <= width - 1)
        and np.all(px[:, 1] >= 0)
        and np.all(px[:, 1] <= height - 1)
    )


def room_rows(
    frames: Iterable[RoomFrame],
    *,
    config: LocateConfig,
    errors: Callable[..., dict[str, float]],
    perturb: Callable[[np.ndarray, float, np.random.Generator], np.ndarray],
    detector: Any | None = None,
    methods: Iterable[str] = ("image",),
    open3d_every: int = 0,
    progress: Callable[[Iterable[Any]], Iterable[Any]] | None = None,
) -> list[dict[str, Any]]:
    """Render the room at each pose and run the 3D stage on every object in view.

    Args:
        frames: chair poses.
        config: 3D-stage configuration.
        errors: (size, centre_cam, yaw, distance, gt) → error dict (the bench's `_errors`).
        perturb: (quad, fraction, rng) → perturbed quad.
        detector: a Pipeline (``detect_2d``) for the 'model' quads, or None.
        methods: extraction methods; "open3d" runs on GT quads of every `open3d_every`-th
            frame only (0 = never).
        progress: wraps the frame iterable (tqdm).

    Returns:
        One row per (frame, object, quad kind, method).
    """
    syn = _synthetic()
    scene = syn.build_scene("room")
    renderer = syn.Renderer(scene, seed=0)
    rows: list[dict[str, Any]] = []
    frame_list = list(frames)
    it: Iterable[Any] = progress(frame_list) if progress else frame_list
    for k, rf in enumerate(it):
        res = renderer.render(rf.pose, frame_index=k)
        intr = res.intrinsics
        cands = [
            o
            for o in res.objects
            if o.label in LABELS and o.in_front and o.distance_m <= MAX_RANGE_M
            and _in_view(o, intr.width, intr.height)
        ]  # fmt: skip
        if not cands:
            continue
        frame = res.frame(k, 0)
        prepared = prepare_frame(frame, config=config)
        det2d: dict[str, np.ndarray] = {}
        t2d = 0.0
        if detector is not None:
            t0 = time.perf_counter()
            for d in detector.detect_2d(frame, {}):
                if d.label not in det2d:  # the best-scored quad of each class
                    det2d[d.label] = np.asarray(d.corners_px, dtype=np.float64)
            t2d = (time.perf_counter() - t0) * 1e3
        for gt in cands:
            rng = np.random.default_rng([k, LABELS.index(gt.label), 11])
            quads: dict[str, np.ndarray | None] = {
                "gt": np.asarray(gt.corners_px, dtype=np.float64),
                "pert10": perturb(np.asarray(gt.corners_px), PERTURB_FRACTION, rng),
            }
            if detector is not None:
                quads["model"] = det2d.get(gt.label)
            for kind, quad in quads.items():
                for method in methods:
                    if method == "open3d" and (
                        kind != "gt" or not open3d_every or k % open3d_every
                    ):
                        continue
                    rows.append(
                        _room_row(rf, k, gt, kind, quad, method, prepared, config, errors, t2d)
                    )
    return rows


def _room_row(
    rf: RoomFrame,
    k: int,
    gt: Any,
    kind: str,
    quad: np.ndarray | None,
    method: str,
    prepared: Any,
    config: LocateConfig,
    errors: Callable[..., dict[str, float]],
    t2d_ms: float,
) -> dict[str, Any]:
    row: dict[str, Any] = {
        "sweep": "room",
        "path": rf.path,
        "frame": k,
        "pose": list(rf.pose),
        "label": gt.label,
        "quad": kind,
        "method": method,
        "gt_distance_m": float(gt.distance_m),
        "visible_fraction": float(gt.visible_fraction),
        "full_view": bool(gt.visible_fraction >= FULL_VIEW_FRACTION),
        # The sensor reads nothing past MAX_RANGE_M: a far desk's back is not seen at all.
        "in_range": bool(np.max(np.asarray(gt.corners_cam)[:, 2]) <= MAX_RANGE_M),
        "detected_2d": quad is not None,
        "ms_2d_frame": t2d_ms,
        "reason": None,
    }
    if quad is None:
        row["reason"] = "not_detected_2d"
        return row
    cfg = config.model_copy(
        update={"extraction": config.extraction.model_copy(update={"method": method})}
    )
    det = {"label": gt.label, "score": 1.0, "corners_px": quad}
    t0, c0 = time.perf_counter(), time.process_time()
    located = locate_object_full(prepared, det, config=cfg)
    row["ms"] = (time.perf_counter() - t0) * 1e3
    row["cpu_ms"] = (time.process_time() - c0) * 1e3
    d = located.detection
    row["timings_ms"] = located.timings_ms
    row["n_points"] = d.n_points
    row["reason"] = d.reason
    gt_quad = np.asarray(gt.corners_px, dtype=np.float64)
    row["quad_corner_err_px"] = float(np.max(np.linalg.norm(quad - gt_quad, axis=1)))
    if d.size_m is not None and d.center_m is not None and d.yaw_deg is not None:
        assert d.distance_m is not None
        row["errors"] = errors(
            np.asarray(d.size_m), np.asarray(d.center_m), d.yaw_deg, d.distance_m, gt
        )
        row["size_m"] = list(d.size_m)
        row["gt_size_m"] = list(gt.size_lwh)
    if d.door is not None:
        aff = gt.affordance or {}
        row["door_closed"] = d.door.closed
        row["door_closed_gt"] = float(aff.get("leaf_open_deg", 0.0)) == 0.0
        row["opening_m"] = d.door.opening_width_m
        row["opening_gt_m"] = (
            aff.get("opening_width_m") if row["door_closed_gt"] else aff.get("passage_width_m")
        )
        row["passable"] = d.door.passable
    return row


def _stats(values: list[float]) -> dict[str, float]:
    return describe(values, ("median", "mean", "p90", "max"))


VIEWS = ("full", "occluded", "beyond_range")


def view_of(r: dict[str, Any]) -> str:
    """'full' (unoccluded, whole box within the sensor's range), 'occluded' or 'beyond_range'."""
    if not r.get("in_range", True):
        return "beyond_range"
    return "full" if r["full_view"] else "occluded"


def band(r: dict[str, Any]) -> str:
    """Range band of a row: 'le3m' or '3to4.5m' (GT nearest-corner distance)."""
    return "le3m" if r["gt_distance_m"] <= 3.0 + 1e-6 else "3to4.5m"


def _group(sel: list[dict[str, Any]]) -> dict[str, Any]:
    ok = [r for r in sel if r.get("errors")]
    tol = [r["errors"]["distance"] <= 0.01 + 0.01 * r["gt_distance_m"] for r in ok]
    return {
        "n_cases": len(sel),
        "n_boxes": len(ok),
        **{m: _stats([r["errors"][m] for r in ok]) for m in METRICS},
        "distance_tolerance_pass": float(np.mean(tol)) if tol else None,
    }


def summarize_room(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Statistics per (method, quad kind, range band, view), overall and per class."""
    room = [r for r in rows if r.get("sweep") == "room"]
    out: dict[str, Any] = {"groups": {}, "by_class": {}, "detection_2d": {}, "timings": {}}
    for method in sorted({r["method"] for r in room}):
        for kind in QUADS:
            for b in ("le3m", "3to4.5m"):
                for view in VIEWS:
                    sel = [
                        r
                        for r in room
                        if r["method"] == method
                        and r["quad"] == kind
                        and band(r) == b
                        and view_of(r) == view
                        and r["detected_2d"]
                    ]
                    if not sel:
                        continue
                    key = f"{method}|{kind}|{b}|{view}"
                    out["groups"][key] = _group(sel)
                    if view == "full":
                        for label in LABELS:
                            s2 = [r for r in sel if r["label"] == label]
                            if s2:
                                out["by_class"][f"{key}|{label}"] = _group(s2)
        model_rows = [r for r in room if r["method"] == method and r["quad"] == "model"]
        for label in LABELS:
            s3 = [r for r in model_rows if r["label"] == label and view_of(r) == "full"]
            if s3:
                out["detection_2d"][label] = {
                    "n": len(s3),
                    "detected": float(np.mean([r["detected_2d"] for r in s3])),
                    "corner_err_px": _stats(
                        [r["quad_corner_err_px"] for r in s3 if "quad_corner_err_px" in r]
                    ),
                }
        timed = [r for r in room if r["method"] == method and "cpu_ms" in r and not r["reason"]]
        out["timings"][method] = {
            "per_object_cpu_ms": _stats([r["cpu_ms"] for r in timed]),
            "per_object_ms": _stats([r["ms"] for r in timed]),
        }
    doors = [r for r in room if "door_closed" in r and r["method"] == "image"]
    if doors:
        out["door"] = {
            kind: {
                "n": len(s),
                "closed_correct": float(
                    np.mean([r["door_closed"] == r["door_closed_gt"] for r in s])
                ),
                "passable_rate": float(np.mean([r["passable"] for r in s])),
                "opening_error_m": _stats(
                    [abs(r["opening_m"] - r["opening_gt_m"]) for r in s if r["opening_gt_m"]]
                ),
            }
            for kind in QUADS
            if (s := [r for r in doors if r["quad"] == kind])
        }
    failures: dict[str, int] = {}
    for r in room:
        if r["reason"]:
            key = f"{r['method']}|{r['quad']}|{str(r['reason']).split(':')[0]}"
            failures[key] = failures.get(key, 0) + 1
    out["failures"] = failures
    return out


def _fmt(s: dict[str, Any], key: str, scale: float) -> str:
    st = s.get(key, {})
    if not st or not st.get("n"):
        return "–"
    return " / ".join(f"{st[k] * scale:.1f}" for k in ("median", "mean", "max"))


QUAD_NAMES = {
    "gt": "ground truth",
    "pert10": "GT ±10% diag.",
    "model": "2D model",
}


def room_markdown(summary: dict[str, Any], meta: dict[str, Any]) -> str:
    """The clutter tables of the docs/RESULTS.md 3D section."""
    lines = [
        "### In clutter: the synthetic room",
        "",
        "What the image path does about clutter (service/vision3d/extraction.py): the region "
        "is the quad grown by 10% of its size on each side; vertical planes are fitted by "
        "RANSAC on the ground projection and removed when they are background (seen past two "
        "sides of the quad, or filling it with the rest in front, and almost nothing behind "
        "them: a wall, never a cabinet front); the object is the group of clusters whose "
        "pixel mask has the highest IoU with the quad (clusters on its footprint, then those "
        "within 10 cm — for a desk up to 70 cm behind, seen through its knee space — while "
        "they raise the IoU), not the farthest or the largest; depth breaks spare surfaces "
        "seen at a grazing angle; a door is bounded by its frame's jambs and head, found "
        "standing about a centimetre proud of the wall.",
        "",
        f'{meta.get("room_frames", "?")} frames of `build_scene("room")` (Kinect noise): '
        "every 6th frame of `room_tour`, `drive_to_door` and `drive_to_desk` (300 frames each) "
        f"and {meta.get('room_random', '?')} random chair poses looking at an object. Every "
        "object whose eight box corners project into the image within 4.5 m is located with "
        "three 2D inputs: the ground-truth quad, the same with each corner moved by up to ±10% "
        "of its diagonal, and the quad of the trained 2D model "
        f"({meta.get('room_model') or 'none: no model'}). 'full' = at least "
        f"{FULL_VIEW_FRACTION:.0%} of the object's pixels unoccluded and the whole box within "
        f"the sensor's {MAX_RANGE_M} m; 'occluded' = less unoccluded; 'beyond_range' = part of "
        "the box past 4.5 m, where the Kinect reads nothing (a far desk's back). "
        "Errors median / mean / max; size per dimension and centre in cm, yaw in degrees, "
        "distance to the nearest corner in cm; 'dist ok' = within 1 cm + 1%.",
        "",
        "| method | 2D quad | range | view | n (boxes) | l cm | w cm | h cm | centre cm | yaw ° "
        "| distance cm | dist ok |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for key, s in summary["groups"].items():
        method, kind, b, view = key.split("|")
        ok = s.get("distance_tolerance_pass")
        lines.append(
            f"| {method} | {QUAD_NAMES.get(kind, kind)} | {b} | {view} "
            f"| {s['n_cases']} ({s['n_boxes']}) | {_fmt(s, 'size_l', 100)} "
            f"| {_fmt(s, 'size_w', 100)} | {_fmt(s, 'size_h', 100)} | {_fmt(s, 'center', 100)} "
            f"| {_fmt(s, 'yaw', 1)} | {_fmt(s, 'distance', 100)} "
            f"| {'–' if ok is None else f'{ok:.0%}'} |"
        )
    lines += ["", *_target_lines(summary)]
    lines += [
        "",
        "Per class (image path, fully in view):",
        "",
        "| 2D quad | range | class | n (boxes) | l cm | w cm | h cm | centre cm | yaw ° "
        "| distance cm |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for key, s in summary["by_class"].items():
        method, kind, b, _, label = key.split("|")
        if method != "image":
            continue
        lines.append(
            f"| {QUAD_NAMES.get(kind, kind)} | {b} | {label} | {s['n_cases']} ({s['n_boxes']}) "
            f"| {_fmt(s, 'size_l', 100)} | {_fmt(s, 'size_w', 100)} | {_fmt(s, 'size_h', 100)} "
            f"| {_fmt(s, 'center', 100)} | {_fmt(s, 'yaw', 1)} | {_fmt(s, 'distance', 100)} |"
        )
    det = summary.get("detection_2d") or {}
    if det:
        lines += [
            "",
            "2D model on the same objects (fully in view, ≤ 4.5 m): share detected, and the "
            "largest corner offset from the ground-truth quad (px, median / mean / max): "
            + "; ".join(
                f"{k} {v['detected']:.0%} ({_fmt(v, 'corner_err_px', 1)})" for k, v in det.items()
            )
            + ". Objects the 2D model missed are not in the 3D rows.",
        ]
    door = summary.get("door") or {}
    if door:
        lines += [
            "",
            "Door (closed in the room): "
            + "; ".join(
                f"{QUAD_NAMES.get(k, k)}: closed reported right {v['closed_correct']:.0%}, "
                f"passable {v['passable_rate']:.0%}, opening error median "
                f"{v['opening_error_m'].get('median', float('nan')) * 100:.1f} cm (n {v['n']})"
                for k, v in door.items()
            )
            + ".",
        ]
    t = summary.get("timings", {}).get("image", {})
    pc = t.get("per_object_cpu_ms", {})
    if pc.get("n"):
        lines += [
            "",
            f"Image path, CPU per object in the room (one thread): median {pc['median']:.1f} ms, "
            f"mean {pc['mean']:.1f}, p90 {pc['p90']:.1f}, max {pc['max']:.1f} (n {pc['n']}).",
        ]
    if summary.get("failures"):
        lines += [
            "",
            "No box (by method | quad | reason): "
            + "; ".join(f"{k}: {v}" for k, v in sorted(summary["failures"].items()))
            + ".",
        ]
    lines += ["", "![room sweep](results_3d_room.png)", ""]
    return "\n".join(lines)


#: The 3D stage's targets (≤ 3 m, fully in view): median size error per dimension and centre
#: error, metres; median yaw error, degrees; distance within 1 cm + 1%.
TARGETS = {"size_m": 0.02, "center_m": 0.02, "yaw_deg": 3.0}


def _target_lines(summary: dict[str, Any]) -> list[str]:
    """One line per 2D input: the ≤ 3 m fully-in-view medians against the targets."""
    out = []
    for kind in QUADS:
        s = summary["groups"].get(f"image|{kind}|le3m|full")
        if not s or not s.get("n_boxes"):
            continue
        med = {m: s[m]["median"] for m in METRICS}
        ok = (
            max(med["size_l"], med["size_w"], med["size_h"]) <= TARGETS["size_m"]
            and med["center"] <= TARGETS["center_m"]
            and med["yaw"] <= TARGETS["yaw_deg"]
            and (s.get("distance_tolerance_pass") or 0.0) >= 0.5
        )
        out.append(
            f"- Targets (≤ 3 m, fully in view, {QUAD_NAMES[kind]} quads): "
            f"{'met' if ok else 'NOT met'} — median l / w / h {med['size_l'] * 100:.1f} / "
            f"{med['size_w'] * 100:.1f} / {med['size_h'] * 100:.1f} cm (≤ 2), centre "
            f"{med['center'] * 100:.1f} cm (≤ 2), yaw {med['yaw']:.2f}° (≤ 3), distance within "
            f"1 cm + 1% for {(s.get('distance_tolerance_pass') or 0.0):.0%}."
        )
    return out


def room_plot(rows: list[dict[str, Any]], out_dir: Path) -> Path | None:
    """Median error per class and 2D input (≤ 3 m and 3-4.5 m, fully in view)."""
    room = [
        r
        for r in rows
        if r.get("sweep") == "room" and r.get("errors") and view_of(r) == "full"
        and r["method"] == "image"
    ]  # fmt: skip
    if not room:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [
        ("size (max of l, w, h)", None, "cm", 100.0),
        ("centre", "center", "cm", 100.0),
        ("yaw", "yaw", "deg", 1.0),
        ("distance", "distance", "cm", 100.0),
    ]
    fig, axes = plt.subplots(2, 4, figsize=(17, 7))
    for row_i, b in enumerate(("le3m", "3to4.5m")):
        for ax, (title, key, unit, scale) in zip(axes[row_i], panels, strict=True):
            width = 0.8 / len(QUADS)
            for qi, kind in enumerate(QUADS):
                vals = []
                for label in LABELS:
                    sel = [r for r in room if r["quad"] == kind and r["label"] == label
                           and band(r) == b]  # fmt: skip
                    if not sel:
                        vals.append(np.nan)
                        continue
                    e = [
                        max(r["errors"]["size_l"], r["errors"]["size_w"], r["errors"]["size_h"])
                        if key is None
                        else r["errors"][key]
                        for r in sel
                    ]
                    vals.append(float(np.median(e)) * scale)
                x = np.arange(len(LABELS)) + qi * width
                ax.bar(x, vals, width, label=QUAD_NAMES[kind])
            ax.set_xticks(np.arange(len(LABELS)) + width * (len(QUADS) - 1) / 2)
            ax.set_xticklabels(LABELS)
            ax.set_title(f"median {title} error, {'≤ 3 m' if b == 'le3m' else '3-4.5 m'}")
            ax.set_ylabel(unit)
            ax.grid(alpha=0.3, axis="y")
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    p = out_dir / "results_3d_room.png"
    fig.savefig(p, dpi=100)
    plt.close(fig)
    return p
