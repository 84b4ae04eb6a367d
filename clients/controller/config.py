"""Typed configuration of the controller: chair geometry, limits, shared control, behaviours."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator
from wheelchair_perception.schemas.chair import ChairConfig

from .errors import ConfigError


class _Config(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class SharedControlConfig(_Config):
    """Reactive control (VFH-style) and the minimax weight of thesis §2.2.1."""

    alpha_per_m: float = Field(
        default=0.8, gt=0, description="Safety = 1 - exp(-alpha * dis); dis in metres."
    )
    beta_s_per_rad: float = Field(
        default=0.8, gt=0, description="Comfort = exp(-beta * |omega - omega0|); omega in rad/s."
    )
    gamma_per_rad: float = Field(
        default=0.7, gt=0, description="Obedience = exp(-gamma * |xi - xi*|); xi in radians."
    )
    heading_horizon_s: float = Field(
        default=1.0,
        gt=0,
        description="T: a command (v, omega) points at atan2(omega*T, v) (xi, and VFH's goal).",
    )
    path_length_m: float = Field(
        default=3.0, gt=0, description="Longest path checked ahead (dis saturates here), metres."
    )
    path_step_m: float = Field(default=0.05, gt=0, description="Path sampling step, metres.")
    rotation_radius_m: float = Field(
        default=0.5,
        gt=0,
        description="Converts turning into path length: 1 rad of turning = this many metres.",
    )
    sector_deg: float = Field(default=5.0, gt=0, le=30, description="Histogram sector, degrees.")
    window_deg: float = Field(
        default=90.0, gt=0, le=180, description="Sectors searched: +-window around the heading."
    )
    free_distance_m: float = Field(
        default=1.5, gt=0, description="A sector is free when its path is clear this far, m."
    )
    view_half_angle_deg: float | None = Field(
        default=None,
        gt=0,
        description="Cap sectors outside this half field of view (28.5 for the 57° camera) at "
        "unseen_free_m; None: no cap (tried: it kept VFH out of unseen corridors but also "
        "turned it away from targets it could not see, a net loss).",
    )
    unseen_free_m: float = Field(
        default=1.0,
        gt=0,
        description="VFH counts a sector outside the view as clear at most this far, metres.",
    )
    valley_margin_sectors: int = Field(
        default=2, ge=0, description="Keep this many sectors away from a valley's edge."
    )
    lateral_margin_m: float = Field(
        default=0.03, ge=0, description="Footprint inflation on the sides for path checks, m."
    )
    front_margin_m: float = Field(
        default=0.08, ge=0, description="Footprint inflation ahead / behind for path checks, m."
    )
    min_height_m: float = Field(
        default=0.05, description="Obstacle points above the floor by more than this count, m."
    )
    max_height_m: float = Field(
        default=1.05, description="... and below this (the chair height), metres."
    )
    range_m: float = Field(default=3.8, gt=0, description="Points farther than this are ignored.")
    max_points: int = Field(
        default=320, ge=1, description="At most this many points, the nearest (bounds the tick)."
    )
    voxel_m: float = Field(
        default=0.05, gt=0, description="Points are thinned to one per floor cell this wide, m."
    )
    grid_points: int = Field(
        default=11, ge=3, description="Rough search: k on this many evenly spaced values."
    )
    golden_tol: float = Field(default=5e-3, gt=0, description="Golden-section tolerance on k.")
    dis_subdivisions: int = Field(
        default=5, ge=1, description="dis(k) is computed on a grid this much finer than the rough."
    )
    min_geometry_speed_mps: float = Field(
        default=0.2,
        gt=0,
        description="VFH's arcs are drawn as if moving at least this fast (their curvature).",
    )


class BehaviourConfig(_Config):
    """Intention estimation and the target behaviours (thesis §6.6, Fig 6.18)."""

    intent_angle_deg: float = Field(
        default=20.0, ge=0, le=90, description="Joystick direction within this of the target."
    )
    intent_dwell_s: float = Field(
        default=1.0, ge=0, description="... for this long (evidence decays twice as fast)."
    )
    intent_range_m: float = Field(default=4.5, gt=0, description="Targets beyond are ignored.")
    intent_min_speed_mps: float = Field(
        default=0.05, ge=0, description="The user must push forward at least this much."
    )
    intent_horizon_s: float = Field(
        default=0.7,
        gt=0,
        description="Joystick direction = yaw + omega_user * this (clipped to 90°), seconds.",
    )
    cancel_omega_radps: float = Field(
        default=0.75, gt=0, description="Turning against the plan harder than this cancels."
    )
    cancel_reverse_mps: float = Field(
        default=0.10, gt=0, description="Pulling back faster than this cancels."
    )
    cancel_time_s: float = Field(default=0.4, ge=0, description="... held this long, seconds.")
    release_time_s: float = Field(
        default=2.0, ge=0, description="Joystick released this long ends the behaviour, s."
    )
    cooldown_s: float = Field(
        default=4.0, ge=0, description="A cancelled target is not offered again for this long."
    )
    target_memory_s: float = Field(
        default=20.0, gt=0, description="A target not seen for this long is forgotten, s."
    )
    outline_min_sightings: int = Field(
        default=5,
        ge=1,
        description="A target's box outline is an obstacle once it was seen this often (or "
        "while its behaviour is active): a false target seen once or twice must not block.",
    )
    fusion_time_constant_s: float = Field(
        default=8.0, gt=0, description="Old sightings of a target fade with this time constant."
    )
    sigma_base_m: float = Field(
        default=0.02, gt=0, description="Assumed detection noise at 0 m (fusion weights), m."
    )
    sigma_per_m: float = Field(
        default=0.01, ge=0, description="... growing by this per metre of distance."
    )
    cruise_speed_mps: float = Field(default=0.5, gt=0, description="Approach speed, m/s.")
    pass_speed_mps: float = Field(default=0.35, gt=0, description="Speed through a door, m/s.")
    final_speed_mps: float = Field(
        default=0.15, gt=0, description="Speed for the last part of a docking / parking, m/s."
    )
    slow_zone_m: float = Field(
        default=0.5, gt=0, description="Slow down over the last this many metres, m."
    )
    door_approach_m: float = Field(
        default=2.4, gt=0, description="Approach pose: axle this far before the door plane, m."
    )
    door_exit_m: float = Field(
        default=0.25, ge=0, description="Done when the rear edge is this far past the door, m."
    )
    door_clearance_m: float = Field(
        default=0.01, ge=0, description="Least side clearance the door gate accepts, metres."
    )
    dock_insert_m: float = Field(
        default=0.30, ge=0, description="Docked: chair front this far under the desk edge, m."
    )
    dock_lane_m: float = Field(
        default=1.5, gt=0, description="Straight final lane before the docking pose, metres."
    )
    bed_lane_m: float = Field(
        default=2.0, gt=0, description="Straight final lane before the parking pose, metres."
    )
    goal_tolerance_m: float = Field(
        default=0.005, gt=0, description="Docking / parking done within this distance, m."
    )
    goal_tolerance_deg: float = Field(
        default=1.5, gt=0, description="... and this heading error, degrees."
    )
    align_tolerance_deg: float = Field(
        default=4.0, gt=0, description="Approach pose reached: turn on the spot to within this."
    )
    k_turn: float = Field(default=1.5, gt=0, description="Turn on the spot: gain, 1/s.")
    reverse_angle_deg: float = Field(
        default=120.0, ge=90, le=180, description="Approach pose behind by more: back up to it."
    )
    reverse_speed_mps: float = Field(default=0.2, gt=0, description="Backing-up speed, m/s.")
    switch_distance_m: float = Field(
        default=0.12, gt=0, description="Approach pose reached: switch to the lane within this."
    )
    k_rho: float = Field(default=3.0, gt=0, description="Pose controller gain on distance.")
    k_alpha: float = Field(default=8.0, gt=0, description="Pose controller gain on bearing.")
    k_beta: float = Field(default=-2.0, lt=0, description="Pose controller gain on goal heading.")
    k_lateral: float = Field(
        default=36.0, gt=0, description="Lane: gain on lateral error per metre driven, 1/m²."
    )
    k_heading: float = Field(
        default=12.0, gt=0, description="Lane: gain on heading error per metre driven, 1/m."
    )
    max_retries: int = Field(default=2, ge=0, description="Back-up-and-retry attempts at a door.")
    blocked_s: float = Field(
        default=4.0,
        gt=0,
        description="The plan drives but the chair has not moved this long: give up.",
    )

    @model_validator(mode="after")
    def _check(self) -> BehaviourConfig:
        # Strong stability of the polar pose controller (Siegwart et al., §3.6.2.4).
        if self.k_alpha - self.k_rho <= 0:
            raise ValueError(f"k_alpha={self.k_alpha} must exceed k_rho={self.k_rho}")
        if self.k_alpha + 5.0 / 3.0 * self.k_beta - 2.0 / 3.141592653589793 * self.k_rho <= 0:
            raise ValueError("k_alpha + 5/3 k_beta - 2/pi k_rho must be > 0 (strong stability)")
        return self


def _behaviour_shared() -> SharedControlConfig:
    # While a behaviour drives, the plan is the "user": obey it much more, and check the path
    # with a thinner inflation (the plan is already centred with cm accuracy).
    return SharedControlConfig(
        gamma_per_rad=4.0, alpha_per_m=3.0, lateral_margin_m=0.01, front_margin_m=0.03
    )


class ControllerConfig(_Config):
    """Everything the controller needs, validated at start."""

    rate_hz: float = Field(default=20.0, ge=20.0, le=200.0, description="Control loop rate, Hz.")
    max_speed_mps: float = Field(default=0.8, gt=0, le=3, description="Forward speed limit.")
    max_reverse_mps: float = Field(default=0.3, ge=0, le=3, description="Reverse speed limit.")
    max_omega_radps: float = Field(default=1.0, gt=0, le=6, description="Turn rate limit.")
    max_accel_mps2: float = Field(default=0.6, gt=0, description="Speed-up limit, m/s².")
    max_decel_mps2: float = Field(default=1.2, gt=0, description="Braking limit, m/s².")
    max_alpha_radps2: float = Field(default=2.5, gt=0, description="Turn-rate change, rad/s².")
    user_timeout_s: float = Field(default=0.5, gt=0, description="Older joystick input: stop.")
    detections_timeout_s: float = Field(
        default=0.5, gt=0, description="Older detections: stop (the perception stream is dead)."
    )
    odom_timeout_s: float = Field(
        default=0.5, gt=0, description="Older odometry (once seen): stop, seconds."
    )
    obstacles_timeout_s: float = Field(
        default=0.5, gt=0, description="Older obstacle points (once seen): stop, seconds."
    )
    future_tolerance_s: float = Field(
        default=0.2,
        ge=0,
        description="Messages stamped further ahead of this host's clock are refused (skew), s.",
    )
    odom_max_abs_m: float = Field(
        default=1.0e5, gt=0, description="Odometry positions beyond this are refused, metres."
    )
    odom_max_speed_mps: float = Field(
        default=5.0, gt=0, description="Odometry speeds (reported or implied) beyond: refused."
    )
    odom_max_omega_radps: float = Field(
        default=10.0, gt=0, description="Odometry turn rates beyond this are refused, rad/s."
    )
    odom_jump_margin_m: float = Field(
        default=0.3,
        ge=0,
        description="Odometry may move this much more than its speed limit allows between two "
        "messages (jitter); a larger jump is refused, metres (radians for yaw).",
    )
    odom_reset_after: int = Field(
        default=10,
        ge=2,
        description="This many consecutive odometry messages consistent with each other but not "
        "with the last accepted pose are taken as a re-zeroed odometry (remembered obstacles "
        "and targets are dropped).",
    )
    obstacle_memory_s: float = Field(
        default=15.0, ge=0, description="Obstacle points are remembered (odom frame) this long."
    )
    obstacle_keep_near_m: float = Field(
        default=1.5,
        ge=0,
        description="... and longer while they are within this of the chair and out of the "
        "camera's view (they cannot be seen again: turning on the spot after a long stop "
        "would sweep into them), metres; 0: off.",
    )
    camera_x_m: float = Field(
        default=0.45, description="Depth camera ahead of the rotation centre, metres."
    )
    camera_hfov_deg: float = Field(
        default=57.0, gt=0, le=180, description="Depth camera's horizontal field of view, °."
    )
    camera_min_range_m: float = Field(
        default=0.5, ge=0, description="Depth camera's nearest reading, metres."
    )
    obstacles_from_boxes: bool = Field(
        default=True, description="Also treat detected 3D boxes as obstacles (door: its jambs)."
    )
    recognition: bool = Field(
        default=True, description="Use recognized targets (False: plain shared control)."
    )
    stop_margin_m: float = Field(
        default=0.05, ge=0, description="The speed governor stops this short of an obstacle."
    )
    behaviour_stop_margin_m: float = Field(
        default=0.02,
        ge=0,
        description="... while a behaviour drives (docking ends 10 cm from the desk's edge), m.",
    )
    chair: ChairConfig = Field(default_factory=ChairConfig)
    shared: SharedControlConfig = Field(default_factory=SharedControlConfig)
    behaviour_shared: SharedControlConfig = Field(default_factory=_behaviour_shared)
    behaviour: BehaviourConfig = Field(default_factory=BehaviourConfig)

    @property
    def dt_s(self) -> float:
        """Control period, seconds."""
        return 1.0 / self.rate_hz

    @classmethod
    def load(cls, path: Path | None = None, overrides: dict[str, Any] | None = None) -> Any:
        """Load a JSON file (optional), apply dotted overrides, validate.

        Args:
            path: a JSON file with any subset of the fields (nested sections as objects).
            overrides: ``{"max_speed_mps": 0.5, "shared.alpha_per_m": 2.0}``.

        Returns:
            The validated ControllerConfig.

        Raises:
            ConfigError: unreadable file or invalid value (the message names the field).
        """
        data: dict[str, Any] = {}
        if path is not None:
            try:
                data = json.loads(Path(path).read_text())
            except (OSError, json.JSONDecodeError) as exc:
                raise ConfigError(f"controller config {path}: {exc}") from None
            if not isinstance(data, dict):
                raise ConfigError(f"controller config {path}: expected a JSON object")
        for dotted, value in (overrides or {}).items():
            node = data
            parts = dotted.split(".")
            for p in parts[:-1]:
                node = node.setdefault(p, {})
            node[parts[-1]] = value
        try:
            return cls.model_validate(data)
        except ValidationError as exc:
            err = exc.errors()[0]
            loc = ".".join(str(p) for p in err.get("loc", ()))
            raise ConfigError(f"controller config {loc or '?'}: {err.get('msg')}") from None
