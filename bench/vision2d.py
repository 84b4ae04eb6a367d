"""``perception bench 2d``: the thesis's 2D evaluation (§6.2–6.3) reproduced on real photos."""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from threadpoolctl import threadpool_limits
from tqdm import tqdm
from wheelchair_perception.service.cli2d import (
    confusion_percent,
    error_rate,
    plot_confusion,
    setup_logging,
)
from wheelchair_perception.service.vision2d.augment import synthesize_views
from wheelchair_perception.service.vision2d.bof import BagOfFeatures
from wheelchair_perception.service.vision2d.datasets import (
    BACKGROUND_SOURCES,
    BENCHMARK_OBJECTS,
    Scene,
    benchmark_objects,
    benchmark_scenes,
    negative_scenes,
    render_scene,
)
from wheelchair_perception.service.vision2d.detector import Detection2D, MultiViewDetector, View
from wheelchair_perception.service.vision2d.features import (
    FeatureConfig,
    Features,
    extract_features,
)
from wheelchair_perception.service.vision2d.geometry import corner_error_fraction, rect_corners
from wheelchair_perception.service.vision2d.model import Recognizer

logger = logging.getLogger(__name__)

RESULTS_BEGIN = "<!-- BEGIN 2D -->"
RESULTS_END = "<!-- END 2D -->"

#: A detection is correct when its label is right and its mean corner error is at most this
#: fraction of the ground-truth diagonal.
CORNER_TOLERANCE = 0.05


@dataclass
class BenchSettings:
    """Sizes of one benchmark run (full or ``--quick``)."""

    labels: list[str]
    train_per_class: int
    test_per_class: int
    negatives: int
    k_values: list[int]
    curve_reps: int
    pitch_values: list[float]
    yaw_values: list[float]
    beta_values: list[float]
    sigma_values: list[float]
    descriptors: list[str]
    timing_frames: int
    renders: bool
    max_features: int = 1000
    seed: int = 0
    extra: dict[str, Any] = field(default_factory=dict)


def settings(quick: bool, seed: int = 0) -> BenchSettings:
    """The full benchmark, or a bounded smoke version (< 60 s) for the test suite."""
    if quick:
        return BenchSettings(
            labels=["astronaut", "coins"],
            train_per_class=3,
            test_per_class=2,
            negatives=3,
            k_values=[50, 150],
            curve_reps=1,
            pitch_values=[0.0, 45.0],
            yaw_values=[0.0, 45.0],
            beta_values=[-0.5, 0.5],
            sigma_values=[0.0, 3.0],
            descriptors=["rootsift", "orb"],
            timing_frames=3,
            renders=False,
            max_features=500,
            seed=seed,
        )
    return BenchSettings(
        labels=list(BENCHMARK_OBJECTS),
        train_per_class=30,
        test_per_class=20,
        negatives=50,
        k_values=[100, 500, 1000, 2000, 3000],
        curve_reps=2,
        pitch_values=[0.0, 15.0, 30.0, 45.0, 60.0, 75.0],
        yaw_values=[0.0, 15.0, 30.0, 45.0, 60.0, 75.0],
        beta_values=[-1.0, -0.75, -0.5, -0.25, 0.0, 0.25, 0.5, 0.75, 1.0],
        sigma_values=[0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
        descriptors=["sift", "rootsift", "orb", "akaze"],
        timing_frames=40,
        renders=True,
        seed=seed,
    )


# ---------------------------------------------------------------------------- scoring
def score_frame(dets: Sequence[Detection2D], scene: Scene) -> tuple[int, int, float | None]:
    """(correct detections (0 or 1), detections, corner error of the correct one).

    A detection is correct when its label is the scene's and its mean corner error is at most
    ``CORNER_TOLERANCE`` of the ground-truth diagonal; a second detection of the same object is a
    false one.
    """
    if scene.label is None or scene.corners_px is None:
        return 0, len(dets), None
    best: float | None = None
    for d in dets:
        if d.label == scene.label:
            err = corner_error_fraction(d.corners_px, scene.corners_px)
            if err <= CORNER_TOLERANCE and (best is None or err < best):
                best = err
    return (1 if best is not None else 0), len(dets), best


@dataclass
class Tally:
    """P/R accumulator: recall = correct / objects, precision = correct / detections."""

    objects: int = 0
    correct: int = 0
    detections: int = 0
    corner_errors: list[float] = field(default_factory=list)

    def add(self, dets: Sequence[Detection2D], scene: Scene) -> None:
        c, n, err = score_frame(dets, scene)
        self.objects += scene.label is not None
        self.correct += c
        self.detections += n
        if err is not None:
            self.corner_errors.append(err)

    @property
    def recall(self) -> float | None:
        return self.correct / self.objects if self.objects else None

    @property
    def precision(self) -> float | None:
        return self.correct / self.detections if self.detections else None

    def as_dict(self) -> dict[str, Any]:
        return {
            "objects": self.objects,
            "correct": self.correct,
            "detections": self.detections,
            "precision": self.precision,
            "recall": self.recall,
        }


def _pct(values: Sequence[float]) -> dict[str, Any]:
    if not values:
        return {"n": 0, "mean_pct": None, "median_pct": None, "p95_pct": None, "max_pct": None}
    a = 100.0 * np.asarray(values)
    return {
        "n": int(a.size),
        "mean_pct": float(a.mean()),
        "median_pct": float(np.median(a)),
        "p95_pct": float(np.percentile(a, 95)),
        "max_pct": float(a.max()),
    }


# ---------------------------------------------------------------------------- model building
class FeatureCache:
    """Features of every benchmark image, computed once per descriptor."""

    def __init__(self, max_features: int) -> None:
        self.max_features = max_features
        self._store: dict[tuple[str, str], Features] = {}

    def config(self, descriptor: str) -> FeatureConfig:
        return FeatureConfig(descriptor=descriptor, max_features=self.max_features)  # type: ignore[arg-type]

    def get(self, key: str, image: np.ndarray, descriptor: str) -> Features:
        k = (descriptor, key)
        if k not in self._store:
            self._store[k] = extract_features(image, self.config(descriptor))
        return self._store[k]


def photo_views(
    photos: dict[str, np.ndarray], cache: FeatureCache, descriptor: str, multi_view: bool
) -> dict[str, list[View]]:
    """Detector views per class: the photo alone (single view) or its 15° synthetic set."""
    out: dict[str, list[View]] = {}
    for label, img in photos.items():
        synth = (
            synthesize_views(img)
            if multi_view
            else synthesize_views(img, betas=(), sigmas_px=())[:1]
        )
        out[label] = [
            View(
                cache.get(f"view:{label}:{v.name}", v.image, descriptor),
                v.corners_px,
                v.name,
                source=0,
                to_source=v.to_source,
            )
            for v in synth
        ]
    return out


def bof_training(
    photos: dict[str, np.ndarray],
    train: Sequence[Scene],
    cache: FeatureCache,
    descriptor: str,
) -> tuple[list[Features], list[str]]:
    """BoF training set: each photo's 16 synthetic views + the training renders in clutter."""
    feats: list[Features] = []
    labels: list[str] = []
    for label, img in photos.items():
        for v in synthesize_views(img):
            feats.append(cache.get(f"view:{label}:{v.name}", v.image, descriptor))
            labels.append(label)
    for i, sc in enumerate(train):
        feats.append(cache.get(f"train:{i}", sc.image, descriptor))
        labels.append(str(sc.label))
    return feats, labels


def refit_svm(
    bof: BagOfFeatures,
    feats: Sequence[Features],
    labels: Sequence[str],
    *,
    kernel: str,
    norm: str,
    svm_c: float,
) -> BagOfFeatures:
    """A copy of a fitted BoF with the same vocabulary and new SVMs (kernel map, norm, C)."""
    params = {**bof.get_params(), "kernel": kernel, "norm": norm, "svm_c": svm_c}
    arrays = bof.state_arrays()
    out = BagOfFeatures.from_state(params, arrays)
    counts = np.stack(
        [np.bincount(out.words(f), minlength=out.vocabulary_.shape[0]) for f in feats]
    ).astype(np.float64)
    y = np.searchsorted(out.classes_, np.array(labels, dtype=str))
    out._fit_svms(out._encode(counts), y)
    return out


# ---------------------------------------------------------------------------- experiments
def run_bench(s: BenchSettings, progress: bool = True) -> dict[str, Any]:
    """Run every experiment; returns the JSON-ready results."""
    t_start = time.perf_counter()
    cv2.setNumThreads(1)
    all_photos = benchmark_objects()
    photos = {k: all_photos[k] for k in s.labels}
    cache = FeatureCache(s.max_features)
    res: dict[str, Any] = {
        "settings": {k: v for k, v in s.__dict__.items() if k != "extra"},
        "objects": list(photos),
        "backgrounds": list(BACKGROUND_SOURCES),
        "corner_tolerance": CORNER_TOLERANCE,
        "definitions": {
            "correct": "label right and mean corner error ≤ 5 % of the ground-truth diagonal",
            "recall": "correct detections / objects present",
            "precision": "correct detections / all detections",
            "error_rate": "thesis §6.2: R = 1 − Σ|C_j| M_jj / Σ|C_j|",
        },
    }
    train = list(
        benchmark_scenes(s.seed + 1000, s.train_per_class, objects=all_photos, labels=s.labels)
    )
    test = list(
        benchmark_scenes(s.seed + 2000, s.test_per_class, objects=all_photos, labels=s.labels)
    )
    negs = list(negative_scenes(s.seed + 3000, s.negatives))
    bar = tqdm(total=9, desc="bench 2d", unit="step", file=sys.stderr, disable=not progress)

    def test_feats(descriptor: str) -> list[Features]:
        return [cache.get(f"test:{i}", sc.image, descriptor) for i, sc in enumerate(test)]

    def neg_feats(descriptor: str) -> list[Features]:
        return [cache.get(f"neg:{i}", sc.image, descriptor) for i, sc in enumerate(negs)]

    with threadpool_limits(limits=1):
        # (a) error rate against the vocabulary size (thesis Fig 6.1)
        main = FeatureConfig().descriptor
        res["descriptor"] = main
        bof_x, bof_y = bof_training(photos, train, cache, main)
        tf = test_feats(main)
        sweep: list[dict[str, Any]] = []
        bofs: dict[int, BagOfFeatures] = {}
        for k in s.k_values:
            t0 = time.perf_counter()
            bof = BagOfFeatures(k, descriptor=main, random_state=s.seed).fit(bof_x, bof_y)
            fit_s = time.perf_counter() - t0
            guesses = [bof.predict(f) for f in tf]
            err = float(np.mean([p != sc.label for p, sc in zip(guesses, test, strict=True)]))
            t0 = time.perf_counter()
            for f in tf[:20]:
                bof.predict_proba(f)
            ms = (time.perf_counter() - t0) * 1e3 / max(min(len(tf), 20), 1)
            sweep.append(
                {
                    "k": k,
                    "words": int(bof.vocabulary_.shape[0]),
                    "error_rate": err,
                    "fit_s": fit_s,
                    "predict_ms": ms,
                }
            )
            bofs[k] = bof
            logger.info("event=k_sweep k=%d error=%.3f fit_s=%.1f", k, err, fit_s)
        res["k_sweep"] = sweep
        best_err = min(r["error_rate"] for r in sweep)
        # Smallest k within one test image of the best: the cheapest vocabulary that is as good.
        slack = 1.0 / max(len(test), 1) + 1e-9
        chosen = int(min(r["k"] for r in sweep if r["error_rate"] <= best_err + slack))
        res["chosen_k"] = chosen
        bof = bofs[chosen]
        bar.update()

        # (b) confusion matrix at the chosen k (Table 6.1), BoF and the full recognizer
        multi = MultiViewDetector().fit(photo_views(photos, cache, main, True))
        single = MultiViewDetector().fit(photo_views(photos, cache, main, False))
        cfg = cache.config(main)
        rec = Recognizer(cfg, bof, multi)
        rec_all = Recognizer(cfg, bof, multi, gate=0.0, max_classes=None)
        names = [str(c) for c in bof.classes_]
        cols = [*names, "none"]
        bof_counts = np.zeros((len(names), len(names)), np.int64)
        rec_counts = np.zeros((len(names), len(cols)), np.int64)
        tally = Tally()
        top3 = 0
        for f, sc in zip(tf, test, strict=True):
            probs = bof.predict_proba(f)
            r = names.index(str(sc.label))
            bof_counts[r, names.index(bof.predict(f))] += 1
            top3 += str(sc.label) in sorted(probs, key=lambda c: -probs[c])[:3]
            dets = rec.detect_features(f)
            tally.add(dets, sc)
            c, _, _ = score_frame(dets[:1], sc)
            pred = str(sc.label) if c else (dets[0].label if dets else "none")
            if pred == sc.label and not c:
                pred = "none"
            rec_counts[r, cols.index(pred)] += 1
        res["recognition"] = {
            "test_images": len(test),
            "bof": {
                "classes": names,
                "confusion_percent": np.round(confusion_percent(bof_counts), 1).tolist(),
                "error_rate": error_rate(bof_counts),
                "top3_accuracy": top3 / max(len(test), 1),
            },
            "recognizer": {
                "columns": cols,
                "confusion_percent": np.round(confusion_percent(rec_counts), 1).tolist(),
                "error_rate": error_rate(rec_counts),
                **tally.as_dict(),
            },
        }
        neg_tally = [len(rec.detect_features(f)) for f in neg_feats(main)]
        res["negatives"] = {
            "frames": len(negs),
            "frames_with_detections": int(sum(n > 0 for n in neg_tally)),
            "false_detections": int(sum(neg_tally)),
        }
        bar.update()

        # gate vs all classes (same frames)
        res["gate_comparison"] = {}
        for name, model in (("gated", rec), ("all_classes", rec_all)):
            g = Tally()
            times: list[float] = []
            for f, sc in zip(tf, test, strict=True):
                t0 = time.perf_counter()
                dets = model.detect_features(f)
                times.append((time.perf_counter() - t0) * 1e3)
                g.add(dets, sc)
            res["gate_comparison"][name] = {
                **g.as_dict(),
                "gate": model.gate,
                "max_classes": model.max_classes,
                "ms_after_features": float(np.mean(times)),
            }
        bar.update()

        # (c) precision / recall against viewpoint, light and blur (Figs 6.3–6.9)
        rng = np.random.default_rng(s.seed + 4000)
        curves: dict[str, Any] = {}
        corner_all: list[float] = []
        conditions: list[tuple[str, list[float]]] = [
            ("pitch", s.pitch_values),
            ("yaw", s.yaw_values),
            ("beta", s.beta_values),
            ("sigma", s.sigma_values),
        ]
        models = {"single_view": Recognizer(cfg, bof, single), "multi_view_15deg": rec}
        for cond, values in conditions:
            entry: dict[str, Any] = {"values": values}
            per_model: dict[str, list[dict[str, Any]]] = {m: [] for m in models}
            for v in values:
                tallies = {m: Tally() for m in models}
                for label in photos:
                    for _ in range(s.curve_reps):
                        sign = 1.0 if rng.random() < 0.5 else -1.0
                        kw: dict[str, Any] = {
                            "pitch_deg": 0.0,
                            "yaw_deg": 0.0,
                            "occlusion_prob": 0.0,
                        }
                        if cond == "pitch":
                            kw["pitch_deg"] = sign * v
                        elif cond == "yaw":
                            kw["yaw_deg"] = sign * v
                        elif cond == "beta":
                            kw["beta"] = v
                        else:
                            kw["sigma_px"] = v
                        sc = render_scene(all_photos[label], label, rng, **kw)
                        f = extract_features(sc.image, cfg)
                        for m, model in models.items():
                            tallies[m].add(model.detect_features(f), sc)
                for m in models:
                    per_model[m].append(tallies[m].as_dict())
                    if m == "multi_view_15deg":
                        corner_all.extend(tallies[m].corner_errors)
            for m in models:
                entry[m] = {
                    "precision": [t["precision"] for t in per_model[m]],
                    "recall": [t["recall"] for t in per_model[m]],
                    "counts": per_model[m],
                }
            curves[cond] = entry
        res["curves"] = curves
        bar.update()

        # (d) corner error on correct detections (recognition set + curves, multi-view model)
        res["corner_error"] = {
            "recognition_set": _pct(tally.corner_errors),
            "curves_multi_view": _pct(corner_all),
        }

        # (e) per-stage time at 640×480, one core
        stage_names = ["features", "quantization", "svm", "matching", "homography", "total"]
        res["timing_ms"] = {}
        for name, model in (("gated", rec), ("all_classes", rec_all)):
            rows: dict[str, list[float]] = {k: [] for k in stage_names}
            for sc in test[: s.timing_frames]:
                st: dict[str, float] = {}
                model.detect(sc.image, timings=st)
                for stage in stage_names:
                    rows[stage].append(st.get(stage, 0.0))
            res["timing_ms"][name] = {
                stage: {"mean": float(np.mean(v)), "median": float(np.median(v))}
                for stage, v in rows.items()
                if v
            }
        res["timing_ms"]["frame_size"] = [640, 480]
        res["timing_ms"]["threads"] = 1
        bar.update()

        # BoF variants at the chosen vocabulary: kernel map / normalisation and SVM C
        res["bof_variants"] = []
        y_test = [str(sc.label) for sc in test]
        for kernel, norm, c_svm in s.extra.get(
            "bof_variants",
            [
                ("hellinger", "l1", 3.0),
                ("hellinger", "l1", 1.0),
                ("hellinger", "l1", 10.0),
                ("linear", "l1", 3.0),
                ("linear", "l2", 3.0),
                ("chi2", "l1", 3.0),
            ],
        ):
            variant = refit_svm(bof, bof_x, bof_y, kernel=kernel, norm=norm, svm_c=c_svm)
            err = float(np.mean([variant.predict(f) != y for f, y in zip(tf, y_test, strict=True)]))
            res["bof_variants"].append(
                {"kernel": kernel, "norm": norm, "svm_c": c_svm, "error_rate": err}
            )
        bar.update()

        # Detector variants on the test renders (same features, same BoF, all classes verified)
        res["detector_variants"] = {}
        variants: dict[str, dict[str, Any]] = {
            "default (pooled views, knn 8, MAGSAC, strict 0.7)": {},
            "thesis matching (per view, knn 2)": {"knn": 2, "pool_views": False},
            "per view, knn 8 (view-aware ratio)": {"pool_views": False},
            "RANSAC instead of MAGSAC": {"method": "ransac"},
            "no stricter second ratio": {"strict_ratio": None},
        }
        mv = photo_views(photos, cache, main, True)
        for name, kw in variants.items():
            det = MultiViewDetector(**kw).fit(mv)
            model = Recognizer(cfg, bof, det)
            g = Tally()
            spent: list[float] = []
            for f, sc in zip(tf, test, strict=True):
                stage_t: dict[str, float] = {}
                g.add(model.detect_features(f, timings=stage_t), sc)
                spent.append(stage_t.get("matching", 0.0) + stage_t.get("homography", 0.0))
            fp = sum(len(model.detect_features(f)) for f in neg_feats(main))
            res["detector_variants"][name] = {
                **g.as_dict(),
                "negative_false_detections": int(fp),
                "corner_error": _pct(g.corner_errors),
                "match_plus_homography_ms": float(np.mean(spent)),
            }
        bar.update()

        # (f) descriptor comparison
        res["descriptors"] = {}
        for desc in s.descriptors:
            t0 = time.perf_counter()
            x, y = bof_training(photos, train, cache, desc)
            b = (
                bof
                if desc == main
                else BagOfFeatures(chosen, descriptor=desc, random_state=s.seed).fit(x, y)
            )
            d = MultiViewDetector().fit(photo_views(photos, cache, desc, True))
            model = Recognizer(cache.config(desc), b, d)
            fit_s = time.perf_counter() - t0
            g = Tally()
            bof_err = 0
            stage_ms: dict[str, list[float]] = {stage: [] for stage in stage_names}
            for i, sc in enumerate(test):
                st = {}
                t0 = time.perf_counter()
                f = extract_features(sc.image, model.feature_config)
                st["features"] = (time.perf_counter() - t0) * 1e3
                dets = model.detect_features(f, timings=st)
                st["total"] = (time.perf_counter() - t0) * 1e3
                g.add(dets, sc)
                bof_err += b.predict(f) != sc.label
                if i < s.timing_frames:
                    for stage in stage_names:
                        stage_ms[stage].append(st.get(stage, 0.0))
            fp = sum(len(model.detect_features(f)) for f in neg_feats(desc))
            res["descriptors"][desc] = {
                **g.as_dict(),
                "bof_error_rate": bof_err / max(len(test), 1),
                "negative_false_detections": int(fp),
                "corner_error": _pct(g.corner_errors),
                "timing_ms": {k: float(np.mean(v)) for k, v in stage_ms.items() if v},
                "train_s": fit_s,
            }
            logger.info(
                "event=descriptor desc=%s recall=%s precision=%s", desc, g.recall, g.precision
            )
        bar.update()

        # second set: rendered furniture views from drivers.synthetic, when available
        res["renders"] = run_renders(s) if s.renders else {"skipped": "quick mode"}
        bar.update()
    bar.close()
    res["targets"] = targets(res)
    res["seconds"] = time.perf_counter() - t_start
    return res


def run_renders(s: BenchSettings) -> dict[str, Any]:
    """Recognition + detection on drivers.synthetic's rendered furniture views (3D, not planar).

    Train on light 0 at yaw −60…60 step 30 and pitch 0/30; test on light 1 at yaw ±15, ±45 and
    pitch 15 (unseen viewpoints and light). Ground truth: each image's rectangle.
    """
    try:
        from wheelchair_perception.drivers.synthetic import write_training_views
    except Exception as exc:
        logger.warning("event=renders_skipped reason=%s", exc)
        return {"skipped": f"drivers.synthetic not importable: {exc}"}
    tmp = Path(tempfile.mkdtemp(prefix="v2d-renders-"))
    try:
        try:
            write_training_views(
                tmp, yaw_step_deg=15.0, yaw_range_deg=60.0, pitches_deg=(0.0, 15.0, 30.0)
            )
        except Exception as exc:
            logger.warning("event=renders_skipped reason=%s", exc)
            return {"skipped": f"write_training_views failed: {exc}"}
        index = json.loads((tmp / "views.json").read_text())
        cfg = FeatureConfig(max_features=s.max_features)
        train_f: list[Features] = []
        train_y: list[str] = []
        views: dict[str, list[View]] = {}
        test_items: list[tuple[Features, str, np.ndarray]] = []
        for rec in index["views"]:
            img = cv2.imread(str(tmp / rec["file"]), cv2.IMREAD_COLOR)
            if img is None:
                continue
            f = extract_features(img, cfg)
            yaw, pitch, light = rec["yaw_deg"], rec["pitch_deg"], rec["light"]
            rect = rect_corners(img.shape[1], img.shape[0])
            if light == 0 and abs(yaw) % 30 == 0 and pitch in (0.0, 30.0):
                train_f.append(f)
                train_y.append(rec["label"])
                views.setdefault(rec["label"], []).append(View(f, rect))
            elif light == 1 and abs(yaw) % 30 == 15 and pitch == 15.0:
                test_items.append((f, rec["label"], rect))
        bof = BagOfFeatures(min(1000, 50 * len(views)), random_state=s.seed).fit(train_f, train_y)
        det = MultiViewDetector(pool_views=False).fit(views)
        model = Recognizer(cfg, bof, det)
        tally = Tally()
        bof_err = 0
        for f, label, rect in test_items:
            dets = model.detect_features(f)
            tally.add(dets, Scene(np.zeros((1, 1, 3), np.uint8), label, rect))
            bof_err += bof.predict(f) != label
        return {
            "classes": sorted(views),
            "train_images": len(train_f),
            "test_images": len(test_items),
            "bof_error_rate": bof_err / max(len(test_items), 1),
            **tally.as_dict(),
            "corner_error": _pct(tally.corner_errors),
        }
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def targets(res: dict[str, Any]) -> dict[str, Any]:
    """The brief's targets, measured."""

    def upto(cond: str, limit: float, key: str, model: str = "multi_view_15deg") -> float | None:
        c = res["curves"][cond]
        vals = [
            v
            for x, v in zip(c["values"], c[model][key], strict=True)
            if abs(x) <= limit + 1e-9 and v is not None
        ]
        return min(vals) if vals else None

    out = {
        "multi_view_min_precision_to_45deg": min(
            filter(None, [upto("pitch", 45, "precision"), upto("yaw", 45, "precision")]),
            default=None,
        ),
        "multi_view_min_recall_to_45deg": min(
            filter(None, [upto("pitch", 45, "recall"), upto("yaw", 45, "recall")]), default=None
        ),
        "min_recall_beta_pm0.5": upto("beta", 0.5, "recall"),
        "min_recall_sigma_le3": upto("sigma", 3, "recall"),
        "corner_error_mean_pct": res["corner_error"]["curves_multi_view"]["mean_pct"],
        "recognition_error_bof": res["recognition"]["bof"]["error_rate"],
        "recognition_error_recognizer": res["recognition"]["recognizer"]["error_rate"],
    }
    return out


# ---------------------------------------------------------------------------- output
def _plot_curves(res: dict[str, Any], out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    axes_names = {
        "pitch": "pitch (deg)",
        "yaw": "yaw (deg)",
        "beta": "illumination β",
        "sigma": "blur σ (px)",
    }
    for group, conds in (("viewpoint", ["pitch", "yaw"]), ("photometric", ["beta", "sigma"])):
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
        for ax, cond in zip(axes, conds, strict=True):
            c = res["curves"][cond]
            for model, style in (("single_view", "--"), ("multi_view_15deg", "-")):
                for key, color in (("precision", "tab:blue"), ("recall", "tab:red")):
                    ys = [np.nan if v is None else v for v in c[model][key]]
                    ax.plot(
                        c["values"],
                        ys,
                        style,
                        color=color,
                        marker="o",
                        ms=3,
                        label=f"{key}, {model.replace('_', ' ')}",
                    )
            ax.set_xlabel(axes_names[cond])
            ax.set_ylim(-0.02, 1.02)
            ax.grid(alpha=0.3)
        axes[0].set_ylabel("precision / recall")
        axes[1].legend(fontsize=7, loc="lower left")
        fig.tight_layout()
        p = out / f"results_2d_{group}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ks = [r["k"] for r in res["k_sweep"]]
    ax.plot(ks, [100 * r["error_rate"] for r in res["k_sweep"]], "o-")
    ax.set_xlabel("vocabulary size k")
    ax.set_ylabel("BoF error rate R (%)")
    ax.set_title(f"BoF error vs k (chosen k = {res['chosen_k']})")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    p = out / "results_2d_k.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)
    rb = res["recognition"]["bof"]
    p = out / "results_2d_confusion.png"
    plot_confusion(
        np.asarray(rb["confusion_percent"]),
        rb["classes"],
        rb["classes"],
        f"BoF, k = {res['chosen_k']}, R = {100 * rb['error_rate']:.1f} %",
        p,
    )
    paths.append(p)
    return paths


def _fmt(v: float | None, pct: bool = False, digits: int = 2) -> str:
    if v is None:
        return "–"
    return f"{100 * v:.1f} %" if pct else f"{v:.{digits}f}"


def results_markdown(res: dict[str, Any], command: str) -> str:
    """The 2D section of docs/RESULTS.md."""
    rb, rr = res["recognition"]["bof"], res["recognition"]["recognizer"]
    t = res["targets"]
    lines = [
        "## 2D module: recognition and detection (thesis §6.2–6.3)",
        "",
        f"Produced by `{command}` ({res['seconds'] / 60:.1f} min, one core for timings; "
        f"descriptor {res['descriptor']}, ≤ {res['settings']['max_features']} keypoints). "
        f"Benchmark: {len(res['objects'])} planar objects made from skimage photos "
        f"({', '.join(res['objects'])}) pasted by random perspective homographies (pitch/yaw "
        "±45°, scale, roll, position, occluders up to 20 % of the box) into clutter made from "
        f"other skimage photos ({', '.join(res['backgrounds'])}); "
        f"{res['settings']['train_per_class']} training and {res['settings']['test_per_class']} "
        "test renders per object from different seeds, plus "
        f"{res['negatives']['frames']} background-only frames. Each object is trained from ONE "
        "photo: its 15° multi-view set (pitch/yaw ±45°, β ±0.5, σ 2 and 4 px) plus the training "
        "renders for the BoF.",
        "",
        "A detection is **correct** when its label is right and its mean corner error is ≤ 5 % "
        "of the ground-truth diagonal; **recall** = correct / objects present, **precision** = "
        "correct / detections.",
        "",
        "| measure | thesis | ours | target |",
        "|---|---|---|---|",
        f"| recognition error R, BoF alone (k = {res['chosen_k']}) | 29 % (Caltech-256, 10 "
        f"categories) | {_fmt(rb['error_rate'], True)} | ≤ 5 % |",
        f"| recognition error R, BoF + verification (best detection) | – | "
        f"{_fmt(rr['error_rate'], True)} | ≤ 5 % |",
        f"| 15° multi-view precision, pitch/yaw ≤ 45° (worst point) | 0.87 | "
        f"{_fmt(t['multi_view_min_precision_to_45deg'])} | ≥ 0.95 |",
        f"| 15° multi-view recall, pitch/yaw ≤ 45° (worst point) | 0.67 | "
        f"{_fmt(t['multi_view_min_recall_to_45deg'])} | ≥ 0.90 |",
        f"| recall, β ∈ [−0.5, 0.5] (worst point) | – | {_fmt(t['min_recall_beta_pm0.5'])} | "
        "≥ 0.90 |",
        f"| recall, σ ≤ 3 px (worst point) | – | {_fmt(t['min_recall_sigma_le3'])} | ≥ 0.90 |",
        f"| corner error, mean, correct detections | – | "
        f"{_fmt(t['corner_error_mean_pct'], digits=2)} % of diagonal | ≤ 2 % |",
        f"| false detections on {res['negatives']['frames']} background-only frames | – | "
        f"{res['negatives']['false_detections']} | 0 |",
        "",
        "Caltech-256 is a category-level task (any bread maker, any t-shirt); ours is "
        "instance-level (this photo, seen in clutter), which is much easier for a BoF: the "
        "numbers are not comparable, they are reported side by side because the brief asks "
        "for the thesis's protocol.",
        "",
        "### Vocabulary size (Fig 6.1)",
        "",
        "| k | " + " | ".join(str(r["k"]) for r in res["k_sweep"]) + " |",
        "|---|" + "---|" * len(res["k_sweep"]),
        "| BoF error R | " + " | ".join(_fmt(r["error_rate"], True) for r in res["k_sweep"]) + " |",
        "| fit (s) | " + " | ".join(f"{r['fit_s']:.1f}" for r in res["k_sweep"]) + " |",
        "",
        f"Chosen k = {res['chosen_k']}: the smallest k whose error is within one test image of "
        "the best (ties broken towards the cheaper vocabulary).",
        "",
        "### Confusion matrix (Table 6.1 form, BoF, % of each true class)",
        "",
        "| true ↓ / predicted → | " + " | ".join(rb["classes"]) + " |",
        "|---|" + "---|" * len(rb["classes"]),
    ]
    for c, row in zip(rb["classes"], rb["confusion_percent"], strict=True):
        lines.append(f"| {c} | " + " | ".join(f"{v:.0f}" for v in row) + " |")
    lines += ["", "### Precision / recall against viewpoint, light, blur (Figs 6.3–6.9)", ""]
    for cond, unit in (("pitch", "°"), ("yaw", "°"), ("beta", ""), ("sigma", " px")):
        c = res["curves"][cond]
        lines.append(f"| {cond} | " + " | ".join(f"{v:g}{unit}" for v in c["values"]) + " |")
        lines.append("|---|" + "---|" * len(c["values"]))
        for m in ("single_view", "multi_view_15deg"):
            for key in ("precision", "recall"):
                lines.append(
                    f"| {m.replace('_', ' ')} {key} | "
                    + " | ".join(_fmt(v) for v in c[m][key])
                    + " |"
                )
        lines.append("")
    lines += [
        "![viewpoint](results_2d_viewpoint.png) ![photometric](results_2d_photometric.png)",
        "",
        "### Corner error on correct detections (% of the diagonal)",
        "",
        "| set | n | mean | median | p95 | max |",
        "|---|---|---|---|---|---|",
    ]
    for name, ce in res["corner_error"].items():
        lines.append(
            f"| {name.replace('_', ' ')} | {ce['n']} | {_fmt(ce['mean_pct'])} | "
            f"{_fmt(ce['median_pct'])} | {_fmt(ce['p95_pct'])} | {_fmt(ce['max_pct'])} |"
        )
    tm = res["timing_ms"]
    stages = ["features", "quantization", "svm", "matching", "homography", "total"]
    lines += [
        "",
        "### Time per stage, 640×480, one core (ms, mean)",
        "",
        "| recognizer | " + " | ".join(stages) + " |",
        "|---|" + "---|" * len(stages),
    ]
    for name in ("gated", "all_classes"):
        lines.append(
            f"| {name.replace('_', ' ')} | "
            + " | ".join(f"{tm[name][k]['mean']:.1f}" for k in stages if k in tm[name])
            + " |"
        )
    gc = res["gate_comparison"]
    lines += [
        "",
        "Gate vs all classes on the test renders: gated (verify only classes with BoF "
        f"probability ≥ {gc['gated']['gate']}, at most {gc['gated']['max_classes']}) recall "
        f"{_fmt(gc['gated']['recall'])}, precision {_fmt(gc['gated']['precision'])}, "
        f"{gc['gated']['ms_after_features']:.1f} ms after features; all classes recall "
        f"{_fmt(gc['all_classes']['recall'])}, precision {_fmt(gc['all_classes']['precision'])}, "
        f"{gc['all_classes']['ms_after_features']:.1f} ms.",
        "",
        "### BoF variants at the chosen k (same vocabulary)",
        "",
        "| kernel map | norm | C | BoF error |",
        "|---|---|---|---|",
        *[
            f"| {v['kernel']} | {v['norm']} | {v['svm_c']:g} | {_fmt(v['error_rate'], True)} |"
            for v in res["bof_variants"]
        ],
        "",
        "### Detector variants (test renders, same features and BoF)",
        "",
        "| variant | precision | recall | false det. on negatives | corner err mean (%) | "
        "matching + homography ms |",
        "|---|---|---|---|---|---|",
        *[
            f"| {n} | {_fmt(v['precision'])} | {_fmt(v['recall'])} | "
            f"{v['negative_false_detections']} | {_fmt(v['corner_error']['mean_pct'])} | "
            f"{v['match_plus_homography_ms']:.1f} |"
            for n, v in res["detector_variants"].items()
        ],
        "",
        "### Descriptors (SURF is absent from OpenCV 5: the choice measured)",
        "",
        "| descriptor | precision | recall | BoF error | false det. on negatives | corner err mean "
        "(%) | features ms | matching ms | total ms |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for d, r in res["descriptors"].items():
        tmd = r["timing_ms"]
        lines.append(
            f"| {d} | {_fmt(r['precision'])} | {_fmt(r['recall'])} | "
            f"{_fmt(r['bof_error_rate'], True)} | {r['negative_false_detections']} | "
            f"{_fmt(r['corner_error']['mean_pct'])} | {tmd.get('features', 0):.1f} | "
            f"{tmd.get('matching', 0):.1f} | {tmd.get('total', 0):.1f} |"
        )
    rd = res["renders"]
    lines += ["", "### Second set: rendered furniture views (drivers.synthetic)", ""]
    if "skipped" in rd:
        lines.append(f"Skipped: {rd['skipped']}.")
    else:
        lines.append(
            f"{len(rd['classes'])} classes ({', '.join(rd['classes'])}), "
            f"{rd['train_images']} training views (light 0, yaw −60…60 step 30, pitch 0/30), "
            f"{rd['test_images']} test views (light 1, yaw ±15/±45, pitch 15): BoF error "
            f"{_fmt(rd['bof_error_rate'], True)}, detector precision {_fmt(rd['precision'])}, "
            f"recall {_fmt(rd['recall'])} (3D boxes, not planar: a homography of the whole "
            "view only approximates them)."
        )
    lines.append("")
    return "\n".join(lines)


def update_results_md(path: Path, section: str) -> None:
    """Replace only the text between the 2D markers (creating the file/markers if needed)."""
    text = path.read_text(encoding="utf-8") if path.exists() else ""
    if RESULTS_BEGIN not in text or RESULTS_END not in text:
        text = text.rstrip("\n") + ("\n\n" if text.strip() else "")
        text += f"{RESULTS_BEGIN}\n{RESULTS_END}\n"
    head, rest = text.split(RESULTS_BEGIN, 1)
    _, tail = rest.split(RESULTS_END, 1)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(f"{head}{RESULTS_BEGIN}\n{section}\n{RESULTS_END}{tail}", encoding="utf-8")


def main(argv: list[str] | None = None) -> int:
    """``perception bench 2d --out DIR [--quick] [--docs DOCS_DIR]``."""
    p = argparse.ArgumentParser(
        prog="perception bench 2d",
        description="Reproduce the thesis's 2D evaluation on the real-photo benchmark.",
    )
    p.add_argument("--out", type=Path, required=True, help="folder for results_2d.json + PNGs")
    p.add_argument("--quick", action="store_true", help="bounded smoke version (< 60 s)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--docs",
        type=Path,
        default=None,
        help="also write the PNGs there and the 2D section of DOCS/RESULTS.md "
        "(default: docs/ for a full run, nothing for --quick)",
    )
    p.add_argument("--no-docs", action="store_true", help="never touch docs/")
    p.add_argument("--log-level", default="WARNING", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    args = p.parse_args(argv)
    setup_logging(args.log_level)
    s = settings(args.quick, args.seed)
    res = run_bench(s)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results_2d.json").write_text(json.dumps(res, indent=1) + "\n")
    pngs = _plot_curves(res, args.out)
    docs = args.docs if args.docs is not None else (None if args.quick else Path("docs"))
    if docs is not None and not args.no_docs:
        docs.mkdir(parents=True, exist_ok=True)
        for png in pngs:
            shutil.copyfile(png, docs / png.name)
        cmd = "perception bench 2d --out " + str(args.out) + (" --quick" if args.quick else "")
        update_results_md(docs / "RESULTS.md", results_markdown(res, cmd))
    t = res["targets"]
    print(f"wrote {args.out / 'results_2d.json'} ({res['seconds']:.0f} s)")
    for k, v in t.items():
        print(f"  {k:40s} {v if v is None else round(float(v), 4)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
