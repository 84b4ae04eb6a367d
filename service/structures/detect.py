"""The structure detectors' entry point: one prepared frame in, geometric Detections out."""

from __future__ import annotations

from typing import TYPE_CHECKING

from pydantic import BaseModel, ConfigDict
from wheelchair_perception.schemas.chair import ChairConfig
from wheelchair_perception.schemas.detections import Detection

if TYPE_CHECKING:
    from ..vision3d.locate import PreparedFrame


class StructuresConfig(BaseModel):
    """How doorways, desks and beds are found (work in progress: the detectors land next)."""

    model_config = ConfigDict(extra="forbid", frozen=True)


def detect_structures(
    prepared: PreparedFrame,
    *,
    config: StructuresConfig | None = None,
    chair: ChairConfig | None = None,
    timings: dict[str, float] | None = None,
) -> list[Detection]:
    """Doorways, desks and beds in one frame, from its depth and floor alone.

    Args:
        prepared: the frame's 3D preparation (`service.vision3d.locate.prepare_frame`): depth
            in metres and the level frame (from the mount, else a floor fit).
        config: detector options.
        chair: the chair the affordances are judged for.
        timings: if given, per-detector milliseconds are added ("structures.<stage>").

    Returns:
        One Detection per structure found, label 'door', 'desk' or 'bed', source 'geometry',
        with its box and its `door` / `desk` / `bed` affordance.
    """
    return []
