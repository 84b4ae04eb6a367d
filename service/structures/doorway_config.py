"""How doorways are found and measured: `DoorwayConfig`, the options of `doorways.py`."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from .jambs import JambRule


class DoorwayConfig(BaseModel):
    """How doorways are found and measured."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    band_m: tuple[float, float] = Field(
        default=(0.25, 1.75), description="Heights searched for the jambs and the gap, metres."
    )
    min_width_m: float = Field(default=0.6, gt=0, description="Narrowest opening, metres.")
    max_width_m: float = Field(default=1.6, gt=0, description="Widest opening, metres.")
    min_height_m: float = Field(
        default=1.8, gt=0, description="Lowest head (where the top is in view), metres."
    )
    bin_m: float = Field(default=0.02, gt=0, description="Bins along the wall, metres.")
    min_see_through_m: float = Field(
        default=0.2,
        ge=0,
        description="An opening shows this much width of what lies behind the wall, metres.",
    )
    min_floor_through: int = Field(
        default=5, ge=0, description="Floor samples seen behind the wall through the opening."
    )
    closed_angle_deg: float = Field(
        default=5.0, ge=0, description="A leaf within this angle of the wall closes it, deg."
    )
    open_angle_deg: float = Field(
        default=80.0, ge=0, description="A leaf at this angle or more leaves it open, deg."
    )
    min_leaf_m: float = Field(default=0.25, gt=0, description="Shortest leaf seen, metres.")
    max_leaf_m: float = Field(
        default=1.2,
        gt=0,
        description="Widest leaf, metres (a door whose far jamb is not seen is measured by its "
        "leaf: a line seen longer is a wall).",
    )
    hinge_reach_m: float = Field(
        default=0.15, gt=0, description="A leaf's inner end lies this close to a jamb, metres."
    )
    min_wall_samples: int = Field(
        default=120, ge=10, description="Samples (every eighth pixel row) on a wall."
    )
    min_jamb_rows: int = Field(
        default=8, ge=1, description="Sampled rows in which each jamb's edge is seen."
    )
    max_jamb_spread_m: float = Field(
        default=0.06,
        gt=0,
        description="A jamb's edge is within this of the same place in 80 % of the rows, m.",
    )
    max_jamb_scatter_m: float = Field(
        default=0.09,
        gt=0,
        description="... or within this, m, when the edge is straight (`max_jamb_bend_m`): a "
        "jamb at an ajar leaf's hinge seen through noisy depth (3 m and more), whose rows "
        "scatter about one place.",
    )
    max_jamb_bend_m: float = Field(
        default=0.01,
        ge=0,
        description="A straight edge's medians over four bands of rows (heights) lie within "
        "this of each other, m (a person's side bends with the body: 2-7 cm).",
    )
    side_strip_m: float = Field(
        default=0.25, gt=0, description="The strip of wall checked beside each jamb, metres."
    )
    max_recess_share: float = Field(
        default=0.15,
        ge=0,
        le=1,
        description="Of what is seen through that strip, at most this share lies behind the "
        "wall line (a wall is solid; shelves and people in a row are not).",
    )
    min_jamb_proud_m: float = Field(
        default=0.005,
        ge=0,
        description="A closed door's jambs stand at least this far out of the wall, metres.",
    )
    max_closed_width_m: float = Field(
        default=1.45, gt=0, description="Widest closed door (frame inner width), metres."
    )
    obstacle_heights_m: tuple[float, float] = Field(
        default=(0.05, 1.8), description="What stands in the opening between these heights, m."
    )
    leaf_thickness_m: float = Field(
        default=0.04,
        ge=0,
        le=0.12,
        description="A door leaf's thickness (interior leaves are 35-45 mm), metres: what an "
        "ajar leaf takes of the opening is its width (the opening's) times cos(angle) plus "
        "this times sin(angle).",
    )
    leaf_seen_share: float = Field(
        default=0.75,
        ge=0,
        le=1,
        description="An ajar leaf's passage is measured from its angle when the leaf is seen "
        "along at least this share of the opening it takes (its free end may be unseen).",
    )

    @property
    def jamb_rule(self) -> JambRule:
        """The jamb fields, as `jambs.jamb_edge` takes them."""
        return JambRule(
            self.min_jamb_rows,
            self.max_jamb_spread_m,
            self.max_jamb_scatter_m,
            self.max_jamb_bend_m,
        )
