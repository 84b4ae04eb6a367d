"""Planar geometry: poses, frame changes, footprints, segment distances (numpy, metres/radians)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .config import ChairConfig


def wrap_angle(a: float) -> float:
    """Wrap an angle to [-pi, pi), radians."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def wrap_angles(a: np.ndarray) -> np.ndarray:
    """Element-wise wrap to [-pi, pi), radians."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


@dataclass(frozen=True)
class Pose2:
    """A pose on the floor: x, y in metres, heading in radians (CCW from +x)."""

    x: float
    y: float
    yaw: float

    def compose(self, other: Pose2) -> Pose2:
        """This pose followed by `other` expressed in this pose's frame."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return Pose2(
            self.x + c * other.x - s * other.y,
            self.y + s * other.x + c * other.y,
            wrap_angle(self.yaw + other.yaw),
        )

    def inverse(self) -> Pose2:
        """The inverse transform."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return Pose2(-c * self.x - s * self.y, s * self.x - c * self.y, wrap_angle(-self.yaw))

    def to_world(self, pts: np.ndarray) -> np.ndarray:
        """(N, 2) points in this pose's frame → the parent frame."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        p = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
        return np.stack([self.x + c * p[:, 0] - s * p[:, 1], self.y + s * p[:, 0] + c * p[:, 1]], 1)

    def to_local(self, pts: np.ndarray) -> np.ndarray:
        """(N, 2) points in the parent frame → this pose's frame."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        p = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
        dx, dy = p[:, 0] - self.x, p[:, 1] - self.y
        return np.stack([c * dx + s * dy, -s * dx + c * dy], 1)

    def forward(self, d: float) -> Pose2:
        """This pose moved `d` metres along its heading."""
        return Pose2(self.x + d * math.cos(self.yaw), self.y + d * math.sin(self.yaw), self.yaw)

    def as_tuple(self) -> tuple[float, float, float]:
        """(x_m, y_m, yaw_rad)."""
        return (self.x, self.y, self.yaw)


def integrate_unicycle(pose: Pose2, v: float, omega: float, dt: float) -> Pose2:
    """Exact unicycle motion over dt with constant v (m/s) and omega (rad/s)."""
    if abs(omega) < 1e-9:
        return Pose2(
            pose.x + v * dt * math.cos(pose.yaw), pose.y + v * dt * math.sin(pose.yaw), pose.yaw
        )
    th1 = pose.yaw + omega * dt
    r = v / omega
    return Pose2(
        pose.x + r * (math.sin(th1) - math.sin(pose.yaw)),
        pose.y - r * (math.cos(th1) - math.cos(pose.yaw)),
        wrap_angle(th1),
    )


def footprint_box(
    chair: ChairConfig, margin_side: float = 0.0, margin_long: float = 0.0
) -> tuple[float, float, float]:
    """Footprint rectangle in the base frame: (x_min, x_max, half_width), metres."""
    return (
        -chair.rear_overhang_m - margin_long,
        chair.front_m + margin_long,
        chair.width_m / 2.0 + margin_side,
    )


def rectangle(x_min: float, x_max: float, half_w: float) -> np.ndarray:
    """(4, 2) corners of an axis-aligned rectangle, counter-clockwise."""
    return np.array([[x_min, -half_w], [x_max, -half_w], [x_max, half_w], [x_min, half_w]])


def footprint_polygon(chair: ChairConfig, pose: Pose2, *, high: bool = False) -> np.ndarray:
    """(4, 2) world corners of the chair at `pose`.

    Args:
        chair: geometry.
        pose: base pose in the world.
        high: the part above the knee height (armrests, backrest): without the front
            `knee_depth_m` that reaches under a desk.
    """
    x_min, x_max, hw = footprint_box(chair)
    if high:
        x_max -= chair.knee_depth_m
    return pose.to_world(rectangle(x_min, x_max, hw))


def oriented_rectangle(
    center: tuple[float, float], length: float, width: float, yaw: float
) -> np.ndarray:
    """(4, 2) corners of a rectangle of `length` along `yaw` and `width` across it."""
    p = Pose2(center[0], center[1], yaw)
    return p.to_world(rectangle(-length / 2, length / 2, width / 2))


def polygon_edges(poly: np.ndarray) -> np.ndarray:
    """(N, 2, 2) closed edges of a polygon given as (N, 2) vertices."""
    p = np.asarray(poly, dtype=np.float64)
    return np.stack([p, np.roll(p, -1, axis=0)], axis=1)


def points_in_convex(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """(N,) True for points inside (or on) a counter-clockwise convex polygon."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    e = polygon_edges(poly)
    a, b = e[:, 0], e[:, 1]
    cross = (b[None, :, 0] - a[None, :, 0]) * (p[:, None, 1] - a[None, :, 1]) - (
        b[None, :, 1] - a[None, :, 1]
    ) * (p[:, None, 0] - a[None, :, 0])
    return np.all(cross >= -1e-12, axis=1)


def _point_segment_dist(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distances from points p (..., 2) to segments a-b (..., 2), broadcast."""
    ab = b - a
    denom = np.maximum(np.sum(ab * ab, axis=-1), 1e-18)
    t = np.clip(np.sum((p - a) * ab, axis=-1) / denom, 0.0, 1.0)
    q = a + t[..., None] * ab
    return np.linalg.norm(p - q, axis=-1)


def _segments_intersect(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Proper or touching intersection of segments a-b and c-d (broadcast)."""

    def orient(p: np.ndarray, q: np.ndarray, r: np.ndarray) -> np.ndarray:
        return (q[..., 0] - p[..., 0]) * (r[..., 1] - p[..., 1]) - (q[..., 1] - p[..., 1]) * (
            r[..., 0] - p[..., 0]
        )

    o1, o2 = orient(a, b, c), orient(a, b, d)
    o3, o4 = orient(c, d, a), orient(c, d, b)
    return (o1 * o2 <= 0) & (o3 * o4 <= 0)


def segment_distances(seg_a: np.ndarray, seg_b: np.ndarray) -> np.ndarray:
    """(N, M) distances between segments (N, 2, 2) and (M, 2, 2); 0 where they cross."""
    a = np.asarray(seg_a, dtype=np.float64)[:, None, 0]
    b = np.asarray(seg_a, dtype=np.float64)[:, None, 1]
    c = np.asarray(seg_b, dtype=np.float64)[None, :, 0]
    d = np.asarray(seg_b, dtype=np.float64)[None, :, 1]
    dist = np.minimum(
        np.minimum(_point_segment_dist(a, c, d), _point_segment_dist(b, c, d)),
        np.minimum(_point_segment_dist(c, a, b), _point_segment_dist(d, a, b)),
    )
    return np.where(_segments_intersect(a, b, c, d), 0.0, dist)


def polygon_clearance(poly: np.ndarray, segments: np.ndarray) -> float:
    """Distance from a convex polygon to a set of segments; 0 when any touches or lies inside.

    Args:
        poly: (4, 2) counter-clockwise convex polygon, metres.
        segments: (M, 2, 2) obstacle segments, metres.

    Returns:
        The clearance, metres (inf with no segments).
    """
    segs = np.asarray(segments, dtype=np.float64).reshape(-1, 2, 2)
    if segs.shape[0] == 0:
        return math.inf
    inside = points_in_convex(segs.reshape(-1, 2), poly)
    if np.any(inside):
        return 0.0
    return float(np.min(segment_distances(polygon_edges(poly), segs)))


def segment_of(line_a: tuple[float, float], line_b: tuple[float, float]) -> np.ndarray:
    """A (2, 2) segment from two points."""
    return np.array([line_a, line_b], dtype=np.float64)
