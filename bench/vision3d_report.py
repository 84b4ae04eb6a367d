"""``perception bench 3d``: summaries, plots and the 3D section of docs/RESULTS.md."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from wheelchair_perception.service.vision3d.transforms import (
    kinect_sigma_z_m,
)

from . import room3d as bench_room
from .results_md import write_block
from .stats import describe

LABELS = ("desk", "door", "bed", "cabinet", "box")
BEGIN, END = "<!-- BEGIN 3D -->", "<!-- END 3D -->"
RESULTS_MD = Path("docs/RESULTS.md")
#: The Open3D path costs 0.1-3 s per object: it runs on this sub-grid of the sweep only.
OPEN3D_DISTANCES = (1.5, 2.5, 3.5)
OPEN3D_YAWS = (-30.0, 30.0)
METRICS = ("size_l", "size_w", "size_h", "center", "yaw", "distance")
#: The extraction's stages, in order, as its timings name them (``extract.<stage>``).
EXTRACT_STAGES = (
    "crop",
    "passthrough",
    "downsample",
    "normals",
    "plane",
    "outliers",
    "cluster",
    "select",
)


def _stats(values: list[float]) -> dict[str, float]:
    return describe(values, ("median", "mean", "std", "p90", "max"))


def summarize(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Statistics per (method, noise, corners, range band) and per class, and stage timings."""
    out: dict[str, Any] = {"groups": {}, "by_class": {}, "timings": {}, "failures": {}}

    def band(r: dict[str, Any]) -> str:
        return "le3m" if r["gt_distance_m"] <= 3.0 + 1e-6 else "3to4.5m"

    def add(
        key: str, sel: list[dict[str, Any]], target: dict[str, Any], est: str = "errors"
    ) -> None:
        ok = [r for r in sel if r.get(est)]
        target[key] = {
            "n_cases": len(sel),
            "n_boxes": len(ok),
            **{m: _stats([r[est][m] for r in ok]) for m in METRICS},
            "distance_tolerance_pass": (
                float(np.mean([r[est]["distance"] <= 0.01 + 0.01 * r["gt_distance_m"] for r in ok]))
                if ok
                else None
            ),
        }

    geo = [r for r in rows if r["sweep"] in ("distance_yaw", "occlusion")]
    for method in sorted({r["method"] for r in geo}):
        for noisy in (True, False):
            for pert in (False, True):
                for b in ("le3m", "3to4.5m"):
                    for view in ("all", "in_view"):
                        sel = [
                            r
                            for r in geo
                            if r["method"] == method
                            and r["noise"] == noisy
                            and r["perturbed"] == pert
                            and band(r) == b
                            and r["sweep"] == "distance_yaw"
                            and (view == "all" or r["in_view"])
                        ]
                        if not sel:
                            continue
                        depth = "noise" if noisy else "clean"
                        quad = "pert2%" if pert else "gt"
                        key = f"{method}|{depth}|{quad}|{b}|{view}"
                        add(key, sel, out["groups"])
                        if method == "image":
                            add(key + "|thesis", sel, out["groups"], "thesis_errors")
                grid = [
                    r
                    for r in geo
                    if r["method"] == method
                    and r["noise"] == noisy
                    and not r["perturbed"]
                    and r["sweep"] == "distance_yaw"
                    and r["distance_m"] in OPEN3D_DISTANCES
                    and r["yaw_deg"] in OPEN3D_YAWS
                ]
                if grid:
                    tag = "noise" if noisy else "clean"
                    add(f"{method}|{tag}|gt|open3d-grid", grid, out["groups"])
                sel = [
                    r
                    for r in geo
                    if r["method"] == method
                    and r["noise"] == noisy
                    and not r["perturbed"]
                    and r["sweep"] == "occlusion"
                ]
                if sel:
                    add(
                        f"{method}|{'noise' if noisy else 'clean'}|gt|occlusion", sel, out["groups"]
                    )
    for label in LABELS:
        sel = [
            r
            for r in geo
            if r["label"] == label
            and r["method"] == "image"
            and r["noise"]
            and not r["perturbed"]
            and r["sweep"] == "distance_yaw"
            and band(r) == "le3m"
        ]
        if sel:
            add(label, sel, out["by_class"])
    for method in sorted({r["method"] for r in rows}):
        sel = [r for r in rows if r["method"] == method and r["noise"] and not r["reason"]]
        stages: dict[str, list[float]] = {}
        for r in sel:
            for k, v in r["timings_ms"].items():
                stages.setdefault(k, []).append(v)
        out["timings"][method] = {
            "per_object_ms": _stats([r["ms"] for r in sel]),
            "per_object_cpu_ms": _stats([r.get("cpu_ms", r["ms"]) for r in sel]),
            "stages_ms": {k: _stats(v) for k, v in sorted(stages.items())},
        }
        reasons: dict[str, int] = {}
        for r in rows:
            if r["method"] == method and r["reason"]:
                key = str(r["reason"]).split(":")[0]
                reasons[key] = reasons.get(key, 0) + 1
        out["failures"][method] = reasons
    out["affordances"] = _affordances(rows)
    return out


def _image_rows(
    rows: list[dict[str, Any]],
    sweep: str,
    field: str,
    label: str | None = None,
    max_gt_m: float | None = None,
) -> list[dict[str, Any]]:
    """The noisy, unperturbed image-path rows of `sweep` (of `label`, ≤ `max_gt_m`) with `field`."""
    return [
        r
        for r in rows
        if (label is None or r["label"] == label)
        and r["sweep"] == sweep
        and r["method"] == "image"
        and r["noise"]
        and not r["perturbed"]
        and field in r
        and (max_gt_m is None or r["gt_distance_m"] <= max_gt_m)
    ]


def _affordances(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Door opening and passability, desk knee space, bed free side against the ground truth."""
    aff: dict[str, Any] = {}
    doors = _image_rows(rows, "door_open", "opening_m")
    if doors:
        aff["door_open_opening_error_m"] = _stats(
            [abs(r["opening_m"] - r["opening_gt_m"]) for r in doors]
        )
        aff["door_open_passable_rate"] = float(np.mean([r["passable"] for r in doors]))
    closed = _image_rows(rows, "distance_yaw", "opening_m", label="door")
    if closed:
        aff["door_closed_reported_passable_rate"] = float(np.mean([r["passable"] for r in closed]))
    desks = _image_rows(rows, "distance_yaw", "knee_height_m", label="desk", max_gt_m=3.0)
    if desks:
        aff["desk_knee_height_error_m"] = _stats(
            [abs(r["knee_height_m"] - r["knee_height_gt_m"]) for r in desks]
        )
        aff["desk_knee_width_error_m"] = _stats(
            [abs(r["knee_width_m"] - r["knee_width_gt_m"]) for r in desks]
        )
    beds = _image_rows(rows, "distance_yaw", "free_side", label="bed", max_gt_m=3.0)
    if beds:
        aff["bed_free_side_accuracy"] = float(
            np.mean([r["free_side"] == r["free_side_gt"] for r in beds])
        )
        aff["bed_free_space_error_m"] = _stats(
            [abs(r["free_space_m"] - r["free_space_gt_m"]) for r in beds]
        )
    return aff


def _plots(rows: list[dict[str, Any]], out_dir: Path) -> list[Path]:
    """Error against distance (shape of the thesis's Fig 6.10) and time per stage (6.14-6.15)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths: list[Path] = []
    geo = [
        r for r in rows if r["sweep"] == "distance_yaw" and r.get("errors") and not r["perturbed"]
    ]
    fig, axes = plt.subplots(1, 4, figsize=(17, 4))
    panels = [
        ("size (max of l, w, h)", None, "cm", 100.0),
        ("center", "center", "cm", 100.0),
        ("yaw", "yaw", "deg", 1.0),
        ("distance", "distance", "cm", 100.0),
    ]
    for ax, (title, key, unit, scale) in zip(axes, panels, strict=True):
        for method, noisy, style in (
            ("image", True, "-o"),
            ("image", False, "--o"),
            ("open3d", True, "-s"),
            ("open3d", False, "--s"),
        ):
            sel = [r for r in geo if r["method"] == method and r["noise"] == noisy]
            if not sel:
                continue
            ds = sorted({r["distance_m"] for r in sel})
            med = []
            for d in ds:
                vals = [
                    (
                        max(r["errors"]["size_l"], r["errors"]["size_w"], r["errors"]["size_h"])
                        if key is None
                        else r["errors"][key]
                    )
                    for r in sel
                    if r["distance_m"] == d
                ]
                med.append(float(np.median(vals)) * scale)
            ax.plot(ds, med, style, label=f"{method} {'noise' if noisy else 'clean'}", ms=4)
        if unit == "cm":
            z = np.linspace(1.0, 4.5, 50)
            ax.plot(z, kinect_sigma_z_m(z) * 100.0, ":", color="grey", label="Kinect σz(z)")
        ax.set_title(f"median {title} error")
        ax.set_xlabel("distance to nearest corner, m")
        ax.set_ylabel(unit)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    p = out_dir / "results_3d_error_vs_distance.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)

    fig, ax = plt.subplots(figsize=(9, 4))
    methods = sorted({r["method"] for r in rows})
    stages = [*EXTRACT_STAGES, "to_level"]
    width = 0.8 / max(1, len(methods))
    for i, m in enumerate(methods):
        sel = [r for r in rows if r["method"] == m and r["noise"] and not r["reason"]]
        vals = [
            float(np.mean([r["timings_ms"].get(f"extract.{s}", 0.0) for r in sel])) if sel else 0.0
            for s in stages
        ]
        vals.append(
            float(np.mean([r["timings_ms"].get("geometry", 0.0) for r in sel])) if sel else 0.0
        )
        vals.append(
            float(np.mean([r["timings_ms"].get("affordance", 0.0) for r in sel])) if sel else 0.0
        )
        x = np.arange(len(vals)) + i * width
        ax.bar(x, vals, width, label=m)
    ax.set_xticks(np.arange(len(stages) + 2) + width * (len(methods) - 1) / 2)
    ax.set_xticklabels([*stages, "geometry", "affordance"], rotation=30)
    ax.set_yscale("log")
    ax.set_ylabel("mean ms per object (one core)")
    ax.set_title("3D stage: time per stage per object")
    ax.legend()
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    p = out_dir / "results_3d_stage_times.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)
    return paths


def _fmt(s: dict[str, Any], key: str, scale: float, digits: int = 1) -> str:
    st = s.get(key, {})
    if not st or not st.get("n"):
        return "–"
    vals = (st["median"], st["mean"], st["std"], st["max"])
    return " / ".join(f"{v * scale:.{digits}f}" for v in vals)


def markdown(summary: dict[str, Any], meta: dict[str, Any]) -> str:
    """The docs/RESULTS.md section."""
    lines = [
        "## 3D stage (size, pose, distance)",
        "",
        f"`{meta['command']}` — {meta['n_rows']} runs on {meta['n_cases']} synthetic scenes "
        f"(drivers.synthetic, Kinect v1 640×480, mount 1.0 m / 10° down), 2D input = the "
        "ground-truth quad (or perturbed by ±2% of its diagonal), one core "
        f"({meta['machine']}), {meta['elapsed_s']:.0f} s.",
        "",
        "Errors: median / mean / σ / max. Size in cm per dimension (l, w, h), centre in cm, yaw "
        "in degrees (mod 180°, mod 90° for near-square footprints), distance to the nearest "
        "corner in cm. 'dist ok' = share within 1 cm + 1% of the distance.",
        "",
        "| method | depth | 2D quad | range | n (boxes) | l cm | w cm | h cm | centre cm | yaw ° "
        "| distance cm | dist ok |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for key, s in summary["groups"].items():
        parts = key.split("|")
        if parts[-1] == "thesis":
            parts = parts[:-1]
            parts[0] += " (thesis footprint)"
        if len(parts) == 5 and parts[4] == "in_view":
            parts[3] += " in view"
        elif len(parts) == 5:
            parts[3] += " all"
        ok = s.get("distance_tolerance_pass")
        lines.append(
            f"| {parts[0]} | {parts[1]} | {parts[2]} | {parts[3]} "
            f"| {s['n_cases']} ({s['n_boxes']}) "
            f"| {_fmt(s, 'size_l', 100)} | {_fmt(s, 'size_w', 100)} | {_fmt(s, 'size_h', 100)} "
            f"| {_fmt(s, 'center', 100)} | {_fmt(s, 'yaw', 1)} | {_fmt(s, 'distance', 100)} "
            f"| {'–' if ok is None else f'{ok:.0%}'} |"
        )
    lines += [
        "",
        "Per class (image path, noise, ground-truth quad, ≤ 3 m, all):",
        "",
        "| class | n (boxes) | l cm | w cm | h cm | centre cm | yaw ° | distance cm |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for label, s in summary["by_class"].items():
        lines.append(
            f"| {label} | {s['n_cases']} ({s['n_boxes']}) | {_fmt(s, 'size_l', 100)} "
            f"| {_fmt(s, 'size_w', 100)} | {_fmt(s, 'size_h', 100)} | {_fmt(s, 'center', 100)} "
            f"| {_fmt(s, 'yaw', 1)} | {_fmt(s, 'distance', 100)} |"
        )
    lines += [
        "",
        "Time per object, one thread in every library (noisy depth; ms, median / mean / σ / max)."
        " CPU = the process CPU time; wall = elapsed, inflated when the machine is shared "
        f"(load average {meta.get('load_avg', '?')} at the end of the run). Stage columns: "
        "mean wall ms.",
        "",
        "| method | per object CPU | per object wall | "
        + " | ".join([*EXTRACT_STAGES, "geometry", "affordance"])
        + " |",
        "|---|---|---|" + "---|" * 10,
    ]
    for m, t in summary["timings"].items():
        st = t["stages_ms"]

        def g(k: str, st: dict[str, Any] = st) -> str:
            v = st.get(k)
            return f"{v['mean']:.2f}" if v else "–"

        po = t["per_object_ms"]
        pc = t.get("per_object_cpu_ms", po)
        nan = float("nan")
        lines.append(
            f"| {m} | {pc.get('median', nan):.1f} / {pc.get('mean', nan):.1f} / "
            f"{pc.get('std', nan):.1f} / {pc.get('max', nan):.1f} "
            f"| {po.get('median', nan):.1f} / {po.get('mean', nan):.1f} / "
            f"{po.get('std', nan):.1f} / {po.get('max', nan):.1f} | "
            + " | ".join(g(f"extract.{k}") for k in EXTRACT_STAGES)
            + f" | {g('geometry')} | {g('affordance')} |"
        )
    lines += [
        "",
        "Stage columns are means in ms.",
        "",
        "Failures (no box) by reason: "
        + "; ".join(f"{m}: {r or 'none'}" for m, r in summary["failures"].items()),
        "",
    ]
    if summary.get("affordances"):
        lines += ["Affordances (image path, noise, ≤ 3 m where noted): ", ""]
        for k, v in summary["affordances"].items():
            if isinstance(v, dict):
                nan = float("nan")
                lines.append(
                    f"- {k}: median {v.get('median', nan):.3f}, mean {v.get('mean', nan):.3f}, "
                    f"max {v.get('max', nan):.3f} (n {v.get('n')})"
                )
            else:
                lines.append(f"- {k}: {v:.2f}")
        lines.append("")
    lines += [
        "The thesis's Table 6.2 (geometric error μ 2.39 mm, σ 1.67, max 8.64) measured the "
        "Euclidean error of a single reference point on a few real objects close to the sensor; "
        "this benchmark measures every box dimension, the centre, the yaw and the nearest-corner "
        "distance over 1–4.5 m, yaws ±60°, occlusion and a perturbed 2D quad — a much harder "
        "test, so its figures are not comparable one to one.",
        "",
        "![error vs distance](results_3d_error_vs_distance.png)",
        "![time per stage](results_3d_stage_times.png)",
    ]
    return "\n".join(lines)


def write_results_md(section: str, path: Path = RESULTS_MD) -> None:
    """Replace only the text between the 3D markers (create the file with them if missing)."""
    write_block(path, BEGIN, END, section)


def _section(summary: dict[str, Any], meta: dict[str, Any]) -> str:
    """The whole 3D section: the single-object tables, then the room's."""
    parts = []
    if summary.get("groups"):
        parts.append(markdown(summary, meta))
    room = summary.get("room") or {}
    if room.get("groups"):
        parts.append(bench_room.room_markdown(room, meta))
    return "\n\n".join(parts)


def _print_summary(summary: dict[str, Any], elapsed: float) -> None:
    for key, s in summary["groups"].items():
        if not key.endswith(("in_view", "occlusion", "open3d-grid")) and "|thesis" not in key:
            continue
        med = {m: s[m].get("median") for m in METRICS if s[m].get("n")}
        txt = " ".join(
            f"{m}={v * (1 if m == 'yaw' else 100):.2f}" for m, v in med.items() if v is not None
        )
        print(f"{key:45s} n={s['n_cases']:4d} boxes={s['n_boxes']:4d} median {txt}")
    for m, t in summary["timings"].items():
        po = t["per_object_ms"]
        pc = t.get("per_object_cpu_ms", po)
        if po.get("n"):
            print(
                f"time {m}: per object CPU median {pc['median']:.1f} ms mean {pc['mean']:.1f} ms;"
                f" wall median {po['median']:.1f} ms mean {po['mean']:.1f} ms"
            )
    room = summary.get("room") or {}
    for key, s in room.get("groups", {}).items():
        med = {m: s[m].get("median") for m in METRICS if s[m].get("n")}
        txt = " ".join(
            f"{m}={v * (1 if m == 'yaw' else 100):.2f}" for m, v in med.items() if v is not None
        )
        print(f"room {key:40s} n={s['n_cases']:4d} boxes={s['n_boxes']:4d} median {txt}")
    for m, t in room.get("timings", {}).items():
        pc = t.get("per_object_cpu_ms", {})
        if pc.get("n"):
            print(f"room time {m}: per object CPU median {pc['median']:.1f} ms mean "
                  f"{pc['mean']:.1f} ms")  # fmt: skip
    for key, s in (summary.get("clutter") or {}).get("groups", {}).items():
        big = s["big_error_share"]
        txt = " ".join(
            f"{m}={s[m]['median'] * (1 if m == 'yaw' else 100):.2f}"
            for m in ("size_l", "size_w", "size_h", "center", "yaw")
            if s[m].get("n")
        )
        print(f"clutter {key:30s} n={s['n_cases']:4d} boxes={s['n_boxes']:4d} median {txt} "
              f">10cm={'-' if big is None else f'{big:.0%}'}")  # fmt: skip
    print(f"elapsed {elapsed:.0f} s")
