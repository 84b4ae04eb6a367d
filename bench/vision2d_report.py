"""``perception bench 2d``: the plots, the markdown and the 2D section of docs/RESULTS.md."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from wheelchair_perception.service.cli2d import (
    plot_confusion,
)

from .results_md import write_block

RESULTS_BEGIN = "<!-- BEGIN 2D -->"
RESULTS_END = "<!-- END 2D -->"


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
    write_block(path, RESULTS_BEGIN, RESULTS_END, section)
