"""The configuration of ``perception serve`` (:class:`ServeConfig`)."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator
from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.wire import (
    DEFAULT_FUTURE_TOLERANCE_S,
)

from ..pipeline import PipelineConfig
from ..tracking import TrackerConfig
from ..vision2d.quadtrack import QuadTrackerConfig
from .cluster import ClusterConfig

log = logging.getLogger(__name__)


class ServeConfig(BaseModel):
    """Configuration of the daemon (a JSON file via ``--config``, overridden by flags)."""

    model_config = ConfigDict(extra="forbid")

    robot: str = Field(default=keys.DEFAULT_ROBOT, description="Robot id in the key space.")
    model: Path | None = Field(default=None, description="2D model directory.")
    watch_model: bool = Field(
        default=True,
        description="Load a new model found in the model directory (its manifest changed) "
        "in fresh workers and switch to them when they are ready (service/daemon/swap.py).",
    )
    reload_control: bool = Field(
        default=True,
        description="Answer ReloadRequests on the control key …/perception/control/reload "
        "with the same swap as the folder watch (service/daemon/control.py; not in a cluster).",
    )
    reload_root: Path | None = Field(
        default=None,
        description="A ReloadRequest may name a model folder under this folder only (a "
        "relative name is taken inside it; symbolic links are resolved first). None: only "
        "the service's own model folder may be reloaded.",
    )
    reload_timeout_s: float = Field(
        default=180.0,
        gt=0,
        description="A new model's workers not ready this long after their start fail the "
        "swap (the old model keeps running), s; the unit's TimeoutStartSec is 180 s.",
    )
    reload_nice: int = Field(
        default=10,
        ge=0,
        le=19,
        description="Niceness of a new model's workers while they load (a swap is never urgent: "
        "the old workers serve meanwhile, and the load must not take their CPU). Recognizers "
        "go to recognizer_nice once loaded, as always.",
    )
    workers: int = Field(default=2, ge=1, le=32, description="Worker processes.")
    threads_per_worker: int = Field(
        default=2, ge=1, le=8, description="Threads inside a worker (2D ∥ 3D, objects ∥)."
    )
    max_age_ms: float = Field(
        default=500.0,
        gt=0,
        description="Frames older than this at dispatch are not processed, and results older "
        "than this when their turn to be published comes are not published (both counted in "
        "Metrics.stale), ms.",
    )
    future_tolerance_s: float = Field(
        default=DEFAULT_FUTURE_TOLERANCE_S,
        ge=0,
        description="Frames stamped more than this ahead of this host's clock are refused when "
        "they arrive (errors future_stamp), s: one frame from a wrong clock must not be "
        "published as the newest (the controller would then find every later set old).",
    )
    bad_input_log_s: float = Field(
        default=10.0,
        gt=0,
        description="Bad input is logged at most once per kind per this many seconds, with "
        "counts (a flood must not make journald rate-limit the unit and drown real errors).",
    )
    result_timeout_s: float = Field(
        default=10.0,
        gt=0,
        description="A worker silent this long on a frame is replaced, s. Time it spent waiting "
        "for a CPU does not count: a niced recognizer beside busy processes is slow, not hung "
        "(killed on wall time, it was restarted every 20 s and never finished a recognition).",
    )
    metrics_period_s: float = Field(default=1.0, gt=0, description="Metrics period, s.")
    simulate_work_ms: float = Field(
        default=0.0, ge=0, description="Extra work per frame, ms (load tests only)."
    )
    mode: Literal["auto", "tracked", "full"] = Field(
        default="auto",
        description=(
            "tracked: one worker carries recognized objects from frame to frame (optical flow) "
            "and runs the 3D stage on every frame; the others recognize the newest frame "
            "whenever they are free. full: every worker runs the whole pipeline on a frame. "
            "auto: tracked with 2 workers or more, else full."
        ),
    )
    recognition_hz: float = Field(
        default=0.0, ge=0, description="tracked mode: recognitions per second at most (0: free)."
    )
    recognizer_nice: int = Field(
        default=19,
        ge=0,
        le=19,
        description="tracked mode: niceness of recognizer processes (19: they get the CPU the "
        "per-frame path leaves; measured 0 drops at 30 Hz against 27 at niceness 5 without "
        "helpers).",
    )
    quadtrack: QuadTrackerConfig = Field(default_factory=QuadTrackerConfig)
    slot_frames: int | None = Field(
        default=None,
        ge=1,
        le=8,
        description="Frames waiting for a worker at most (latest-frame-wins beyond). Default: "
        "2 in tracked mode, which keeps a frame that arrives back to back with the previous one "
        "(delivered in the same event-loop turn, it would replace it before dispatch runs); 1 "
        "in full mode, where workers are slower than the camera anyway.",
    )
    locate_helpers: int = Field(
        default=2,
        ge=0,
        le=8,
        description="tracked mode: helper processes of the tracking worker that run the 3D "
        "stage of its objects, so that tracking frame N+1 overlaps the 3D stage of frame N and "
        "objects overlap each other (the 3D stage holds the GIL: threads do not overlap it). "
        "0: the tracking worker runs the 3D stage itself.",
    )
    track_in_flight: int = Field(
        default=6,
        ge=1,
        le=12,
        description="tracked mode: frames the tracking worker may hold at once (with helpers): "
        "a stall of the 3D stage then delays the next frames instead of dropping them (60 s "
        "at 30 Hz with 10 classes, measured: 1 drop with 3, 0 or 1 with 4, 0 with 6).",
    )
    pipeline: PipelineConfig = Field(default_factory=PipelineConfig)
    tracker: TrackerConfig = Field(default_factory=TrackerConfig)
    cluster: ClusterConfig = Field(
        default_factory=ClusterConfig,
        description="Scale-out: share the camera's frames with other members "
        "(service/daemon/cluster.py).",
    )

    @property
    def effective_mode(self) -> Literal["tracked", "full"]:
        """The mode that runs (``auto`` resolved)."""
        if self.mode == "auto":
            return "tracked" if self.workers >= 2 else "full"
        return self.mode

    @model_validator(mode="after")
    def _tracked_needs_two(self) -> ServeConfig:
        if self.mode == "tracked" and self.workers < 2:
            raise ValueError(
                "mode 'tracked' needs workers >= 2 (one tracks, the others recognize); "
                "use mode 'full' for a single worker"
            )
        return self

    @classmethod
    def load(cls, path: Path | None) -> ServeConfig:
        """Read a JSON config file (or the defaults)."""
        if path is None:
            return cls()
        try:
            return cls.model_validate(json.loads(Path(path).read_text()))
        except (OSError, json.JSONDecodeError) as exc:
            raise SystemExit(f"perception serve: cannot read config {path}: {exc}") from None
        except ValidationError as exc:
            raise SystemExit(f"perception serve: invalid config {path}: {exc}") from None
