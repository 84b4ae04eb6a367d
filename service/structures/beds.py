"""Beds: a large horizontal surface 0.35–0.75 m above the floor, long side at least 1.8 m."""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from .cloud import LevelCloud
from .desks import overhangs
from .order import percentile, percentiles
from .stages import NO_CLOCK, StageClock
from .surfaces import Surface, find_surfaces, grazing_completion
from .walls import find_walls


class BedConfig(BaseModel):
    """How beds are found."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    top_heights_m: tuple[float, float] = Field(
        default=(0.35, 0.75), description="Heights of a mattress top, metres."
    )
    min_area_m2: float = Field(default=1.5, gt=0, description="Smallest top, square metres.")
    min_length_m: float = Field(default=1.8, gt=0, description="Shortest long side, metres.")
    max_length_m: float = Field(default=2.6, gt=0, description="Longest long side, metres.")
    max_width_m: float = Field(default=2.2, gt=0, description="Widest short side, metres.")
    min_top_depth_m: float = Field(
        default=0.5,
        gt=0,
        description="A top seen only by its edge: the next reading above the edge is at least "
        "this much farther (what stands behind the bed), metres.",
    )
    max_overhang_m: float = Field(
        default=0.4,
        gt=0,
        description="A top whose edge overhangs free room under it (the view going on at "
        "least 0.25 m farther right below) along more than this is a table or a desk, metres.",
    )


@dataclass
class Bed:
    """One bed top.

    Attributes:
        surface: the seen part of the top.
        centre_xz: (2,) centre of the completed top's rectangle, metres.
        yaw_deg: heading of its long side (level x toward z), degrees.
        length_m: long side, metres.
        width_m: short side, metres.
        area_m2: completed top's area, square metres.
        head_sign: +1 when the head end (headboard, wall) is along +length axis, -1 when
            along -length, 0 when not seen.
    """

    surface: Surface
    centre_xz: np.ndarray
    yaw_deg: float
    length_m: float
    width_m: float
    area_m2: float
    head_sign: float

    @property
    def top_height_m(self) -> float:
        """Floor to the top, metres."""
        return self.surface.height_m


def find_beds(
    cloud: LevelCloud, config: BedConfig | None = None, *, clock: StageClock = NO_CLOCK
) -> list[Bed]:
    """Bed tops in the frame, largest first.

    Args:
        cloud: the levelled sample of the frame.
        config: detector options.
        clock: CPU time of the horizontal surface search ('surfaces').
    """
    cfg = config or BedConfig()
    lo, hi = cfg.top_heights_m
    out: list[Bed] = []
    with clock.stage("surfaces"):
        seen = find_surfaces(cloud, min_height_m=lo, max_height_m=hi, min_area_m2=0.3)
    over: np.ndarray | None = None  # only once a top makes a bed
    for s in [*seen, *_hidden_tops(cloud, cfg)]:
        bed = _bed_of(cloud, s, cfg)
        if bed is None:
            continue
        if over is None:
            over = overhangs(cloud, (lo - 0.12, hi + 0.03), 0.25)
        if _overhung_m(cloud, over, bed) > cfg.max_overhang_m:
            continue
        if all(np.linalg.norm(bed.centre_xz - o.centre_xz) > 0.5 * o.width_m for o in out):
            out.append(bed)
    out.sort(key=lambda b: -b.area_m2)
    return out


def _bed_of(cloud: LevelCloud, s: Surface, cfg: BedConfig) -> Bed | None:
    """The bed a top (seen, or only its edge) makes once completed, if it is one."""
    done = grazing_completion(cloud, s, max_extent_m=cfg.max_length_m)
    g = np.vstack([cloud.ground_of(s.mask), done]).astype(np.float32)
    if g.shape[0] < 5:
        return None
    hull = cv2.convexHull(g)
    area = float(cv2.contourArea(hull))
    (cx, cz), (a, b), angle = cv2.minAreaRect(g)
    length, width, yaw = (a, b, angle) if a >= b else (b, a, angle + 90.0)
    if area < cfg.min_area_m2 or not cfg.min_length_m <= length <= cfg.max_length_m:
        return None
    if width > cfg.max_width_m:
        return None
    centre = np.array([cx, cz], dtype=np.float64)
    yaw = (yaw + 90.0) % 180.0 - 90.0
    head = _head_sign(cloud, s, centre, yaw, length, width)
    return Bed(s, centre, float(yaw), float(length), float(width), area, head)


def _overhung_m(cloud: LevelCloud, over: np.ndarray, bed: Bed) -> float:
    """How far along one side the top's edge overhangs free room under it, metres: a
    mattress's side goes down to its frame (or the floor), a desk's front edge has knee
    room under it."""
    h = cloud.height[over]
    top = bed.top_height_m
    at = (h >= top - 0.12) & (h <= top + 0.03)
    if np.count_nonzero(at) < 5:
        return 0.0
    t = math.radians(bed.yaw_deg)
    c, s = math.cos(t), math.sin(t)
    rx, rz = cloud.gx[over][at] - bed.centre_xz[0], cloud.gz[over][at] - bed.centre_xz[1]
    u, v = rx * c + rz * s, rz * c - rx * s
    inside = (np.abs(u) <= bed.length_m / 2 + 0.1) & (np.abs(v) <= bed.width_m / 2 + 0.1)
    if np.count_nonzero(inside) < 5:
        return 0.0
    spread = [p95 - p5 for p5, p95 in (percentiles(x[inside], (5, 95)) for x in (u, v))]
    return max(spread)


def _hidden_tops(cloud: LevelCloud, cfg: BedConfig) -> list[Surface]:
    """Tops seen only by their edge: from afar a mattress is met at grazing incidence and
    gives no reading at all, but the top edge of its foot (the highest samples at mattress
    height with nothing read right above them) is seen; grazing completion then finds how far
    the top goes back."""
    h, ok = cloud.height, cloud.valid
    lo, hi = cfg.top_heights_m
    above_ok = np.zeros_like(ok)
    above_ok[1:] = ok[:-1]
    above_ok[2:] |= ok[:-2]
    with np.errstate(invalid="ignore"):
        r, c = np.nonzero(ok & (h >= lo) & (h <= hi) & ~above_ok)
    if r.size < 20:
        return []  # the edge samples are among these
    # The next reading above, across the missing band: far behind the top (a headboard, a
    # wall) or nothing. A hole in a wall (a dark paint, a shadow) has the wall right above.
    rows = np.arange(ok.shape[0])[:, None]
    last = np.maximum.accumulate(np.where(ok, rows, -1), axis=0)
    above = np.where(r > 0, last[np.maximum(r - 1, 0), c], -1)
    above_rng = np.where(above >= 0, cloud.range_m[np.maximum(above, 0), c], np.inf)
    keep = above_rng > cloud.range_m[r, c] + cfg.min_top_depth_m
    r, c = r[keep], c[keep]  # the edge samples, in row-major order
    if r.size < 20:
        return []
    out = []
    x, z = cloud.gx[r, c], cloud.gz[r, c]
    for line in find_walls((x, z), max_walls=2, min_inliers=20, min_extent_m=0.6, iterations=80):
        d = line.behind_xz(x, z)
        sel = np.abs(d) <= 0.05
        heights = h[r[sel], c[sel]]
        if heights.size < 20 or float(np.std(heights)) > 0.08:
            continue
        on = np.zeros_like(ok)
        on[r[sel], c[sel]] = True
        # The top is the highest of them (a few columns see a sliver of the top itself).
        top = percentile(heights, 90)
        out.append(Surface(top, on, line.origin_xz, line.yaw_deg, 0.0, 0.0, 0.0))
    return out


def _head_sign(
    cloud: LevelCloud, s: Surface, centre: np.ndarray, yaw: float, length: float, width: float
) -> float:
    """Which end of the long side has tall things (a headboard, the wall) right at it."""
    t = math.radians(yaw)
    c, sn = math.cos(t), math.sin(t)
    f = cloud.flat()
    rx, rz = f.x - centre[0], f.z - centre[1]
    u, v = rx * c + rz * sn, rz * c - rx * sn
    tall = f.h > s.height_m + 0.15
    near = (
        tall
        & (np.abs(v) < width / 2)
        & (np.abs(u) > length / 2 - 0.3)
        & (np.abs(u) < length / 2 + 0.3)
    )
    plus, minus = np.count_nonzero(near & (u > 0)), np.count_nonzero(near & (u < 0))
    if max(plus, minus) < 10:
        return 0.0
    return 1.0 if plus > minus else -1.0
