"""``perception bench pipeline``: the plots, the targets and the markdown report."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

STAGE_ORDER = (
    "2d.features",
    "2d.quantization",
    "2d.svm",
    "2d.matching",
    "2d.homography",
    "3d.prepare",
    "3d.objects",
    "total",
)


def _without_raw(run: dict[str, Any]) -> dict[str, Any]:
    """An end-to-end run without its raw per-frame arrays (the ``_`` keys)."""
    return {k: v for k, v in run.items() if not k.startswith("_")}


def plot(results: dict[str, Any], out: Path) -> None:
    """Where one frame's time goes: the thesis baseline, the full pipeline, the tracked path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 4))
    names = [s for s in (*STAGE_ORDER, "2d.track") if s != "total"]
    rows = [
        ("thesis_baseline", "thesis baseline"),
        ("ours", "ours, full (every frame)"),
        ("tracked", "ours, tracked (per frame)"),
    ]
    rows = [(k, lab) for k, lab in rows if k in results]
    for row, (key, _) in enumerate(rows):
        stages = results[key]["stages"]
        left = 0.0
        for i, s in enumerate(names):
            w = stages.get(s, {}).get("mean_ms", 0.0)
            ax.barh(row, w, left=left, color=plt.cm.tab10(i % 10), label=s if row == 0 else None)
            left += w
        ax.text(left + 5, row, f"{left:.0f} ms", va="center", fontsize=8)
    ax.set_yticks(range(len(rows)), [lab for _, lab in rows])
    ax.set_xlabel("mean time per frame, ms (one core)")
    ax.axvline(1000 / 30, color="k", lw=0.8, ls="--")
    ax.text(1000 / 30, len(rows) - 0.5, " 33 ms (30 Hz)", fontsize=8)
    ax.set_xlim(0, max(ax.get_xlim()[1], 1.0) * 1.1)
    ax.legend(ncol=5, fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.2))
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def plot_latency(results: dict[str, Any], out: Path) -> None:
    """Capture-to-detection latency, one curve per end-to-end run (CDF)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for name, run in results.get("e2e_30hz", {}).items():
        lat = np.sort(np.asarray(run.get("_latency", []), float))
        if lat.size:
            ax.plot(lat, np.linspace(0, 1, lat.size), label=f"30 Hz, {name} classes")
    ax.axvline(100, color="k", lw=0.8, ls="--")
    ax.set_xlabel("capture → subscriber latency, ms")
    ax.set_ylabel("fraction of frames")
    ax.set_xlim(left=0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def targets(r: dict[str, Any]) -> list[dict[str, Any]]:
    """The performance issue's targets, each with the measured figure and whether it is met."""
    n = str(r["classes"][-1])
    run = r["e2e_30hz"][n]
    acc = (r.get("accuracy") or {}).get(n) or {}
    d = acc.get("fast_minus_slow", {})
    growth = run["pss_mb_last"] - run["pss_mb_first"]
    rows = [
        (
            f"30 Hz, {n} classes: every frame processed (dropped + stale, or gaps in seq)",
            max(run["dropped"] + run["stale"], run["seq_gaps"]),
            "frames lost",
            lambda v: v == 0,
        ),
        (
            "p95 capture → detection latency ≤ 100 ms",
            run["latency_ms"]["p95"],
            "ms",
            lambda v: v <= 100,
        ),
        (
            "capacity ≥ 10× the sequential thesis baseline",
            r["capacity_ratio_vs_thesis"],
            "×",
            lambda v: v >= 10,
        ),
        (
            "daemon memory ≤ 1.5 GB (PSS, all processes)",
            run["pss_mb_peak"],
            "MB",
            lambda v: v <= 1536,
        ),
        (
            "daemon memory ≤ 1.5 GB (RSS summed over processes)",
            run["rss_mb_peak"],
            "MB",
            lambda v: v <= 1536,
        ),
        ("no memory growth over the run (PSS last − first)", growth, "MB", lambda v: v <= 20),
    ]
    fd = r.get("first_detection") or run.get("first_detection") or {}
    if fd.get("detected"):
        rows.append(
            (
                f"time to first detection p95 ≤ 200 ms at 30 Hz ({fd['entries']} entries)",
                fd["p95_ms"],
                "ms",
                lambda v: v <= 200,
            )
        )
    if d:
        rows += [
            (
                "precision not below slow mode by > 2 points",
                d.get("precision_points"),
                "points",
                lambda v: v is not None and v >= -2,
            ),
            (
                "recall not below slow mode by > 2 points",
                d.get("recall_points"),
                "points",
                lambda v: v is not None and v >= -2,
            ),
            (
                "3D centre error within 5 mm of slow mode (same objects)",
                d.get("paired_center_mm"),
                "mm",
                lambda v: v is not None and v <= 5,
            ),
            (
                "3D size error within 5 mm of slow mode (same objects)",
                d.get("paired_size_mm"),
                "mm",
                lambda v: v is not None and v <= 5,
            ),
        ]
    return [{"target": t, "measured": v, "unit": u, "met": bool(ok(v))} for t, v, u, ok in rows]


def _public(results: dict[str, Any]) -> dict[str, Any]:
    """The results without the raw per-frame arrays."""
    out = dict(results)
    out["e2e_30hz"] = {n: _without_raw(run) for n, run in results["e2e_30hz"].items()}
    return out


def _machine() -> dict[str, Any]:
    import platform

    load = list(os.getloadavg())
    return {
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "load_avg_1m": load[0],
        "load_avg_at_start": load,
    }


def report(r: dict[str, Any]) -> str:
    """The figures as Markdown tables, with the targets."""
    lines = [
        "| stage | full mean ms | full p95 ms | tracked mean ms | tracked p95 ms "
        "| thesis baseline mean ms |",
        "|---|---|---|---|---|---|",
    ]
    for s in (*STAGE_ORDER[:-1], "2d.track", "total"):
        a = r["ours"]["stages"].get(s)
        t = r.get("tracked", {}).get("stages", {}).get(s)
        b = r["thesis_baseline"]["stages"].get(s)
        if a is None and t is None:
            continue

        def cell(x: dict[str, float] | None, key: str) -> str:
            return f"{x[key]:.1f}" if x else "–"

        lines.append(
            f"| {s} | {cell(a, 'mean_ms')} | {cell(a, 'p95_ms')} | {cell(t, 'mean_ms')} | "
            f"{cell(t, 'p95_ms')} | {cell(b, 'mean_ms')} |"
        )
    lines += [
        "",
        "| end to end | classes | fps in | fps out | dropped | stale | p50 ms | p95 ms | p99 ms "
        "| CPU % service | CPU % capture | RSS MB first → last (peak) | PSS MB first → last "
        "(peak) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    runs = [("30 Hz replay", n, x) for n, x in r["e2e_30hz"].items()]
    runs.append(("as fast as possible", str(r["classes"][-1]), r["e2e_fast"]))
    for name, n, x in runs:
        lines.append(
            f"| {name} | {n} | {x['fps_in']:.1f} | {x['fps_out']:.1f} | {x['dropped']} | "
            f"{x['stale']} | {x['latency_ms']['p50']:.0f} | {x['latency_ms']['p95']:.0f} | "
            f"{x['latency_ms']['p99']:.0f} | {x['cpu_percent']:.0f} | "
            f"{x.get('cpu_percent_capture', float('nan')):.0f} | "
            f"{x['rss_mb_first']:.0f} → {x['rss_mb_last']:.0f} ({x['rss_mb_peak']:.0f}) | "
            f"{x['pss_mb_first']:.0f} → {x['pss_mb_last']:.0f} ({x['pss_mb_peak']:.0f}) |"
        )
    named = [
        (f"room tour, {n} classes", x.get("first_detection")) for n, x in r["e2e_30hz"].items()
    ]
    look = r.get("first_detection")
    if look:
        named.append((f"looking around, {look['classes']} classes", look))
    for name, fd in named:
        if fd and fd.get("entries"):
            shown = (
                f"p50 {fd['p50_ms']:.0f} ms, p95 {fd['p95_ms']:.0f} ms, max {fd['max_ms']:.0f} ms"
                if fd["detected"]
                else "none detected"
            )
            lines.append(
                f"\ntime to first detection, 30 Hz, {name}: {fd['entries']} objects "
                f"entering the view, {fd['detected']} detected within 5 s ({shown}), "
                f"{fd['missed']} missed"
            )
    lines.append(
        f"\ncapacity vs the sequential thesis baseline "
        f"({r['thesis_baseline']['fps_one_core']:.2f} fps): "
        f"{r['capacity_ratio_vs_thesis']:.1f}× (load average at start "
        f"{r['machine']['load_avg_1m']:.1f})"
    )
    for n, acc in r.get("accuracy", {}).items():
        if acc is None:
            lines.append("\naccuracy: the recording has no ground truth")
            continue
        sl, fa, d = acc["slow"], acc["fast"], acc["fast_minus_slow"]

        def fig(x: dict[str, Any], k: str, scale: float = 1.0) -> str:
            v = x.get(k)
            if v is None:
                return "–"
            return f"{v['mean'] * scale:.1f}" if isinstance(v, dict) else f"{v:.3f}"

        lines += [
            "",
            f"accuracy against ground truth, {n} classes, {acc['frames']} frames:",
            "",
            "| mode | precision | recall | centre mm | size mm | distance mm | yaw ° |",
            "|---|---|---|---|---|---|---|",
        ]
        for name, x in (("slow (full, every frame)", sl), ("service at 30 Hz", fa)):
            lines.append(
                f"| {name} | {fig(x, 'precision')} | {fig(x, 'recall')} | "
                f"{fig(x, 'center_m', 1e3)} | {fig(x, 'size_m', 1e3)} | "
                f"{fig(x, 'distance_m', 1e3)} | {fig(x, 'yaw_deg')} |"
            )
        lines.append("\nservice minus slow: " + ", ".join(f"{k} {v:+.1f}" for k, v in d.items()))
    if r.get("targets"):
        lines += ["", "| target | measured | met |", "|---|---|---|"]
        for t in r["targets"]:
            v = t["measured"]
            shown = "–" if v is None else f"{v:.1f} {t['unit']}"
            lines.append(f"| {t['target']} | {shown} | {'yes' if t['met'] else 'NO'} |")
    return "\n".join(lines)
