"""Safety layer: stale inputs stop the chair, limits hold, non-finite inputs are refused."""

from __future__ import annotations

import math

import numpy as np
import pytest
from wheelchair_perception.clients.controller.config import (
    ChairConfig,
    ControllerConfig,
    SharedControlConfig,
)
from wheelchair_perception.clients.controller.errors import ConfigError
from wheelchair_perception.clients.controller.safety import (
    RateLimiter,
    speed_governor,
    stopping_speed,
)
from wheelchair_perception.schemas.control import ControlMode, UserCommand

from .conftest import Feeder


def test_fresh_inputs_drive(feeder: Feeder) -> None:
    out = None
    for _ in range(40):
        out = feeder.tick(v=0.5)
    assert out is not None
    assert out.command.v_mps == pytest.approx(0.5, abs=1e-6)
    assert out.command.mode == ControlMode.SHARED
    assert out.status.stale_inputs == []


@pytest.mark.parametrize("missing", ["user", "dets", "odom"])
def test_stale_input_stops_the_chair(feeder: Feeder, missing: str) -> None:
    for _ in range(40):
        feeder.tick(v=0.5)
    out = None
    # 0.5 s timeout at 20 Hz: still driving at first, stopped once the input is older.
    for i in range(15):
        out = feeder.tick(
            v=0.5, user=missing != "user", dets=missing != "dets", odom=missing != "odom"
        )
        if i < 8:
            assert out.command.v_mps > 0.0
    assert out is not None
    assert out.command.v_mps == 0.0 and out.command.omega_radps == 0.0
    assert out.command.mode == ControlMode.STOP
    name = {"user": "user", "dets": "detections", "odom": "odom"}[missing]
    assert name in out.status.stale_inputs
    assert "stopped" in out.status.message


def test_never_received_detections_mean_stop() -> None:
    f = Feeder()
    out = f.tick(v=0.5, dets=False)
    assert out.command.v_mps == 0.0
    assert "detections" in out.status.stale_inputs


def test_future_stamps_are_not_trusted(feeder: Feeder) -> None:
    for _ in range(5):
        feeder.tick(v=0.5)
    c = feeder.ctrl
    c.on_user(UserCommand(stamp_ns=feeder.t_ns + 10_000_000_000, v_mps=0.5, omega_radps=0.0))
    out = c.step(feeder.t_ns)
    assert out.command.v_mps == 0.0
    assert "user" in out.status.stale_inputs


def test_non_finite_user_input_is_rejected(feeder: Feeder) -> None:
    for _ in range(10):
        feeder.tick(v=0.3)
    bad = UserCommand.model_construct(
        stamp_ns=feeder.t_ns + 1, v_mps=math.nan, omega_radps=0.0, robot="jiaolong"
    )
    feeder.ctrl.on_user(bad)
    assert feeder.ctrl.rejected["user"] == 1
    assert feeder.ctrl.user is not None and math.isfinite(feeder.ctrl.user.v_mps)
    inf = UserCommand.model_construct(
        stamp_ns=feeder.t_ns + 1, v_mps=0.1, omega_radps=math.inf, robot="jiaolong"
    )
    feeder.ctrl.on_user(inf)
    assert feeder.ctrl.rejected["user"] == 2
    feeder.ctrl.on_obstacles(np.array([[1.0, math.nan, 0.5], [2.0, 0.0, 0.5]]), feeder.t_ns)
    assert feeder.ctrl.obstacle_points(feeder.t_ns, feeder.ctrl.pose).shape == (1, 3)


def test_speed_and_acceleration_limits() -> None:
    cfg = ControllerConfig(
        max_speed_mps=0.6, max_omega_radps=0.8, max_accel_mps2=0.5, max_alpha_radps2=2.0
    )
    f = Feeder(cfg)
    vs, ws = [], []
    for i in range(80):
        out = f.tick(v=2.5 if i < 60 else -2.5, omega=5.0 if i % 20 < 10 else -5.0)
        vs.append(out.command.v_mps)
        ws.append(out.command.omega_radps)
    v, w = np.array(vs), np.array(ws)
    dt = cfg.dt_s
    assert v.max() <= 0.6 + 1e-9 and v.min() >= -cfg.max_reverse_mps - 1e-9
    assert np.abs(w).max() <= 0.8 + 1e-9
    dv = np.diff(v)
    up = dv[(np.abs(v[1:]) > np.abs(v[:-1]))]
    assert np.all(np.abs(up) <= cfg.max_accel_mps2 * dt + 1e-9)
    assert np.all(np.abs(dv) <= cfg.max_decel_mps2 * dt + 1e-9)
    assert np.all(np.abs(np.diff(w)) <= cfg.max_alpha_radps2 * dt + 1e-9)
    assert v[-1] < 0  # reversed after braking through zero


def test_rate_limiter_brakes_before_reversing() -> None:
    r = RateLimiter(0.5, 1.0, 2.0, v=0.3)
    seq = [r.limit(-0.3, 0.0, 0.1)[0] for _ in range(8)]
    assert seq[0] == pytest.approx(0.2)
    assert seq[2] == pytest.approx(0.0)
    assert seq[3] == pytest.approx(-0.05)
    assert min(seq) >= -0.3


def test_governor_stops_short_of_a_wall() -> None:
    chair, cfg = ChairConfig(), SharedControlConfig()
    ys = np.arange(-1.0, 1.0, 0.03)
    wall = np.stack([np.full_like(ys, chair.front_m + 0.3), ys, np.zeros_like(ys)], 1)
    g = speed_governor(
        wall, 0.8, 0.0, chair, cfg, decel_mps2=1.0, reaction_s=0.05, stop_margin_m=0.05
    )
    assert g.limited
    free = 0.3 - cfg.front_margin_m
    assert g.v_mps == pytest.approx(stopping_speed(free - 0.05, 1.0, 0.05), rel=1e-6)
    touching = speed_governor(wall - [0.28, 0, 0], 0.3, 0.0, chair, cfg, 1.0, 0.05, 0.05)
    assert touching.v_mps == 0.0
    free_road = speed_governor(np.zeros((0, 3)), 0.8, 0.2, chair, cfg, 1.0, 0.05, 0.05)
    assert not free_road.limited and free_road.v_mps == 0.8


def test_stopping_speed_is_consistent() -> None:
    v = stopping_speed(0.5, 1.2, 0.05)
    assert v * 0.05 + v * v / (2 * 1.2) == pytest.approx(0.5)
    assert stopping_speed(-1.0, 1.2, 0.05) == 0.0


def test_config_validation_and_overrides(tmp_path) -> None:
    p = tmp_path / "c.json"
    p.write_text('{"max_speed_mps": 0.5, "shared": {"alpha_per_m": 2.0}}')
    cfg = ControllerConfig.load(p, {"behaviour.intent_dwell_s": 0.5})
    assert cfg.max_speed_mps == 0.5 and cfg.shared.alpha_per_m == 2.0
    assert cfg.behaviour.intent_dwell_s == 0.5
    with pytest.raises(ConfigError, match="rate_hz"):
        ControllerConfig.load(None, {"rate_hz": 10})
    with pytest.raises(ConfigError, match="max_speed_mps"):
        ControllerConfig.load(None, {"max_speed_mps": math.nan})
    with pytest.raises(ConfigError, match="strong stability"):
        ControllerConfig.load(None, {"behaviour.k_beta": -20.0})
