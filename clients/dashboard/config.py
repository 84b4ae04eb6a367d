"""DashboardConfig: every setting of the dashboard, validated at start."""

from __future__ import annotations

from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from clients.dashboard.errors import ConfigError
from schemas import keys


class DashboardConfig(BaseModel):
    """Settings of ``perception dashboard``; loadable from a JSON file, overridable by flags."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    host: str = Field(default="127.0.0.1", description="HTTP bind address.")
    port: int = Field(default=8080, ge=0, le=65535, description="HTTP port (0 = any free one).")
    robot: str = Field(default=keys.DEFAULT_ROBOT, description="Robot id of the key expressions.")
    update_hz: float = Field(
        default=20.0, gt=0, le=60, description="State pushes per second to each page."
    )
    history_len: int = Field(
        default=300, ge=10, le=10_000, description="Metric points kept per component."
    )
    max_components: int = Field(
        default=32, ge=1, le=1024, description="Components tracked at most (liveliness/metrics)."
    )
    max_stages: int = Field(default=16, ge=1, le=64, description="Stage names kept per component.")
    max_clients: int = Field(default=8, ge=1, le=256, description="Concurrent event streams.")
    jpeg_quality: int = Field(default=80, ge=10, le=100, description="JPEG quality, 10..100.")
    depth_max_m: float = Field(
        default=6.0, gt=0, le=20, description="Depth at the far end of the colour map, metres."
    )
    metrics_fresh_s: float = Field(
        default=3.0, gt=0, description="Metrics younger than this count as fresh, seconds."
    )
    metrics_dead_s: float = Field(
        default=10.0, gt=0, description="Metrics older than this mean the component is gone, s."
    )
    aliases: dict[str, str] = Field(
        default_factory=lambda: {"serve": "perception"},
        description="Liveliness token name -> metrics component name, where they differ.",
    )

    @field_validator("robot")
    @classmethod
    def _robot(cls, v: str) -> str:
        keys.robot_prefix(v)  # raises ValueError naming the bad id
        return v

    @property
    def frame_interval_s(self) -> float:
        """Seconds between two state pushes."""
        return 1.0 / self.update_hz

    @classmethod
    def load(cls, path: Path | None = None, **overrides: object) -> DashboardConfig:
        """A config from a JSON file (or the defaults), then the given overrides.

        Raises:
            ConfigError: the file is missing or a value is invalid.
        """
        data: dict[str, object] = {}
        if path is not None:
            if not path.exists():
                raise ConfigError(f"dashboard config {path} does not exist")
            try:
                data = cls.model_validate_json(path.read_text()).model_dump()
            except ValidationError as exc:
                raise ConfigError(f"dashboard config {path}: {exc}") from None
        data.update({k: v for k, v in overrides.items() if v is not None})
        try:
            return cls.model_validate(data)
        except ValidationError as exc:
            raise ConfigError(f"dashboard config: {exc}") from None
