"""Scenario variants of the closed-loop simulation: door states, desk builds, bed covers.

A trial's variant is a scene parameter like the door's opening: `trial_specs` deals the
variants of a run out in turn (trial i gets variants[i % n]) and draws each one's own
parameters (an ajar door's leaf angle) from the trial's generator, so a run with
`--variants open,ajar,closed` mixes them reproducibly.

- door open: the doorway without its leaf (the sim's historic scene);
- door ajar: the leaf swung 25-60° into the room. This builder's leaf is as wide as the
  opening, so it leaves 0.08-0.67 m of a 1.0-1.4 m opening: never enough for the chair;
- door ajar_wide: the leaf swung 76-88°, leaving 0.72-1.31 m: it may or may not fit;
- door closed: the leaf shut in the frame;
- desk plain: legs at both ends, no pedestal (1.2 m long: 1.10 m of knee room);
- desk pedestal: a drawer pedestal on the right, 1.6 m long (1.15 m of knee room left);
- bed printed: the photo bedspread the 2D model was trained on;
- bed plain: a plain fabric cover (no texture to recognize).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

VARIANTS: dict[str, tuple[str, ...]] = {
    "door": ("open", "ajar", "ajar_wide", "closed"),
    "desk": ("plain", "pedestal"),
    "bed": ("printed", "plain"),
}
DEFAULT_VARIANT = {"door": "open", "desk": "plain", "bed": "printed"}
AJAR_DEG = {"ajar": (25.0, 60.0), "ajar_wide": (76.0, 88.0)}
"""Leaf angles of the ajar variants, degrees from closed (90 = square to the wall)."""
PEDESTAL_DESK_LENGTH_M = 1.6
"""The pedestal desk's length: the builder's 1.2 m desk with its 0.40 m pedestal leaves 0.75 m
of knee room, less than the 0.90 m chair; at 1.6 m it leaves 1.15 m."""
LEAF_TRIANGLES = 12  # one cuboid: 6 faces x 2 triangles


def parse_variants(task: str, text: str | None) -> tuple[str, ...]:
    """`--variants a,b,c` of a task (None: its default).

    Raises:
        ValueError: an unknown or empty variant, named with the ones that exist.
    """
    if text is None:
        return (DEFAULT_VARIANT[task],)
    names = tuple(v.strip() for v in text.split(",") if v.strip())
    known = VARIANTS[task]
    bad = [v for v in names if v not in known]
    if not names or bad:
        raise ValueError(
            f"--variants {text!r}: {task} variants are {', '.join(known)} (comma-separated)"
        )
    return names


def variant_params(task: str, variant: str, rng: np.random.Generator) -> dict[str, Any]:
    """A trial's scene parameters for its variant (drawn from the trial's generator)."""
    if variant not in VARIANTS[task]:
        raise ValueError(f"{task} variant {variant!r}: expected one of {VARIANTS[task]}")
    p: dict[str, Any] = {"variant": variant}
    if variant in AJAR_DEG:
        p["leaf_open_deg"] = round(float(rng.uniform(*AJAR_DEG[variant])), 1)
    return p


def scene_params(task: str, params: dict[str, Any]) -> tuple[dict[str, Any], str | None]:
    """(build_scene parameters, variant) from a trial's parameters.

    Without a `variant` the parameters go to build_scene as given (variant None: a door is
    still the open doorway, as before variants existed).
    """
    p = dict(params)
    variant = p.pop("variant", None)
    leaf = p.pop("leaf_open_deg", None)
    if variant is None:
        return p, None
    if task == "door" and variant in AJAR_DEG:
        p["open_angle_deg"] = float(leaf if leaf is not None else AJAR_DEG[variant][0])
    elif task == "desk":
        p["pedestal"] = variant == "pedestal"
    elif task == "bed" and variant == "plain":
        p["cover"] = "plain"
    return p, variant


def with_variant(scene: Any, task: str, variant: str | None) -> Any:
    """The scene with what its builder cannot be asked for: the pedestal desk's length, the
    open door's missing leaf."""
    if task == "door" and variant in (None, "open"):
        objects = [without_leaf(o) if o.label == "door" else o for o in scene.objects]
        return dataclasses.replace(scene, objects=objects)
    if task != "desk" or variant != "pedestal":
        return scene
    from wheelchair_perception.drivers.synthetic.furniture import make_object

    old = scene.object("desk")
    b = old.box
    top = float(old.affordance.get("top_height_m", 0.74))
    desk = make_object(
        scene.materials,
        "desk",
        old.instance_id,
        float(b.center_m[0]),
        float(b.center_m[1]),
        float(b.yaw_rad),
        pedestal=True,
        length_m=PEDESTAL_DESK_LENGTH_M,
        top_height_m=top,
    )
    objects = [desk if o is old else o for o in scene.objects]
    return dataclasses.replace(scene, objects=objects)


def door_leaf_mask(obj: Any) -> np.ndarray:
    """(T,) True on the triangles of a door's leaf (closed or swung into the room).

    The leaf is the one cuboid whose corners all lie between the jambs' inner faces and under
    the head's underside (it stops 4 mm below it, and a swung leaf stays between the jambs in
    the wall's direction).

    Raises:
        ValueError: not exactly one cuboid found (the builder changed).
    """
    box = obj.box
    opening = float(obj.affordance["opening_width_m"])
    height = float(obj.affordance["opening_height_m"])
    c = np.asarray(box.center_m[:2], dtype=np.float64)
    a = np.array([math.cos(box.yaw_rad), math.sin(box.yaw_rad)])
    m = obj.mesh
    tri = m.vertices[m.triangles]  # (T, 3, 3)
    along = (tri[..., :2] - c) @ a
    leaf = np.all(np.abs(along) <= opening / 2 + 1e-6, axis=1) & np.all(
        tri[..., 2] <= height - 0.002, axis=1
    )
    if int(leaf.sum()) != LEAF_TRIANGLES:
        raise ValueError(f"door leaf: {int(leaf.sum())} triangles found, expected 12")
    return np.asarray(leaf)


def without_leaf(obj: Any) -> Any:
    """The door object without its leaf (an open doorway), the affordance saying so."""
    from wheelchair_perception.drivers.synthetic.mesh import Mesh

    m = obj.mesh
    keep = ~door_leaf_mask(obj)
    _, face = np.unique(m.face_ids()[keep], return_inverse=True)
    frame = Mesh(
        m.vertices,
        m.triangles[keep],
        m.uvs[keep],
        m.material[keep],
        m.texel_density[keep],
        face.astype(np.int32),
    )
    opening = float(obj.affordance["opening_width_m"])
    aff = dict(obj.affordance, leaf_open_deg=90.0, passage_width_m=opening, leaf=False)
    return dataclasses.replace(obj, mesh=frame, affordance=aff)


def door_state(aff: dict[str, Any]) -> tuple[str, float]:
    """(state, clear width in metres) of a door's ground truth.

    open: no leaf (the full opening); closed: the leaf shut (0 clear); ajar: what the swung
    leaf leaves (the builder's passage_width_m).
    """
    opening = float(aff["opening_width_m"])
    if not aff.get("leaf", True):
        return "open", opening
    deg = float(aff.get("leaf_open_deg", 0.0))
    if deg <= 0.0:
        return "closed", 0.0
    return "ajar", float(aff.get("passage_width_m", 0.0))


def passage_offset_m(aff: dict[str, Any]) -> float:
    """Where the clear passage's centre lies from the opening's centre along the door's length
    axis (+x of the object, away from the hinge), metres: the leaf hangs on the -x jamb."""
    state, clear = door_state(aff)
    if state != "ajar":
        return 0.0
    opening = float(aff["opening_width_m"])
    return (opening - clear) / 2.0
