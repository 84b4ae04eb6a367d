"""``perception bench speed2d``: full 2D recognition's cost per stage against its accuracy.

Every variant runs on the same frames of the 2D benchmark (its test renders and background-only
frames), back to back, variants interleaved per frame (the order rotates frame by frame), so a
load change on a shared machine hits every variant alike. One model is trained as
``perception bench 2d`` trains it (today's feature settings); a variant changes how the FRAME's
features are computed (pyramid level, SIFT settings, a grid-spread keypoint budget) and/or the
detector's FLANN search (checks, trees, neighbours). Times are CPU ms of the measuring thread
(``time.thread_time``) with ``cv2.setNumThreads(1)`` and BLAS limited to one thread.
"""

from __future__ import annotations

import copy
import json
import logging
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from threadpoolctl import threadpool_limits
from wheelchair_perception.plumbing.cliopts import CommandParser, add_log_arg
from wheelchair_perception.service.cli2d import setup_logging
from wheelchair_perception.service.vision2d.bof import BagOfFeatures
from wheelchair_perception.service.vision2d.datasets import (
    BENCHMARK_OBJECTS,
    Scene,
    benchmark_objects,
    benchmark_scenes,
    negative_scenes,
)
from wheelchair_perception.service.vision2d.detector import MultiViewDetector, View
from wheelchair_perception.service.vision2d.errors import Vision2DError
from wheelchair_perception.service.vision2d.features import FeatureConfig, extract_features
from wheelchair_perception.service.vision2d.model import Recognizer
from wheelchair_perception.service.vision2d.store import is_model_dir, load_model, save_model

from .vision2d_score import Tally, _pct
from .vision2d_train import FeatureCache, bof_training, photo_views

logger = logging.getLogger(__name__)

#: Issue 16's target for full recognition (features + BoF + verification), CPU ms per frame.
TARGET_MS = 50.0
#: Precision the target asks for, and how far recall may fall below today's (points).
TARGET_PRECISION = 0.99
TARGET_RECALL_POINTS = 2.0


@dataclass(frozen=True)
class Variant:
    """One configuration: frame features and detector search settings.

    Attributes:
        name: row label.
        features: FeatureConfig fields that differ from the model's (frames only).
        detector: MultiViewDetector search fields that differ (``checks``, ``knn``, ``trees``).
    """

    name: str
    features: dict[str, Any] = field(default_factory=dict)
    detector: dict[str, Any] = field(default_factory=dict)


#: Every variant's baseline: the settings before checks 16 became the detector's default.
TODAY_DETECTOR: dict[str, Any] = {"checks": 64}


def default_variants(max_features: int) -> list[Variant]:
    """The second session's set: grid budgets at scales 1.0/0.75/0.6, selected before or after
    the descriptors, all with checks 16; today's settings first (checks 64)."""
    grid = (8, 6)
    c16 = {"checks": 16}
    out = [
        Variant("today", detector=dict(TODAY_DETECTOR)),
        Variant("checks 16", detector=c16),
        Variant("scale 0.75, checks 16", {"pyramid_scale": 0.75}, c16),
        Variant("scale 0.6, checks 16", {"pyramid_scale": 0.6}, c16),
        Variant("scale 0.5, checks 16", {"pyramid_scale": 0.5}, c16),
    ]
    for scale in (1.0, 0.75, 0.6):
        for budget in (max_features // 2, round(max_features * 0.7)):
            feats: dict[str, Any] = {"max_features": budget, "keypoint_grid": grid}
            if scale != 1.0:
                feats["pyramid_scale"] = scale
            prefix = f"scale {scale}, " if scale != 1.0 else ""
            out.append(Variant(f"{prefix}grid budget {budget}, checks 16", feats, c16))
            if scale != 0.6:
                out.append(
                    Variant(
                        f"{prefix}grid budget {budget}, checks 16, describe selected",
                        {**feats, "describe_selected": True},
                        c16,
                    )
                )
    return out


def octave_variants(max_features: int) -> list[Variant]:
    """The first octave (``--set octave``): OpenCV doubles the frame, so ``pyramid_scale`` s
    puts the first octave at 2s × native; a smaller ``sift_sigma`` (1.6 s) keeps today's
    finest scale (0.8 full-resolution px) when the first octave is coarser. s = 0.5: the first
    octave at native resolution."""
    c16 = {"checks": 16}
    out = [
        Variant("today", detector=dict(TODAY_DETECTOR)),
        Variant("checks 16", detector=c16),
    ]
    for scale in (0.75, 0.6, 0.5):
        out.append(Variant(f"scale {scale}, checks 16", {"pyramid_scale": scale}, c16))
        for sigma in (round(1.6 * scale, 2), round(0.8 * scale + 0.8, 2)):
            out.append(
                Variant(
                    f"scale {scale}, sigma {sigma}, checks 16",
                    {"pyramid_scale": scale, "sift_sigma": sigma},
                    c16,
                )
            )
    half = max_features // 2
    out.append(
        Variant(
            f"scale 0.5, sigma 0.8, grid budget {round(max_features * 0.7)}, checks 16",
            {
                "pyramid_scale": 0.5,
                "sift_sigma": 0.8,
                "max_features": round(max_features * 0.7),
                "keypoint_grid": (8, 6),
            },
            c16,
        )
    )
    out.append(
        Variant(
            f"scale 0.5, sigma 0.8, grid budget {half}, checks 16",
            {
                "pyramid_scale": 0.5,
                "sift_sigma": 0.8,
                "max_features": half,
                "keypoint_grid": (8, 6),
            },
            c16,
        )
    )
    return out


def native_variants(max_features: int) -> list[Variant]:
    """The first octave at native resolution (``--set native``: scale 0.5, σ 0.8–1.2) with
    cheaper matching (checks 8/12, 2 trees, a smaller budget) toward the 50 ms target."""
    out = [
        Variant("today", detector=dict(TODAY_DETECTOR)),
        Variant("checks 16", detector={"checks": 16}),
    ]
    budget = round(max_features * 0.8)
    for sigma, checks, extra, trees in (
        (0.8, 16, {}, None),
        (1.0, 16, {}, None),
        (1.2, 16, {}, None),
        (0.8, 12, {}, None),
        (0.8, 8, {}, None),
        (1.0, 8, {}, None),
        (1.2, 8, {}, None),
        (1.0, 8, {}, 2),
        (1.0, 16, {"max_features": budget}, None),
        (1.0, 8, {"max_features": budget}, None),
    ):
        det: dict[str, Any] = {"checks": checks}
        name = f"scale 0.5, sigma {sigma}"
        if extra:
            name += f", budget {budget}"
        name += f", checks {checks}"
        if trees is not None:
            det["trees"] = trees
            name += f", trees {trees}"
        out.append(Variant(name, {"pyramid_scale": 0.5, "sift_sigma": sigma, **extra}, det))
    out.append(
        Variant(
            "scale 0.6, sigma 0.96, checks 8",
            {"pyramid_scale": 0.6, "sift_sigma": 0.96},
            {"checks": 8},
        )
    )
    return out


def lever_variants(max_features: int) -> list[Variant]:
    """The first session's set: today's settings first, then each lever alone, then
    combinations (``--set levers``)."""
    half = max_features // 2
    levers = [
        Variant("today", detector=dict(TODAY_DETECTOR)),
        Variant("scale 0.75", {"pyramid_scale": 0.75}),
        Variant("scale 0.5", {"pyramid_scale": 0.5}),
        Variant("octave layers 2", {"sift_octave_layers": 2}),
        Variant("contrast 0.02", {"sift_contrast_threshold": 0.02}),
        Variant(f"budget {half}", {"max_features": half}),
        Variant(f"grid 8x6 budget {half}", {"max_features": half, "keypoint_grid": (8, 6)}),
        Variant(f"grid 8x6 budget {max_features}", {"keypoint_grid": (8, 6)}),
        Variant("checks 32", detector={"checks": 32}),
        Variant("checks 16", detector={"checks": 16}),
        Variant("checks 16, trees 2", detector={"checks": 16, "trees": 2}),
        Variant("checks 16, knn 4", detector={"checks": 16, "knn": 4}),
        Variant("scale 0.5, checks 32", {"pyramid_scale": 0.5}, {"checks": 32}),
        Variant("scale 0.5, checks 16", {"pyramid_scale": 0.5}, {"checks": 16}),
        Variant("scale 0.5, checks 8", {"pyramid_scale": 0.5}, {"checks": 8}),
        Variant(
            "scale 0.5, contrast 0.005, checks 16",
            {"pyramid_scale": 0.5, "sift_contrast_threshold": 0.005},
            {"checks": 16},
        ),
        Variant(
            f"scale 0.5, budget {half}, checks 16",
            {"pyramid_scale": 0.5, "max_features": half},
            {"checks": 16},
        ),
        Variant(
            f"scale 0.75, grid budget {half}, checks 16",
            {"pyramid_scale": 0.75, "max_features": half, "keypoint_grid": (8, 6)},
            {"checks": 16},
        ),
        Variant(
            f"scale 0.5, grid budget {half}, checks 16",
            {"pyramid_scale": 0.5, "max_features": half, "keypoint_grid": (8, 6)},
            {"checks": 16},
        ),
    ]
    # Checks 64 unless the variant says otherwise: the rows keep the first session's meaning.
    return [Variant(v.name, v.features, {**TODAY_DETECTOR, **v.detector}) for v in levers]


#: ``--set`` choices.
VARIANT_SETS: dict[str, Callable[[int], list[Variant]]] = {
    "budget": default_variants,
    "levers": lever_variants,
    "octave": octave_variants,
    "native": native_variants,
}


@dataclass
class SpeedSettings:
    """Sizes of one run (full or ``--quick``)."""

    labels: list[str]
    train_per_class: int
    test_per_class: int
    negatives: int
    vocab_size: int
    max_features: int
    seed: int = 0


def settings(quick: bool, seed: int = 0) -> SpeedSettings:
    """The benchmark's recognition set (as ``bench 2d``), or a bounded smoke version (< 60 s)."""
    if quick:
        return SpeedSettings(["astronaut", "coins"], 3, 2, 2, 150, 500, seed)
    return SpeedSettings(list(BENCHMARK_OBJECTS), 30, 20, 50, 2000, 1000, seed)


class _Row:
    """Per-variant accumulator: CPU ms per stage and the P/R tally."""

    STAGES = ("features", "bof", "verification", "total")

    def __init__(self) -> None:
        self.ms: dict[str, list[float]] = {k: [] for k in self.STAGES}
        self.wall_split: dict[str, list[float]] = {
            k: [] for k in ("quantization", "svm", "matching", "homography", "refine")
        }
        self.keypoints: list[int] = []
        self.tally = Tally()
        self.false_on_negatives = 0


def _build_model(
    s: SpeedSettings, model_dir: Path | None = None
) -> tuple[Recognizer, Callable[[], dict[str, list[View]]], list[Scene], list[Scene], float]:
    """Train as ``bench 2d`` does (same seeds, scenes, views, vocabulary), or load the model a
    previous run saved in ``model_dir``; returns the model, its detector views (computed on
    demand: only a ``trees`` variant needs them), the test renders, the background-only frames
    and the training (or loading) seconds."""
    t0 = time.perf_counter()
    all_photos = benchmark_objects()
    photos = {k: all_photos[k] for k in s.labels}
    cache = FeatureCache(s.max_features)
    test = list(
        benchmark_scenes(s.seed + 2000, s.test_per_class, objects=all_photos, labels=s.labels)
    )
    negs = list(negative_scenes(s.seed + 3000, s.negatives))
    main = FeatureConfig().descriptor
    views_memo: dict[str, list[View]] = {}

    def views() -> dict[str, list[View]]:
        if not views_memo:
            views_memo.update(photo_views(photos, cache, main, True))
        return views_memo

    if model_dir is not None and is_model_dir(model_dir):
        model = load_model(model_dir)
        if sorted(model.classes) != sorted(s.labels) or model.bof.vocab_size != s.vocab_size:
            raise ValueError(f"{model_dir}: a model of other classes or vocabulary size")
        logger.info("event=speed_model_loaded dir=%s", model_dir)
        return model, views, test, negs, time.perf_counter() - t0
    train = list(
        benchmark_scenes(s.seed + 1000, s.train_per_class, objects=all_photos, labels=s.labels)
    )
    x, y = bof_training(photos, train, cache, main)
    bof = BagOfFeatures(s.vocab_size, descriptor=main, random_state=s.seed).fit(x, y)
    model = Recognizer(cache.config(main), bof, MultiViewDetector().fit(views()))
    if model_dir is not None:
        save_model(model, model_dir)
        logger.info("event=speed_model_saved dir=%s", model_dir)
    return model, views, test, negs, time.perf_counter() - t0


def _variant_models(
    model: Recognizer, views: Callable[[], dict[str, list[View]]], variants: list[Variant]
) -> list[Recognizer]:
    """One Recognizer per variant sharing the model's BoF and (unless trees change) indexes."""
    by_trees: dict[int, MultiViewDetector] = {model.detector.trees: model.detector}
    out: list[Recognizer] = []
    for v in variants:
        trees = int(v.detector.get("trees", model.detector.trees))
        if trees not in by_trees:
            by_trees[trees] = MultiViewDetector(trees=trees).fit(views())
        det = copy.copy(by_trees[trees])
        for k, val in v.detector.items():
            if k != "trees":
                setattr(det, k, val)
        cfg = model.feature_config.model_copy(update=v.features)
        out.append(Recognizer(cfg, model.bof, det, gate=model.gate, max_classes=model.max_classes))
    return out


def _measure(model: Recognizer, scene: Scene, row: _Row, negative: bool) -> None:
    """One frame through one variant: CPU ms per stage, detections scored."""
    t0 = time.thread_time()
    feats = extract_features(scene.image, model.feature_config)
    t1 = time.thread_time()
    wall: dict[str, float] = {}
    dets = model.detect_features(feats, timings=wall)
    t2 = time.thread_time()
    # CPU time after features, split between BoF and verification in the wall-clock proportion
    # detect_features measured (the two stages run back to back on this thread).
    after = (t2 - t1) * 1e3
    bof_wall = wall.get("quantization", 0.0) + wall.get("svm", 0.0)
    ver_wall = wall.get("matching", 0.0) + wall.get("homography", 0.0) + wall.get("refine", 0.0)
    share = bof_wall / (bof_wall + ver_wall) if bof_wall + ver_wall > 0 else 0.0
    row.ms["features"].append((t1 - t0) * 1e3)
    row.ms["bof"].append(after * share)
    row.ms["verification"].append(after * (1.0 - share))
    row.ms["total"].append((t2 - t0) * 1e3)
    for k in row.wall_split:
        row.wall_split[k].append(wall.get(k, 0.0))
    row.keypoints.append(len(feats))
    if negative:
        row.false_on_negatives += len(dets)
    else:
        row.tally.add(dets, scene)


def run_speed(
    s: SpeedSettings, variants: list[Variant] | None = None, model_dir: Path | None = None
) -> dict[str, Any]:
    """Train once (or load ``model_dir``), then measure every variant on the same frames;
    JSON-ready results."""
    t_start = time.perf_counter()
    cv2.setNumThreads(1)
    vs = variants if variants is not None else default_variants(s.max_features)
    with threadpool_limits(limits=1):
        model, views, test, negs, train_s = _build_model(s, model_dir)
        models = _variant_models(model, views, vs)
        rows = [_Row() for _ in vs]
        frames = [(sc, False) for sc in test] + [(sc, True) for sc in negs]
        for i, (scene, negative) in enumerate(frames):
            # Rotate the order per frame: no variant always runs first (cold caches) or last.
            for j in range(len(vs)):
                k = (i + j) % len(vs)
                _measure(models[k], scene, rows[k], negative)
            logger.debug("event=speed_frame i=%d of=%d", i + 1, len(frames))
    base = rows[0]
    out_rows: list[dict[str, Any]] = []
    for v, m, row in zip(vs, models, rows, strict=True):
        t = row.tally.as_dict()
        recall_pts = None
        if t["recall"] is not None and base.tally.recall is not None:
            recall_pts = 100.0 * (t["recall"] - base.tally.recall)
        total = float(np.mean(row.ms["total"]))
        meets = (
            total <= TARGET_MS
            and (t["precision"] or 0.0) >= TARGET_PRECISION
            and recall_pts is not None
            and recall_pts >= -TARGET_RECALL_POINTS
        )
        out_rows.append(
            {
                "name": v.name,
                "feature_config": m.feature_config.model_dump(mode="json"),
                "detector": {k: getattr(m.detector, k) for k in ("checks", "trees", "knn")},
                "frames_measured": len(row.ms["total"]),
                "keypoints_mean": float(np.mean(row.keypoints)),
                "cpu_ms_mean": {k: float(np.mean(x)) for k, x in row.ms.items()},
                "cpu_ms_median": {k: float(np.median(x)) for k, x in row.ms.items()},
                "cpu_ms_p95_total": float(np.percentile(row.ms["total"], 95)),
                "wall_ms_mean": {k: float(np.mean(x)) for k, x in row.wall_split.items()},
                **t,
                "recall_points_vs_today": recall_pts,
                "corner_error": _pct(row.tally.corner_errors),
                "false_detections_on_negatives": row.false_on_negatives,
                "meets_target": bool(meets),
            }
        )
    return {
        "settings": dict(s.__dict__),
        "frames": {"test_renders": len(test), "negatives": len(negs)},
        "train_s": train_s,
        "target": {
            "total_cpu_ms": TARGET_MS,
            "precision": TARGET_PRECISION,
            "recall_points_below_today": TARGET_RECALL_POINTS,
        },
        "timing": "CPU ms (time.thread_time), one thread, variants interleaved per frame; "
        "bof/verification split in the wall-clock proportion detect_features measured",
        "variants": out_rows,
        "seconds": time.perf_counter() - t_start,
    }


def table(res: dict[str, Any]) -> str:
    """The results as a Markdown table (the one docs/PERFORMANCE.md shows)."""
    lines = [
        "| variant | keypoints | features ms | BoF ms | verification ms | total ms | p95 ms "
        "| precision | recall | Δ recall pts | false det. (negatives) | target |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]

    def f(v: float | None, nd: int = 2) -> str:
        return "–" if v is None else f"{v:.{nd}f}"

    for r in res["variants"]:
        ms = r["cpu_ms_mean"]
        lines.append(
            f"| {r['name']} | {r['keypoints_mean']:.0f} | {ms['features']:.1f} | {ms['bof']:.1f} "
            f"| {ms['verification']:.1f} | {ms['total']:.1f} | {r['cpu_ms_p95_total']:.1f} "
            f"| {f(r['precision'], 3)} | {f(r['recall'], 3)} "
            f"| {f(r['recall_points_vs_today'], 1)} | {r['false_detections_on_negatives']} "
            f"| {'yes' if r['meets_target'] else 'no'} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """``perception bench speed2d --out DIR [--quick] [--seed N] [--set S] [--model DIR]``."""
    p = CommandParser(
        prog="perception bench speed2d",
        description="Per-stage CPU time of full 2D recognition and its precision/recall, for "
        "feature and matching variants on the same frames (issue 16, point 1).",
    )
    p.add_argument("--out", type=Path, required=True, help="folder for results_2d_speed.json")
    p.add_argument("--quick", action="store_true", help="bounded smoke version (< 60 s)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--set",
        choices=sorted(VARIANT_SETS),
        default="budget",
        help="variants: 'budget' (grid budgets before/after the descriptors, checks 16; the "
        "default), 'octave' (the first octave's resolution and blur), 'native' (the first "
        "octave at native resolution with cheaper matching) or 'levers' (the first session's "
        "single levers and combinations)",
    )
    p.add_argument(
        "--model",
        type=Path,
        default=None,
        help="model folder: loaded when it holds a model of these settings, otherwise the "
        "trained model is saved there (saves the training on the next run)",
    )
    add_log_arg(p, daemon=False)
    args = p.parse_args(argv)
    setup_logging(args.log_level)
    load0 = _load()
    s = settings(args.quick, args.seed)
    try:
        res = run_speed(s, VARIANT_SETS[args.set](s.max_features), args.model)
    except (ValueError, OSError, Vision2DError) as exc:
        p.error(str(exc))
    res["load_average"] = {"start": load0, "end": _load()}
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "results_2d_speed.json"
    path.write_text(json.dumps(res, indent=1) + "\n")
    print(table(res))
    print(
        f"wrote {path} ({res['seconds']:.0f} s; {res['frames']['test_renders']} renders + "
        f"{res['frames']['negatives']} negatives; load {load0} → {res['load_average']['end']})"
    )
    return 0


def _load() -> float | None:
    try:
        import os

        return round(os.getloadavg()[0], 2)
    except OSError:
        return None


if __name__ == "__main__":
    sys.exit(main())
