"""A located object carried into a later frame by the rigid motion of its own tracked points.

The 3D stage of an object costs 8-20 ms on one core (extraction, geometry, affordances); on a
30 Hz stream with two objects in view that alone is most of a core. Between two runs of it, a
tracked object's box is carried instead: the tracker's seeds (the recognition's inliers, points
on the object, each with an identity) are back-projected with the frame's depth in the level
frame, paired by identity with the same points in the frame where the 3D stage last ran (the
keyframe), and the planar rigid motion between the two sets (a rotation about the vertical and
a horizontal translation: the chair moves on the floor, the camera is fixed on it) moves the
keyframe's box, its pose and its affordances' poses. The box's size, the door's width, the
desk's knee room stay the keyframe's. A motion is only accepted from enough points that agree
(a trimmed fit, residual bounded); otherwise the 3D stage runs on the frame.

:class:`Carrier` decides per object and frame: the 3D stage at most `hz` times a second per
tracked object, a carried box in between.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from wheelchair_perception.schemas.detections import Detection
from wheelchair_perception.schemas.frames import CameraIntrinsics, CameraMount

from .transforms import (
    DOWN_AXIS,
    GROUND_AXES,
    LevelFrame,
    backproject_pixels,
    kinect_sigma_z_m,
    project,
    wrap_yaw_deg,
)


class CarryConfig(BaseModel):
    """When a box may be carried by its points instead of measured again."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    min_points: int = Field(
        default=8, ge=3, description="Seeds paired with the keyframe's, with depth in both."
    )
    min_inlier_fraction: float = Field(
        default=0.5, gt=0, le=1, description="Of the paired seeds, the share the motion fits."
    )
    inlier_sigmas: float = Field(
        default=2.5,
        gt=0,
        description="A point fits the motion within this many sigmas of the Kinect depth noise "
        "of a difference of two readings at its distance (at least min_tolerance_m).",
    )
    min_tolerance_m: float = Field(default=0.01, gt=0, description="The smallest fit bound, m.")
    max_normalized_rms: float = Field(
        default=1.5,
        gt=0,
        description="The inliers' RMS residual, in units of their expected noise, at most this.",
    )
    max_age_s: float = Field(
        default=0.5, gt=0, description="A keyframe older than this is not carried from."
    )
    max_rotation_deg: float = Field(default=20.0, gt=0, le=90, description="Largest rotation.")
    max_translation_m: float = Field(default=0.6, gt=0, description="Largest translation, m.")
    max_vertical_m: float = Field(
        default=0.03, gt=0, description="Largest median vertical shift of the points, m."
    )


@dataclass(frozen=True)
class SeedPoints:
    """Seeds with depth: identities and level-frame positions, metres."""

    ids: np.ndarray
    level: np.ndarray


def seed_points(
    depth: np.ndarray,
    intrinsics: CameraIntrinsics,
    level: LevelFrame,
    seeds_px: Any,
    ids: Any,
) -> SeedPoints:
    """The seeds (full-size pixels) with a depth reading, in the level frame.

    Args:
        depth: (H, W) depth, raw sensor units (integers, 1/intrinsics.depth_scale m) or metres
            (floats); 0, negative or NaN = no reading.
        intrinsics: the frame's intrinsics.
        level: the frame's level frame.
        seeds_px: (N, 2) pixels.
        ids: (N,) the seeds' identities.
    """
    px = np.asarray(seeds_px, np.float64).reshape(-1, 2)
    pid = np.asarray(ids, np.int64).reshape(-1)
    if len(px) != len(pid):
        raise ValueError(f"seed_points: {len(px)} seeds but {len(pid)} ids")
    cam, ok = backproject_pixels(depth, intrinsics, px)
    return SeedPoints(pid[ok], level.to_level(cam))


@dataclass(frozen=True)
class PlanarMotion:
    """q = R(theta) p + t on the level frame's ground axes; heights unchanged. `rms` is the
    fit's residual in units of the points' expected depth noise."""

    theta_rad: float
    t: np.ndarray
    rms: float
    n_points: int

    def apply(self, points_level: np.ndarray) -> np.ndarray:
        """(N, 3) level-frame points moved."""
        gx, gz = GROUND_AXES
        p = np.array(points_level, np.float64, copy=True).reshape(-1, 3)
        p[:, [gx, gz]] = _rotated(self.theta_rad, p[:, [gx, gz]]) + self.t
        return p

    def rotate(self, direction_level: np.ndarray) -> np.ndarray:
        """A level-frame direction turned by the motion's rotation."""
        moved = PlanarMotion(self.theta_rad, np.zeros(2), 0.0, 0).apply(direction_level)
        return moved.reshape(3)


def _rotated(theta: float, xz: np.ndarray) -> np.ndarray:
    """(N, 2) ground coordinates turned by `theta` (from the first axis toward the second)."""
    c, s = math.cos(theta), math.sin(theta)
    xz = np.asarray(xz, np.float64).reshape(-1, 2)
    return np.stack([c * xz[:, 0] - s * xz[:, 1], s * xz[:, 0] + c * xz[:, 1]], axis=1)


def _fit(p: np.ndarray, q: np.ndarray) -> tuple[float, np.ndarray]:
    """Least-squares rotation and translation taking (N, 2) p onto q."""
    cp, cq = p.mean(axis=0), q.mean(axis=0)
    a, b = p - cp, q - cq
    theta = math.atan2(float(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])), float(np.sum(a * b)))
    return theta, cq - _rotated(theta, cp)[0]


def planar_motion(
    before: SeedPoints, after: SeedPoints, config: CarryConfig | None = None
) -> PlanarMotion | None:
    """The planar rigid motion of the seeds both sets hold, or None when they do not agree on
    one (too few, residuals beyond the depth noise, a vertical shift, a motion beyond bounds).

    Depth noise sets the bounds: at 4 m a Kinect reading is 2.6 cm (1 sigma) and moves by
    whole disparity steps of about 4.7 cm from frame to frame, so a fixed centimetre bound
    refuses most far objects' points (measured on the room tour: half the door's seeds)."""
    cfg = config or CarryConfig()
    _, ia, ib = np.intersect1d(before.ids, after.ids, assume_unique=False, return_indices=True)
    if len(ia) < cfg.min_points:
        return None
    gx, gz = GROUND_AXES
    p3, q3 = before.level[ia], after.level[ib]
    p, q = p3[:, [gx, gz]], q3[:, [gx, gz]]
    dy = q3[:, DOWN_AXIS] - p3[:, DOWN_AXIS]
    # A difference of two readings: sqrt(2) sigma, at the farther of the two.
    far = np.maximum(np.linalg.norm(p3, axis=1), np.linalg.norm(q3, axis=1))
    noise = np.maximum(
        math.sqrt(2.0) * np.asarray(kinect_sigma_z_m(far)), cfg.min_tolerance_m / cfg.inlier_sigmas
    )
    keep = np.ones(len(p), bool)
    theta, t, r = 0.0, np.zeros(2), np.zeros(len(p))
    for _ in range(3):
        if keep.sum() < 3:
            return None
        theta, t = _fit(p[keep], q[keep])
        moved = _rotated(theta, p) + t
        dz = dy - np.median(dy[keep])
        r = np.sqrt(((moved - q) ** 2).sum(axis=1) + dz**2)
        keep = r <= cfg.inlier_sigmas * noise
    n = int(keep.sum())
    if n > 3:
        # A rotation the points do not resolve (within 2 standard errors of none: a small or
        # far object's seeds span little) is none: it would only add their noise to the yaw.
        a = p[keep] - p[keep].mean(axis=0)
        se = math.sqrt(float(np.sum(r[keep] ** 2)) / (n - 3) / max(float(np.sum(a * a)), 1e-12))
        if abs(theta) < 2.0 * se:
            theta, t = 0.0, q[keep].mean(axis=0) - p[keep].mean(axis=0)
    rms = float(np.sqrt(np.mean((r[keep] / noise[keep]) ** 2))) if n else math.inf
    shift = float(np.linalg.norm(q[keep].mean(axis=0) - p[keep].mean(axis=0))) if n else math.inf
    if (
        n < cfg.min_points
        or n < cfg.min_inlier_fraction * len(p)
        or rms > cfg.max_normalized_rms
        or abs(math.degrees(theta)) > cfg.max_rotation_deg
        or shift > cfg.max_translation_m
        or abs(float(np.median(dy[keep]))) > cfg.max_vertical_m
    ):
        return None
    return PlanarMotion(theta, t, rms, n)


def _moved_pose(pose: dict[str, Any], motion: PlanarMotion, level: LevelFrame) -> dict[str, Any]:
    """A base-frame Pose2D (as a dict) moved by a level-frame motion."""
    assert level.camera_to_base is not None
    r = level.camera_to_base[:3, :3]
    yaw = math.radians(float(pose["yaw_deg"]))
    at = level.from_base(np.array([pose["x_m"], pose["y_m"], 0.0]))
    assert at is not None
    moved = level.to_base(motion.apply(at))
    assert moved is not None
    d_level = level.rotation @ (r.T @ np.array([math.cos(yaw), math.sin(yaw), 0.0]))
    d_base = r @ (level.rotation.T @ motion.rotate(d_level))
    heading = math.degrees(math.atan2(d_base[1], d_base[0]))
    return {**pose, "x_m": float(moved[0, 0]), "y_m": float(moved[0, 1]), "yaw_deg": heading}


def carry_detection(
    located: Detection, motion: PlanarMotion, level: LevelFrame, part: dict[str, Any]
) -> Detection:
    """`located` (a keyframe's Detection with a box) moved by `motion`, with the 2D fields of
    `part` (id, label, score, corners_px, inliers of the current frame)."""
    if located.corners_m is None or located.center_m is None or located.yaw_deg is None:
        raise ValueError("carry_detection: the keyframe's detection has no box")
    f = located.model_dump()
    f.update(part)
    corners = motion.apply(level.to_level(np.asarray(located.corners_m, np.float64)))
    centre = motion.apply(level.to_level(np.asarray([located.center_m], np.float64)))
    f["corners_m"] = [tuple(map(float, c)) for c in level.to_camera(corners)]
    f["center_m"] = tuple(map(float, level.to_camera(centre)[0]))
    yaw = wrap_yaw_deg(float(located.yaw_deg) + math.degrees(motion.theta_rad))
    f["yaw_deg"] = yaw
    distance = float(np.linalg.norm(corners, axis=1).min())
    f["distance_m"] = distance
    f["uncertainty_m"] = float(kinect_sigma_z_m(distance))
    base = level.to_base(centre)
    if base is not None:
        gx, gz = GROUND_AXES
        axis = np.zeros(3)
        axis[gx], axis[gz] = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
        f["base_position_m"] = tuple(map(float, base[0]))
        f["base_yaw_deg"] = level.base_yaw_deg(axis)
        for name in ("door", "desk", "bed"):
            aff = f.get(name)
            if aff is not None and aff.get("approach") is not None:
                aff["approach"] = _moved_pose(aff["approach"], motion, level)
    return Detection.model_validate(f)


#: How far (a share of the quadrilateral's size) a carried box's centre may move in the image
#: relative to the tracked quadrilateral, against where it was in the keyframe.
IMAGE_AGREEMENT = 0.25


def _image_offset(det: Detection, intrinsics: CameraIntrinsics) -> np.ndarray | None:
    """The box centre's pixel relative to the quadrilateral's centre, in quad sizes."""
    if det.center_m is None or det.center_m[2] <= 0:
        return None
    corners = np.asarray(det.corners_px, np.float64)
    size = max(float(np.ptp(corners, axis=0).max()), 1.0)
    uv = project(np.asarray([det.center_m], np.float64), intrinsics)[0]
    return np.asarray((uv - corners.mean(axis=0)) / size)


def _agrees_in_image(keyframe: Detection, carried: Detection, intrinsics: CameraIntrinsics) -> bool:
    """The seeds' 3D motion and the tracker's 2D motion agree: the carried box sits where the
    keyframe's box sat relative to the tracked quadrilateral (within IMAGE_AGREEMENT). A set
    of seeds that moved together but wrongly (slid onto a wall behind) fails this."""
    before, after = _image_offset(keyframe, intrinsics), _image_offset(carried, intrinsics)
    return (
        before is not None
        and after is not None
        and float(np.linalg.norm(after - before)) <= IMAGE_AGREEMENT
    )


@dataclass
class _Keyframe:
    stamp_ns: int
    detection: Detection
    points: SeedPoints


class Carrier:
    """Per tracked object: the 3D stage at most `hz` times a second, carried boxes between.

    Call :meth:`plan` with each frame's tracked objects (dicts with ``track_key``,
    ``seed_ids`` and ``seeds_px``: ``service.vision2d.quadtrack.as_dicts``), run the 3D stage
    on the objects it leaves to do, and hand each result to :meth:`located` (in any order,
    later frames first or not). Not thread-safe; one per tracking worker.

    Args:
        hz: the 3D stage per object at most this often (by the frames' stamps); 0: every
            frame (nothing is carried).
        config: the acceptance of a carried motion.
    """

    def __init__(self, hz: float, config: CarryConfig | None = None) -> None:
        self.hz = hz
        self.config = config or CarryConfig()
        self._keyframes: dict[int, _Keyframe] = {}
        self._dispatched: dict[int, int] = {}
        self._pending: dict[tuple[int, int], SeedPoints] = {}
        self.stats = {"carried": 0, "located": 0, "refused": 0}

    def plan(
        self,
        stamp_ns: int,
        depth: np.ndarray,
        intrinsics: CameraIntrinsics,
        mount: CameraMount | None,
        dets2d: list[dict[str, Any]],
    ) -> tuple[dict[int, Detection], list[int]]:
        """The objects carried into this frame (by index) and those the 3D stage must locate.

        Args:
            stamp_ns: the frame's stamp.
            depth: the frame's depth image (raw units or metres).
            intrinsics, mount: the frame's; without a mount nothing is carried (the level
                frame would need the floor fit that the 3D stage does).
            dets2d: the tracked objects (a carried one takes its 2D fields from its entry).
        """
        from .locate import two_d_part

        self._prune(stamp_ns)
        carried: dict[int, Detection] = {}
        todo: list[int] = []
        level = LevelFrame.from_mount(mount) if mount is not None else None
        period_ns = 1e9 / self.hz if self.hz > 0 else 0.0
        for i, d in enumerate(dets2d):
            key, ids, seeds = d.get("track_key"), d.get("seed_ids"), d.get("seeds_px")
            if level is None or period_ns <= 0 or key is None or ids is None or seeds is None:
                todo.append(i)
                continue
            try:
                now = seed_points(depth, intrinsics, level, seeds, ids)
            except (TypeError, ValueError):  # malformed seeds: the 3D stage says what is wrong
                self.stats["refused"] += 1
                todo.append(i)
                continue
            last = self._dispatched.get(key)
            due = last is None or not 0 <= stamp_ns - last < 0.95 * period_ns
            kf = self._keyframes.get(key)
            if (
                not due
                and kf is not None
                and 0 <= stamp_ns - kf.stamp_ns <= self.config.max_age_s * 1e9
            ):
                motion = planar_motion(kf.points, now, self.config)
                part, _, bad = two_d_part(d)
                got = None
                if motion is not None and bad is None:
                    got = carry_detection(kf.detection, motion, level, part)
                if got is not None and _agrees_in_image(kf.detection, got, intrinsics):
                    carried[i] = got
                    self.stats["carried"] += 1
                    continue
                self.stats["refused"] += 1
            todo.append(i)
            self._dispatched[key] = stamp_ns
            self._pending[(key, stamp_ns)] = now
        return carried, todo

    def located(self, stamp_ns: int, det2d: dict[str, Any], detection: Detection) -> None:
        """The 3D stage's result for an object :meth:`plan` left to do in frame `stamp_ns`:
        its keyframe, when it has a box and is newer than the one held."""
        key = det2d.get("track_key") if isinstance(det2d, dict) else None
        points = self._pending.pop((key, stamp_ns), None) if key is not None else None
        if points is None:
            return
        self.stats["located"] += 1
        if detection.corners_m is None or detection.reason is not None:
            self._keyframes.pop(key, None)  # type: ignore[arg-type]
            return
        held = self._keyframes.get(key)  # type: ignore[arg-type]
        if held is None or held.stamp_ns < stamp_ns:
            self._keyframes[key] = _Keyframe(stamp_ns, detection, points)  # type: ignore[index]

    def _prune(self, stamp_ns: int) -> None:
        """Forget what is older than a few keyframe lifetimes (tracks that ended)."""
        horizon = stamp_ns - 4 * self.config.max_age_s * 1e9
        for k in [k for k, kf in self._keyframes.items() if kf.stamp_ns < horizon]:
            del self._keyframes[k]
        for k in [k for k, s in self._dispatched.items() if s < horizon]:
            del self._dispatched[k]
        for pk in [pk for pk in self._pending if pk[1] < horizon]:
            del self._pending[pk]
