"""Doorways: an opening between two jambs in a wall plane, the floor continuing through it
(options: `doorway_config.DoorwayConfig`)."""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from .cloud import LevelCloud
from .doorframes import bin_index, closed_frames, find_ridges, protrusion_profile
from .doorway_config import DoorwayConfig
from .jambs import jamb_edge, jamb_edges
from .leaves import find_leaf, passage_beside_leaf
from .order import median, percentile
from .stages import NO_CLOCK, StageClock
from .walls import Wall, band_threshold_m, find_walls


@dataclass
class Doorway:
    """One opening in a wall.

    Attributes:
        wall: the wall it is in.
        jambs_t: (left, right) inner edges of the jambs along the wall, metres.
        clear_t: (start, end) of the clear passage along the wall, metres.
        state: 'open', 'ajar' (a leaf at an angle in the opening) or 'closed'.
        leaf_angle_deg: the leaf's angle to the wall, degrees, when a leaf is seen.
        blocked: something other than a leaf stands in the opening.
        head_m: floor to the underside of the head, metres, when it is in view.
        top_seen_m: the highest height seen on the wall beside the opening, metres.
        see_through_m: width along the wall through which the space behind is seen, metres.
        floor_through: floor samples seen behind the wall through the opening.
        jamb_spread_m: how far the jambs' edges wander over the rows (p10-p90, the worse
            side), metres: the smaller, the straighter.
        far_jamb_seen: False when the jamb away from an ajar leaf's hinge is not seen (out of
            the image, or hidden): the width is the leaf's seen length, and the width and the
            clear passage are lower bounds.
    """

    wall: Wall
    jambs_t: tuple[float, float]
    clear_t: tuple[float, float]
    state: str
    leaf_angle_deg: float | None
    blocked: bool
    head_m: float | None
    top_seen_m: float
    see_through_m: float
    floor_through: int
    jamb_spread_m: float = 0.0
    far_jamb_seen: bool = True

    @property
    def width_m(self) -> float:
        """Between the jambs, metres."""
        return self.jambs_t[1] - self.jambs_t[0]

    @property
    def clear_width_m(self) -> float:
        """The clear passage, metres."""
        return max(0.0, self.clear_t[1] - self.clear_t[0])


@dataclass
class _Samples:
    """The cloud's valid samples, flattened (as x and z arrays: numpy's row-wise ops on (N, 2)
    arrays cost about ten times more), with what every wall's search uses."""

    x: np.ndarray
    z: np.ndarray
    h: np.ndarray
    rng: np.ndarray
    row: np.ndarray
    col_pitch: float
    """Angle between sampled columns, radians (a column's width at range r is r * pitch)."""
    edge_rays_xz: np.ndarray
    """(2, 2) ground directions of the image's first and last columns (the field of view)."""
    band: np.ndarray
    """(N,) True for the samples between the band's heights (`DoorwayConfig.band_m`)."""

    @classmethod
    def of(cls, cloud: LevelCloud, band_m: tuple[float, float]) -> _Samples:
        """The cloud's valid samples (shared with the other detectors)."""
        f = cloud.flat()
        pitch = float(np.abs(cloud.rays[0, 1, 0] - cloud.rays[0, 0, 0])) if f.x.size else 0.0
        lo, hi = band_m
        band = (f.h >= lo) & (f.h <= hi)
        return cls(f.x, f.z, f.h, f.rng, f.row, pitch, cloud.edge_rays_xz(), band)


def find_doorways(
    cloud: LevelCloud, config: DoorwayConfig | None = None, *, clock: StageClock = NO_CLOCK
) -> list[Doorway]:
    """Openings between jambs in the frame's wall planes.

    Args:
        cloud: the levelled sample of the frame.
        config: detector options.
        clock: CPU time of the wall fits ('walls') and closed-door profiles ('doorframes').

    Returns:
        The doorways found, widest clear passage first.
    """
    cfg = config or DoorwayConfig()
    s = _Samples.of(cloud, cfg.band_m)
    if np.count_nonzero(s.band) < 60:
        return []
    out: list[Doorway] = []
    thr = band_threshold_m(s.rng)
    # Walls from every fourth sampled row: plenty for a line, a quarter of the cost.
    sel = s.band & (s.row % 4 == 0)
    with clock.stage("walls"):
        walls = find_walls((s.x[sel], s.z[sel]), min_inliers=cfg.min_wall_samples)
    for wall in walls:
        t, d = wall.coords_xz(s.x, s.z)
        found = _openings_in(wall, s, t, d, thr, cfg)
        with clock.stage("doorframes"):
            out += found + _closed_in(wall, s, t, d, thr, cfg, found)
    return _one_per_place(out, 2 * cfg.hinge_reach_m)


def _same_place(a: Doorway, b: Doorway) -> bool:
    """True when b's opening lies along a's wall and overlaps a's by a quarter of the
    narrower one."""
    ends = b.wall.origin_xz + np.outer(b.jambs_t, b.wall.along)
    t, d = a.wall.coords(ends)
    if float(np.max(np.abs(d))) > 0.3:
        return False
    lo, hi = max(min(t), a.jambs_t[0]), min(max(t), a.jambs_t[1])
    return hi - lo >= 0.25 * min(a.width_m, b.width_m)


def _jamb_points(door: Doorway) -> np.ndarray:
    """(2, 2) the jambs' ground points (level x, z), metres."""
    return door.wall.origin_xz + np.outer(door.jambs_t, door.wall.along)


def _shares_a_jamb(seen: Doorway, hinged: Doorway, reach_m: float) -> bool:
    """True when a doorway whose far jamb is not seen has a jamb where one of a doorway seen
    whole has one: a leaf and its wall meet at the hinge, and either line can be taken for
    the wall; the doorway found between two jambs has the right one."""
    a, b = _jamb_points(seen), _jamb_points(hinged)
    gaps = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)
    return bool(np.min(gaps) <= reach_m)


def _one_per_place(doors: list[Doorway], reach_m: float) -> list[Doorway]:
    """One doorway per place: of those that overlap along a wall, the one with the straightest
    jambs (a person's side in an opening can pass for a jamb); those seen between two jambs
    first, and one whose far jamb is not seen only where it shares no jamb with them
    (`reach_m`: how near two jambs are the same)."""
    kept: list[Doorway] = []
    for door in sorted(doors, key=lambda d: (not d.far_jamb_seen, d.jamb_spread_m)):
        if any(_same_place(k, door) for k in kept):
            continue
        if not door.far_jamb_seen and any(
            _shares_a_jamb(k, door, reach_m) for k in kept if k.far_jamb_seen
        ):
            continue
        kept.append(door)
    kept.sort(key=lambda d: -d.clear_width_m)
    return kept


def _closed_in(
    wall: Wall,
    s: _Samples,
    t: np.ndarray,
    d: np.ndarray,
    thr: np.ndarray,
    cfg: DoorwayConfig,
    found: list[Doorway],
) -> list[Doorway]:
    """Closed doors in a wall: two jambs standing proud of it, a leaf in its plane between."""
    if wall.t_range[1] - wall.t_range[0] < cfg.min_width_m + 0.1:
        return []  # too short a wall to hold a frame
    # A bin holds at least one sampled column at the wall's distance.
    bin_m = max(cfg.bin_m, 1.2 * s.col_pitch * float(np.linalg.norm(wall.origin_xz)))
    edges, prof = protrusion_profile(
        t, d, thr, s.h, wall.t_range, band_m=cfg.band_m, bin_m=bin_m, band=s.band
    )
    ridges = find_ridges(
        edges, prof, min_proud_m=cfg.min_jamb_proud_m, view_t=wall.view_t(s.edge_rays_xz)
    )
    out = []
    for a, b in closed_frames(
        edges, prof, ridges, width_m=(cfg.min_width_m, cfg.max_closed_width_m)
    ):
        if any(abs(a - o.jambs_t[0]) < 0.15 or abs(b - o.jambs_t[1]) < 0.15 for o in found):
            continue  # the frame of an opening already found
        out.append(Doorway(wall, (a, b), (a, b), "closed", 0.0, False, None, 0.0, 0.0, 0))
    return out


def _gaps(t_wall: np.ndarray, t0: float, t1: float, bin_m: float) -> list[tuple[float, float]]:
    """Runs of empty bins between occupied ones along the wall: (start, end), metres."""
    edges = np.arange(t0, t1 + bin_m, bin_m)
    if edges.size < 3:
        return []
    idx = np.flatnonzero(_occupied(t_wall, edges))
    out = []
    for i, j in itertools.pairwise(idx):
        if j - i > 1:
            out.append((float(edges[i + 1]), float(edges[j])))
    return out


def _occupied(values: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """(B,) bool: the bins of `edges` (B + 1, increasing) holding at least one value, as
    `np.histogram(values, bins=edges)[0] > 0` (the last bin closed) without its sort."""
    n_bins = edges.size - 1
    i = bin_index(values, edges)
    i[values == edges[-1]] = n_bins - 1
    out = np.zeros(n_bins, bool)
    out[i[(i >= 0) & (i < n_bins)]] = True
    return out


def _leaf_samples(
    view: _WallView, s: _Samples, fi: np.ndarray, ahead: np.ndarray, e: float, cfg: DoorwayConfig
) -> np.ndarray | None:
    """The samples in front of the wall that could be a leaf hinged at its jamb `e` (every
    fourth sampled row, as for the walls: plenty for a line), or None when they cannot: none
    reaches as far from the jamb as a leaf would, or seen from the jamb, most of what stands
    within a leaf's reach does not share one direction (a 4° bin): a leaf is a line through
    its hinge. `fi`: the wall's samples in front of it; `ahead`: their distance from the jamb
    along the wall, away from the wall."""
    front = fi[(ahead > 0) & (ahead < cfg.max_width_m)]
    front = front[s.row[front] % 4 == 0]
    ex, ez = view.wall.origin_xz + e * view.wall.along
    dx, dz = s.x[front] - ex, s.z[front] - ez
    r2 = dx * dx + dz * dz
    within = r2 <= (cfg.max_leaf_m + cfg.hinge_reach_m) ** 2
    front, dx, dz = front[within], dx[within], dz[within]
    far = cfg.min_width_m - cfg.hinge_reach_m  # the hinge is within reach of the jamb
    if front.size < 15 or float(np.max(r2[within])) < far * far:
        return None
    bearing = np.degrees(np.arctan2(dz, dx))
    peak = int(np.max(np.bincount(((bearing + 180.0) // 4.0).astype(np.intp))))
    return front if peak >= max(15, 0.3 * front.size) else None


@dataclass
class _WallView:
    """One wall's coordinates of the frame's samples, and what every opening in it uses."""

    wall: Wall
    t: np.ndarray
    """(N,) along the wall, metres."""
    d: np.ndarray
    """(N,) behind it (negative: in front), metres."""
    thr: np.ndarray
    """(N,) the wall's inlier distance at each sample's range, metres."""
    near: np.ndarray
    """(N,) on the wall's line (|d| <= thr), at any height."""
    on_wall: np.ndarray
    """(N,) on its line within the band's heights."""
    _behind: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    _front: tuple[np.ndarray, np.ndarray] | None = None
    _front_idx: np.ndarray | None = None

    def behind(self, s: _Samples) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(where d > thr (N,) bool, t where their rays cross the wall line, their band
        flags): the view through the wall, computed once per wall."""
        if self._behind is None:
            behind = self.d > self.thr
            cross = self.wall.crossing_t_xz(s.x[behind], s.z[behind])
            self._behind = (behind, cross, s.band[behind])
        return self._behind

    def front(self, s: _Samples) -> tuple[np.ndarray, np.ndarray]:
        """(t where their rays cross the wall line, their own t) of the band's samples in
        front of the line: what hides the wall from the camera, computed once per wall."""
        if self._front is None:
            front = self.front_idx(s)
            self._front = (self.wall.crossing_t_xz(s.x[front], s.z[front]), self.t[front])
        return self._front

    def front_idx(self, s: _Samples) -> np.ndarray:
        """Indices of the band's samples in front of the wall line, computed once per wall."""
        if self._front_idx is None:
            self._front_idx = np.flatnonzero((self.d < -self.thr) & s.band)
        return self._front_idx


def _openings_in(
    wall: Wall, s: _Samples, t: np.ndarray, d: np.ndarray, thr: np.ndarray, cfg: DoorwayConfig
) -> list[Doorway]:
    near = np.abs(d) <= thr
    on_wall = near & s.band
    view = _WallView(wall, t, d, thr, near, on_wall)
    t_on, rows_on = t[on_wall], s.row[on_wall]
    # A leaf swung toward the camera can hide one side of the wall: the opening may end at
    # the few samples where the leaf meets the wall line, beyond the wall's own extent.
    t0, t1 = wall.t_range
    out = []
    for gap in _gaps(t_on, t0 - cfg.max_width_m, t1 + cfg.max_width_m, cfg.bin_m):
        if not cfg.min_width_m - 2 * cfg.bin_m <= gap[1] - gap[0] <= cfg.max_width_m:
            continue
        edges = jamb_edges(t_on, rows_on, gap, 0.1, cfg.jamb_rule)
        if edges is None:
            continue
        jambs, spread = (edges[0], edges[1]), edges[2]
        width = jambs[1] - jambs[0]
        if not cfg.min_width_m <= width <= cfg.max_width_m:
            continue
        door = _measure(view, s, jambs, cfg)
        if door is not None:
            door.jamb_spread_m = spread
            out.append(door)
    return out + _hinged_at_ends(view, s, t_on, rows_on, cfg, out)


def _hinged_at_ends(
    view: _WallView,
    s: _Samples,
    t_on: np.ndarray,
    rows_on: np.ndarray,
    cfg: DoorwayConfig,
    found: list[Doorway],
) -> list[Doorway]:
    """Doorways whose far jamb is not seen: the wall ends in view at a jamb, and an ajar
    leaf swung toward the camera is hinged there and hides the opening (near a door, or seen
    from aside, the far jamb lies out of the image or in the shadow of the leaf's free edge).
    A leaf fills its frame, so the opening is at least as wide as the leaf is seen: its
    width, and the passage beside the leaf, are lower bounds (`Doorway.far_jamb_seen`).
    `found`: the wall's doorways between two jambs (an end that is one of their jambs is
    theirs)."""
    wall = view.wall
    reach = 2 * cfg.hinge_reach_m  # the leaf is seen reaching its hinge at the end
    lo, hi = wall.view_t(s.edge_rays_xz)
    out = []
    for end, sign in ((wall.t_range[0], -1.0), (wall.t_range[1], 1.0)):
        inside_m = sign * ((hi if sign > 0 else lo) - end)  # from the end to the image edge
        seen_m = sign * (end - (lo if sign > 0 else hi))  # the wall seen before the end
        if inside_m < 2 * cfg.bin_m or seen_m < cfg.side_strip_m:
            continue  # the wall runs out of the image there, or is hardly seen
        if any(min(abs(d.jambs_t[0] - end), abs(d.jambs_t[1] - end)) < reach for d in found):
            continue
        fi = view.front_idx(s)
        ahead = sign * (view.t[fi] - end)
        if np.count_nonzero((ahead > -reach) & (ahead < reach) & (view.d[fi] > -reach)) < 5:
            continue
        near = sign * (t_on - end) > -0.1
        edge = jamb_edge(t_on[near], rows_on[near], sign > 0, cfg.jamb_rule)
        if edge is None:
            continue
        e = edge[0]
        front = _leaf_samples(view, s, fi, ahead + sign * (end - e), e, cfg)
        if front is None:
            continue
        t0, t1 = min(e, e + sign * cfg.max_width_m), max(e, e + sign * cfg.max_width_m)
        leaf = find_leaf(
            s.x[front], s.z[front], view.d[front], wall, t0, t1, cfg.min_leaf_m, cfg.hinge_reach_m
        )
        if leaf is None or not cfg.closed_angle_deg < leaf.angle_deg < cfg.open_angle_deg:
            continue
        if abs(leaf.hinge_t - e) > cfg.hinge_reach_m or leaf.touch_m > 2 * cfg.hinge_reach_m:
            continue  # hinged at the jamb, and seen reaching it
        wall_seen_m = sign * (end - wall.t_range[0 if sign > 0 else 1])
        if not cfg.min_width_m <= leaf.seen_m <= min(cfg.max_leaf_m, wall_seen_m):
            # A leaf is no narrower than the narrowest door, no wider than the widest leaf,
            # and shorter than the wall seen (where a leaf meets its wall at the hinge, either
            # line could be taken for the wall: the longer one is).
            continue
        width = min(leaf.seen_m, cfg.max_width_m)
        door = _measure(view, s, (e, e + width) if sign > 0 else (e - width, e), cfg)
        if door is not None and door.state == "ajar":
            door.jamb_spread_m, door.far_jamb_seen = edge[1], False
            out.append(door)
    return out


def _measure(
    view: _WallView, s: _Samples, jambs: tuple[float, float], cfg: DoorwayConfig
) -> Doorway | None:
    wall, t, d = view.wall, view.t, view.d
    a, b = jambs
    width = b - a
    behind, cross, band_b = view.behind(s)
    if not _solid_beside(t, view.on_wall, cross, band_b, view.front(s), a, b, cfg):
        return None
    through = (cross > a) & (cross < b)
    see = _covered_m(cross[through], a, b, cfg.bin_m)
    floor_through = int(np.count_nonzero(through & (np.abs(s.h[behind]) < 0.04)))
    h0, h1 = cfg.obstacle_heights_m
    # What stands in the opening, tested on the samples between the jambs only.
    inside = np.flatnonzero((t > a) & (t < b))
    ti, di, hi = t[inside], d[inside], s.h[inside]
    keep = (hi >= h0) & (hi <= h1) & (np.abs(di) <= width)
    keep &= ~(view.near[inside] & ((ti < a + 0.02) | (ti > b - 0.02)))
    inside = inside[keep]
    leaf = find_leaf(
        s.x[inside], s.z[inside], d[inside], wall, a, b, cfg.min_leaf_m, cfg.hinge_reach_m
    )
    # What lies behind must be seen through it; a leaf hinged at a jamb may hide most of it.
    seen = see >= cfg.min_see_through_m and floor_through >= cfg.min_floor_through
    if not seen:
        # Not seen through: only an ajar leaf hinged right at a jamb, hiding the opening,
        # makes it a doorway.
        if leaf is None or leaf.angle_deg >= cfg.open_angle_deg:
            return None
        if min(abs(leaf.hinge_t - a), abs(leaf.hinge_t - b)) > cfg.hinge_reach_m:
            return None
        if leaf.touch_m > 2 * cfg.hinge_reach_m:  # the leaf must be seen reaching its hinge
            return None
    head, top_seen = _head(s, t, view.near, a, b)
    if head is not None and head < cfg.min_height_m:
        return None
    c0, c1 = _largest_gap(t[inside], a, b)
    angle: float | None = None
    if leaf is not None:
        angle, hinge_t = leaf.angle_deg, leaf.hinge_t
        # The leaf can hide the wall beyond its hinge: then the frame ends at the hinge (a
        # leaf swung toward the camera hides the wall next to it too, so its hinge may lie a
        # little outside the jambs seen).
        reach = cfg.hinge_reach_m
        if a - reach < hinge_t < a + 0.5 * width:
            a = min(hinge_t, c0)
        elif b - 0.5 * width < hinge_t < b + reach:
            b = max(hinge_t, c1)
    state = "open" if angle is None or angle >= cfg.open_angle_deg else "ajar"
    if state == "ajar" and angle is not None:
        c0, c1 = passage_beside_leaf(
            (a, b), (c0, c1), angle, hinge_t, cfg.leaf_thickness_m, cfg.leaf_seen_share
        )
    blocked = angle is None and c1 - c0 < (b - a) - 0.05
    return Doorway(
        wall, (a, b), (c0, c1), state, angle, blocked, head, top_seen, see, floor_through
    )


def _solid_beside(
    t: np.ndarray,
    on: np.ndarray,
    cross_behind: np.ndarray,
    band_b: np.ndarray,
    front: tuple[np.ndarray, np.ndarray],
    a: float,
    b: float,
    cfg: DoorwayConfig,
) -> bool:
    """A doorway's wall is solid beside it: of what is seen through the strips of wall line
    next to each jamb (`side_strip_m` wide), at most `max_recess_share` lies behind the line.
    The gap between two shelves or two people standing in a row is framed by their fronts,
    but the view goes into the shelves' compartments and between the people (what stands in
    front of a wall does not count against it: an open leaf hides its hinge side).

    `on`: the samples on the wall line in the band; `cross_behind`, `band_b`: where the rays
    of the samples behind it cross the line, and which of those are in the band;
    `front`: where the rays of the band's samples in front of it cross the line, and where
    those samples are along it. A strip hidden by a leaf open toward the camera (most of what
    is seen through it stands at right angles to the wall at the jamb) is not judged: the few
    rays that pass the leaf's edge say nothing of it. A person in front of the wall is no
    leaf: the gap between two people standing before a wall stays framed by people."""
    cross_front, t_front = front
    w = cfg.side_strip_m
    for s0, s1, jamb in ((a - w, a, a), (b, b + w, b)):
        n_on = int(np.count_nonzero(on & (t > s0) & (t < s1)))
        n_back = int(np.count_nonzero(band_b & (cross_behind > s0) & (cross_behind < s1)))
        if n_on + n_back < 20:
            continue  # too little seen there to judge
        hiding = (cross_front > s0) & (cross_front < s1)
        n_front = int(np.count_nonzero(hiding))
        at_jamb = int(np.count_nonzero(np.abs(t_front[hiding] - jamb) <= cfg.hinge_reach_m))
        if n_front > 2 * (n_on + n_back) and at_jamb >= 0.8 * n_front:
            continue  # hidden by a leaf open toward the camera
        if n_back > cfg.max_recess_share * (n_on + n_back):
            return False
    return True


def _covered_m(values: np.ndarray, a: float, b: float, bin_m: float) -> float:
    if values.size == 0:
        return 0.0
    edges = np.arange(a, b + bin_m, bin_m)
    return float(np.count_nonzero(_occupied(values, edges)) * bin_m)


def _head(
    s: _Samples, t: np.ndarray, near: np.ndarray, a: float, b: float
) -> tuple[float | None, float]:
    """The head's underside over the opening (None when not in view), and how high the wall
    beside the opening is seen.

    The head spans the opening: in bins of 5 cm across it, the samples on the wall line above
    1 m, where at least half the bins see it; the bins whose lowest sample is far below the
    others' are not the head (an ajar leaf crosses the wall line near its hinge, from the floor
    up, in a bin or two). `near`: the samples on the wall line (any height)."""
    # Only the wall's samples from 0.3 m before the opening to 0.3 m after it matter.
    win = np.flatnonzero(near & (t > a - 0.3) & (t < b + 0.3))
    t, h = t[win], s.h[win]
    over = (t > a + 0.05) & (t < b - 0.05) & (h > 1.0)
    beside = ((t > a - 0.3) & (t < a)) | ((t > b) & (t < b + 0.3))
    top_seen = percentile(h[beside], 98) if np.any(beside) else 0.0
    n_bins = max(1, int((b - a - 0.1) / 0.05))
    if not np.any(over):
        return None, top_seen
    idx = np.minimum(((t[over] - (a + 0.05)) / 0.05).astype(int), n_bins - 1)
    lowest = np.full(n_bins, np.inf)
    np.minimum.at(lowest, idx, h[over])
    seen = np.isfinite(lowest)
    if np.count_nonzero(seen) < 0.5 * n_bins:
        return None, top_seen
    # The bins of the head: not far below the bins' median (the leaf's bins are).
    head_bins = seen & (lowest >= median(lowest[seen]) - 0.15)
    return percentile(h[over][head_bins[idx]], 2), top_seen


def _largest_gap(values: np.ndarray, lo: float, hi: float) -> tuple[float, float]:
    v = np.sort(values[(values > lo) & (values < hi)])
    v = np.concatenate([[lo], v, [hi]])
    i = int(np.argmax(np.diff(v)))
    return float(v[i]), float(v[i + 1])
