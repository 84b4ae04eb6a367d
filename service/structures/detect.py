"""The structure detectors' entry point: one prepared frame in, geometric Detections out."""

from __future__ import annotations

import logging
import math
import time
from typing import TYPE_CHECKING, Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from wheelchair_perception.schemas.chair import ChairConfig
from wheelchair_perception.schemas.detections import DeskInfo, Detection, DoorInfo

from ..vision3d.affordances import AffordanceConfig, BoxAxes, bed_sides, pose_on_floor
from ..vision3d.boxes import box_from_rectangle
from ..vision3d.geometry import BoxEstimate
from ..vision3d.transforms import LevelFrame, project
from .beds import Bed, BedConfig, find_beds
from .cloud import LevelCloud
from .desks import Desk, DeskConfig, find_desks
from .doorway_config import DoorwayConfig
from .doorways import Doorway, find_doorways
from .stages import NO_CLOCK, StageClock

if TYPE_CHECKING:
    from ..vision3d.locate import PreparedFrame

log = logging.getLogger(__name__)


class StructuresConfig(BaseModel):
    """How doorways, desks and beds are found from the depth alone."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    doorways: DoorwayConfig | None = Field(
        default_factory=DoorwayConfig, description="Doorway detector options; None: off."
    )
    desks: DeskConfig | None = Field(
        default_factory=DeskConfig, description="Desk detector options; None: off."
    )
    beds: BedConfig | None = Field(
        default_factory=BedConfig, description="Bed detector options; None: off."
    )
    row_step_px: int = Field(default=2, ge=1, le=8, description="Row stride of the sample.")
    col_step_px: int = Field(default=4, ge=1, le=8, description="Column stride of the sample.")
    max_depth_m: float = Field(
        default=6.0, gt=0, description="Readings beyond this are not used (too noisy), metres."
    )
    wall_thickness_m: float = Field(
        default=0.14, gt=0, description="A doorway's box depth (wall and frame), metres."
    )
    head_thickness_m: float = Field(
        default=0.05, ge=0, description="A doorway's head above the opening, metres."
    )
    unseen_door_height_m: float = Field(
        default=2.0, gt=0, description="A doorway's height when its head is out of view, m."
    )
    affordances: AffordanceConfig = Field(default_factory=AffordanceConfig)


def detect_structures(
    prepared: PreparedFrame,
    *,
    config: StructuresConfig | None = None,
    chair: ChairConfig | None = None,
    timings: dict[str, float] | None = None,
    clock: StageClock | None = None,
) -> list[Detection]:
    """Doorways, desks and beds in one frame, from its depth and floor alone.

    Never raises on a frame: a detector that fails is logged and contributes nothing.

    Args:
        prepared: the frame's 3D preparation (`service.vision3d.locate.prepare_frame`): depth
            in metres and the level frame (from the mount, else a floor fit).
        config: detector options.
        chair: the chair the affordances are judged for.
        timings: if given, per-detector milliseconds are added ("structures.<stage>").
        clock: if given, each stage's thread CPU time is added to it (`stages.STAGES`: the
            cloud, wall fits, doorway search, closed-door profiles, desks, horizontal
            surfaces, beds; each exclusive of the stages inside it).

    Returns:
        One Detection per structure found, label 'door', 'desk' or 'bed', source 'geometry',
        with its box and its `door` / `desk` / `bed` affordance. Nothing without a floor.
    """
    cfg = config or StructuresConfig()
    ch = chair or ChairConfig()
    clk = clock or NO_CLOCK
    stage: dict[str, float] = {}
    t = time.perf_counter()
    with clk.stage("cloud"):
        cloud = LevelCloud.from_depth(
            prepared.depth_m,
            prepared.intrinsics,
            prepared.level,
            row_step=cfg.row_step_px,
            col_step=cfg.col_step_px,
            max_depth_m=cfg.max_depth_m,
        )
        if cloud is not None:
            cloud.flat()  # shared by the detectors: counted once, here
    stage["cloud"] = (time.perf_counter() - t) * 1e3
    out: list[Detection] = []
    if cloud is not None:
        for name, run in (("doorways", _doors), ("desks", _desks), ("beds", _beds)):
            if getattr(cfg, name) is None:
                continue
            t = time.perf_counter()
            try:
                with clk.stage(name):
                    out += run(cloud, prepared, cfg, ch, clk)
            except Exception as exc:  # one detector's bug must not cost the frame
                log.warning("event=structure_failed detector=%s error=%r", name, exc)
            stage[name] = (time.perf_counter() - t) * 1e3
    if timings is not None:
        for k, v in stage.items():
            timings[f"structures.{k}"] = timings.get(f"structures.{k}", 0.0) + v
    return out


def _detection(
    label: str, score: float, box: BoxEstimate, prepared: PreparedFrame, n_points: int
) -> dict[str, Any]:
    """The Detection fields of a measured box (its image quad bounds the box's projection)."""
    assert box.center_cam is not None and box.corners_cam is not None
    fields: dict[str, Any] = {
        "label": label,
        "score": float(min(1.0, max(0.0, score))),
        "source": "geometry",
        "corners_px": _quad_px(box.corners_cam, prepared),
        "center_m": tuple(float(x) for x in box.center_cam),
        "size_m": tuple(float(x) for x in box.size_lwh_m),
        "yaw_deg": float(box.yaw_deg),
        "distance_m": float(box.distance_m),
        "corners_m": [tuple(float(x) for x in c) for c in box.corners_cam],
        "n_points": int(n_points),
        "uncertainty_m": float(box.uncertainty_m),
    }
    if box.center_base is not None:
        fields["base_position_m"] = tuple(float(x) for x in box.center_base)
        fields["base_yaw_deg"] = box.base_yaw_deg
    return fields


def _quad_px(corners_cam: np.ndarray, prepared: PreparedFrame) -> list[tuple[float, float]]:
    """The image rectangle (TL, TR, BR, BL) bounding a box's projection, clipped to the image."""
    intr = prepared.intrinsics
    ahead = corners_cam[corners_cam[:, 2] > 0.1]
    if ahead.shape[0] == 0:
        return [(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)]
    uv = project(ahead, intr)
    u0, v0 = np.clip(uv.min(axis=0), 0, [intr.width - 1, intr.height - 1])
    u1, v1 = np.clip(uv.max(axis=0), 0, [intr.width - 1, intr.height - 1])
    u1, v1 = max(u1, u0 + 1.0), max(v1, v0 + 1.0)
    return [
        (float(u0), float(v0)),
        (float(u1), float(v0)),
        (float(u1), float(v1)),
        (float(u0), float(v1)),
    ]


def _level_y(level: LevelFrame, height_m: float) -> float:
    assert level.floor_y_m is not None
    return level.floor_y_m - height_m


def _doors(
    cloud: LevelCloud,
    prepared: PreparedFrame,
    cfg: StructuresConfig,
    chair: ChairConfig,
    clock: StageClock,
) -> list[Detection]:
    assert cfg.doorways is not None
    out = []
    for door in find_doorways(cloud, cfg.doorways, clock=clock):
        out.append(Detection(**_door_fields(door, prepared, cfg, chair)))
    return out


def _door_fields(
    door: Doorway, prepared: PreparedFrame, cfg: StructuresConfig, chair: ChairConfig
) -> dict[str, Any]:
    w = door.wall
    a, b = door.jambs_t
    jamb = cfg.affordances.jamb_width_m
    centre = w.origin_xz + 0.5 * (a + b) * w.along - 0.5 * cfg.wall_thickness_m * w.normal
    height = door.head_m if door.head_m is not None else cfg.unseen_door_height_m
    box = box_from_rectangle(
        centre,
        w.yaw_deg,
        (b - a) + 2 * jamb,
        cfg.wall_thickness_m,
        _level_y(prepared.level, height + cfg.head_thickness_m),
        _level_y(prepared.level, 0.0),
        level=prepared.level,
    )
    clear = door.clear_width_m
    required = chair.required_width_m
    reason = None
    if door.state == "closed":
        reason = "closed"
    elif door.blocked and clear < required:
        reason = "blocked"
    elif clear < required:
        reason = "too_narrow"
    elif door.head_m is not None and door.head_m < chair.height_m:
        reason = "too_low"
    c0, c1 = door.clear_t
    mid = w.origin_xz + 0.5 * (c0 + c1) * w.along
    floor_y = prepared.level.floor_y_m
    assert floor_y is not None
    approach = pose_on_floor(
        prepared.level, floor_y, mid + cfg.affordances.door_approach_m * w.normal, -w.normal
    )
    score = 0.5 + 0.5 * min(1.0, door.see_through_m / max(0.3, door.width_m))
    fields = _detection(
        "door",
        score if door.leaf_angle_deg is None else max(score, 0.8),
        box,
        prepared,
        door.floor_through,
    )
    fields["door"] = DoorInfo(
        opening_width_m=float(clear),
        required_width_m=float(required),
        closed=door.state == "closed",
        passable=reason is None and door.state != "closed",
        approach=approach,
        state=door.state,  # type: ignore[arg-type]
        opening_height_m=door.head_m,
        reason=reason,
    )
    return fields


def _desks(
    cloud: LevelCloud,
    prepared: PreparedFrame,
    cfg: StructuresConfig,
    chair: ChairConfig,
    clock: StageClock,
) -> list[Detection]:
    assert cfg.desks is not None
    return [Detection(**_desk_fields(d, prepared, chair)) for d in find_desks(cloud, cfg.desks)]


def _desk_fields(desk: Desk, prepared: PreparedFrame, chair: ChairConfig) -> dict[str, Any]:
    f = desk.front
    u0, u1 = desk.u_range
    centre = f.origin_xz + 0.5 * (u0 + u1) * f.along - 0.5 * desk.depth_m * f.normal
    box = box_from_rectangle(
        centre,
        f.yaw_deg,
        desk.length_m,
        desk.depth_m,
        _level_y(prepared.level, desk.top_height_m),
        _level_y(prepared.level, 0.0),
        level=prepared.level,
    )
    k0, k1 = desk.knee_u
    floor_y = prepared.level.floor_y_m
    assert floor_y is not None
    mid = f.origin_xz + 0.5 * (k0 + k1) * f.along
    approach = pose_on_floor(
        prepared.level,
        floor_y,
        mid + (chair.length_m / 2 + chair.front_margin_m) * f.normal,
        -f.normal,
    )
    required_w = chair.required_width_m
    fields = _detection("desk", 0.5 + 0.5 * min(1.0, desk.n_edge / 30), box, prepared, desk.n_edge)
    fields["desk"] = DeskInfo(
        knee_height_m=float(desk.knee_height_m),
        knee_width_m=float(desk.knee_width_m),
        required_height_m=float(chair.knee_height_m),
        required_width_m=float(required_w),
        dockable=bool(
            desk.knee_height_m >= chair.knee_height_m and desk.knee_width_m >= required_w
        ),
        approach=approach,
        top_height_m=float(desk.top_height_m),
        knee_depth_m=desk.knee_depth_m,
        knee_width_complete=not desk.knee_cut,
    )
    return fields


def _beds(
    cloud: LevelCloud,
    prepared: PreparedFrame,
    cfg: StructuresConfig,
    chair: ChairConfig,
    clock: StageClock,
) -> list[Detection]:
    assert cfg.beds is not None
    out = []
    for bed in find_beds(cloud, cfg.beds, clock=clock):
        out.append(Detection(**_bed_fields(bed, prepared, cfg, chair)))
    return out


def _bed_fields(
    bed: Bed, prepared: PreparedFrame, cfg: StructuresConfig, chair: ChairConfig
) -> dict[str, Any]:
    box = box_from_rectangle(
        bed.centre_xz,
        bed.yaw_deg,
        bed.length_m,
        bed.width_m,
        _level_y(prepared.level, bed.top_height_m),
        _level_y(prepared.level, 0.0),
        level=prepared.level,
    )
    floor_y = prepared.level.floor_y_m
    assert floor_y is not None
    t = math.radians(box.yaw_deg)
    ax = BoxAxes(
        np.asarray(bed.centre_xz, float),
        np.array([math.cos(t), math.sin(t)]),
        np.array([-math.sin(t), math.cos(t)]),
        float(box.size_lwh_m[0]),
        float(box.size_lwh_m[1]),
        float(box.size_lwh_m[2]),
        floor_y,
    )
    head = bed.head_sign
    if not head:  # no headboard or wall seen at either end: the far end is taken as the head
        head = 1.0 if float(ax.centre @ ax.e_len) >= 0 else -1.0
    grid = prepared.ground_grid(cfg.affordances)
    info = bed_sides(
        ax,
        head,
        grid,
        prepared.level,
        chair=chair,
        config=cfg.affordances,
        top_height_m=bed.top_height_m,
    )
    fields = _detection(
        "bed",
        0.5 + 0.5 * min(1.0, bed.area_m2 / 2.0),
        box,
        prepared,
        int(np.count_nonzero(bed.surface.mask)),
    )
    fields["bed"] = info
    return fields
