"""``perception bench enroll``: teach a model an object from a 10 s synthetic pass, then score it.

A camera swings ±45° round a printed cabinet (``bench/enroll_pass.py``) at 15 Hz for 10 s; the
cabinet is enrolled without ``--box`` (the depth cluster at the image centre) into a 10-class
model that does not know it (door, desk, bed, box and six photos; trained once and cached),
on one core. Then:

- recognition of the new class from 52 viewpoints the pass did not keep — yaw within the
  pass's ±45°, other pitches and distances, new sensor noise — precision and recall (a
  detection is right when its box overlaps the truth by IoU ≥ 0.5; false positives also
  counted on the other classes' test images);
- the thesis's 5 % corner criterion on the enrolled quadrilateral (its corners cast on the
  plane fitted to the first frame's depth, projected into each test view);
- the 3D size of each recognized view (the 3D stage on the detection) against the truth;
- the other classes' TP/FP/FN on their own test images, before and after enrolment.

``--quick`` (tests): a 3 s pass at 8 Hz into a 2-class photo model, 6 test views.

``--swap``: the model swap's targets instead (the enrolled model swapped into a running service
under 30 Hz input: frames lost or reordered, the first detection of the new class;
``bench/enroll_swap.py``).
"""

from __future__ import annotations

import json
import logging
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from threadpoolctl import threadpool_limits
from wheelchair_perception.plumbing.cliopts import CommandParser, add_log_arg
from wheelchair_perception.plumbing.logs import setup_logging

from .enroll_eval import (
    TestImage,
    changed_classes,
    enrolled_plane,
    new_class_tests,
    score_classes,
    score_new_class,
)
from .enroll_pass import PassRenderer, Pose, object_scene, orbit
from .results_md import write_block

log = logging.getLogger(__name__)

LABEL = "cabinet"
BASE_FURNITURE = ("door", "desk", "bed", "box")
BASE_PHOTOS = ("page", "logo", "brick", "retina", "horse", "moon")
QUICK_PHOTOS = ("logo", "retina")
#: Distance of the pass and of the furniture test views, metres (bigger objects further).
DISTANCE_M = {"cabinet": 2.5, "box": 1.6, "desk": 3.0, "door": 4.0, "bed": 4.0}
BEGIN = "<!-- BEGIN ENROLL -->"
END = "<!-- END ENROLL -->"
#: The block goes after the 2D module's.
AFTER = "<!-- END 2D -->"


def _photo(name: str) -> np.ndarray:
    from wheelchair_perception.service.vision2d.datasets import skimage_photo

    photo = skimage_photo(name)
    s = 400 / max(photo.shape[:2])
    return cv2.resize(photo, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)


def _train_base(furniture: tuple[str, ...], photos: tuple[str, ...], words: int) -> Any:
    """A base model of furniture training views (the demo's renders) and photos (15° sets)."""
    from wheelchair_perception.service.vision2d.augment import synthesize_views
    from wheelchair_perception.service.vision2d.bof import BagOfFeatures
    from wheelchair_perception.service.vision2d.datasets import load_caltech
    from wheelchair_perception.service.vision2d.features import FeatureConfig
    from wheelchair_perception.service.vision2d.model import TrainingImage, train_recognizer

    from .demo import cache_dir, demo_model

    items: list[TrainingImage] = []
    if furniture:
        demo_model(progress=True)  # renders the furniture's training views into the cache
        views_root = next((cache_dir() / "views").glob("synthetic-*"))
        with tempfile.TemporaryDirectory() as tmp:
            for lab in furniture:
                (Path(tmp) / lab).symlink_to(views_root / lab)
            items += [
                TrainingImage(s.load(), s.label, s.corners_px, name=s.path.name)
                for s in load_caltech(tmp)
            ]
    for lab in photos:
        for i, v in enumerate(synthesize_views(_photo(lab))):
            items.append(TrainingImage(v.image, lab, np.asarray(v.corners_px), name=f"{lab}_{i}"))
    model, _ = train_recognizer(
        items,
        feature_config=FeatureConfig(descriptor="sift", max_features=1000),
        bof=BagOfFeatures(words, random_state=0),
        metadata={"bench": "enroll-base"},
    )
    return model


def base_model(quick: bool) -> Any:
    """The model the cabinet is enrolled into (the full one cached after its first training)."""
    from wheelchair_perception.service.vision2d.store import load_model, save_model

    from .demo import cache_dir, recipe_digest

    if quick:
        return _train_base((), QUICK_PHOTOS, 200)
    recipe = {"furniture": BASE_FURNITURE, "photos": BASE_PHOTOS, "words": 2000, "v": 1}
    out = cache_dir() / "models" / f"enroll-base-{recipe_digest(recipe)}"
    if not (out / "manifest.json").exists():
        print(f"training the 10-class base model (first use only) into {out} …", file=sys.stderr)
        save_model(_train_base(BASE_FURNITURE, BASE_PHOTOS, 2000), out)
    return load_model(out)


def _base_tests(furniture: tuple[str, ...], photos: tuple[str, ...], n: int) -> list[TestImage]:
    """Test images of the base classes: furniture renders and photo scenes they never saw."""
    from wheelchair_perception.service.vision2d.datasets import benchmark_scenes

    out: list[TestImage] = []
    yaws = np.linspace(-35.0, 35.0, n)
    for lab in furniture:
        pr = PassRenderer(object_scene(lab), seed=7)
        for i, yaw in enumerate(yaws):
            pose = Pose(float(yaw), 12.0, DISTANCE_M.get(lab, 3.0))
            _, res = pr.render(pose, 20_000 + i)
            gt = res.object(lab)
            if gt is not None:
                out.append(TestImage(res.color, lab, gt.corners_px))
    objs = {lab: _photo(lab) for lab in photos}
    for s in benchmark_scenes(5, n, objects=objs, labels=list(photos)):
        out.append(TestImage(s.image, s.label, s.corners_px))
    return out


def _test_poses(quick: bool) -> list[Pose]:
    if quick:
        return [Pose(y, 10.0, 2.7) for y in (-25.0, -8.0, 12.0, 30.0)]
    yaws = np.arange(-45.0, 45.1, 7.5)
    return [Pose(float(y), p, d) for y in yaws for p in (8.0, 20.0) for d in (2.2, 3.0)]


def run(quick: bool) -> dict[str, Any]:
    """The whole benchmark; returns the JSON document."""
    from wheelchair_perception.service.enroll import EnrollConfig, enroll
    from wheelchair_perception.service.enroll.follow import FollowConfig

    seconds, rate = (3.0, 8.0) if quick else (10.0, 15.0)
    renderer = PassRenderer(object_scene(LABEL), seed=1)
    poses = orbit(seconds, rate, 45.0, 15.0, DISTANCE_M[LABEL])
    frames = [renderer.render(p, i)[0] for i, p in enumerate(poses)]
    base = base_model(quick)
    furniture = () if quick else BASE_FURNITURE
    photos = QUICK_PHOTOS if quick else BASE_PHOTOS
    base_tests = _base_tests(furniture, photos, 2 if quick else 6)
    T_wc0 = renderer.render(poses[0], 0)[1].world_from_camera
    plane = enrolled_plane(frames[0], T_wc0)
    test_poses = _test_poses(quick)
    tests = new_class_tests(renderer, LABEL, test_poses, plane)
    cv2.setNumThreads(1)
    with threadpool_limits(limits=1):
        marks: dict[str, float] = {}
        t0 = time.perf_counter()
        model, summary = enroll(
            frames,
            LABEL,
            base=base,
            source="bench:synthetic-pass",
            progress=lambda stage, _d: marks.setdefault(stage, time.perf_counter() - t0),
        )
        enroll_s = time.perf_counter() - t0
        before = score_classes(base, base_tests)
        after = score_classes(model, base_tests)
        new = score_new_class(model, LABEL, tests, base_tests)
        # The same with the tracked quadrilateral as every view's corners (the planar choice).
        quad_cfg = EnrollConfig(follow=FollowConfig(view_corners="quad"))
        quad_model, _ = enroll(frames, LABEL, base=base, config=quad_cfg)
        quad = score_new_class(quad_model, LABEL, tests, base_tests)
        # The masks searched in the tracked quadrilateral only (an oblique view's side cut off).
        narrow_cfg = EnrollConfig(follow=FollowConfig(mask_grow=0.0))
        narrow_model, _ = enroll(frames, LABEL, base=base, config=narrow_cfg)
        narrow = score_new_class(narrow_model, LABEL, tests, base_tests)
        # Every one-vs-all SVM refitted instead of the new class's alone.
        all_model, _ = enroll(frames, LABEL, base=base, config=EnrollConfig(refit="all"))
        after_all = score_classes(all_model, base_tests)
        new_all = score_new_class(all_model, LABEL, tests, base_tests)
    return {
        "benchmark": "enroll",
        "quick": quick,
        "pass": {
            "label": LABEL,
            "seconds": seconds,
            "rate_hz": rate,
            "frames": len(frames),
            "yaw_range_deg": 45.0,
            "pitch_deg": 15.0,
            "distance_m": DISTANCE_M[LABEL],
            "truth_size_lwh_m": [round(float(v), 4) for v in tests[0].size_lwh or ()]
            if tests
            else None,
        },
        "enroll": {
            **summary.to_dict(),
            "seconds_one_core": round(enroll_s, 2),
            # When each stage began, s after the start (find, follow, train).
            "stage_start_s": {k: round(v, 2) for k, v in marks.items()},
        },
        "test": {
            "pitches_deg": sorted({q.pitch_deg for q in test_poses}),
            "distances_m": sorted({q.distance_m for q in test_poses}),
        },
        "base_classes": base.classes,
        "max_classes": base.max_classes,
        "new_class": {"test_views": len(tests), **new.as_dict()},
        "truth_box_misses": new.truth_box_misses(),
        "per_view": new.per_view,
        "new_class_quad_corners": {"test_views": len(tests), **quad.as_dict()},
        "new_class_mask_in_quad": {"test_views": len(tests), **narrow.as_dict()},
        "refit_all": {
            "new_class": {"test_views": len(tests), **new_all.as_dict()},
            "base_after": {c: t.as_dict() for c, t in after_all.items() if c != LABEL},
            "base_changed": changed_classes(before, after_all, LABEL),
        },
        "base_before": {c: t.as_dict() for c, t in before.items()},
        "base_after": {c: t.as_dict() for c, t in after.items() if c != LABEL},
        "base_changed": changed_classes(before, after, LABEL),
        "base_test_images": len(base_tests),
    }


def _fmt(v: Any, pct: bool = False) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "–"
    return f"{100 * v:.1f} %" if pct else f"{v}"


def _changed_text(doc: dict[str, Any], changed: dict[str, Any]) -> str:
    shown = ", ".join(
        f"{c} {v['before']['tp']}→{v['after']['tp']} TP, {v['before']['fp']}→{v['after']['fp']} FP"
        for c, v in changed.items()
    )
    return f"{len(changed)} of {len(doc['base_before'])}" + (f" ({shown})" if shown else "")


def _misses_text(m: dict[str, Any]) -> str:
    if not m["views"]:
        return "it misses no view"
    sides = [
        f"{name} in {k} ({100 * lo:+.1f}..{100 * hi:+.1f} cm)"
        for name, k, (lo, hi) in zip(("l", "w", "h"), m["by_side"], m["range_m"], strict=True)
        if k
    ]
    return f"of the {m['views']} views it has beyond 2 cm, the side beyond is " + ", ".join(sides)


def markdown(doc: dict[str, Any]) -> str:
    """The docs/RESULTS.md section."""
    e, p, t = doc["enroll"], doc["pass"], doc["test"]
    n, m, q = doc["new_class"], doc["new_class_mask_in_quad"], doc["new_class_quad_corners"]
    r = doc["refit_all"]
    rn = r["new_class"]

    def cm(values: list[float] | None) -> str:
        return " × ".join(f"{100 * v:+.1f}" for v in values) + " cm" if values else "–"

    def row(name: str, key: str, target: str = "", pct: bool = True) -> str:
        cells = " | ".join(_fmt(c[key], pct) for c in (n, m, q))
        return f"| {name} | {cells} | {target} |"

    tally = " | ".join(f"{c['tp']} / {c['fp']} / {c['fn']}" for c in (n, m, q))
    signed = " | ".join(cm(c["size_error_signed_median_m"]) for c in (n, m, q))
    signed_alone = " | ".join(cm(c["measured_size_error_signed_median_m"]) for c in (n, m, q))
    size = e.get("size_lwh_m")
    truth = doc["pass"].get("truth_size_lwh_m")
    size_text = (
        f"measured size {' × '.join(f'{v:.3f}' for v in size)} m (truth "
        f"{' × '.join(f'{v:.3f}' for v in truth)} m)"
        if size and truth
        else "size not measured"
    )
    lines = [
        "## Enrolment from a synthetic pass (`perception bench enroll`, issue 18)",
        "",
        f"A {p['seconds']:g} s pass at {p['rate_hz']:g} Hz ({p['frames']} frames) swinging "
        f"±{p['yaw_range_deg']:g}° round the printed `{p['label']}` at {p['distance_m']} m, "
        f"camera {p['pitch_deg']:g}° down, Kinect noise; enrolled without `--box` into a "
        f"{len(doc['base_classes'])}-class model that did not know it, on one core. Test: "
        f"{n['test_views']} viewpoints the pass did not keep (yaw within ±45°, pitch "
        f"{t['pitches_deg']}°, {t['distances_m']} m, new noise); the other classes on "
        f"{doc['base_test_images']} images of their own. A detection is right when its box "
        "overlaps the true box's image rectangle by IoU ≥ 0.5. Columns: each kept view's "
        "corners are the box of its depth mask, the mask searched in the tracked "
        "quadrilateral's box grown by its size on every side with the tracked points as seeds "
        "(the default); the same with the mask searched in the quadrilateral only "
        "(`mask_grow=0`, how views were masked before); or the tracked quadrilateral itself. "
        "Measured on the shared 2-core machine (times vary with its load).",
        "",
        f"Views kept: {e['views']} (estimated yaw {e['yaw_deg'][0]:+.0f}..{e['yaw_deg'][1]:+.0f}°, "
        f"pitch {e['pitch_deg'][0]:+.0f}..{e['pitch_deg'][1]:+.0f}°); enrol time on one core "
        f"{e['seconds_one_core']:.1f} s (target ≤ 30 s); other classes changed: "
        f"{_changed_text(doc, doc['base_changed'])} (target: unchanged); {size_text}.",
        "",
        "| figure | view corners: mask box | mask box, mask in the quad only | tracked quad "
        "| target |",
        "|---|---|---|---|---|",
        row("precision", "precision", "≥ 99 %"),
        row("recall", "recall", "≥ 90 %"),
        f"| TP / FP / missed | {tally} | |",
        row("corners within 5 % of the true box's rectangle", "corner_box_within_5pct", "5 %"),
        row(
            "corners within 5 %, enrolled quad on its plane (planar criterion)",
            "corner_plane_within_5pct",
            "5 %",
        ),
        row("3D size within 2 cm, every side (the enrolled size known)", "size_within_2cm", "2 cm"),
        f"| 3D size error, median l × w × h (signed) | {signed} | |",
        row("3D size within 2 cm, measured alone (no size known)", "measured_size_within_2cm"),
        f"| 3D size error measured alone, median (signed) | {signed_alone} | |",
        row(
            "3D stage on the true box, measured alone, within 2 cm (reference)",
            "truth_box_size_within_2cm",
        ),
        "",
        "The 3D stage is run as it treats a label a user enrolled: without the built-in class "
        f"prior for `{p['label']}` (the default config's, the test object's own depth), with "
        "only the size enrolment measured: each kept view's box of its depth mask, the 75th "
        "percentile of length and width over the views (a box seen at a grazing angle loses "
        "the far end of its face at the silhouette's edge, so each view's is a lower bound; the "
        "width over the views that saw one), the median height. A detection of the class "
        "carries that size (`Detection2D.known_size_m`) and the 3D stage extends a footprint "
        "narrower than it away from the camera. Of the detections, "
        f"{n['prior_used']} were completed so, {n['prior_within_2cm']} of them within 2 cm. "
        "The reference row is the 3D stage alone on the true box of the same views: "
        f"{_misses_text(doc['truth_box_misses'])}. "
        "A detection's corners are a kept view's corners "
        "mapped by the homography of the object's dominant plane: when the view's mask was "
        "searched in the tracked quadrilateral only, an oblique view's side was cut off the "
        "mask, its box and so the detection's (the width, here the cabinet's depth, suffered); "
        "searched around it with the tracked points choosing the cluster, the mask holds the "
        "whole object as seen from there.",
        "",
        "The new class is added by fitting its own one-vs-all SVM and Platt calibration "
        "(negatives: the base's stored views); the other classes keep theirs exactly (their "
        "probabilities can still move a little: they are normalised over the classes, and at "
        f"most {doc['max_classes']} classes are verified per image). Refitting every SVM "
        "instead (`refit='all'`): "
        f"other classes changed {_changed_text(doc, r['base_changed'])}; the new class "
        f"{_fmt(rn['precision'], True)} precision, {_fmt(rn['recall'], True)} recall "
        f"({rn['tp']} / {rn['fp']} / {rn['fn']}).",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """``perception bench enroll [--out DIR] [--results-md PATH] [--quick] [--swap]``."""
    ap = CommandParser(prog="perception bench enroll", description=__doc__)
    ap.add_argument("--out", type=Path, default=Path("out/bench"))
    ap.add_argument("--results-md", type=Path, default=None, help="update this RESULTS.md")
    ap.add_argument("--quick", action="store_true", help="a short pass, a small model")
    ap.add_argument(
        "--swap",
        action="store_true",
        help="instead: the model swap under 30 Hz input through a real serve (enroll_swap.py)",
    )
    add_log_arg(ap, daemon=False)
    args = ap.parse_args(argv)
    setup_logging(args.log_level)
    if args.swap:
        from .enroll_swap import main_swap

        return main_swap(args.out, args.quick)
    doc = run(args.quick)
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "enroll.json"
    path.write_text(json.dumps(doc, indent=2) + "\n")
    section = markdown(doc)
    print(section)
    print(f"\nwrote {path}")
    if args.results_md is not None:
        write_block(args.results_md, BEGIN, END, section, after=AFTER)
        print(f"updated {args.results_md}")
    return 0
