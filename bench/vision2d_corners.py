"""``perception bench 2d --corners``: corner error before / after each refinement step.

Exact-ground-truth renders: the benchmark's object photos pasted into clutter by a known
homography (``datasets.render_scene``: its corners are the photo's corners through that
homography, exactly). Three sets: the recognition set's conditions (pitch/yaw ±45°, occluders,
β ±0.3, σ ≤ 1 px, sensor noise), the same without occluders, light, blur or noise (the floor),
and oblique views (pitch/yaw ±65°). Every class is verified in every frame (no BoF
gate), once, without refinement; each variant then refines those detections the way the
detector does (``refine_all``: the same call, the same detections), so that precision, recall
and corner error compare on identical inputs. The photometric steps get the class's photo as
the reference image (the reference frame of the pooled views). Cost is CPU time
(``time.process_time``) per detection on one thread.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from threadpoolctl import threadpool_limits
from wheelchair_perception.service.vision2d.datasets import (
    BENCHMARK_OBJECTS,
    Scene,
    benchmark_objects,
    benchmark_scenes,
)
from wheelchair_perception.service.vision2d.detector import Detection2D, MultiViewDetector
from wheelchair_perception.service.vision2d.features import extract_features
from wheelchair_perception.service.vision2d.refine import (
    DEFAULT_REFINE,
    RefineConfig,
    refine_all,
    refine_detection,
)

from .results_md import write_block
from .vision2d_score import Tally, _pct
from .vision2d_train import FeatureCache, photo_views

BEGIN = "<!-- BEGIN 2D CORNERS -->"
END = "<!-- END 2D CORNERS -->"

#: Render conditions of each set (forwarded to ``benchmark_scenes``).
SETS: dict[str, dict[str, Any]] = {
    "recognition": {},
    "clean": {"occlusion_prob": 0.0, "beta": 0.0, "sigma_px": 0.0, "noise": 0.0},
    "oblique": {"max_angle_deg": 65.0},
}

#: name → (config, photometric reference given); "none" is the detection as verified.
VARIANTS: dict[str, tuple[RefineConfig | None, bool]] = {
    "none": (None, False),
    "lm": (DEFAULT_REFINE, False),
    "lm+direct": (DEFAULT_REFINE, True),
    "lm+ecc": (replace(DEFAULT_REFINE, photometric_method="ecc"), True),
    "direct": (replace(DEFAULT_REFINE, geometric=False), True),
}


def corner_settings(quick: bool) -> dict[str, Any]:
    """Objects and renders per set: all ten × 10, or two × 3 for ``--quick`` (< 60 s)."""
    if quick:
        return {"labels": ["astronaut", "coins"], "per_class": 3, "max_features": 500}
    return {"labels": list(BENCHMARK_OBJECTS), "per_class": 10, "max_features": 1000}


def _refined(
    dets: list[Detection2D],
    sizes: np.ndarray,
    cfg: RefineConfig | None,
    photometric: bool,
    reference: dict[str, np.ndarray],
    image: np.ndarray,
) -> tuple[list[Detection2D], list[float]]:
    """The detections as this variant refines them, and the CPU ms of each."""
    out: list[Detection2D] = []
    spent: list[float] = []
    for d in dets:
        t0 = time.process_time()
        if cfg is None:
            r = d
        elif photometric:
            r = refine_detection(
                d, cfg, reference=reference[d.label], frame=image, sizes=sizes[d.inlier_rows]
            )
        else:
            r = refine_all([d], cfg, sizes)[0]
        spent.append((time.process_time() - t0) * 1e3)
        out.append(r)
    return out, spent


def run_corners(quick: bool, seed: int = 0) -> dict[str, Any]:
    """Every set × variant: P/R, corner error (% of the diagonal), CPU ms per detection."""
    t_start = time.perf_counter()
    load_before = os.getloadavg()
    cv2.setNumThreads(1)
    s = corner_settings(quick)
    objs = benchmark_objects()
    photos = {k: objs[k] for k in s["labels"]}
    cache = FeatureCache(s["max_features"])
    res: dict[str, Any] = {"settings": s, "sets": {}, "variants": list(VARIANTS)}
    with threadpool_limits(limits=1):
        det = MultiViewDetector(refine=None).fit(photo_views(photos, cache, "rootsift", True))
        cfg_feat = cache.config("rootsift")
        for si, (set_name, kw) in enumerate(SETS.items()):
            tallies = {v: Tally() for v in VARIANTS}
            ms: dict[str, list[float]] = {v: [] for v in VARIANTS}
            accepted: dict[str, int] = {v: 0 for v in VARIANTS}
            paired: dict[str, list[float]] = {v: [] for v in VARIANTS}
            frames = 0
            for sc in benchmark_scenes(
                seed + 8000 + si, s["per_class"], objects=objs, labels=s["labels"], **kw
            ):
                frames += 1
                f = extract_features(sc.image, cfg_feat)
                dets = det.detect(f)
                per: dict[str, list[Detection2D]] = {}
                for name, (cfg, photometric) in VARIANTS.items():
                    got, spent = _refined(dets, f.sizes, cfg, photometric, photos, sc.image)
                    per[name] = got
                    tallies[name].add(got, sc)
                    ms[name].extend(spent)
                    accepted[name] += sum(g is not d for g, d in zip(got, dets, strict=True))
                _pair(per, sc, paired)
            res["sets"][set_name] = {
                "render": {k: v for k, v in kw.items()},
                "frames": frames,
                "variants": {
                    v: {
                        **tallies[v].as_dict(),
                        "corner_error": _pct(tallies[v].corner_errors),
                        "corner_error_paired": _pct(paired[v]),
                        "changed": accepted[v],
                        "cpu_ms_per_detection": _ms(ms[v]),
                    }
                    for v in VARIANTS
                },
            }
        res["detector_check"] = _detector_check(photos, cache, seed)
    res["load_average_before"] = [round(x, 2) for x in load_before]
    res["load_average_after"] = [round(x, 2) for x in os.getloadavg()]
    res["cpus"] = os.cpu_count()
    res["seconds"] = time.perf_counter() - t_start
    return res


def _pair(per: dict[str, list[Detection2D]], sc: Scene, paired: dict[str, list[float]]) -> None:
    """Corner error of the scene's object in every variant, when all variants found it."""
    from wheelchair_perception.service.vision2d.geometry import corner_error_fraction

    if sc.corners_px is None:
        return
    errs: dict[str, float] = {}
    for name, dets in per.items():
        mine = [
            corner_error_fraction(d.corners_px, sc.corners_px) for d in dets if d.label == sc.label
        ]
        if not mine or min(mine) > 0.05:
            return
        errs[name] = min(mine)
    for name, e in errs.items():
        paired[name].append(e)


def _ms(values: list[float]) -> dict[str, Any]:
    if not values:
        return {"n": 0, "mean": None, "p95": None}
    a = np.asarray(values)
    return {"n": int(a.size), "mean": float(a.mean()), "p95": float(np.percentile(a, 95))}


def _detector_check(
    photos: dict[str, np.ndarray], cache: FeatureCache, seed: int
) -> dict[str, Any]:
    """The detector with its default refinement gives what ``refine_all`` gave here."""
    views = photo_views(photos, cache, "rootsift", True)
    off = MultiViewDetector(refine=None).fit(views)
    on = MultiViewDetector().fit(views)
    worst = 0.0
    n = 0
    for sc in benchmark_scenes(seed + 9000, 1, objects=photos, labels=list(photos)):
        f = extract_features(sc.image, cache.config("rootsift"))
        a = refine_all(off.detect(f), DEFAULT_REFINE, f.sizes)
        b = on.detect(f)
        if len(a) != len(b):
            return {"frames": n, "same": False, "reason": "detection count differs"}
        for x, y in zip(a, b, strict=True):
            worst = max(worst, float(np.abs(x.corners_px - y.corners_px).max()))
        n += 1
    return {"frames": n, "same": worst < 1e-6, "max_corner_difference_px": worst}


def corners_markdown(res: dict[str, Any], cmd: str) -> str:
    """The RESULTS.md block of a corner run."""
    lb, la = res["load_average_before"], res["load_average_after"]
    lines = [
        "## 2D corners: sub-pixel refinement (issue 16, point 3)",
        "",
        f"Produced by `{cmd}` ({res['seconds']:.0f} s, {len(res['settings']['labels'])} objects "
        f"× {res['settings']['per_class']} renders per set). Exact-ground-truth renders (the "
        "object photo through a known homography into clutter); every class verified in every "
        "frame, the same detections refined by each variant. *lm*: Levenberg–Marquardt on the "
        "inliers' symmetric transfer error (Huber, weighted by keypoint size) — the detector's "
        "default; *direct*: robust direct alignment of the class's photo to the frame "
        "(`service/vision2d/align.py`); *ecc*: `cv2.findTransformECC`. A step is kept only when "
        "it lowers its residual and moves no corner more than 2 % of the diagonal. Corner error "
        "in % of the diagonal over correct detections (*paired*: frames where every variant "
        "found the object). CPU ms per detection (`time.process_time`, one thread) on the "
        f"shared 2-core machine with other jobs running (load {lb[0]:.1f} before, {la[0]:.1f} "
        "after): inflated, compare only within this table. Target: mean ≤ 0.05 %, ≤ 5 ms.",
        "",
        "| set | variant | precision | recall | corner err mean | median | p95 | paired mean "
        "| changed | CPU ms / det (mean / p95) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]

    def f(x: float | None, nd: int = 3) -> str:
        return "–" if x is None else f"{x:.{nd}f}"

    for set_name, entry in res["sets"].items():
        for v, r in entry["variants"].items():
            ce, cp, t = r["corner_error"], r["corner_error_paired"], r["cpu_ms_per_detection"]
            lines.append(
                f"| {set_name} | {v} | {f(r['precision'], 2)} | {f(r['recall'], 2)} | "
                f"{f(ce['mean_pct'])} | {f(ce['median_pct'])} | {f(ce['p95_pct'])} | "
                f"{f(cp['mean_pct'])} | {r['changed']}/{r['detections']} | "
                f"{f(t['mean'], 1)} / {f(t['p95'], 1)} |"
            )
    chk = res["detector_check"]
    lines += [
        "",
        f"The detector with its default refinement reproduces the *lm* rows "
        f"({chk['frames']} frames, same corners: {chk['same']}). The detector runs *lm* by "
        "default (`MultiViewDetector(refine=...)`); the photometric steps need the class's "
        "reference image, which a stored model does not keep, so they run only where the caller "
        "holds it (`refine_detection(..., reference=, frame=)`).",
    ]
    return "\n".join(lines)


def write_corners_block(path: Any, res: dict[str, Any], cmd: str) -> None:
    """Rewrite the corner block of docs/RESULTS.md (after the 2D block)."""
    write_block(path, BEGIN, END, corners_markdown(res, cmd), after="<!-- END 2D -->")


def corners_main(args: argparse.Namespace) -> int:
    """``--corners``: results_2d_corners.json and the 2D CORNERS block of RESULTS.md."""
    res = run_corners(args.quick, args.seed)
    args.out.mkdir(parents=True, exist_ok=True)
    out = args.out / "results_2d_corners.json"
    out.write_text(json.dumps(res, indent=1) + "\n")
    docs = args.docs if args.docs is not None else (None if args.quick else Path("docs"))
    if docs is not None and not args.no_docs:
        cmd = f"perception bench 2d --corners --out {args.out}" + (" --quick" if args.quick else "")
        write_corners_block(docs / "RESULTS.md", res, cmd)
    print(f"wrote {out} ({res['seconds']:.0f} s)")
    for name, entry in res["sets"].items():
        for v, r in entry["variants"].items():
            ce, t = r["corner_error"]["mean_pct"], r["cpu_ms_per_detection"]["mean"]
            print(f"  {name:12s} {v:10s} recall {r['recall']} precision {r['precision']} "
                  f"corner mean % {ce if ce is None else round(ce, 4)} "
                  f"cpu ms {t if t is None else round(t, 2)}")  # fmt: skip
    return 0
