"""The wheelchair's geometry and its user's needs: one model for vision3d and the controller."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, model_validator


class ChairConfig(BaseModel):
    """The chair's footprint and its user's needs (JiaoLong: 1.10 x 0.90 x 1.05 m).

    The base frame's origin is the rotation centre: the midpoint of the driven rear axle.
    All lengths are metres.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    width_m: float = Field(default=0.90, gt=0, description="Footprint width, metres.")
    length_m: float = Field(default=1.10, gt=0, description="Footprint length, metres.")
    rear_overhang_m: float = Field(
        default=0.30, ge=0, description="Rear edge behind the axle (the base origin), metres."
    )
    height_m: float = Field(default=1.05, gt=0, description="Chair height, metres.")
    knee_height_m: float = Field(
        default=0.65, gt=0, description="Clear height the user's knees need under a desk, m."
    )
    knee_depth_m: float = Field(
        default=0.40,
        ge=0,
        description="How far the low front part (feet, knees) reaches ahead of the armrests, m.",
    )
    side_margin_m: float = Field(
        default=0.05, ge=0, description="Clearance wanted on each side (doors, desks), metres."
    )
    front_margin_m: float = Field(
        default=0.05, ge=0, description="Clearance wanted in front when docking, metres."
    )

    @property
    def front_m(self) -> float:
        """Front edge ahead of the axle, metres."""
        return self.length_m - self.rear_overhang_m

    @property
    def centre_offset_m(self) -> float:
        """Footprint centre ahead of the axle, metres."""
        return self.length_m / 2.0 - self.rear_overhang_m

    @property
    def required_width_m(self) -> float:
        """Chair width plus both side margins, metres."""
        return self.width_m + 2.0 * self.side_margin_m

    @model_validator(mode="after")
    def _check(self) -> ChairConfig:
        if self.rear_overhang_m >= self.length_m:
            raise ValueError(
                f"rear_overhang_m={self.rear_overhang_m} must be below length_m={self.length_m}"
            )
        if self.knee_depth_m >= self.length_m:
            raise ValueError(f"knee_depth_m={self.knee_depth_m} must be below length_m")
        return self
