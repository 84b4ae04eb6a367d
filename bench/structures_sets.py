"""The sets of ``perception bench structures``: approaches, their renders and ground truth.

See bench/structures.py for what each set holds and the conventions shared with the detectors.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from wheelchair_perception.schemas.chair import ChairConfig
from wheelchair_perception.schemas.frames import CameraIntrinsics, CameraMount
from wheelchair_perception.service.vision3d.locate import FrameArrays, PreparedFrame, prepare_frame

log = logging.getLogger(__name__)

LABELS = ("door", "desk", "bed")
TILTS_DEG = (0.0, 5.0, 10.0, 15.0, 20.0)
#: Nominal distances of the measured range (the issue's targets), metres.
MEASURED = (1.0, 3.5)
#: Door approaches: found-rate-only frames at 0.8 m and 4-5.5 m around the measured ones.
DOOR_DISTANCES = (5.5, 5.0, 4.5, 4.0, 3.5, 3.0, 2.5, 2.0, 1.5, 1.0, 0.8)
NEAR_DISTANCES = (3.5, 3.0, 2.5, 2.0, 1.5, 1.0)
REAL_DIR = Path("tests/data/real")
CHAIR = ChairConfig()


def door_state(leaf_open_deg: float) -> str:
    """The shared convention: 'closed' below 5°, 'open' from 80°, 'ajar' between."""
    if leaf_open_deg < 5.0:
        return "closed"
    return "open" if leaf_open_deg >= 80.0 else "ajar"


# --------------------------------------------------------------------------------------------
# The sets
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Approach:
    """A sequence of frames of one scene, at decreasing nominal distance.

    Attributes:
        set: 'door', 'desk', 'bed', 'tilt' or 'negative'.
        key: unique name of the approach.
        label: the structure in view ('door', 'desk', 'bed'), None for negatives.
        scene: build_scene name (or 'clutter_scene', 'people', 'real').
        params: the scene's parameters.
        distances: nominal distances, chair base to the structure's front, metres.
        lateral_m: chair offset from the structure's centre line (+ = left), metres.
        heading_deg: chair heading from the room's axis (+ = turned left), degrees.
        tilt_deg: camera tilt (1 m high).
        seed: noise seed.
        tags: what the summary groups by (state, pedestal, cover, against, kind …).
        poses: explicit chair poses (negatives), instead of distances.
    """

    set: str
    key: str
    label: str | None
    scene: str
    params: tuple[tuple[str, Any], ...]
    distances: tuple[float, ...] = ()
    lateral_m: float = 0.0
    heading_deg: float = 0.0
    tilt_deg: float = 10.0
    seed: int = 0
    tags: tuple[tuple[str, Any], ...] = ()
    poses: tuple[tuple[float, float, float], ...] = field(default=())


DOOR_CONFIGS = (  # (state, width m, leaf angle °)
    ("open", 0.8, 90.0),
    ("open", 0.9, 90.0),
    ("open", 1.0, 90.0),
    ("ajar", 0.8, 60.0),
    ("ajar", 0.9, 40.0),
    ("ajar", 1.0, 25.0),
    ("closed", 0.8, 0.0),
    ("closed", 0.9, 0.0),
    ("closed", 1.0, 0.0),
)
#: (lateral m, heading °): centred, off to each side, turned ±15° toward the doorway.
DOOR_VIEWS = ((0.0, 0.0), (0.4, 0.0), (-0.3, 15.0), (0.3, -15.0))
DESK_VIEWS = ((0.0, 0.0), (0.3, 0.0), (-0.2, 10.0))


def _door(
    state: str,
    w: float,
    ang: float,
    view: tuple[float, float],
    tilt: float,
    dists: tuple[float, ...],
    seed: int,
    set_name: str = "door",
) -> Approach:
    lat, head = view
    return Approach(
        set_name,
        f"{set_name}:{state}:w{w:g}:a{ang:g}:y{lat:g}:h{head:g}:t{tilt:g}",
        "door",
        "door",
        (("opening_width_m", w), ("open_angle_deg", ang), ("distance_m", max(dists))),
        dists,
        lat,
        head,
        tilt,
        seed,
        (("state", state), ("width_m", w), ("angle_deg", ang)),
    )


def _desk(
    ped: bool,
    top: float,
    view: tuple[float, float],
    tilt: float,
    dists: tuple[float, ...],
    seed: int,
    set_name: str = "desk",
) -> Approach:
    lat, head = view
    return Approach(
        set_name,
        f"{set_name}:{'pedestal' if ped else 'legs'}:top{top:g}:y{lat:g}:h{head:g}:t{tilt:g}",
        "desk",
        "desk",
        (("pedestal", ped), ("top_height_m", top), ("distance_m", max(dists))),
        dists,
        lat,
        head,
        tilt,
        seed,
        (("pedestal", ped), ("top_height_m", top)),
    )


def _bed(
    cover: str, against: str, top: float, lat: float, dists: tuple[float, ...], seed: int
) -> Approach:
    return Approach(
        "bed",
        f"bed:{cover}:{against}:top{top:g}:y{lat:g}",
        "bed",
        "bed",
        (
            ("against", against),
            ("cover", cover),
            ("mattress_top_m", top),
            ("distance_m", max(dists)),
        ),
        dists,
        lat,
        0.0,
        10.0,
        seed,
        (("cover", cover), ("against", against), ("top_height_m", top)),
    )


def _bed_offsets(against: str, quick: bool) -> tuple[float, ...]:
    """Chair offsets from the bed's centre line: centred, and toward (each) free side."""
    toward = {"left": (-0.6,), "right": (0.6,), "none": (-0.6, 0.6)}[against]
    return toward if quick else (0.0, *toward)


def _negatives(quick: bool) -> list[Approach]:
    out: list[Approach] = []
    walls = ((1.5, 0.0),) if quick else ((0.8, 0.0), (1.5, 0.0), (2.5, 20.0), (4.0, -20.0))
    for d, h in walls:
        for tilt in (10.0,) if quick else (0.0, 10.0, 20.0):
            out.append(
                Approach(
                    "negative",
                    f"neg:flat_wall:d{d:g}:h{h:g}:t{tilt:g}",
                    None,
                    "flat_wall",
                    (("distance_m", d),),
                    poses=((0.0, 0.0, math.radians(h)),),
                    tilt_deg=tilt,
                    seed=700,
                    tags=(("kind", "flat_wall"),),
                )
            )
    clutter = (
        [("cabinet", 2.0, 20.0)]
        if quick
        else [
            (lab, d, y)
            for lab in ("cabinet", "box")
            for d in (1.2, 1.8, 2.5, 3.2)
            for y in (-25.0, 20.0)
        ]
    )
    for i, (lab, d, y) in enumerate(clutter):
        out.append(
            Approach(
                "negative",
                f"neg:clutter:{lab}:d{d:g}:y{y:g}",
                None,
                "clutter_scene",
                (("label", lab), ("distance_m", d), ("yaw_deg", y), ("seed", 820 + i)),
                poses=((0.0, 0.0, 0.0),),
                seed=820 + i,
                tags=(("kind", "clutter"),),
            )
        )
    # The room (6 x 5 m; door in the far wall at y = 1, desk far right, bed left): chair poses
    # facing its bare walls, kept only where no doorway, desk or bed is visible.
    room = (
        ((1.2, 0.0, math.pi),)
        if quick
        else (
            (1.2, 0.0, math.pi),
            (2.0, -1.0, math.pi),
            (1.0, 1.2, math.pi * 0.85),
            (3.0, 0.5, -math.pi / 2),
            (4.0, 1.0, -math.pi / 2),
            (1.5, -1.2, math.pi * 0.8),
            (2.5, 0.0, math.pi),
            (3.5, -0.5, math.pi * 0.95),
        )
    )
    out.append(
        Approach(
            "negative", "neg:room", None, "room", (), poses=room, seed=860, tags=(("kind", "room"),)
        )
    )
    for s in range(1 if quick else 8):
        out.append(
            Approach(
                "negative",
                f"neg:people:{s}",
                None,
                "people",
                (("seed", s),),
                poses=((0.0, 0.0, 0.0),),
                seed=880 + s,
                tags=(("kind", "people"),),
            )
        )
    return out


def _tilt_sweep(quick: bool, seed: int) -> list[Approach]:
    """Door (0.9 m open, ajar, closed) and desk approaches at each tilt, 3 and 2 views."""
    out: list[Approach] = []
    doors = [("open", 0.9, 90.0), ("ajar", 0.9, 40.0), ("closed", 0.9, 0.0)]
    for tilt in (0.0, 20.0) if quick else TILTS_DEG:
        for state, w, ang in doors[:1] if quick else doors:
            for view in DOOR_VIEWS[:1] if quick else DOOR_VIEWS[:3]:
                seed += 1
                door_d: tuple[float, ...] = (2.5,) if quick else DOOR_DISTANCES
                out.append(_door(state, w, ang, view, tilt, door_d, seed, "tilt"))
        for ped in (False,) if quick else (True, False):
            for view in DESK_VIEWS[:1] if quick else DESK_VIEWS[:2]:
                seed += 1
                desk_d: tuple[float, ...] = (1.5,) if quick else (*NEAR_DISTANCES, 0.8)
                out.append(_desk(ped, 0.74, view, tilt, desk_d, seed, "tilt"))
    return out


def structure_sets(
    quick: bool, sets: Iterable[str] = ("door", "desk", "bed", "negative", "tilt")
) -> list[Approach]:
    """The benchmark's approaches (`quick`: a small bounded subset)."""
    want = set(sets)
    out: list[Approach] = []
    seed = 100
    if "door" in want:
        configs = DOOR_CONFIGS[1::3] if quick else DOOR_CONFIGS
        views = DOOR_VIEWS[:1] if quick else DOOR_VIEWS
        dists = (3.0, 1.5) if quick else DOOR_DISTANCES
        for state, w, ang in configs:
            for view in views:
                seed += 1
                out.append(_door(state, w, ang, view, 10.0, dists, seed))
    if "desk" in want:
        for ped in (True, False):
            for top in (0.74,) if quick else (0.65, 0.74, 0.82, 0.90):
                for view in DESK_VIEWS[:1] if quick else DESK_VIEWS:
                    seed += 1
                    out.append(
                        _desk(ped, top, view, 10.0, (2.0,) if quick else NEAR_DISTANCES, seed)
                    )
    if "bed" in want:
        beds = (
            [("plain", "left", 0.55), ("printed", "none", 0.55)]
            if quick
            else [
                (c, a, t)
                for c in ("plain", "printed")
                for a in ("left", "right", "none")
                for t in (0.4, 0.55, 0.7)
            ]
        )
        for cover, against, top in beds:
            for lat in _bed_offsets(against, quick):
                seed += 1
                out.append(
                    _bed(cover, against, top, lat, (2.0,) if quick else NEAR_DISTANCES, seed)
                )
    if "negative" in want:
        out += _negatives(quick)
    if "tilt" in want:
        out += _tilt_sweep(quick, seed)
    return out


# --------------------------------------------------------------------------------------------
# Rendering and truth
# --------------------------------------------------------------------------------------------


@dataclass
class BenchFrame:
    """One frame ready for the detectors: its prepared depth and its truth record."""

    prepared: PreparedFrame
    truth: dict[str, Any]


def _build(ap: Approach) -> Any:
    from ..drivers.synthetic.clutter import clutter_scene, people_scene
    from ..drivers.synthetic.scene import build_scene

    p = dict(ap.params)
    if ap.scene == "clutter_scene":
        return clutter_scene(
            p["label"],
            p["distance_m"],
            p["yaw_deg"],
            seed=p["seed"],
            mount=CameraMount(tilt_deg=ap.tilt_deg),
        )
    if ap.scene == "people":
        return people_scene(seed=p["seed"])
    return build_scene(ap.scene, seed=ap.seed, **p)


def ground_xy(points_cam: np.ndarray, mount: CameraMount) -> np.ndarray:
    """(N, 3) camera-frame points -> (N, 2) base-frame ground positions."""
    t = mount.camera_to_base()
    return (np.asarray(points_cam, np.float64) @ t[:3, :3].T + t[:3, 3])[:, :2]


def _polygon_distance(p: np.ndarray, poly: np.ndarray) -> float:
    """Distance from a 2D point to a convex polygon (0 inside), metres."""
    inside = True
    best = math.inf
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        ab, ap_ = b - a, p - a
        cross = ab[0] * ap_[1] - ab[1] * ap_[0]
        inside &= cross >= 0
        t = float(np.clip(np.dot(ap_, ab) / max(float(np.dot(ab, ab)), 1e-12), 0.0, 1.0))
        best = min(best, float(np.linalg.norm(p - (a + t * ab))))
    return 0.0 if inside else best


def _head_in_view(obj: Any, res: Any) -> bool:
    """Both ends of the doorway's head underside project inside the image (in front)."""
    from ..drivers.synthetic.mesh import pose_matrix

    aff = obj.affordance
    w, h = aff["opening_width_m"], aff["opening_height_m"]
    depth = obj.box.size_lwh[1]
    local = np.array([[-w / 2, -depth / 2, h, 1.0], [w / 2, -depth / 2, h, 1.0]])
    world = local @ pose_matrix(obj.box.center_m[0], obj.box.center_m[1], obj.box.yaw_rad).T
    cam = world @ np.linalg.inv(res.world_from_camera).T
    k = res.intrinsics
    if np.any(cam[:, 2] <= 0.05):
        return False
    u = k.fx * cam[:, 0] / cam[:, 2] + k.cx
    v = k.fy * cam[:, 1] / cam[:, 2] + k.cy
    return bool(np.all((u >= 0) & (u <= k.width - 1) & (v >= 0) & (v <= k.height - 1)))


def structure_truth(ap: Approach, obj: Any, gt: Any, res: Any) -> dict[str, Any]:
    """The truth record of one structure in one render (what the scoring compares)."""
    from ..drivers.synthetic.truth import bed_free_width

    mount = res.mount
    cam_xy = np.array([mount.x_m, mount.y_m])
    centre_xy = np.asarray(gt.center_base, np.float64)[:2]
    footprint = ground_xy(gt.corners_cam[:4], mount)
    aff = gt.affordance
    t: dict[str, Any] = {
        "center_base": [float(x) for x in gt.center_base],
        "center_cam": [float(x) for x in gt.center_cam],
        "size_lwh": list(gt.size_lwh),
        "corners_px": np.asarray(gt.corners_px).tolist(),
        "distance_m": float(gt.distance_m),
        "centre_ground_m": float(np.linalg.norm(centre_xy - cam_xy)),
        "front_ground_m": _polygon_distance(cam_xy, footprint),
        "visible_fraction": float(gt.visible_fraction),
        "visible_px": int(gt.visible_px),
        "truncated": bool(gt.truncated),
        # Its box's projection lies within the image's columns: both jambs, both ends in view.
        "in_image": bool(
            np.min(np.asarray(gt.corners_px)[:, 0]) >= 0
            and np.max(np.asarray(gt.corners_px)[:, 0]) <= res.intrinsics.width - 1
        ),
    }
    if ap.label == "door":
        state = door_state(float(aff["leaf_open_deg"]))
        clear = aff["opening_width_m"] if state == "closed" else aff["passage_width_m"]
        head = _head_in_view(obj, res)
        t["door"] = {
            "state": state,
            "clear_width_m": float(clear),
            "opening_width_m": float(aff["opening_width_m"]),
            "opening_height_m": float(aff["opening_height_m"]),
            "leaf_open_deg": float(aff["leaf_open_deg"]),
            "head_in_view": head,
            "passable": bool(state != "closed" and clear >= CHAIR.required_width_m),
        }
    elif ap.label == "desk":
        t["desk"] = {
            k: float(aff[k])
            for k in ("top_height_m", "knee_height_m", "knee_width_m", "knee_depth_m")
        }
        t["desk"]["dockable"] = bool(
            aff["knee_height_m"] >= CHAIR.knee_height_m
            and aff["knee_width_m"] >= CHAIR.required_width_m
        )
    elif ap.label == "bed":
        fs = bed_free_width(res, gt)
        t["bed"] = {
            "top_height_m": float(aff["mattress_top_m"]),
            "cover": aff.get("cover", "printed"),
            **fs.to_dict(),
            "accostable": bool(
                fs.free_side in ("left", "right") and fs.free_space_m >= CHAIR.required_width_m
            ),
            "scene_free_left_m": float(aff["free_left_m"]),
            "scene_free_right_m": float(aff["free_right_m"]),
        }
    return t


def _poses(ap: Approach, scene: Any) -> list[tuple[float, float, float]]:
    if ap.poses:
        return list(ap.poses)
    obj = scene.objects[0]
    # Each scene puts the structure's front `distance_m` ahead of the start pose (x = 1).
    front_x = 1.0 + float(dict(ap.params)["distance_m"])
    y0 = float(obj.box.center_m[1])
    return [(front_x - d, y0 + ap.lateral_m, math.radians(ap.heading_deg)) for d in ap.distances]


def _record(ap: Approach, i: int, pose: tuple[float, float, float]) -> dict[str, Any]:
    return {
        "set": ap.set,
        "approach": ap.key,
        "label": ap.label,
        "index": i,
        "nominal_m": ap.distances[i] if ap.distances else None,
        "tilt_deg": ap.tilt_deg,
        "lateral_m": ap.lateral_m,
        "heading_deg": ap.heading_deg,
        "pose": [float(x) for x in pose],
        **dict(ap.tags),
    }


def render_approach(ap: Approach) -> Iterator[BenchFrame]:
    """Render an approach's frames (fitted Kinect noise) with their truth records."""
    from ..drivers.synthetic.noise import KinectNoise
    from ..drivers.synthetic.render import Renderer

    scene = _build(ap)
    intr, mount = CameraIntrinsics.kinect_v1(), CameraMount(tilt_deg=ap.tilt_deg)
    renderer = Renderer(
        scene, intrinsics=intr, mount=mount, noise=KinectNoise.fitted_to_real(), seed=ap.seed
    )
    for i, pose in enumerate(_poses(ap, scene)):
        res = renderer.render(pose, frame_index=i)
        rec = _record(ap, i, pose)
        visible = [o for o in res.objects if o.label in LABELS and o.visible_px > 0]
        if ap.label is None:
            if visible:  # a negative pose that sees a structure is no negative
                log.info("event=negative_skipped approach=%s pose=%s", ap.key, pose)
                continue
        else:
            gt = res.object(ap.label)
            if gt is None or gt.visible_px == 0:
                rec["truth"] = None  # not in view at all: counted, never scored as a miss
            else:
                obj = next(o for o in scene.objects if o.instance_id == gt.instance_id)
                rec["truth"] = structure_truth(ap, obj, gt, res)
        t0 = time.perf_counter()
        prepared = prepare_frame(FrameArrays(res.depth, intr, mount))
        rec["prepare_ms"] = (time.perf_counter() - t0) * 1e3
        yield BenchFrame(prepared, rec)


def real_frames(folder: Path = REAL_DIR) -> Iterator[BenchFrame]:
    """The real Kinect / stereo frames (no doorway, desk or bed in any): negatives, no mount."""
    import cv2

    if not folder.is_dir():
        log.warning("event=real_frames_missing path=%s", folder)
        return
    for sub in sorted(p for p in folder.iterdir() if (p / "depth.png").exists()):
        depth = cv2.imread(str(sub / "depth.png"), cv2.IMREAD_UNCHANGED)
        if depth is None:
            log.warning("event=real_frame_unreadable path=%s", sub)
            continue
        intr = CameraIntrinsics(**json.loads((sub / "intrinsics.json").read_text()))
        rec: dict[str, Any] = {
            "set": "negative",
            "approach": f"neg:real:{sub.name}",
            "label": None,
            "index": 0,
            "nominal_m": None,
            "tilt_deg": None,
            "kind": "real",
        }
        t0 = time.perf_counter()
        prepared = prepare_frame(FrameArrays(depth, intr, None))
        rec["prepare_ms"] = (time.perf_counter() - t0) * 1e3
        yield BenchFrame(prepared, rec)


def bench_frames(
    approaches: Iterable[Approach],
    *,
    real: Path | None = REAL_DIR,
    progress: Callable[[list[Approach]], Iterable[Approach]] = lambda x: x,
) -> Iterator[BenchFrame]:
    """Every frame of the approaches (and the real frames when `real` is given)."""
    aps = list(approaches)
    for ap in progress(aps):
        try:
            yield from render_approach(ap)
        except ValueError as exc:  # a scene the builder refuses
            log.warning("event=approach_skipped approach=%s error=%s", ap.key, exc)
    if real is not None and any(a.set == "negative" for a in aps):
        yield from real_frames(real)
