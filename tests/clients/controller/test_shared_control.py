"""Shared control: golden section, the indicators, the free path, VFH and the user weight k."""

from __future__ import annotations

import math

import numpy as np
import pytest
from wheelchair_perception.clients.controller.config import ChairConfig, SharedControlConfig
from wheelchair_perception.clients.controller.freepath import free_path_lengths
from wheelchair_perception.clients.controller.geometry import footprint_box
from wheelchair_perception.clients.controller.shared_control import (
    SharedController,
    blend,
    comfort,
    command_orientation,
    golden_section_max,
    obedience,
    points_from_depth,
    prepare_points,
    reactive_command,
    rough_then_golden,
    safety,
)

CHAIR = ChairConfig()
CFG = SharedControlConfig()


# ----------------------------------------------------------------------------- golden section


@pytest.mark.parametrize(
    "f",
    [
        lambda x: -((x - 0.37) ** 2),
        lambda x: -abs(x - 0.81),
        lambda x: math.exp(-3 * x) * math.sin(2 * x + 0.2),  # asymmetric, peak inside
        lambda x: min(1 - math.exp(-2 * x), math.exp(-1.5 * x)),  # a minimax kink
        lambda x: x,  # monotone: the maximum is at the bracket's end
    ],
)
def test_golden_section_matches_brute_force(f) -> None:
    grid = np.linspace(0.0, 1.0, 20_001)
    values = np.array([f(float(x)) for x in grid])
    x_brute = float(grid[int(np.argmax(values))])
    x, fx = golden_section_max(f, 0.0, 1.0, tol=1e-6)
    assert x == pytest.approx(x_brute, abs=1e-4)
    assert fx >= float(values.max()) - 1e-6  # at least as good as the brute-force grid


def test_golden_section_costs_one_evaluation_per_step() -> None:
    calls = []

    def f(x: float) -> float:
        calls.append(x)
        return -((x - 0.3) ** 2)

    golden_section_max(f, 0.0, 1.0, tol=1e-3)
    # The bracket shrinks by 0.618 per evaluation: log(1e-3) / log(0.618) ≈ 14.4, plus 2.
    assert len(calls) <= 17


def test_rough_grid_then_golden_finds_the_global_maximum() -> None:
    # Two humps: the golden section alone from [0, 1] could end on the lower one.
    def f(x: float) -> float:
        return math.exp(-((x - 0.15) ** 2) / 0.002) * 0.6 + math.exp(-((x - 0.72) ** 2) / 0.004)

    x, fx = rough_then_golden(f, 0.0, 1.0, grid_points=11, tol=1e-5)
    assert x == pytest.approx(0.72, abs=1e-3)
    assert fx == pytest.approx(1.0, abs=1e-4)


def test_rough_grid_ties_go_to_the_user() -> None:
    x, _ = rough_then_golden(lambda k: 0.5, 0.0, 1.0, grid_points=11)
    assert x == 1.0


# ----------------------------------------------------------------------------- indicators


def test_indicator_formulas() -> None:
    assert safety(0.0, 1.5) == 0.0
    assert safety(1.0, 1.5) == pytest.approx(1 - math.exp(-1.5))
    assert safety(-1.0, 1.5) == 0.0  # a negative distance is a contact, not a bonus
    assert comfort(0.3, 0.3, 1.0) == 1.0
    assert comfort(0.5, -0.2, 2.0) == pytest.approx(math.exp(-2.0 * 0.7))
    assert obedience(0.2, 0.2, 1.5) == 1.0
    assert obedience(0.5, 0.1, 1.5) == pytest.approx(math.exp(-1.5 * 0.4))
    # Orientations wrap: just left of backwards and just right of backwards are close.
    assert obedience(math.pi - 0.05, -math.pi + 0.05, 1.0) == pytest.approx(math.exp(-0.1))


def test_command_orientation() -> None:
    assert command_orientation(0.5, 0.0, 1.0) == 0.0
    assert command_orientation(0.5, 0.5, 1.0) == pytest.approx(math.pi / 4)
    assert command_orientation(0.0, 0.4, 1.0) == pytest.approx(math.pi / 2)
    assert abs(command_orientation(-0.3, 0.0, 1.0)) == pytest.approx(math.pi)


# ----------------------------------------------------------------------------- free path


def _brute_free(pts: np.ndarray, v: float, w: float, ds: float = 0.004) -> float:
    n = math.hypot(v, w * CFG.rotation_radius_m)
    if n < 1e-9:
        return CFG.path_length_m
    vh, wh = v / n, w / n
    x0, x1, hw = footprint_box(CHAIR)
    lat, lon = CFG.lateral_margin_m, CFG.front_margin_m
    near = (pts[:, 0] > x0 - lon) & (pts[:, 0] < x1 + lon) & (np.abs(pts[:, 1]) < hw + lat)
    lo = np.where(near, x0, x0 - lon)
    hi = np.where(near, x1, x1 + lon)
    h = np.where(near, hw, hw + lat)
    x = y = th = s = 0.0
    while s < CFG.path_length_m:
        c, sn = math.cos(th), math.sin(th)
        dx, dy = pts[:, 0] - x, pts[:, 1] - y
        lx, ly = c * dx + sn * dy, -sn * dx + c * dy
        if np.any((lx >= lo) & (lx <= hi) & (np.abs(ly) <= h)):
            return s
        x += vh * ds * math.cos(th + wh * ds / 2)
        y += vh * ds * math.sin(th + wh * ds / 2)
        th += wh * ds
        s += ds
    return CFG.path_length_m


def test_free_path_matches_a_sampled_sweep() -> None:
    rng = np.random.default_rng(3)
    for _ in range(40):
        pts = rng.uniform([-3, -3], [4, 3], (int(rng.integers(1, 4)), 2))
        v = float(rng.choice([0.0, rng.uniform(-0.5, 0.8)]))
        w = float(rng.choice([0.0, rng.uniform(-1.5, 1.5)]))
        got = free_path_lengths(pts, np.array([[v, w]]), CHAIR, CFG, horizon_s=math.inf)[0]
        assert got == pytest.approx(_brute_free(pts, v, w), abs=0.008), (v, w, pts)


def test_free_path_turns_for_the_horizon_then_goes_straight() -> None:
    # Turning at 0.3 rad/s for T = 1 s ends 0.3 rad to the left; a point on that heading's
    # straight line 2.5 m out is met, one on the (curling) circle's later part is not.
    v, w = 0.5, 0.3
    th = w * CFG.heading_horizon_s
    r = v / w
    end = np.array([r * math.sin(th), r * (1 - math.cos(th))])
    ahead = end + 2.0 * np.array([math.cos(th), math.sin(th)])
    free = free_path_lengths(ahead[None], np.array([[v, w]]), CHAIR, CFG)[0]
    n = math.hypot(v, w * CFG.rotation_radius_m)
    expected = n * CFG.heading_horizon_s + 2.0 - CHAIR.front_m - CFG.front_margin_m
    assert free == pytest.approx(expected, abs=1e-6)


def test_free_path_straight_ahead() -> None:
    _x0, x1, hw = footprint_box(CHAIR)
    pts = np.array([[3.0, 0.0], [2.0, hw + CFG.lateral_margin_m + 0.01]])
    free = free_path_lengths(pts, np.array([[0.5, 0.0], [0.0, 0.0]]), CHAIR, CFG)
    assert free[0] == pytest.approx(3.0 - x1 - CFG.front_margin_m, abs=1e-9)
    assert free[1] == CFG.path_length_m  # standing still goes nowhere


def test_prepare_points_height_band_and_thinning() -> None:
    pts = np.array(
        [
            [2.0, 0.0, 0.01],  # floor
            [2.0, 0.1, 0.50],  # obstacle
            [2.01, 0.1, 0.50],  # same cell
            [2.0, 0.3, 1.50],  # above the chair
            [0.2, 0.0, 0.5],  # inside the footprint (the user's feet)
            [9.0, 0.0, 0.5],  # out of range
        ]
    )
    out = prepare_points(pts, CHAIR, CFG)
    assert out.shape == (1, 3)
    assert out[0, :2] == pytest.approx([2.0, 0.1])


def test_points_from_depth_flat_floor_is_at_height_zero() -> None:
    from wheelchair_perception.schemas.frames import CameraMount

    mount = CameraMount(height_m=1.0, tilt_deg=20.0)
    fx = fy = 100.0
    cx, cy = 32.0, 24.0
    h, w = 48, 64
    vv, _uu = np.mgrid[0:h, 0:w]
    # Depth of the floor plane seen by a camera tilted down: z = H / (sin t + cos t * y_n).
    t = math.radians(20.0)
    yn = (vv - cy) / fy
    denom = math.sin(t) + math.cos(t) * yn
    depth = np.where(denom > 0.05, 1.0 / np.maximum(denom, 1e-6), np.nan)
    pts = points_from_depth(depth, fx, fy, cx, cy, mount.camera_to_base(), stride=4)
    assert pts.shape[0] > 20
    assert np.allclose(pts[:, 2], 0.0, atol=1e-9)
    assert np.all(pts[:, 0] > 0)
    assert np.any(pts[:, 1] > 0) and np.any(pts[:, 1] < 0)


# ----------------------------------------------------------------------------- VFH and k


def _wall(x: float, y0: float, y1: float, step: float = 0.03) -> np.ndarray:
    ys = np.arange(y0, y1 + 1e-9, step)
    return np.stack([np.full_like(ys, x), ys, np.full_like(ys, 0.5)], 1)


def test_no_obstacle_gives_the_user_full_weight() -> None:
    sc = SharedController(CHAIR, CFG, max_omega=1.0)
    r = sc.step(np.zeros((0, 3)), 0.5, 0.2, 0.2)
    assert r.k == pytest.approx(1.0, abs=1e-3)
    assert r.omega_radps == pytest.approx(0.2, abs=1e-3)
    assert r.v_mps == 0.5
    assert r.safety == pytest.approx(safety(CFG.path_length_m, CFG.alpha_per_m))
    assert r.obedience == pytest.approx(1.0)


def test_far_obstacles_leave_the_user_in_charge() -> None:
    # Walls on both sides of a 2 m wide corridor: the straight path is free.
    pts = np.concatenate(
        [_wall(0.0, 0, 0)[:0]]
        + [
            np.stack([np.arange(0.5, 4, 0.05), np.full(70, s), np.full(70, 0.5)], 1)
            for s in (-1.0, 1.0)
        ]
    )
    sc = SharedController(CHAIR, CFG, max_omega=1.0)
    r = sc.step(pts, 0.5, 0.0, 0.0)
    assert r.k > 0.95
    assert abs(r.omega_radps) < 0.05


def test_obstacle_ahead_lowers_k_and_turns_away() -> None:
    # A box 0.9 m ahead, a little to the right of the path: the user drives straight at it.
    pts = _wall(0.9 + CHAIR.front_m, -0.6, 0.15)
    sc = SharedController(CHAIR, CFG, max_omega=1.0)
    r = sc.step(pts, 0.5, 0.0, 0.0)
    assert r.k < 0.9
    assert r.omega_mach > 0.1  # the reactive command goes left, around the box
    assert r.omega_radps > 0.05
    # Safer than obeying blindly.
    blind = free_path_lengths(prepare_points(pts, CHAIR, CFG), np.array([[0.5, 0.0]]), CHAIR, CFG)[
        0
    ]
    assert r.dis_m > blind


def test_k_is_the_minimax_of_the_three_indicators() -> None:
    pts = prepare_points(_wall(2.0, -0.5, 0.2), CHAIR, CFG)
    r = blend(pts, 0.5, 0.0, 0.0, CHAIR, CFG, 1.0)
    best = min(r.safety, r.comfort, r.obedience)
    for k in np.linspace(0, 1, 101):
        w = k * 0.0 + (1 - k) * r.omega_mach
        d = free_path_lengths(pts, np.array([[0.5, w]]), CHAIR, CFG)[0]
        s = safety(d, CFG.alpha_per_m)
        c = comfort(w, 0.0, CFG.beta_s_per_rad)
        o = obedience(command_orientation(0.5, w, 1.0), 0.0, CFG.gamma_per_rad)
        # Nothing on a fine grid beats it by more than dis(k)'s sampling (k step 0.02) allows.
        assert min(s, c, o) <= best + 0.03


def test_vfh_finds_the_doorway() -> None:
    # A wall 1.2 m ahead of the chair's front with a 1.2 m opening centred 0.4 m to the left.
    x = 1.2 + CHAIR.front_m
    pts = np.concatenate([_wall(x, -2.0, 0.4 - 0.6), _wall(x, 0.4 + 0.6, 2.0)])
    v = reactive_command(prepare_points(pts, CHAIR, CFG), 0.5, 0.0, CHAIR, CFG, 1.0)
    assert v.chosen_rad > 0.0  # toward the opening, left of straight ahead
    assert not v.free_mask[len(v.free_mask) // 2]  # straight ahead is blocked
    j = int(np.argmin(np.abs(v.directions_rad - v.chosen_rad)))
    assert v.free_mask[j] and v.free_m[j] >= CFG.free_distance_m
