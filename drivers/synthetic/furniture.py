"""Object builders (door, desk, bed, cabinet, box) placed as labelled scene objects."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from .materials import MaterialLibrary
from .mesh import FaceSpec, GroundTruthBox, Mesh, SceneObject, cuboid, pose_matrix

LABELS: tuple[str, ...] = ("door", "desk", "bed", "cabinet", "box")
"""Object classes a scene can hold (the benchmark classes)."""


# --------------------------------------------------------------------------------------------
# Object builders. Each returns (local mesh, size_lwh, affordance) in the object's own frame:
# origin on the floor under the box centre, +x along the length, front facing -y, +z up.
# --------------------------------------------------------------------------------------------

DOOR_WALL_THICKNESS_M = 0.12
JAMB_WIDTH_M = 0.06
HEAD_THICKNESS_M = 0.05
FRAME_PROUD_M = 0.01  # the frame stands this far out of each wall face


def _door(
    lib: MaterialLibrary,
    opening_width_m: float = 0.90,
    height_m: float = 2.0,
    open_angle_deg: float = 0.0,
    wall_thickness_m: float = DOOR_WALL_THICKNESS_M,
) -> tuple[Mesh, tuple[float, float, float], dict[str, Any]]:
    """Door frame (two jambs + head) and a hinged leaf that swings toward the front (-y).

    The leaf hangs on the left jamb (seen from the front); open_angle_deg 0 = closed, 90 = open
    square to the wall. Ground-truth box: jambs' outer extent x frame depth (wall thickness +
    the frame standing 1 cm proud on each side) x frame height (opening + head). Affordance:
    opening_width_m (clear width between the jambs), opening_height_m, leaf_open_deg and
    passage_width_m (what the swung leaf leaves free: 0 when closed, opening - gap - leaf
    thickness at 90 deg).
    """
    if not 0.7 <= opening_width_m <= 1.4:
        raise ValueError(f"opening_width_m={opening_width_m}: expected 0.7..1.4 m")
    if not 0.0 <= open_angle_deg <= 90.0:
        raise ValueError(f"open_angle_deg={open_angle_deg}: expected 0..90")
    depth = wall_thickness_m + 2 * FRAME_PROUD_M
    outer_w = opening_width_m + 2 * JAMB_WIDTH_M
    outer_h = height_m + HEAD_THICKNESS_M
    frame = FaceSpec("frame", 0.5)
    parts = [
        cuboid(
            lib,
            (JAMB_WIDTH_M, depth, outer_h),
            (sx * (outer_w - JAMB_WIDTH_M) / 2, 0, outer_h / 2),
            default=frame,
        )
        for sx in (-1, 1)
    ]
    parts.append(
        cuboid(
            lib,
            (opening_width_m, depth, HEAD_THICKNESS_M),
            (0, 0, height_m + HEAD_THICKNESS_M / 2),
            default=frame,
            skip=("left", "right"),
        )
    )
    gap, leaf_t = 0.004, 0.04
    leaf_w, leaf_h = opening_width_m - 2 * gap, height_m - 0.012
    leaf = cuboid(
        lib,
        (leaf_w, leaf_t, leaf_h),
        (leaf_w / 2, leaf_t / 2, leaf_h / 2 + 0.008),
        faces={"front": FaceSpec("door_front"), "back": FaceSpec("door_back")},
        default=FaceSpec("frame", 0.5),
    )
    # Hinge axis: left jamb's inner face, flush with the wall's front face.
    hinge = pose_matrix(
        -opening_width_m / 2 + gap, -wall_thickness_m / 2, -math.radians(open_angle_deg)
    )
    parts.append(leaf.transformed(hinge))
    # What the swung leaf leaves free of the opening's width (on the side it opens to).
    th = math.radians(open_angle_deg)
    taken = gap + leaf_w * math.cos(th) + leaf_t * math.sin(th)
    aff = {
        "opening_width_m": float(opening_width_m),
        "opening_height_m": float(height_m),
        "leaf_open_deg": float(open_angle_deg),
        "passage_width_m": float(max(0.0, opening_width_m - taken)) if open_angle_deg > 0 else 0.0,
        "wall_thickness_m": float(wall_thickness_m),
    }
    return Mesh.concat(parts), (outer_w, depth, outer_h), aff


def _desk(
    lib: MaterialLibrary,
    length_m: float = 1.2,
    depth_m: float = 0.6,
    top_height_m: float = 0.74,
    top_thickness_m: float = 0.03,
    pedestal: bool = True,
    pedestal_width_m: float = 0.40,
    leg_m: float = 0.05,
) -> tuple[Mesh, tuple[float, float, float], dict[str, Any]]:
    """Desk: top, legs (or a drawer pedestal on the right + two legs), back modesty panel.

    Affordance: knee_height_m (floor to the underside of the top) and knee_width_m (clear width
    between the left legs and the pedestal, or between left and right legs).
    """
    under = top_height_m - top_thickness_m
    wood = FaceSpec("wood", 0.5)
    parts = [
        cuboid(
            lib,
            (length_m, depth_m, top_thickness_m),
            (0, 0, top_height_m - top_thickness_m / 2),
            faces={"top": FaceSpec("desk_top")},
            default=wood,
        )
    ]
    xl = -length_m / 2 + leg_m / 2
    xr = length_m / 2 - leg_m / 2
    yf, yb = -depth_m / 2 + leg_m / 2, depth_m / 2 - leg_m / 2
    legs_x = [xl] if pedestal else [xl, xr]
    for x in legs_x:
        for y in (yf, yb):
            parts.append(
                cuboid(
                    lib,
                    (leg_m, leg_m, under),
                    (x, y, under / 2),
                    default=FaceSpec("metal", 0.3),
                    skip=("bottom",),
                )
            )
    if pedestal:
        ped_d = depth_m - 0.04
        parts.append(
            cuboid(
                lib,
                (pedestal_width_m, ped_d, under),
                (length_m / 2 - pedestal_width_m / 2, 0.0, under / 2),
                faces={"front": FaceSpec("desk_drawers")},
                default=wood,
                skip=("bottom",),
            )
        )
        knee_right = length_m / 2 - pedestal_width_m
    else:
        knee_right = length_m / 2 - leg_m
    knee_left = -length_m / 2 + leg_m
    panel_h, panel_t = 0.40, 0.018
    parts.append(
        cuboid(
            lib,
            (knee_right - knee_left, panel_t, panel_h),
            ((knee_left + knee_right) / 2, depth_m / 2 - leg_m / 2, under - panel_h / 2),
            faces={"front": FaceSpec("desk_modesty")},
            default=wood,
        )
    )
    aff = {
        "knee_height_m": float(under),
        "knee_width_m": float(knee_right - knee_left),
        "knee_depth_m": float(depth_m - leg_m),
        "top_height_m": float(top_height_m),
        "pedestal": bool(pedestal),
    }
    return Mesh.concat(parts), (length_m, depth_m, top_height_m), aff


def _bed(
    lib: MaterialLibrary,
    length_m: float = 2.0,
    width_m: float = 0.9,
    mattress_top_m: float = 0.5,
    headboard_height_m: float = 0.9,
    cover: str = "printed",
) -> tuple[Mesh, tuple[float, float, float], dict[str, Any]]:
    """Bed: wooden base, covered mattress, pillow, headboard at the +x end (foot at -x).

    cover: 'printed' (the photo bedspread the 2D module can recognize) or 'plain' (a
    textureless sheet, the low-noise procedural fabric: what only the geometry finds).
    Free-side ground truth is filled in by the scene (it depends on the surroundings).
    """
    if cover not in ("printed", "plain"):
        raise ValueError(f"cover={cover!r}: expected 'printed' or 'plain'")
    hb_t = 0.05
    base_h = 0.30
    if not base_h < mattress_top_m <= headboard_height_m:
        raise ValueError(
            f"mattress_top_m={mattress_top_m}: expected above the {base_h} m base and at most "
            f"the headboard's {headboard_height_m} m"
        )
    body_l = length_m - hb_t
    xc = -length_m / 2 + body_l / 2
    wood = FaceSpec("wood", 0.5)
    # A bedspread tiled so thin sides keep full detail, or a plain sheet.
    cover_spec = FaceSpec("bed_cover", 0.9) if cover == "printed" else FaceSpec("fabric", 0.5)
    sides = {f: cover_spec for f in ("top", "front", "back", "left")}
    parts = [
        # Base with the bedspread's valance hanging over its sides and foot.
        cuboid(
            lib,
            (body_l, width_m, base_h - 0.05),
            (xc, 0, 0.05 + (base_h - 0.05) / 2),
            faces={f: cover_spec for f in ("front", "back", "left")},
            default=wood,
        ),
        cuboid(
            lib,
            (body_l, width_m, mattress_top_m - base_h),
            (xc, 0, base_h + (mattress_top_m - base_h) / 2),
            faces=sides,
            default=FaceSpec("fabric", 0.5),
            skip=("bottom",),
        ),
        cuboid(
            lib,
            (0.35, width_m * 0.7, 0.12),
            (length_m / 2 - hb_t - 0.22, 0, mattress_top_m + 0.06),
            default=FaceSpec("fabric", 0.4),
            skip=("bottom",),
        ),
        cuboid(
            lib,
            (hb_t, width_m, headboard_height_m),
            (length_m / 2 - hb_t / 2, 0, headboard_height_m / 2),
            faces={"left": FaceSpec("bed_headboard"), "right": FaceSpec("bed_headboard")},
            default=wood,
        ),
    ]
    # Short legs under the base (the base floats 5 cm above the floor).
    for x in (-length_m / 2 + 0.04, length_m / 2 - hb_t - 0.04):
        for y in (-width_m / 2 + 0.04, width_m / 2 - 0.04):
            parts.append(
                cuboid(lib, (0.05, 0.05, 0.05), (x, y, 0.025), default=wood, skip=("bottom",))
            )
    aff = {"mattress_top_m": float(mattress_top_m), "cover": cover}
    return Mesh.concat(parts), (length_m, width_m, headboard_height_m), aff


def _printed_block(
    lib: MaterialLibrary, size_lwh: tuple[float, float, float], faces: dict[str, FaceSpec]
) -> tuple[Mesh, tuple[float, float, float], dict[str, Any]]:
    """A block standing on the floor (no bottom face), its faces printed as `faces`, else wood."""
    mesh = cuboid(
        lib,
        size_lwh,
        (0, 0, size_lwh[2] / 2),
        faces=faces,
        default=FaceSpec("wood", 0.5),
        skip=("bottom",),
    )
    return mesh, size_lwh, {}


def _cabinet(
    lib: MaterialLibrary, length_m: float = 0.8, width_m: float = 0.4, height_m: float = 1.2
) -> tuple[Mesh, tuple[float, float, float], dict[str, Any]]:
    """Cabinet: a carcass with printed double doors (front) and printed sides."""
    faces = {
        "front": FaceSpec("cabinet_doors"),
        "left": FaceSpec("cabinet_sides"),
        "right": FaceSpec("cabinet_sides"),
    }
    return _printed_block(lib, (length_m, width_m, height_m), faces)


def _box(
    lib: MaterialLibrary, length_m: float = 0.4, width_m: float = 0.3, height_m: float = 0.3
) -> tuple[Mesh, tuple[float, float, float], dict[str, Any]]:
    """Cardboard box printed on every side."""
    faces = {
        "front": FaceSpec("box_front"),
        "back": FaceSpec("box_front"),
        "left": FaceSpec("box_sides"),
        "right": FaceSpec("box_sides"),
        "top": FaceSpec("box_top"),
    }
    return _printed_block(lib, (length_m, width_m, height_m), faces)


_BUILDERS: dict[str, Callable[..., tuple[Mesh, tuple[float, float, float], dict[str, Any]]]] = {
    "door": _door,
    "desk": _desk,
    "bed": _bed,
    "cabinet": _cabinet,
    "box": _box,
}


def make_object(
    lib: MaterialLibrary,
    label: str,
    instance_id: int,
    x_m: float,
    y_m: float,
    yaw_rad: float,
    z_m: float = 0.0,
    **params: Any,
) -> SceneObject:
    """Build a labelled object standing at (x, y, z) with its length axis at yaw in the world.

    Args:
        lib: material library of the scene.
        label: one of LABELS.
        instance_id: id >= 1.
        x_m, y_m: floor position of the box centre, metres.
        yaw_rad: heading of the object's length axis (local +x), CCW from world +x.
        z_m: height of the support (0 = floor).
        **params: builder parameters (door: opening_width_m, height_m, open_angle_deg; desk:
            length_m, depth_m, top_height_m, pedestal; bed: length_m, width_m …).

    Returns:
        The placed object.
    """
    if label not in _BUILDERS:
        raise ValueError(f"label={label!r}: expected one of {sorted(_BUILDERS)}")
    mesh, size, aff = _BUILDERS[label](lib, **params)
    t = pose_matrix(x_m, y_m, yaw_rad, z_m)
    box = GroundTruthBox((float(x_m), float(y_m), float(z_m + size[2] / 2)), size, float(yaw_rad))
    return SceneObject(label, instance_id, mesh.transformed(t), box, aff)
