"""Chair trajectories through the synthetic scenes (lists of floor poses, one per frame)."""

from __future__ import annotations

import logging
import math

import numpy as np

from .mesh import Scene
from .scene import ROOM

log = logging.getLogger(__name__)

ChairPose = tuple[float, float, float]

PATH_NAMES: tuple[str, ...] = (
    "static",
    "drive_to_door",
    "drive_to_desk",
    "room_tour",
    "look_around",
)

STOP_BEFORE_DOOR_M = 1.0
STOP_BEFORE_DESK_M = 0.9


def _front_pose(
    center_xy: tuple[float, float], yaw_rad: float, width_m: float, stop_m: float
) -> ChairPose:
    """Pose `stop_m` in front of an object's front face (local -y), facing the object."""
    nx, ny = math.sin(yaw_rad), -math.cos(yaw_rad)  # local -y in the world
    d = width_m / 2 + stop_m
    return (center_xy[0] + nx * d, center_xy[1] + ny * d, math.atan2(-ny, -nx))


def _target(scene: Scene | None, label: str, stop_m: float) -> ChairPose:
    if scene is not None:
        obj = scene.object(label)
        c = obj.box.center_m
        return _front_pose((c[0], c[1]), obj.box.yaw_rad, obj.box.size_lwh[1], stop_m)
    if label == "door":
        return _front_pose((ROOM.length_m + 0.06, ROOM.door_y_m), -math.pi / 2, 0.14, stop_m)
    return _front_pose(ROOM.desk_xy, -math.pi / 2, 0.6, stop_m)


def _ease(n: int) -> np.ndarray:
    """n parameters in [0, 1], smooth start and stop (smoothstep)."""
    s = np.linspace(0.0, 1.0, n) if n > 1 else np.zeros(1)
    return s * s * (3.0 - 2.0 * s)


def _bezier(
    p0: ChairPose, p3: ChairPose, s: np.ndarray, reach_m: float | None = None
) -> list[ChairPose]:
    """Poses along a cubic Bezier leaving p0 along its heading and arriving with p3's heading.

    Headings follow the curve's tangent except at the very ends (start and end headings).
    """
    a = np.array(p0[:2])
    b = np.array(p3[:2])
    dist = float(np.linalg.norm(b - a))
    reach = reach_m if reach_m is not None else dist / 3.0
    h0 = np.array([math.cos(p0[2]), math.sin(p0[2])])
    h3 = np.array([math.cos(p3[2]), math.sin(p3[2])])
    c1, c2 = a + h0 * reach, b - h3 * reach
    t = s[:, None]
    pts = (1 - t) ** 3 * a + 3 * (1 - t) ** 2 * t * c1 + 3 * (1 - t) * t**2 * c2 + t**3 * b
    tan = 3 * (1 - t) ** 2 * (c1 - a) + 6 * (1 - t) * t * (c2 - c1) + 3 * t**2 * (b - c2)
    yaw = np.arctan2(tan[:, 1], tan[:, 0])
    return [(float(x), float(y), float(h)) for (x, y), h in zip(pts, yaw, strict=True)]


def _line(a: tuple[float, float], b: tuple[float, float], yaw: float, n: int) -> list[ChairPose]:
    """n eased poses from a to b at a constant heading."""
    return [
        (a[0] + (b[0] - a[0]) * float(t), a[1] + (b[1] - a[1]) * float(t), yaw) for t in _ease(n)
    ]


def _turn(pose: ChairPose, yaw_to: float, n: int) -> list[ChairPose]:
    """Turn on the spot from pose's heading to yaw_to (shortest way), eased."""
    dy = (yaw_to - pose[2] + math.pi) % (2 * math.pi) - math.pi
    return [(pose[0], pose[1], pose[2] + dy * float(s)) for s in _ease(n)]


def _jitter(
    poses: list[ChairPose], seed: int, amplitude_m: float = 0.03, amplitude_deg: float = 1.5
) -> list[ChairPose]:
    """Add a smooth, seeded wobble (odometry-like) to a path; seed 0 keeps it exact."""
    if seed == 0 or len(poses) < 2:
        return poses
    rng = np.random.default_rng([seed, 97])
    n = len(poses)
    t = np.linspace(0, 1, n)
    out = []
    waves = rng.uniform(0.5, 2.0, size=3)
    phases = rng.uniform(0, 2 * math.pi, size=3)
    for i, (x, y, h) in enumerate(poses):
        out.append(
            (
                x + amplitude_m * math.sin(2 * math.pi * waves[0] * t[i] + phases[0]),
                y + amplitude_m * math.sin(2 * math.pi * waves[1] * t[i] + phases[1]),
                h
                + math.radians(amplitude_deg) * math.sin(2 * math.pi * waves[2] * t[i] + phases[2]),
            )
        )
    return out


#: look_around: where the chair stands (room frame) and the headings it looks at in turn.
LOOK_AROUND_POSE: tuple[float, float] = (2.6, 0.0)
LOOK_AROUND_HEADINGS_DEG: tuple[float, ...] = (0.0, 80.0, 0.0, -80.0)
LOOK_AROUND_DWELL_S = 1.5
LOOK_AROUND_TURN_S = 1.0


def _look_around(n_frames: int, fps: float = 30.0) -> list[ChairPose]:
    """Dwell at each heading, turn to the next, cycling until n_frames poses."""
    dwell, turn = round(LOOK_AROUND_DWELL_S * fps), round(LOOK_AROUND_TURN_S * fps)
    x, y = LOOK_AROUND_POSE
    poses: list[ChairPose] = []
    i = 0
    while len(poses) < n_frames:
        here = math.radians(LOOK_AROUND_HEADINGS_DEG[i % len(LOOK_AROUND_HEADINGS_DEG)])
        nxt = math.radians(LOOK_AROUND_HEADINGS_DEG[(i + 1) % len(LOOK_AROUND_HEADINGS_DEG)])
        poses += [(x, y, here)] * dwell
        poses += _turn((x, y, here), nxt, turn + 1)[1:]
        i += 1
    return poses[:n_frames]


def camera_path(
    name: str, n_frames: int, seed: int = 0, *, scene: Scene | None = None
) -> list[ChairPose]:
    """Chair poses, one per frame, for a named trajectory.

    Paths (world frame of scene `room` unless `scene` is given, whose objects then set the
    targets and whose start_pose the start):
        static: the chair stands still at a pose that sees door and desk (room) or at the
            scene's start pose.
        drive_to_door: from ~5 m away, a gentle S-curve through the room ending 1.0 m in front
            of the door, facing it.
        drive_to_desk: from the near end of the room to a docking pose 0.9 m in front of the
            desk, facing it.
        room_tour: the `make demo` path. Slowly toward the door with door and desk both
            fully in view and in depth range (45 % of the frames), a turn on the spot toward
            the desk (20 %), then straight at the desk until 1.5 m from its front (35 %).
        look_around: standing in the room, the chair looks left, ahead and right in turn
            (headings LOOK_AROUND_HEADINGS_DEG, LOOK_AROUND_DWELL_S at each, LOOK_AROUND_TURN_S
            per turn at 30 fps), so objects leave and enter the view again and again: the
            scene for time-to-first-detection (bench pipeline).

    Args:
        name: one of PATH_NAMES.
        n_frames: number of poses (>= 1).
        seed: 0 = the exact path; other seeds add a smooth few-centimetre wobble.
        scene: take targets and start from this scene instead of the `room` layout.

    Returns:
        n_frames poses (x_m, y_m, yaw_rad).
    """
    if n_frames < 1:
        raise ValueError(f"n_frames={n_frames}: expected >= 1")
    if name not in PATH_NAMES:
        raise ValueError(f"path {name!r}: expected one of {list(PATH_NAMES)}")
    in_room = scene is None or scene.name == "room"
    if name == "static":
        pose: ChairPose = (2.0, -0.1, 0.0) if in_room else scene.start_pose  # type: ignore[union-attr]
        poses = [pose] * n_frames
    elif name == "drive_to_door":
        start = (1.0, -0.4, 0.0) if in_room else scene.start_pose  # type: ignore[union-attr]
        poses = _bezier(start, _target(scene, "door", STOP_BEFORE_DOOR_M), _ease(n_frames))
    elif name == "look_around":
        if not in_room:
            raise ValueError("look_around needs scene 'room'")
        poses = _look_around(n_frames)
    elif name == "drive_to_desk":
        start = (1.0, 0.6, 0.0) if in_room else scene.start_pose  # type: ignore[union-attr]
        poses = _bezier(start, _target(scene, "desk", STOP_BEFORE_DESK_M), _ease(n_frames))
    else:
        if not in_room:
            raise ValueError("room_tour needs scene 'room' (door and desk)")
        n_a = max(1, round(0.45 * n_frames))
        n_t = max(1, round(0.20 * n_frames))
        n_b = max(1, n_frames - n_a - n_t)
        desk_obj = scene.object("desk") if scene is not None else None
        desk_c = desk_obj.box.center_m[:2] if desk_obj is not None else ROOM.desk_xy
        desk_front = _target(scene, "desk", 0.0)[:2]
        # Leg A: slowly toward the door while door and desk are both fully in view: the 2.05 m
        # door needs >= 4.0 m with the default 1.0 m / 10 deg mount, depth needs <= 4.5 m.
        leg_a = _line((1.5, 0.25), (2.0, 0.2), math.radians(-4.0), n_a)
        here = leg_a[-1]
        face_desk = math.atan2(desk_c[1] - here[1], desk_c[0] - here[0])
        leg_t = _turn(here, face_desk, n_t + 1)[1:]
        # Leg B: straight at the desk, stopping 1.5 m from its front (still fully in view).
        ux, uy = math.cos(face_desk), math.sin(face_desk)
        along = (desk_front[0] - here[0]) * ux + (desk_front[1] - here[1]) * uy - 1.5
        stop = (here[0] + ux * along, here[1] + uy * along)
        leg_b = _line(here[:2], stop, face_desk, n_b + 1)[1:]
        poses = (leg_a + leg_t + leg_b)[:n_frames]
    poses = _jitter(poses, seed)
    log.debug("event=path_built name=%s frames=%d seed=%d", name, len(poses), seed)
    return poses
