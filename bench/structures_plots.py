"""The PNG plots of ``perception bench structures`` (rates, errors, time, tilt sweep)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from .structures_report import Row, _scored, door_top_from_m
from .structures_sets import MEASURED, TILTS_DEG


def _series(
    sel: list[Row], value: Callable[[Row], float | None]
) -> tuple[list[float], list[float]]:
    """(nominal distances, median of `value` there); booleans give the share that is True."""
    xs: list[float] = []
    ys: list[float] = []
    for d in sorted({r["nominal_m"] for r in sel}):
        v = [x for x in (value(r) for r in sel if r["nominal_m"] == d) if x is not None]
        if v:
            xs.append(d)
            ys.append(float(np.mean(v)) if isinstance(v[0], bool) else float(np.median(v)))
    return xs, ys


def _abs_err_cm(key: str) -> Callable[[Row], float | None]:
    return lambda r: None if r.get(key) is None else abs(r[key]) * 100


def plots(rows: list[Row], out: Path) -> list[Path]:
    """Rate vs distance per state / kind, error vs distance, time histogram, tilt sweep."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sel = _scored(rows)
    paths = []
    fig, ax = plt.subplots(figsize=(7, 4))
    groups = [("door", "state", s) for s in ("open", "ajar", "closed")] + [
        ("desk", "pedestal", True),
        ("desk", "pedestal", False),
        ("bed", "cover", "plain"),
        ("bed", "cover", "printed"),
    ]
    for set_name, key, val in groups:
        part = [r for r in sel if r["set"] == set_name and r.get(key) == val]
        xs, ys = _series(part, lambda r: bool(r["detected"]))
        if xs:
            name = f"{set_name} {val}"
            if key == "pedestal":
                name = f"desk {'pedestal' if val else 'legs'}"
            ax.plot(xs, ys, marker="o", label=name)
    ax.axvspan(*MEASURED, color="grey", alpha=0.1, label="measured range")
    ax.set(
        xlabel="nominal distance, m",
        ylabel="frames detected",
        ylim=(-0.05, 1.05),
        title="Detection rate against distance",
    )
    ax.grid(alpha=0.3)
    _legend(ax)
    paths.append(_save(fig, out / "results_structures_rate.png"))

    fig, ax = plt.subplots(figsize=(7, 4))
    for set_name, key, name in (
        ("door", "width_err", "door clear width"),
        ("desk", "top_err", "desk top height"),
        ("desk", "knee_h_err", "desk knee height"),
        ("desk", "knee_w_err", "desk knee width"),
        ("bed", "top_err", "bed top height"),
        ("bed", "free_err", "bed free width"),
    ):
        part = [r for r in sel if r["set"] == set_name and r["detected"]]
        xs, ys = _series(part, _abs_err_cm(key))
        if xs:
            ax.plot(xs, ys, marker="o", label=name)
    ax.set(
        xlabel="nominal distance, m",
        ylabel="median |error|, cm",
        title="Measurement error against distance",
    )
    ax.grid(alpha=0.3)
    _legend(ax)
    paths.append(_save(fig, out / "results_structures_errors.png"))

    fig, ax = plt.subplots(figsize=(7, 4))
    cpu = [r["cpu_ms"] for r in rows if r.get("kind") != "real"]
    if cpu:
        ax.hist(cpu, bins=40, color="tab:blue", alpha=0.8)
    ax.axvline(15.0, ls=":", color="red", label="budget 15 ms")
    ax.set(
        xlabel="detect_structures CPU ms per frame (one thread)",
        ylabel="frames",
        title="Time per frame",
    )
    _legend(ax)
    paths.append(_save(fig, out / "results_structures_time.png"))

    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    for ax, lab in zip(axes, ("door", "desk"), strict=True):
        for t in TILTS_DEG:
            part = [
                r for r in sel if r["set"] == "tilt" and r["label"] == lab and r["tilt_deg"] == t
            ]
            xs, ys = _series(part, lambda r: bool(r["detected"]))
            if xs:
                ax.plot(xs, ys, marker="o", label=f"{t:g}° down")
        if lab == "door":
            for t in TILTS_DEG:
                top = door_top_from_m(t)
                if top is not None and top < 6:
                    ax.axvline(top, ls=":", lw=0.8, color="grey")
        ax.set(xlabel="nominal distance, m", title=f"{lab}: rate against tilt", ylim=(-0.05, 1.05))
        ax.grid(alpha=0.3)
        _legend(ax)
    axes[0].set_ylabel("frames detected (dotted: door top enters the view)")
    paths.append(_save(fig, out / "results_structures_tilt.png"))
    return paths


def _legend(ax: Any) -> None:
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7)


def _save(fig: Any, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
