"""Top-down plots of the simulation (thesis Figs 6.20-6.22) and the door-passing statistics."""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

import numpy as np
from wheelchair_perception.clients.controller.config import ControllerConfig
from wheelchair_perception.clients.controller.geometry import Pose2, footprint_polygon

log = logging.getLogger(__name__)

MODE_COLOURS = {
    "door": "#1f77b4",
    "desk": "#1f77b4",
    "bed": "#1f77b4",
    "shared": "#ff7f0e",
    "stop": "#7f7f7f",
    "unknown": "#7f7f7f",
}
TARGET_FILL = {"desk": "#c8a26b", "bed": "#9ecae1"}


def _world_axes(ax: Any, world: Any, centre_offset_m: float = 0.0) -> None:
    from wheelchair_perception.clients.controller.geometry import segment_distances

    low = world.low
    for seg in low:
        ax.plot(seg[:, 0], seg[:, 1], color="#404040", lw=1.0, solid_capstyle="butt", zorder=2)
    # High-band outlines that have no low-band twin: what only the armrests meet (desk tops).
    if world.high.shape[0] and low.shape[0]:
        mid = world.high.mean(axis=1)
        pts = np.stack([mid, mid], axis=1)
        d = segment_distances(pts, low).min(axis=1)
        for seg in world.high[d > 0.01]:
            ax.plot(seg[:, 0], seg[:, 1], color="#8c6d31", lw=1.0, ls="--", zorder=2)
    for j in world.frame:
        ax.fill(j[:, 0], j[:, 1], color="black", zorder=3)
    for o in world.objects:
        if o.label in TARGET_FILL:
            p = o.polygon()
            ax.fill(p[:, 0], p[:, 1], color=TARGET_FILL[o.label], alpha=0.35, zorder=1)
            ax.text(
                o.center_xy[0],
                o.center_xy[1],
                o.label,
                ha="center",
                va="center",
                fontsize=9,
                color="#333333",
                zorder=4,
            )
        if o.label != "door":
            g = o.goal.forward(centre_offset_m)  # the paths are the footprint centre's
            ax.plot([g.x], [g.y], marker="+", color="black", ms=9, mew=1.5, zorder=6)


def _trajectory_xy(res: Any, chair_centre_m: float) -> np.ndarray:
    tr = np.asarray([[r[1], r[2], r[3]] for r in res.trajectory], dtype=np.float64)
    if tr.size == 0:
        return np.zeros((0, 2))
    return np.stack(
        [
            tr[:, 0] + chair_centre_m * np.cos(tr[:, 2]),
            tr[:, 1] + chair_centre_m * np.sin(tr[:, 2]),
        ],
        1,
    )


def _example_index(results: dict[str, list[Any]]) -> int:
    """A trial worth showing: the recognition run succeeded and the shared one is typical."""
    rec = results.get("recognition") or []
    sh = results.get("shared") or []
    n = max(len(rec), len(sh))
    for i in range(n):
        ok_rec = not rec or rec[i].success
        bad_sh = (
            not sh
            or not sh[i].success
            or (sh[i].min_frame_clearance_m is not None and sh[i].min_frame_clearance_m < 0.05)
        )
        if ok_rec and bad_sh:
            return i
    return 0


def plot_task(
    task: str,
    specs: list[Any],
    results: dict[str, list[Any]],
    cfg: ControllerConfig,
    out: Path,
    footprint_every_s: float = 1.0,
) -> Path:
    """One panel per mode: the scene from above, every trial's path, one trial's footprints.

    Args:
        task: door, desk or bed.
        specs: the trials.
        results: mode name ("recognition" / "shared") → results, in trial order.
        cfg: controller configuration (chair geometry).
        out: PNG path.
        footprint_every_s: footprint spacing along the highlighted trial, seconds.

    Returns:
        The PNG path.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    from .sim_trial import make_world

    modes = [m for m in ("recognition", "shared") if results.get(m)]
    ex = _example_index(results)
    chair = cfg.chair
    world = make_world(task, specs[ex].params, cfg)
    tgt = world.objects[0]
    # One extent for both panels (every path, the target, a margin); the figure follows it.
    xs = [tgt.center_xy[0] - 1.0, tgt.center_xy[0] + 1.2]
    ys = [tgt.center_xy[1] - 1.0, tgt.center_xy[1] + 1.0]
    for mode in modes:
        for r in results[mode]:
            xy = _trajectory_xy(r, chair.centre_offset_m)
            if xy.shape[0]:
                xs += [float(xy[:, 0].min()), float(xy[:, 0].max())]
                ys += [float(xy[:, 1].min()), float(xy[:, 1].max())]
    x0, x1 = max(world.bounds[0], min(xs) - 0.7), min(world.bounds[1], max(xs) + 0.7)
    y0, y1 = max(world.bounds[2], min(ys) - 0.7), min(world.bounds[3], max(ys) + 0.7)
    panel_w = 7.0
    panel_h = panel_w * (y1 - y0) / max(x1 - x0, 1e-6)
    fig_h = panel_h + 2.0
    fig, axes = plt.subplots(1, len(modes), figsize=(panel_w * len(modes), fig_h), squeeze=False)
    for ax, mode in zip(axes[0], modes, strict=True):
        res = results[mode]
        _world_axes(ax, world, chair.centre_offset_m)
        if task == "door":
            c = tgt.anchor
            ax.plot(
                [c.x - 5.0 * math.cos(c.yaw), c.x + 2.0 * math.cos(c.yaw)],
                [c.y - 5.0 * math.sin(c.yaw), c.y + 2.0 * math.sin(c.yaw)],
                color="#555555",
                lw=0.8,
                ls=(0, (6, 4)),
                zorder=3,
            )
        alpha = 0.5 if len(res) <= 30 else 0.3
        for r in res:
            xy = _trajectory_xy(r, chair.centre_offset_m)
            if xy.shape[0] == 0:
                continue
            colour = "#2ca02c" if r.success else "#d62728"
            ax.plot(xy[:, 0], xy[:, 1], color=colour, lw=0.7, alpha=alpha, zorder=4)
            ax.plot(xy[0, 0], xy[0, 1], "o", color=colour, ms=2.5, alpha=0.6, zorder=4)
        r = res[ex]
        dt_rec = r.trajectory[1][0] - r.trajectory[0][0] if len(r.trajectory) > 1 else 1.0
        step = max(1, round(footprint_every_s / max(1e-6, dt_rec)))
        last: tuple[float, float, float] | None = None
        for i, (_, x, y, yaw, _, _, m) in enumerate(r.trajectory):
            if i % step and i != len(r.trajectory) - 1:
                continue
            if (
                last is not None
                and math.hypot(x - last[0], y - last[1]) < 0.08
                and abs(yaw - last[2]) < 0.1
            ):
                continue  # standing still: one footprint is enough
            last = (x, y, yaw)
            poly = footprint_polygon(chair, Pose2(x, y, yaw))
            colour = MODE_COLOURS.get(m, "#7f7f7f")
            ax.fill(
                poly[:, 0],
                poly[:, 1],
                facecolor=colour,
                alpha=0.08,
                edgecolor=colour,
                lw=0.9,
                zorder=5,
            )
            nose = Pose2(x, y, yaw).forward(chair.front_m)
            ax.plot([x, nose.x], [y, nose.y], color=colour, lw=0.6, zorder=5)
        xy = _trajectory_xy(r, chair.centre_offset_m)
        ax.plot(xy[:, 0], xy[:, 1], color="black", lw=1.4, zorder=6)
        n_ok = sum(q.success for q in res)
        title = (
            "with recognition (target behaviours)"
            if mode == "recognition"
            else "without recognition (shared control only)"
        )
        what = {
            "door": "passed without collision",
            "desk": "docked within 5 cm / 5°",
            "bed": "parked within 5 cm / 5°",
        }[task]
        ax.set_title(
            f"{title}\n{what}: {n_ok}/{len(res)}; highlighted (black, "
            f"footprints): trial {ex}, {r.outcome}",
            fontsize=10,
        )
        ax.set_xlim(x0, x1)
        ax.set_ylim(y0, y1)
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.grid(True, lw=0.3, alpha=0.5)
    handles = [
        Line2D([], [], color="#2ca02c", lw=1, label="path of a trial (success)"),
        Line2D([], [], color="#d62728", lw=1, label="path of a trial (failure)"),
        Line2D([], [], color="#1f77b4", lw=4, alpha=0.4, label="footprint, behaviour driving"),
        Line2D([], [], color="#ff7f0e", lw=4, alpha=0.4, label="footprint, shared control"),
        Line2D([], [], color="#404040", lw=1, label="walls, legs (up to 0.65 m)"),
    ]
    if task == "door":
        handles.append(Line2D([], [], color="black", lw=5, label="door frame (jambs)"))
        handles.append(
            Line2D([], [], color="#555555", lw=0.8, ls=(0, (6, 4)), label="door centre line")
        )
    else:
        handles.append(
            Line2D([], [], color="#8c6d31", lw=1, ls="--", label="above 0.65 m only (desk top)")
        )
        handles.append(
            Line2D(
                [],
                [],
                color="black",
                marker="+",
                lw=0,
                ms=9,
                label="ideal final position (footprint centre)",
            )
        )
    one = len(modes) == 1
    fig.legend(handles=handles, loc="lower center", ncol=2 if one else 4, fontsize=8, frameon=False)
    names = {"door": "Door passing", "desk": "Desk docking", "bed": "Bed accosting"}
    both = "" if one else ", the same for both"
    fig.suptitle(
        f"{names[task]}: {len(specs)} randomized starts{both}\n"
        "(chair 1.10 × 0.90 m, paths of the footprint centre)"
        if one
        else f"{names[task]}: {len(specs)} randomized starts{both} "
        "(chair 1.10 × 0.90 m, paths of the footprint centre)",
        fontsize=11,
    )
    bottom = (1.4 if one else 0.95) / fig_h
    fig.tight_layout(rect=(0, bottom, 1, 1 - (0.6 if one else 0.35) / fig_h))
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    log.info("event=plot_written path=%s", out)
    return out


def plot_door_stats(results: dict[str, list[Any]], out: Path) -> Path:
    """Door passing: clearance to the frame against the opening, and the lateral offsets."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 4.6))
    w = np.linspace(1.0, 1.4, 10)
    a.plot(w, 100 * (w - 0.90) / 2, color="black", lw=1, label="ideal: centred and square")
    a.axhline(5.0, color="grey", lw=0.8, ls=":", label="5 cm")
    colours = {"recognition": "#1f77b4", "shared": "#ff7f0e"}
    offs = []
    for mode, res in results.items():
        if not res:
            continue
        ok = [r for r in res if r.success]
        bad = [r for r in res if not r.success]
        a.scatter(
            [r.params["opening_width_m"] for r in ok],
            [100 * (r.min_frame_clearance_m or 0.0) for r in ok],
            s=14,
            color=colours[mode],
            label=f"{mode}: passed ({len(ok)})",
        )
        if bad:
            y_bad = -1.5 if mode == "recognition" else -3.0
            a.scatter(
                [r.params["opening_width_m"] for r in bad],
                [y_bad] * len(bad),
                s=30,
                marker="x",
                color=colours[mode],
                label=f"{mode}: did not pass ({len(bad)}), drawn below 0",
            )
        lat = [100 * r.lateral_offset_m for r in res if r.lateral_offset_m is not None]
        offs.append((mode, lat))
    a.set_xlabel("door opening (m)")
    a.set_ylabel("smallest clearance to the door frame (cm)")
    a.axhline(0.0, color="black", lw=0.6)
    a.set_title("Clearance to the frame while passing")
    a.legend(fontsize=8)
    a.grid(True, lw=0.3)
    allv = [v for _, lat in offs for v in lat] or [0.0]
    lim = max(5.0, math.ceil(max(abs(min(allv)), abs(max(allv)))))
    bins = np.linspace(-lim, lim, 41)
    for mode, lat in offs:
        b.hist(lat, bins=bins, alpha=0.6, color=colours[mode], label=f"{mode} (n={len(lat)})")
    b.set_xlabel("lateral offset of the footprint centre at the door plane (cm)")
    b.set_ylabel("trials")
    b.set_title("Where the chair crosses the door")
    b.legend(fontsize=8)
    b.grid(True, lw=0.3)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
