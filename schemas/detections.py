"""Detection messages: what was found in a frame, where, and what the chair may do with it."""

from __future__ import annotations

from typing import ClassVar, Literal

from pydantic import Field

from .base import WireModel

Vec3 = tuple[float, float, float]
Point2 = tuple[float, float]


class Pose2D(WireModel):
    """A pose on the floor in the chair's base frame (+x forward, +y left)."""

    x_m: float = Field(description="Forward, metres.")
    y_m: float = Field(description="Left, metres.")
    yaw_deg: float = Field(description="Heading, degrees, counter-clockwise from +x.")


class DoorInfo(WireModel):
    """What the chair needs to know about a door."""

    opening_width_m: float = Field(
        description="Clear width the chair can use, metres: between the jambs, less what an "
        "open leaf takes; for a closed door, the frame's inner width."
    )
    required_width_m: float = Field(description="Chair width plus both side margins, metres.")
    closed: bool = Field(default=False, description="True when the leaf closes the opening.")
    passable: bool = Field(
        description="True when the door is open and the opening is at least the required width."
    )
    approach: Pose2D | None = Field(
        default=None, description="Pose on the door's centre line, before it, facing through."
    )
    state: Literal["unknown", "open", "ajar", "closed"] = Field(
        default="unknown",
        description="'open': nothing in the opening; 'ajar': a leaf at an angle (the clear "
        "width is what it leaves); 'closed': a leaf in or just behind the wall plane; "
        "'unknown': not measured (a writer older than wire version 2).",
    )
    opening_height_m: float | None = Field(
        default=None,
        description="Floor to the underside of the head, metres; None when the top is not in view.",
    )
    reason: str | None = Field(
        default=None,
        description="Why it is not passable ('closed', 'too_narrow', 'blocked': something "
        "stands in the opening, 'too_low'); None when passable.",
    )


class DeskInfo(WireModel):
    """What the chair needs to know about a desk."""

    knee_height_m: float = Field(description="Clear height under the top, metres.")
    knee_width_m: float = Field(description="Clear width between the legs, metres.")
    required_height_m: float = Field(description="Knee height the user needs, metres.")
    required_width_m: float = Field(description="Chair width plus margins, metres.")
    dockable: bool = Field(description="True when both clearances are sufficient.")
    approach: Pose2D | None = Field(default=None, description="Docking pose, facing the desk.")
    top_height_m: float | None = Field(
        default=None, description="Floor to the top surface, metres, when measured."
    )
    knee_depth_m: float | None = Field(
        default=None,
        description="Free depth under the top, from its front edge back to the first "
        "structure, metres, when seen.",
    )
    knee_width_complete: bool = Field(
        default=True,
        description="False when the knee space runs out of the image: knee_width_m is then "
        "what is seen of it, a lower bound, and `dockable` judges that part only (left out of "
        "the payload while True).",
    )

    #: Fields added after wire version 2 shipped: left out of the payload while at their
    #: default, so that a reader without them (unknown fields are refused) still decodes it.
    WIRE_OMIT_AT_DEFAULT: ClassVar[tuple[str, ...]] = ("knee_width_complete",)


class BedInfo(WireModel):
    """What the chair needs to know about a bed."""

    free_side: str = Field(
        description="Which long side is free to accost: 'left', 'right', 'none', or "
        "'unknown' (the floor beside it is not seen: look from closer)."
    )
    free_space_m: float = Field(
        description="Free floor width beside that side, metres: floor seen free up to the "
        "first obstacle (floor not seen is not free)."
    )
    accostable: bool = Field(description="True when the chair fits alongside.")
    approach: Pose2D | None = Field(default=None, description="Parking pose alongside the bed.")
    top_height_m: float | None = Field(
        default=None, description="Floor to the top of the mattress, metres, when measured."
    )


class Detection(WireModel):
    """One object found in a frame: its 2D part always, its 3D box when one could be made."""

    id: int = Field(default=0, ge=0, description="Track id, stable across frames; 0 = untracked.")
    label: str = Field(min_length=1, max_length=64, description="Class name.")
    score: float = Field(ge=0, le=1, description="Confidence in [0, 1].")
    corners_px: list[Point2] = Field(
        min_length=4, max_length=4, description="Quadrilateral (u, v) pixels: TL, TR, BR, BL."
    )
    inliers: int = Field(default=0, ge=0, description="Homography inliers.")
    source: Literal["appearance", "geometry", "both"] = Field(
        default="appearance",
        description="What found it: 'appearance' (the 2D module recognized it; corners_px is "
        "its verified quadrilateral), 'geometry' (the structure detectors found it in the "
        "depth alone; corners_px bounds its box's projection), 'both' (one object found by "
        "both: the 2D label names it, the geometry measures it).",
    )
    center_m: Vec3 | None = Field(default=None, description="Box centre, camera frame, metres.")
    size_m: Vec3 | None = Field(
        default=None, description="Box length, width, height, metres (length ≥ width)."
    )
    yaw_deg: float | None = Field(
        default=None,
        description="Heading of the box's length axis in the camera's level frame, degrees, "
        "from the camera's horizontal right axis toward its forward axis (counter-clockwise "
        "seen from above), wrapped to (-90, 90]; 0 = parallel to the image rows.",
    )
    distance_m: float | None = Field(
        default=None, description="Distance from the camera to the nearest box corner, metres."
    )
    corners_m: list[Vec3] | None = Field(
        default=None,
        min_length=8,
        max_length=8,
        description="The 8 box corners, camera frame, metres: bottom 4 then top 4.",
    )
    base_position_m: Vec3 | None = Field(
        default=None, description="Box centre in the chair's base frame, metres, when known."
    )
    base_yaw_deg: float | None = Field(
        default=None,
        description="Heading of the box's length axis in the base frame, degrees, "
        "counter-clockwise from base +x (ahead; +y is the chair's left), wrapped to (-90, 90], "
        "when the mount is known; 0 = the length axis points ahead. yaw_deg is measured from "
        "the camera's right instead: for a camera looking ahead base_yaw_deg = yaw_deg - 90, "
        "wrapped.",
    )
    n_points: int = Field(default=0, ge=0, description="Points in the extracted object cloud.")
    uncertainty_m: float | None = Field(
        default=None, description="1-sigma depth uncertainty at the object's distance, metres."
    )
    reason: str | None = Field(
        default=None, description="Why there is no 3D box (None when there is one)."
    )
    door: DoorInfo | None = Field(default=None, description="Door affordance, for doors.")
    desk: DeskInfo | None = Field(default=None, description="Desk affordance, for desks.")
    bed: BedInfo | None = Field(default=None, description="Bed affordance, for beds.")


class DetectionSet(WireModel):
    """Everything found in one processed frame (empty when nothing was found)."""

    robot: str = Field(default="jiaolong", min_length=1, max_length=64, description="Robot id.")
    frame_id: str = Field(default="camera_optical", max_length=64, description="Sensor frame.")
    seq: int = Field(ge=0, description="Sequence number of the source frame.")
    stamp_ns: int = Field(ge=0, description="Capture time of the source frame, ns since epoch.")
    published_ns: int = Field(default=0, ge=0, description="Publication time, ns since epoch.")
    detections: list[Detection] = Field(
        default_factory=list, max_length=256, description="Objects found."
    )
    timings_ms: dict[str, float] = Field(
        default_factory=dict, description="Per-stage processing time, milliseconds."
    )


class StageStats(WireModel):
    """Latency percentiles of one stage over the last reporting window."""

    p50_ms: float = Field(description="Median, milliseconds.")
    p95_ms: float = Field(description="95th percentile, milliseconds.")
    count: int = Field(ge=0, description="Samples in the window.")


class Metrics(WireModel):
    """Health of a component, published about once a second."""

    robot: str = Field(default="jiaolong", min_length=1, max_length=64, description="Robot id.")
    component: str = Field(min_length=1, max_length=64, description="Publishing component.")
    stamp_ns: int = Field(ge=0, description="When the metrics were taken, ns since epoch.")
    uptime_s: float = Field(ge=0, description="Seconds since the component started.")
    fps_in: float = Field(ge=0, description="Frames received per second.")
    fps_out: float = Field(ge=0, description="Results published per second.")
    frames_in: int = Field(default=0, ge=0, description="Frames received since start.")
    frames_out: int = Field(default=0, ge=0, description="Results published since start.")
    dropped: int = Field(ge=0, description="Frames dropped since start (latest-frame-wins).")
    stale: int = Field(default=0, ge=0, description="Frames refused as older than max_age_ms.")
    queue_depth: int = Field(ge=0, description="Frames waiting now.")
    latency_ms: StageStats | None = Field(
        default=None, description="Capture-to-publication latency."
    )
    stages: dict[str, StageStats] = Field(
        default_factory=dict, description="Per-stage processing time."
    )
    errors: dict[str, int] = Field(default_factory=dict, description="Errors since start, by kind.")
    rss_mb: float = Field(default=0.0, ge=0, description="Resident memory, MiB.")
    cpu_percent: float = Field(default=0.0, ge=0, description="CPU use over the window, percent.")
