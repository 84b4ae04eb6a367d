"""Command line of the 2D module: ``perception train | detect | evaluate``."""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from wheelchair_perception.plumbing.cliopts import CommandParser, add_log_arg
from wheelchair_perception.plumbing.logs import setup_logging as plumbing_setup_logging

from .vision2d.errors import Vision2DError

logger = logging.getLogger(__name__)

#: Folder name of the negative class in an evaluation dataset: images with none of the objects.
NEGATIVE_CLASS = "none"
EXIT_BAD_INPUT = 2


def setup_logging(level: str) -> None:
    """One line per event on stderr: ``time level logger key=value…``."""
    plumbing_setup_logging(getattr(logging, level.upper(), logging.INFO), force=True)


def _add_log_level(p: argparse.ArgumentParser) -> None:
    add_log_arg(p, daemon=False)


def _run(prog: str, body: Callable[[], int]) -> int:
    """Run a command body; domain and file errors become one stderr line and exit code 2."""
    try:
        return body()
    except (Vision2DError, OSError) as exc:
        # One line, whatever the message holds (a library's text may span several).
        message = " ".join(str(exc).split())
        print(f"{prog}: error: {message}", file=sys.stderr)
        return EXIT_BAD_INPUT


# ---------------------------------------------------------------------------- train
def _train_parser() -> argparse.ArgumentParser:
    p = CommandParser(
        prog="perception train",
        description="Train the 2D model (BoF recognizer + multi-view detector) from "
        "DATASET/<label>/*.png|jpg|jpeg (optional <image>.json side files give the object's "
        "corners).",
    )
    p.add_argument("dataset", type=Path, help="dataset folder, one sub-folder per class")
    p.add_argument("--out", type=Path, required=True, help="model directory to write")
    p.add_argument(
        "--force",
        action="store_true",
        help="replace --out even when it is not a model (its files are deleted); without it "
        "only a model folder, an empty folder or a new path is accepted",
    )
    p.add_argument("--vocab-size", type=int, default=2000, help="visual words K")
    p.add_argument(
        "--descriptor",
        choices=["sift", "rootsift", "orb", "akaze"],
        default="rootsift",
        help="default rootsift: best precision/recall and BoF error in `perception bench 2d`",
    )
    p.add_argument("--max-features", type=int, default=1000, help="keypoints per image")
    p.add_argument(
        "--augment",
        action="store_true",
        help="synthesise 15° pitch/yaw views (±45°), light and blur variants of every image",
    )
    p.add_argument("--seed", type=int, default=0, help="random seed of k-means / calibration")
    _add_log_level(p)
    return p


def _print_training(args: argparse.Namespace, summary: Any) -> None:
    """What ``perception train`` prints about the trained model (before the time)."""
    width = max(len(c) for c in summary.classes)
    print(f"model      {args.out}")
    print(f"descriptor {args.descriptor} (≤ {args.max_features} keypoints per image)")
    print(f"classes    {len(summary.classes)}")
    for c in summary.classes:
        print(
            f"  {c:<{width}}  images {summary.images_per_class[c]:>4}  "
            f"views {summary.views_per_class[c]:>4}"
        )
    print(f"features   {summary.features_total}")
    print(f"vocabulary {summary.vocabulary_words} words (requested {args.vocab_size})")
    print(f"train acc  {summary.training_accuracy:.3f} (BoF, on the training images)")


def train_main(argv: list[str] | None = None) -> int:
    """``perception train DATASET --out MODEL [--force] [--vocab-size K] [--descriptor D] …``."""
    args = _train_parser().parse_args(argv)
    setup_logging(args.log_level)

    def body() -> int:
        from pydantic import ValidationError
        from tqdm import tqdm

        from .vision2d.augment import count_views
        from .vision2d.bof import BagOfFeatures
        from .vision2d.datasets import dataset_sha256, load_caltech
        from .vision2d.features import FeatureConfig
        from .vision2d.manifest import MAX_WORDS
        from .vision2d.model import TrainingImage, train_recognizer
        from .vision2d.store import check_model_destination, save_model

        if not 2 <= args.vocab_size <= MAX_WORDS:
            print(
                f"perception train: error: --vocab-size must be between 2 and {MAX_WORDS}",
                file=sys.stderr,
            )
            return EXIT_BAD_INPUT
        try:
            config = FeatureConfig(descriptor=args.descriptor, max_features=args.max_features)
        except ValidationError as exc:
            bounds = "; ".join(e["msg"] for e in exc.errors())
            print(f"perception train: error: --max-features: {bounds}", file=sys.stderr)
            return EXIT_BAD_INPUT
        # Before the minutes of training: --out must not be a folder of the user's files.
        check_model_destination(args.out, force=args.force)
        t0 = time.perf_counter()
        samples = load_caltech(args.dataset)
        items = [TrainingImage(s.load(), s.label, s.corners_px, name=s.path.name) for s in samples]
        per_image = count_views() if args.augment else 1
        meta = {
            "dataset": str(args.dataset),
            "dataset_sha256": dataset_sha256([s.path for s in samples], args.dataset),
            "images": len(samples),
            "augment": bool(args.augment),
        }
        with tqdm(
            total=len(items) * per_image, desc="features", unit="img", file=sys.stderr
        ) as bar:
            model, summary = train_recognizer(
                items,
                feature_config=config,
                bof=BagOfFeatures(args.vocab_size, random_state=args.seed),
                augment=args.augment,
                progress=bar.update,
                metadata=meta,
                stage=lambda msg: _stage(bar, msg, t0),
            )
        save_model(model, args.out, force=args.force)
        _print_training(args, summary)
        print(f"time       {time.perf_counter() - t0:.1f} s")
        return 0

    return _run("perception train", body)


def _stage(bar: Any, msg: str, t0: float) -> None:
    """One line on stderr as a training step starts: `[train] <stage> (N s)`."""
    bar.write(f"[train] {msg} ({time.perf_counter() - t0:.0f} s)", file=sys.stderr)


# ---------------------------------------------------------------------------- detect
def annotate(image: np.ndarray, detections: Sequence[Any]) -> np.ndarray:
    """Draw each detection's quadrilateral and ``label score`` on a copy of a BGR image."""
    out = image.copy() if image.ndim == 3 else cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    palette = [(0, 0, 255), (0, 200, 0), (255, 0, 0), (0, 200, 255), (255, 0, 255)]
    for i, d in enumerate(detections):
        color = palette[i % len(palette)]
        quad = np.round(np.asarray(d.corners_px)).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(out, [quad], True, color, 2, cv2.LINE_AA)
        cv2.circle(out, tuple(int(v) for v in quad[0, 0]), 4, color, -1)
        u = int(np.clip(quad[:, 0, 0].min(), 0, out.shape[1] - 1))
        v = int(np.clip(quad[:, 0, 1].min() - 6, 12, out.shape[0] - 1))
        text = f"{d.label} {d.score:.2f}"
        cv2.putText(out, text, (u, v), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(out, text, (u, v), cv2.FONT_HERSHEY_SIMPLEX, 0.5, color, 1, cv2.LINE_AA)
    return out


def detect_main(argv: list[str] | None = None) -> int:
    """``perception detect --model MODEL IMAGE [--json] [--annotate OUT.png]``."""
    p = CommandParser(
        prog="perception detect",
        description="Detect the trained objects in one image.",
        epilog="Output: a table on stdout (label, score, inliers, corners), then the stage "
        'timings; with --json one document {"image": PATH, "detections": [{"label", "score", '
        '"corners_px", "inliers"}, ...], "timings_ms": {stage: ms}} on stdout.',
    )
    p.add_argument("image", type=Path, help="image file (PNG/JPEG)")
    p.add_argument("--model", type=Path, required=True, help="model directory")
    p.add_argument(
        "--json", action="store_true", help="machine-readable: one JSON document on stdout"
    )
    p.add_argument("--annotate", type=Path, metavar="OUT.png", help="write an annotated copy")
    _add_log_level(p)
    args = p.parse_args(argv)
    setup_logging(args.log_level)

    def body() -> int:
        from .vision2d.datasets import read_image
        from .vision2d.store import load_model

        model = load_model(args.model)
        image = read_image(args.image)
        timings: dict[str, float] = {}
        dets = model.detect(image, timings=timings)
        if args.annotate is not None:
            args.annotate.parent.mkdir(parents=True, exist_ok=True)
            if not cv2.imwrite(str(args.annotate), annotate(image, dets)):
                print(f"perception detect: error: cannot write {args.annotate}", file=sys.stderr)
                return EXIT_BAD_INPUT
        if args.json:
            doc = {
                "image": str(args.image),
                "detections": [
                    {k: d.to_dict()[k] for k in ("label", "score", "corners_px", "inliers")}
                    for d in dets
                ],
                "timings_ms": {k: round(v, 3) for k, v in timings.items()},
            }
            print(json.dumps(doc))
            return 0
        if not dets:
            print(f"{args.image}: no trained object found")
        else:
            print(f"{'label':<16} {'score':>6} {'inliers':>7}  corners_px (TL TR BR BL)")
            for d in dets:
                corners = " ".join(f"({u:.0f},{v:.0f})" for u, v in d.corners_px)
                print(f"{d.label:<16} {d.score:>6.3f} {d.inliers:>7}  {corners}")
        print("timings_ms " + " ".join(f"{k}={v:.1f}" for k, v in timings.items()))
        return 0

    return _run("perception detect", body)


# ---------------------------------------------------------------------------- evaluate
def error_rate(confusion_counts: np.ndarray) -> float:
    """Thesis §6.2: ``R = 1 − Σ_j |C_j| M_jj / Σ_j |C_j|`` (rows = true classes, counts)."""
    n = confusion_counts.sum()
    k = min(confusion_counts.shape)
    return float(1.0 - np.trace(confusion_counts[:k, :k]) / n) if n else float("nan")


def confusion_percent(counts: np.ndarray) -> np.ndarray:
    """Row-normalised confusion matrix in percent (thesis Table 6.1: rows = true class)."""
    rows = counts.sum(axis=1, keepdims=True)
    return np.asarray(100.0 * counts / np.maximum(rows, 1))


def _have_matplotlib() -> bool:
    """Whether the plots can be drawn: matplotlib is the bench extra, not in the chair's install."""
    try:
        import matplotlib  # noqa: F401
    except ModuleNotFoundError:
        logger.warning("event=plots_skipped reason=matplotlib_not_installed extra=bench")
        return False
    return True


def plot_confusion(
    percent: np.ndarray, rows: Sequence[str], cols: Sequence[str], title: str, path: Path
) -> None:
    """Write a confusion matrix heat map (matplotlib, Agg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(1.0 + 0.6 * len(cols), 1.0 + 0.5 * len(rows)))
    ax.imshow(percent, cmap="Blues", vmin=0, vmax=100)
    ax.set_xticks(range(len(cols)), labels=list(cols), rotation=45, ha="right")
    ax.set_yticks(range(len(rows)), labels=list(rows))
    ax.set_xlabel("predicted")
    ax.set_ylabel("true class")
    for i in range(percent.shape[0]):
        for j in range(percent.shape[1]):
            v = percent[i, j]
            if v >= 0.5:
                ax.text(
                    j, i, f"{v:.0f}", ha="center", va="center", color="white" if v > 50 else "black"
                )
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _predict_sample(
    model: Any, s: Any, corner_tolerance: float
) -> tuple[str, str, bool, float | None, float]:
    """One sample: (detector prediction, BoF prediction, whether the detection is correct,
    its corner error when the sample has corners and the label is right, detect ms)."""
    from .vision2d.geometry import corner_error_fraction

    img = s.load()
    timings: dict[str, float] = {}
    feats = model.extract(img)
    t0 = time.perf_counter()
    dets = model.detect_features(feats, timings=timings)
    ms = (time.perf_counter() - t0) * 1e3
    bof_pred = model.bof.predict(feats)
    pred = dets[0].label if dets else NEGATIVE_CLASS
    correct = pred == s.label
    err: float | None = None
    if correct and dets and s.corners_px is not None:
        err = corner_error_fraction(dets[0].corners_px, s.corners_px)
        correct = err <= corner_tolerance
    return pred, bof_pred, correct, err, ms


def _confusion_rows(classes: list[str], samples: Sequence[Any]) -> list[str]:
    """Rows of the confusion matrix: the model's classes, unknown true labels, then negatives."""
    true_labels = sorted({s.label for s in samples} - set(classes) - {NEGATIVE_CLASS})
    if true_labels:
        logger.warning("event=unknown_classes labels=%s", ",".join(true_labels))
    rows = (
        classes
        + true_labels
        + ([NEGATIVE_CLASS] if any(s.label == NEGATIVE_CLASS for s in samples) else [])
    )
    return rows


def evaluate_samples(
    model: Any,
    samples: Sequence[Any],
    *,
    corner_tolerance: float = 0.05,
    progress: Callable[[int], object] | None = None,
) -> dict[str, Any]:
    """Evaluate a Recognizer on labelled samples (``Sample`` objects; label ``none`` = negative).

    The prediction for an image is the label of its best detection (``none`` when nothing
    verifies); the BoF prediction (thesis's classifier ``h``) is reported separately. When a
    sample has ground-truth corners, a detection only counts as correct when its mean corner error
    is at most ``corner_tolerance`` of the object's diagonal.

    Returns:
        JSON-ready results: ``classes``, ``columns``, ``confusion_counts``, ``confusion_percent``,
        ``error_rate`` (R), per-class ``precision`` / ``recall``, and the same for ``bof``.
    """
    classes = list(model.classes)
    rows = _confusion_rows(classes, samples)
    cols = [*classes, NEGATIVE_CLASS]
    det_counts = np.zeros((len(rows), len(cols)), np.int64)
    bof_counts = np.zeros((len(rows), len(classes)), np.int64)
    tp = dict.fromkeys(classes, 0)
    n_pred = dict.fromkeys(classes, 0)
    n_true = dict.fromkeys(classes, 0)
    corner_errors: list[float] = []
    times: list[float] = []
    for s in samples:
        pred, bof_pred, correct, err, ms = _predict_sample(model, s, corner_tolerance)
        times.append(ms)
        r = rows.index(s.label)
        bof_counts[r, classes.index(bof_pred)] += 1
        if err is not None:
            corner_errors.append(err)
        if pred != NEGATIVE_CLASS:
            n_pred[pred] += 1
        if s.label in n_true:
            n_true[s.label] += 1
        if correct and pred in tp:
            tp[pred] += 1
        # A wrong-corner detection of the right label is counted as a miss ("none").
        det_counts[r, cols.index(pred if (correct or pred != s.label) else NEGATIVE_CLASS)] += 1
        if progress is not None:
            progress(1)
    det_percent = confusion_percent(det_counts)
    bof_percent = confusion_percent(bof_counts)
    positives = [i for i, lb in enumerate(rows) if lb != NEGATIVE_CLASS]
    det_pos = det_counts[positives]
    result: dict[str, Any] = {
        "classes": classes,
        "rows": rows,
        "columns": cols,
        "images": len(samples),
        "corner_tolerance": corner_tolerance,
        "confusion_counts": det_counts.tolist(),
        "confusion_percent": np.round(det_percent, 1).tolist(),
        "error_rate": error_rate(det_pos),
        "precision": {c: (tp[c] / n_pred[c] if n_pred[c] else None) for c in classes},
        "recall": {c: (tp[c] / n_true[c] if n_true[c] else None) for c in classes},
        "corner_error_mean": float(np.mean(corner_errors)) if corner_errors else None,
        "corner_error_median": float(np.median(corner_errors)) if corner_errors else None,
        "detect_ms_mean": float(np.mean(times)) if times else None,
        "bof": {
            "columns": classes,
            "confusion_counts": bof_counts.tolist(),
            "confusion_percent": np.round(bof_percent, 1).tolist(),
            "error_rate": error_rate(bof_counts[positives]),
        },
    }
    negatives = [i for i, lb in enumerate(rows) if lb == NEGATIVE_CLASS]
    if negatives:
        neg = det_counts[negatives[0]]
        result["false_positive_rate_negatives"] = float(1 - neg[-1] / max(neg.sum(), 1))
    return result


def evaluate_main(argv: list[str] | None = None) -> int:
    """``perception evaluate DATASET --model MODEL [--out DIR]``."""
    p = CommandParser(
        prog="perception evaluate",
        description="Confusion matrix (thesis Table 6.1), error rate R (§6.2), per-class "
        f"precision and recall on DATASET/<label>/* (a '{NEGATIVE_CLASS}' folder holds images "
        "with none of the objects).",
    )
    p.add_argument("dataset", type=Path, help="dataset folder, one sub-folder per class")
    p.add_argument("--model", type=Path, required=True, help="model directory")
    p.add_argument("--out", type=Path, help="write evaluation.json and confusion PNGs here")
    p.add_argument(
        "--corner-tolerance",
        type=float,
        default=0.05,
        help="max mean corner error / diagonal for a correct detection",
    )
    _add_log_level(p)
    args = p.parse_args(argv)
    setup_logging(args.log_level)

    def body() -> int:
        from tqdm import tqdm

        from .vision2d.datasets import load_caltech
        from .vision2d.store import load_model

        model = load_model(args.model)
        samples = load_caltech(args.dataset, load=False)
        with tqdm(total=len(samples), desc="evaluate", unit="img", file=sys.stderr) as bar:
            res = evaluate_samples(
                model,
                samples,
                corner_tolerance=args.corner_tolerance,
                progress=bar.update,
            )
        res["dataset"] = str(args.dataset)
        res["model"] = str(args.model)
        _print_evaluation(res)
        if args.out is not None:
            args.out.mkdir(parents=True, exist_ok=True)
            (args.out / "evaluation.json").write_text(json.dumps(res, indent=2) + "\n")
            if not _have_matplotlib():
                print(
                    f"wrote {args.out / 'evaluation.json'} (no confusion PNGs: matplotlib is not "
                    "installed; pip install 'wheelchair-perception[bench]')"
                )
                return 0
            plot_confusion(
                np.asarray(res["confusion_percent"]),
                res["rows"],
                res["columns"],
                f"detector, R = {100 * res['error_rate']:.1f} %",
                args.out / "confusion.png",
            )
            plot_confusion(
                np.asarray(res["bof"]["confusion_percent"]),
                res["rows"],
                res["bof"]["columns"],
                f"BoF recognition, R = {100 * res['bof']['error_rate']:.1f} %",
                args.out / "confusion_bof.png",
            )
            print(f"wrote {args.out / 'evaluation.json'}, confusion.png, confusion_bof.png")
        return 0

    return _run("perception evaluate", body)


def _print_evaluation(res: dict[str, Any]) -> None:
    rows, cols = res["rows"], res["columns"]
    w = max(len(r) for r in rows)
    cw = max(5, *(min(len(c), 8) for c in cols))
    print("confusion matrix, % of each true class (rows) — prediction = best detection")
    print(" " * (w + 2) + " ".join(f"{c[:8]:>{cw}}" for c in cols))
    for r, vals in zip(rows, res["confusion_percent"], strict=True):
        print(f"{r:<{w}}  " + " ".join(f"{v:>{cw}.0f}" for v in vals))
    print(
        f"error rate R = {100 * res['error_rate']:.1f} %   (BoF alone: "
        f"{100 * res['bof']['error_rate']:.1f} %)"
    )
    print(f"{'class':<{w}}  precision  recall")
    for c in res["classes"]:
        pr, rc = res["precision"][c], res["recall"][c]
        prs = "-" if pr is None else f"{pr:.3f}"
        rcs = "-" if rc is None else f"{rc:.3f}"
        print(f"{c:<{w}}  {prs:>9}  {rcs:>6}")
    if res.get("corner_error_mean") is not None:
        print(
            f"corner error (right label): mean {100 * res['corner_error_mean']:.2f} % of the "
            f"diagonal, median {100 * res['corner_error_median']:.2f} %"
        )
