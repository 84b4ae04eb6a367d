"""``perception bench 2d``: the thesis's 2D evaluation (§6.2–6.3) reproduced on real photos."""

from __future__ import annotations

import json
import logging
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from threadpoolctl import threadpool_limits
from tqdm import tqdm
from wheelchair_perception.plumbing.cliopts import CommandParser, add_log_arg
from wheelchair_perception.service.cli2d import (
    confusion_percent,
    error_rate,
    setup_logging,
)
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
from wheelchair_perception.service.vision2d.detector import MultiViewDetector, View
from wheelchair_perception.service.vision2d.features import (
    FeatureConfig,
    Features,
    extract_features,
)
from wheelchair_perception.service.vision2d.geometry import rect_corners
from wheelchair_perception.service.vision2d.model import Recognizer

from .vision2d_report import (
    _plot_curves,
    results_markdown,
    update_results_md,
)
from .vision2d_score import (
    CORNER_TOLERANCE,
    Tally,
    _pct,
    score_frame,
)
from .vision2d_train import (
    FeatureCache,
    bof_training,
    photo_views,
    refit_svm,
)

logger = logging.getLogger(__name__)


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


# ---------------------------------------------------------------------------- CLI


def main(argv: list[str] | None = None) -> int:
    """``perception bench 2d --out DIR [--quick] [--docs DOCS_DIR]``."""
    p = CommandParser(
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
    p.add_argument(
        "--corners", action="store_true", help="only the corner-refinement sub-benchmark"
    )
    add_log_arg(p, daemon=False)
    args = p.parse_args(argv)
    setup_logging(args.log_level)
    if args.corners:
        from .vision2d_corners import corners_main

        return corners_main(args)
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
