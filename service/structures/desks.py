"""Desks and tables: a top 0.6–0.95 m above the floor with free room for knees under it.

A Kinect sees a desk top only while it is not too oblique (at 1 m mounting height, a 0.74 m top
is lost beyond about 1.9 m), but it always sees the top's front edge overhanging the knee space:
the lowest samples of a surface at desk height, right below which the view goes on to something
much farther away. Those edge samples line up along the desk's front; the front face, the legs,
the knee space and what closes it at the back are measured around that line.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from .cloud import LevelCloud
from .order import median, percentile, percentiles
from .walls import Wall, band_threshold_m, find_walls


class DeskConfig(BaseModel):
    """How desks are found and measured."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    top_heights_m: tuple[float, float] = Field(
        default=(0.60, 0.95), description="Heights of a desk's top, metres."
    )
    min_jump_m: float = Field(
        default=0.25,
        gt=0,
        description="Under the edge the view goes at least this much farther, m.",
    )
    min_length_m: float = Field(default=0.6, gt=0, description="Shortest desk front, metres.")
    max_length_m: float = Field(default=3.0, gt=0, description="Longest desk front, metres.")
    min_edge_samples: int = Field(default=8, ge=3, description="Edge samples on the front line.")
    min_edge_density: float = Field(
        default=0.4,
        ge=0,
        le=1,
        description="Of the sampled columns across the knee space, this share sees the edge.",
    )
    min_knee_width_m: float = Field(
        default=0.35, ge=0, description="A desk has at least this free width under it, metres."
    )
    default_depth_m: float = Field(
        default=0.6,
        gt=0,
        description="A top's depth when neither it nor what is behind is seen, m.",
    )
    back_overhang_m: float = Field(
        default=0.05,
        ge=0,
        description="An unseen top reaches this far past the first structure behind the knee "
        "space (back legs, modesty panel), metres.",
    )
    leg_heights_m: tuple[float, float] = Field(
        default=(0.05, 0.45), description="Heights where legs and pedestals stand, metres."
    )
    knee_probe_depth_m: float = Field(
        default=0.25, gt=0, description="Legs are looked for this far behind the front, metres."
    )
    max_knee_depth_m: float = Field(
        default=1.2, gt=0, description="The knee space is looked into this far, metres."
    )


@dataclass
class Desk:
    """One desk, measured around its front edge.

    Attributes:
        front: the front edge as a line (its normal toward the camera).
        u_range: (lo, hi) extent of the front along `front.along`, metres.
        top_height_m: floor to the top surface, metres.
        knee_height_m: floor to the underside of the front, metres.
        knee_u: (lo, hi) the widest free interval between legs / pedestals, metres.
        knee_depth_m: free depth behind the front edge, metres (None: not seen).
        depth_m: the top's depth front to back, metres.
        depth_seen: True when the top or what closes it behind was seen.
        n_edge: edge samples on the front line.
        knee_cut: the free interval runs out of the image's field of view: knee_u and the
            knee width are then lower bounds (the desk is partly out of view).
    """

    front: Wall
    u_range: tuple[float, float]
    top_height_m: float
    knee_height_m: float
    knee_u: tuple[float, float]
    knee_depth_m: float | None
    depth_m: float
    depth_seen: bool
    n_edge: int
    knee_cut: bool = False

    @property
    def length_m(self) -> float:
        """Along the front, metres."""
        return self.u_range[1] - self.u_range[0]

    @property
    def knee_width_m(self) -> float:
        """Free width between legs / pedestals, metres."""
        return max(0.0, self.knee_u[1] - self.knee_u[0])


def edge_samples(cloud: LevelCloud, config: DeskConfig) -> np.ndarray:
    """(R, C) the lowest samples of a surface at desk height with a view much farther below."""
    lo, hi = config.top_heights_m
    return overhangs(cloud, (lo - 0.05, hi), config.min_jump_m)


def overhangs(cloud: LevelCloud, heights_m: tuple[float, float], min_jump_m: float) -> np.ndarray:
    """(R, C) samples at these heights below which (one or two sampled rows down) the view
    goes on lower and at least `min_jump_m` farther: the front edge of a top with free room
    under it."""
    h, ok, rng = cloud.height.ravel(), cloud.valid.ravel(), cloud.range_m.ravel()
    lo, hi = heights_m
    with np.errstate(invalid="ignore"):
        at = np.flatnonzero(ok & (h >= lo) & (h <= hi))
    # The next reading below (one or two sampled rows down: an edge pixel may be missing),
    # by flat index in the (R, C) grid.
    cols, last = cloud.valid.shape[1], ok.size - 1
    i1, i2 = np.minimum(at + cols, last), np.minimum(at + 2 * cols, last)
    ok1 = (at + cols <= last) & ok[i1]
    ok2 = (at + 2 * cols <= last) & ok[i2]
    b = np.where(ok1, i1, i2)
    keep = (ok1 | ok2) & (rng[b] > rng[at] + min_jump_m) & (h[b] < h[at])
    edge = np.zeros(ok.size, bool)
    edge[at[keep]] = True
    return edge.reshape(cloud.valid.shape)


def find_desks(cloud: LevelCloud, config: DeskConfig | None = None) -> list[Desk]:
    """Desks in the frame, longest front first.

    Args:
        cloud: the levelled sample of the frame.
        config: detector options.

    Returns:
        The desks found.
    """
    cfg = config or DeskConfig()
    edge = edge_samples(cloud, cfg)
    if np.count_nonzero(edge) < cfg.min_edge_samples:
        return []
    xz_e, h_e = cloud.ground_of(edge), cloud.height[edge]
    f = cloud.flat()
    out: list[Desk] = []
    for line in find_walls(
        xz_e,
        max_walls=3,
        min_inliers=cfg.min_edge_samples,
        min_extent_m=cfg.min_length_m * 0.5,
        iterations=100,
    ):
        desk = _measure(line, xz_e, h_e, (f.x, f.z, f.h), cfg, _col_pitch(cloud))
        if desk is not None:
            v0, v1 = line.view_t(cloud.edge_rays_xz())
            # Within a sampled column or two of the image's border: cut by the view.
            near = max(0.05, 2.5 * _col_pitch(cloud) * float(np.linalg.norm(line.origin_xz)))
            desk.knee_cut = desk.knee_u[0] - v0 < near or v1 - desk.knee_u[1] < near
            out.append(desk)
    out.sort(key=lambda d: -d.length_m)
    return out


def _col_pitch(cloud: LevelCloud) -> float:
    """Angle between sampled columns, radians."""
    return float(abs(cloud.rays[0, 1, 0] - cloud.rays[0, 0, 0])) if cloud.rays.shape[1] > 1 else 0.0


def _measure(
    line: Wall,
    xz_e: np.ndarray,
    h_e: np.ndarray,
    samples: tuple[np.ndarray, np.ndarray, np.ndarray],
    cfg: DeskConfig,
    col_pitch: float,
) -> Desk | None:
    """The desk along a line of edge samples (xz_e (M, 2), their heights h_e), measured
    among the frame's valid samples (x, z, height (N,) each), if it is one."""
    u_e, d_e = line.coords(xz_e)
    on = np.abs(d_e) <= band_threshold_m(np.linalg.norm(xz_e, axis=1))
    if np.count_nonzero(on) < cfg.min_edge_samples:
        return None
    knee_h = median(h_e[on])
    if np.std(h_e[on]) > 0.04:
        return None
    # Only what lies near the desk's front matters: a box around its edge samples first.
    lo_xz = xz_e[on].min(axis=0) - cfg.max_length_m / 2 - 0.2
    hi_xz = xz_e[on].max(axis=0) + cfg.max_length_m / 2 + 0.2
    x, z, h = samples
    near = (x >= lo_xz[0]) & (x <= hi_xz[0]) & (z >= lo_xz[1]) & (z <= hi_xz[1])
    x, z, h = x[near], z[near], h[near]
    u, d = line.coords_xz(x, z)
    thr = band_threshold_m(np.sqrt(x * x + z * z))
    # The front face: near the line, from the edge up to the top.
    face = (np.abs(d) <= thr) & (h >= knee_h - 0.02) & (h <= knee_h + 0.12)
    e_lo, e_hi = percentiles(u_e[on], (2, 98))
    along = face & (u > e_lo - 0.8) & (u < e_hi + 0.8)
    u_lo, u_hi = _contiguous(u[along], e_lo, e_hi, 0.1)
    length = u_hi - u_lo
    if not cfg.min_length_m <= length <= cfg.max_length_m:
        return None
    top = percentile(h[along & (u >= u_lo) & (u <= u_hi)], 98)
    lo, hi = cfg.top_heights_m
    if not lo <= top <= hi + 0.03:
        return None
    knee_u, knee_depth = _knee(u, d, h, u_lo, u_hi, knee_h, cfg)
    depth, seen = _top_depth(u, d, h, u_lo, u_hi, top, knee_depth, cfg)
    if knee_u[1] - knee_u[0] < cfg.min_knee_width_m:
        return None  # no room for knees under it: a shelf, a cabinet, a person's arms
    # A desk's edge runs along the whole knee space: most sampled columns across it see the
    # edge (hands hanging at a row of people line up too, but sparsely).
    columns = (knee_u[1] - knee_u[0]) / max(1e-6, col_pitch * float(np.linalg.norm(line.origin_xz)))
    in_knee = on & (u_e > knee_u[0]) & (u_e < knee_u[1])
    if np.count_nonzero(in_knee) < cfg.min_edge_density * columns:
        return None
    return Desk(
        line, (u_lo, u_hi), top, knee_h, knee_u, knee_depth, depth, seen, int(np.count_nonzero(on))
    )


def _contiguous(u: np.ndarray, lo: float, hi: float, max_gap_m: float) -> tuple[float, float]:
    """Grow [lo, hi] over the sorted values as long as no gap exceeds max_gap_m."""
    v = np.sort(u)
    if v.size == 0:
        return lo, hi
    i = int(np.searchsorted(v, lo))
    j = int(np.searchsorted(v, hi)) - 1
    i, j = max(0, min(i, v.size - 1)), max(0, min(j, v.size - 1))
    while i > 0 and v[i] - v[i - 1] <= max_gap_m:
        i -= 1
    while j < v.size - 1 and v[j + 1] - v[j] <= max_gap_m:
        j += 1
    return float(min(v[i], lo)), float(max(v[j], hi))


def _top_depth(
    u: np.ndarray,
    d: np.ndarray,
    h: np.ndarray,
    u_lo: float,
    u_hi: float,
    top: float,
    knee_depth: float | None,
    cfg: DeskConfig,
) -> tuple[float, bool]:
    """The top's depth front to back, and whether it was measured.

    What stands behind the desk (a wall, seen above the top) bounds it. The top's surface,
    where seen, gives its back edge (its samples nearer than what is behind: a wall behind
    has samples at the top's height too). Unseen (too oblique from afar), the top reaches a
    little past the first structure behind the knee space (the back legs, a modesty panel).
    """
    over = (u > u_lo) & (u < u_hi) & (d > 0.05) & (d < 1.5)
    above = over & (h > top + 0.05)
    behind = percentile(d[above], 5) if np.count_nonzero(above) >= 10 else math.inf
    surface = over & (np.abs(h - top) <= 0.025) & (d < behind - 0.03)
    if np.count_nonzero(surface) >= 10:
        return min(percentile(d[surface], 98), behind), True
    if knee_depth is not None:
        return min(knee_depth + cfg.back_overhang_m, behind), True
    if behind < cfg.default_depth_m * 1.5:
        return behind, True
    return cfg.default_depth_m, False


def _knee(
    u: np.ndarray,
    d: np.ndarray,
    h: np.ndarray,
    u_lo: float,
    u_hi: float,
    knee_h: float,
    cfg: DeskConfig,
) -> tuple[tuple[float, float], float | None]:
    """The widest free interval between legs or pedestals, and how deep it is free."""
    h0, h1 = cfg.leg_heights_m
    legs = (u > u_lo) & (u < u_hi) & (d > -0.05) & (d < cfg.knee_probe_depth_m)
    legs &= (h >= h0) & (h <= min(h1, knee_h - 0.05))
    v = np.sort(u[legs])
    v = np.concatenate([[u_lo], v, [u_hi]])
    i = int(np.argmax(np.diff(v)))
    k0, k1 = float(v[i]), float(v[i + 1])
    inner = (u > k0 + 0.03) & (u < k1 - 0.03) & (d > 0.03) & (d < cfg.max_knee_depth_m)
    inner &= (h >= 0.2) & (h <= knee_h - 0.05)
    depth = percentile(d[inner], 2) if np.count_nonzero(inner) >= 5 else None
    return (k0, k1), depth
