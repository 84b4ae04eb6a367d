"""Parameters of object extraction (thesis §5.4.1) and their per-class overrides."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

Method = Literal["image", "open3d"]
Selection = Literal["iou", "largest", "fill", "farthest", "sides", "plane"]

#: Thesis §6.4 "trade-off parameters based on the class of the object": furniture stands on the
#: floor (its own top is never a support plane to remove) and can be far bigger than the thesis's
#: 25000-point cluster limit at 1 cm; small boxes may sit on a table whose top must go.
DEFAULT_CLASS_OVERRIDES: dict[str, dict[str, Any]] = {
    # What is seen of a desk through its knee space (back legs, modesty panel) stands up to its
    # depth behind the front, seen from the camera.
    "desk": {
        "remove_support_plane": False,
        "max_cluster_size": 200000,
        "footprint_reach_behind_m": 0.7,
        "seed_depth_band_m": 1.2,
    },
    "bed": {"remove_support_plane": False, "max_cluster_size": 200000, "seed_depth_band_m": 2.3},
    "cabinet": {"remove_support_plane": False, "max_cluster_size": 200000},
    # A door is part of its wall: no background-plane removal, the wall band is the door.
    "door": {
        "remove_support_plane": False,
        "remove_background_planes": False,
        "max_cluster_size": 200000,
        "merge_depth_m": 0.6,
        "selection": "plane",
        "find_door_frame": True,
    },
    "box": {"min_cluster_size": 50},
}


class ExtractionConfig(BaseModel):
    """Parameters of `extract_object`; defaults are the thesis's (§5.4.1) unless noted."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    method: Method = Field(
        default="image",
        description="'image': organized depth-image operations (default, faster at equal "
        "accuracy); 'open3d': the thesis's PCL pipeline through Open3D.",
    )
    voxel_size: float = Field(
        default=0.01,
        gt=0,
        description="Voxel-grid leaf, metres (thesis 1 cm). The image path "
        "uses it to choose a pixel stride giving about this spacing at the object's depth.",
    )
    passthrough_max_m: float = Field(
        default=4.5,
        gt=0,
        description="Pass-through: drop points farther than this along z, m. Thesis 4 m; "
        "4.5 m (the sensor's range) measured better: 4 m truncates objects straddling it.",
    )
    passthrough_min_m: float = Field(
        default=0.0, ge=0, description="Pass-through: drop points nearer than this along z, m."
    )
    # Normals and plane removal (thesis: normals, then RANSAC of planes perpendicular to up).
    normals_radius_m: float = Field(default=0.03, gt=0, description="Normal-estimation radius.")
    max_nn: int = Field(default=30, ge=3, description="Normal estimation: max neighbours.")
    distance_threshold: float = Field(
        default=0.02, gt=0, description="Plane inlier distance, metres (floor and support)."
    )
    ransac_n: int = Field(default=3, ge=3, description="RANSAC: points per plane hypothesis.")
    num_iterations: int = Field(default=200, ge=1, description="RANSAC iterations.")
    plane_max_tilt_deg: float = Field(
        default=15.0,
        gt=0,
        lt=90,
        description="A plane is horizontal when its normal is within this angle of the vertical.",
    )
    max_planes: int = Field(default=3, ge=0, description="RANSAC plane rounds (open3d path).")
    remove_floor: bool = Field(default=True, description="Remove the floor plane.")
    remove_support_plane: bool = Field(
        default=True, description="Remove a horizontal plane the object stands on (a table top)."
    )
    support_min_above_fraction: float = Field(
        default=0.3,
        gt=0,
        lt=1,
        description="A horizontal plane is a support (not the object's "
        "own top) when at least this fraction of the remaining points lies above it.",
    )
    support_min_points: int = Field(
        default=50, ge=1, description="Fewest horizontal points that make a support plane."
    )
    support_cover_fraction: float = Field(
        default=0.25,
        gt=0,
        le=1,
        description="A horizontal plane is the object's support only when at least this share "
        "of what stands above it (the seeds above it, where given) stands over its outline; "
        "otherwise it is a neighbour's top, beside the object (neighbours.py).",
    )
    neighbour_margin_m: float = Field(
        default=0.02,
        ge=0,
        description="A neighbour's top's outline grows by this much: its sides, seen under "
        "the outline, go with it, metres.",
    )
    # Radius outlier removal. Thesis: 50 neighbours in 50 cm; nb 8 in 3 cm keeps the same points
    # in a third of the time on these clouds (measured, docs/RESULTS.md).
    nb_points: int = Field(default=8, ge=0, description="Radius outliers: min neighbours.")
    radius: float = Field(default=0.03, gt=0, description="Radius outliers: radius, metres.")
    # Euclidean clustering.
    eps: float = Field(
        default=0.05, gt=0, description="Cluster tolerance, metres (open3d DBSCAN eps)."
    )
    min_points: int = Field(default=1, ge=1, description="DBSCAN density (1 = Euclidean).")
    min_cluster_size: int = Field(default=100, ge=1, description="Smallest cluster, points.")
    max_cluster_size: int = Field(default=25000, ge=1, description="Largest cluster, points.")
    selection: Selection = Field(
        default="iou",
        description="Which cluster is the object: 'iou' (default: the group of clusters — one "
        "and those standing on its ground footprint — whose pixel mask has the highest "
        "intersection-over-union with the quadrilateral, then the clusters within "
        "footprint_reach_m that raise it; clusters grow into the region dilated by "
        "grow_fraction), 'largest' (thesis), 'fill' (best fills the 2D "
        "region: bounding-box overlap times density), 'farthest' (the farthest of the "
        "clusters at least farthest_min_ratio of the largest — occluders stand in front), "
        "'sides' (the clusters reaching the region's left and right strips) or 'plane' "
        "(doors: the band around the wall line through both side strips). Only 'iou' (and "
        "the door frame search) look beyond the quadrilateral.",
    )
    grow_fraction: float = Field(
        default=0.10,
        ge=0,
        le=0.5,
        description="'iou' selection: the region searched extends this fraction of the quad's "
        "width (height) beyond its left and right (top and bottom) sides, so that a loose, "
        "shifted or too small 2D quad does not cut the object: segmentation bounds it.",
    )
    grow_min_px: int = Field(
        default=4, ge=0, description="'iou' selection: smallest growth of the region, px."
    )
    footprint_cell_m: float = Field(
        default=0.04,
        gt=0,
        description="'iou' selection: ground-grid cell for the footprint test, metres.",
    )
    footprint_merge_fraction: float = Field(
        default=0.3,
        gt=0,
        le=1,
        description="'iou' selection: a cluster joins another when at least this fraction of "
        "its ground cells lie in the other's footprint (a desk's back legs under its top).",
    )
    footprint_reach_m: float = Field(
        default=0.10,
        ge=0,
        description="'iou' selection: a cluster whose footprint comes this close to the "
        "object's joins it when that raises the IoU with the quad, metres.",
    )
    footprint_reach_behind_m: float = Field(
        default=0.0,
        ge=0,
        description="'iou' selection: ... or this close behind it, seen from the camera "
        "(a desk's back legs and modesty panel through its knee space), metres.",
    )
    # Background vertical planes (walls, the side of a wardrobe behind the object).
    remove_background_planes: bool = Field(
        default=True,
        description="Remove vertical planes that are background: their points run past at "
        "least `background_min_sides` sides of the quad (or fill most of it at the far depth) "
        "and almost nothing of the region lies behind them (a wall behind a desk).",
    )
    background_seed_front_fraction: float = Field(
        default=0.95,
        gt=0.5,
        le=1,
        description="A vertical plane with at least this share of the 2D stage's seeds in "
        "front of it (and at most the rest on it), reaching past them on both sides, is a "
        "wall behind the object (a frame-filling object's quad shows no wall past its sides).",
    )
    background_seed_reach_m: float = Field(
        default=0.05,
        ge=0,
        description="How far past the seeds on each side, along its line, such a wall must "
        "reach, metres.",
    )
    max_background_planes: int = Field(
        default=3, ge=0, description="Vertical-plane hypotheses examined (RANSAC rounds)."
    )
    background_band_m: float = Field(
        default=0.015,
        gt=0,
        description="Smallest half-width of a background plane's inlier band, metres.",
    )
    background_band_sigmas: float = Field(
        default=1.5,
        gt=0,
        description="Inlier band of a background plane in Kinect sigmas at the point's depth "
        "(the 5-px median leaves about 0.6 sigma: 1.5 sigma is 2.5 of the filtered noise).",
    )
    background_min_sides: int = Field(
        default=2,
        ge=1,
        le=4,
        description="Quad sides the plane must be seen past to be background.",
    )
    background_side_fraction: float = Field(
        default=0.25,
        gt=0,
        le=1,
        description="A plane is seen past a quad side when at least this fraction of the "
        "non-floor points in the strip beyond that side are its inliers.",
    )
    background_max_points: int = Field(
        default=1500,
        ge=100,
        description="Background planes are searched on a sub-grid of about this many points.",
    )
    background_max_behind: float = Field(
        default=0.2,
        ge=0,
        le=1,
        description="A background plane has at most this fraction of the region's "
        "off-plane points behind it (the mattress top lies behind the side of a bed).",
    )
    farthest_min_ratio: float = Field(
        default=0.5,
        gt=0,
        le=1,
        description="'farthest' selection: clusters at least this "
        "fraction of the largest compete; the farthest wins (occluders are in front).",
    )
    side_fraction: float = Field(
        default=0.15,
        gt=0,
        lt=0.5,
        description="'sides' selection: width of the region's side "
        "strips a jamb must reach, as a fraction of the region's width.",
    )
    plane_band_m: float = Field(
        default=0.15, gt=0, description="'plane' selection: half-width of the wall band, m."
    )
    find_door_frame: bool = Field(
        default=False,
        description="'plane' selection: bound the door by its frame's jambs and head, found "
        "standing proud of the wall (doors: on).",
    )
    frame_jamb_width_m: float = Field(
        default=0.06, gt=0, description="Door frame: width of a jamb (and of the search), m."
    )
    frame_min_length_m: float = Field(
        default=0.7, gt=0, description="Door frame: least outer width of the two jambs, m."
    )
    frame_min_proud_m: float = Field(
        default=0.004,
        gt=0,
        description="Door frame: least mean offset of a jamb from the wall, metres.",
    )
    merge_depth_m: float = Field(
        default=0.0,
        ge=0,
        description="Also take clusters whose mean depth is within this of "
        "the selected one (a desk's back legs, a door's two jambs); 0 = off.",
    )
    merge_min_points: int = Field(
        default=30, ge=1, description="Smallest cluster merged, voxel-equivalent points."
    )
    # Selection seeded by the 2D evidence (seeds.py).
    use_seeds: bool = Field(
        default=True,
        description="Select by the 2D stage's seeds (homography inliers, tracked points) when "
        "a detection carries them; without seeds `selection` decides.",
    )
    min_seeds: int = Field(
        default=4, ge=1, description="Fewest seeds on kept depth; fewer is too_few_seeds."
    )
    seed_cluster_fraction: float = Field(
        default=0.15,
        gt=0,
        le=1,
        description="A horizontal surface with more than this share of the seeds below it is "
        "not the object's support (a neighbour's top).",
    )
    seed_min_per_cluster: int = Field(
        default=3,
        ge=1,
        description="Seeds a cluster needs to count as seeded (one stray seed is no evidence).",
    )
    seed_agreement: float = Field(
        default=0.6,
        gt=0,
        le=1,
        description="The chosen clusters must hold this share of the seeds, else seeds_disagree.",
    )
    seed_join_m: float = Field(
        default=0.05,
        ge=0,
        description="Seeded clusters farther apart than this on the ground are different "
        "objects (their seeds disagree), metres.",
    )
    seed_top_m: float = Field(
        default=0.03,
        ge=0,
        description="An unseeded cluster touching the object joins it when their tops "
        "(98th height percentile) are this close, metres.",
    )
    seed_gap_m: float = Field(
        default=0.15,
        gt=0,
        description="An empty depth gap this wide past the seeds cuts off what lies beyond "
        "it, when that is at most seed_gap_max_fraction of the points, metres.",
    )
    seed_gap_max_fraction: float = Field(default=0.02, ge=0, le=1, description="See seed_gap_m.")
    seed_depth_band_m: float = Field(
        default=0.8,
        gt=0,
        description="Points this much nearer than the nearest seed or farther than the "
        "farthest are not the object's, metres.",
    )
    # Image-space path.
    max_region_points: int = Field(
        default=40000,
        ge=100,
        description="Image path: the pixel stride grows beyond the voxel spacing until the "
        "(grown) region has at most this many points (time budget).",
    )
    median_ksize_px: int = Field(
        default=5, ge=0, description="Median filter on the depth crop (0, 3 or 5 px; 0 = off)."
    )
    depth_jump_m: float = Field(
        default=0.02,
        ge=0,
        description="Depth discontinuity between neighbour pixels, constant part, metres.",
    )
    depth_jump_per_m2: float = Field(
        default=0.01,
        ge=0,
        description="Depth discontinuity, part growing with z², 1/m.",
    )
    min_neighbors: int = Field(
        default=3, ge=0, le=8, description="Image path outlier filter: fewest valid 8-neighbours."
    )
    min_quad_area_px: float = Field(
        default=64.0, ge=0, description="Smallest quadrilateral area, px²."
    )
    class_overrides: dict[str, dict[str, Any]] = Field(
        default_factory=lambda: {k: dict(v) for k, v in DEFAULT_CLASS_OVERRIDES.items()},
        description="Per-class parameter overrides, by label.",
    )

    def for_label(self, label: str | None) -> ExtractionConfig:
        """This configuration with the overrides of `label` applied (validated)."""
        over = self.class_overrides.get(label or "", {})
        if not over:
            return self
        data = self.model_dump()
        data.update(over)
        return ExtractionConfig.model_validate(data)
