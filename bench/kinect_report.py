"""``perception bench kinect``: the tables, the comparison and the plot of its results."""

from __future__ import annotations

import itertools
from pathlib import Path
from typing import Any

import numpy as np

from .results_md import write_block

BEGIN, END = "<!-- BEGIN KINECT -->", "<!-- END KINECT -->"
#: z_near bands of the shadow table, metres.
Z_BANDS: tuple[tuple[float, float], ...] = ((0.4, 1.0), (1.0, 1.5), (1.5, 2.5), (2.5, 8.0))
#: Jump-size bands of the shadow table: the theory's width f·b·(1/z_near − 1/z_far), pixels.
JUMP_BANDS: tuple[tuple[float, float], ...] = ((0.0, 3.0), (3.0, 6.0), (6.0, 12.0), (12.0, 200.0))


SCALARS = (
    ("hole_fraction", "holes, all pixels", 100.0, "%"),
    ("edge_hole_fraction", "holes within 3 px of an edge", 100.0, "%"),
    ("hole_fraction_off_edges", "holes away from edges", 100.0, "%"),
    ("isolated_valid_fraction", "isolated readings in the edge band", 100.0, "%"),
    ("isolated_hole_fraction", "isolated holes in the edge band", 100.0, "%"),
    ("flying_pixel_fraction", "flying pixels in the edge band", 100.0, "%"),
)


def _cell(v: Any, scale: float = 1.0, digits: int = 2) -> str:
    return "–" if v is None else f"{float(v) * scale:.{digits}f}"


def _band_table(
    frames: dict[str, Any], names: list[str], key: str, title: str, heads: list[str]
) -> list[str]:
    """A markdown table of the shadow width per band (`key` of each frame's shadow stats)."""
    lines = ["", title, "", "| frame | " + " | ".join(heads) + " |", "|---|" + "---|" * len(heads)]
    for n in names:
        cells = [
            "–"
            if not b["n"]
            else f"{b['width_px_median']:.0f} / {b['theory_px_median']:.1f} ({b['n']})"
            for b in frames[n]["shadow"][key]
        ]
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    return lines


def markdown(data: dict[str, Any]) -> str:
    """The docs/RESULTS.md section: real and synthetic statistics side by side."""
    frames = data["frames"]
    names = [n for n, f in frames.items() if f["source"] in ("real", "synthetic_fitted")]
    lines = [
        "## Kinect artefacts: real and synthetic",
        "",
        f"`{data['command']}`. Real: the PCL frames of `tests/data/real` (BSD-3); "
        "synthetic: drivers.synthetic, scenes of the same kinds (objects on a floor seen from "
        "1.1 m at 40° down; the clutter scenes; people standing 1.8–5 m away), with the original "
        "Kinect model (`KinectNoise()`, what every existing scene and benchmark still uses) and "
        "with the artefacts fitted to the real frames (`KinectNoise.fitted_to_real()`, the "
        "clutter set's); the per-frame table shows the fitted one. Statistics are taken inside "
        "the field of view (the registration margins cut off). "
        "An edge is a depth jump > 5 cm·z² between readings that "
        "are neighbours or face each other across ≤ 80 holes; the edge band is 3 px around it. "
        "Shadow: hole runs bridging a jump on the side of the nearer surface where they occur "
        "most; width against f·b·(1/z_near − 1/z_far), b = 7.5 cm. The stereo frame is not a "
        "Kinect: it is shown for contrast only and left out of the Kinect means.",
        "",
        "| frame | holes % | holes near edges % | holes off edges % | lone readings % "
        "| lone holes % | flying % | shadow side | far right holed % | far left holed % "
        "| shadow / theory |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for n in names:
        f, sh = frames[n], frames[n]["shadow"]
        cells = [_cell(f[key], scale) for key, _t, scale, _u in SCALARS]
        cells += [
            sh["shadow_side"].replace("_of_near", ""),
            _cell(sh["sides"]["right_of_near"]["holed_fraction"], 100.0, 0),
            _cell(sh["sides"]["left_of_near"]["holed_fraction"], 100.0, 0),
            _cell(sh["ratio_median"]),
        ]
        lines.append(f"| {n} ({f['kind']}) | " + " | ".join(cells) + " |")
    lines += _band_table(
        frames,
        names,
        "by_z_near",
        "Shadow width against z_near (median px measured / theory, number of hole runs):",
        [f"z_near {lo}–{hi} m" for lo, hi in Z_BANDS],
    )
    lines += _band_table(
        frames,
        names,
        "by_jump",
        "Shadow width against the jump (bands of the theory's width f·b·(1/z_near − 1/z_far); "
        "median px measured / theory, number of hole runs):",
        [f"theory {lo:g}–{hi:g} px" for lo, hi in JUMP_BANDS],
    )
    lines += ["", "![shadow width against theory](kinect_shadow.png)"]
    comp = data.get("comparison", {})
    if comp:
        lines += [
            "",
            "Means over the three real Kinect frames and over the synthetic frames (original "
            "and fitted model), and how close (synthetic / real):",
            "",
            "| statistic | real Kinect | synthetic, original | ratio | synthetic, fitted | ratio |",
            "|---|---|---|---|---|---|",
        ]
        rows = (*SCALARS, ("shadow_ratio", "shadow width / theory", 1.0, ""))
        for key, title, scale, unit in rows:
            c = comp.get(key)
            if c is None:
                continue
            lines.append(
                f"| {title}{', ' + unit if unit else ''} | {_cell(c['real'], scale)} "
                f"| {_cell(c.get('synthetic'), scale)} | {_cell(c.get('synthetic_ratio'))} "
                f"| {_cell(c.get('synthetic_fitted'), scale)} "
                f"| {_cell(c.get('synthetic_fitted_ratio'))} |"
            )
        lines += [
            "",
            "Reading it: the real frames lose readings on both sides of near surfaces about as "
            "often (registration to the colour camera moves part of the projector's shadow to "
            "the other side), 0.25-0.55 times as wide as the IR camera's theory; the original "
            "model "
            "puts the whole shadow on one side at full width, the fitted one splits it "
            "(`registration_offset_m`). The real `laptop_and_box` frame has almost no shadow "
            "holes (10 % / 1 % of its jumps), which pulls the real mean of holes near edges "
            "down. The original model's holes away from edges are mostly its 4.5 m range limit "
            "(walls beyond it in the people and desk scenes); the fitted one reads to 8 m as "
            "the real corridor frame does, and its off-edge holes are dark and specular "
            "surfaces. No real frame shows flying pixels, so the fitted model has none.",
        ]
    return "\n".join(lines)


def compare(frames: dict[str, Any]) -> dict[str, Any]:
    """Means of each statistic over the real Kinect frames and over each synthetic set."""
    real = [f for f in frames.values() if f["source"] == "real" and f["sensor"] == "kinect"]
    out: dict[str, Any] = {}
    for key in [k for k, *_ in SCALARS] + ["shadow_ratio"]:

        def val(f: dict[str, Any], key: str = key) -> float | None:
            return f["shadow"]["ratio_median"] if key == "shadow_ratio" else f[key]

        r = [v for v in (val(f) for f in real) if v is not None]
        if not r:
            continue
        mr = float(np.mean(r))
        out[key] = {"real": mr}
        for src in ("synthetic", "synthetic_fitted"):
            s = [v for f in frames.values() if f["source"] == src and (v := val(f)) is not None]
            if s:
                ms = float(np.mean(s))
                out[key][src] = ms
                out[key][src + "_ratio"] = ms / mr if mr else None
    return out


def shadow_plot(frames: dict[str, Any], out_dir: Path) -> Path:
    """Median shadow width against the theory's, binned, per source (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    edges = np.array([0, 1, 2, 3, 4, 6, 8, 10, 13, 16, 20, 25, 32, 40, 60])
    styles = {"real": "-o", "synthetic": "--s", "synthetic_fitted": "-^"}
    names = {
        "real": "real Kinect",
        "synthetic": "synthetic, original model",
        "synthetic_fitted": "synthetic, fitted model",
    }
    for src, style in styles.items():
        fs = [f for f in frames.values() if f["source"] == src and f["sensor"] == "kinect"]
        w = np.concatenate(
            [np.asarray(f["shadow"]["runs"]["width_px"], float) for f in fs] or [np.zeros(0)]
        )
        t = np.concatenate(
            [np.asarray(f["shadow"]["runs"]["theory_px"], float) for f in fs] or [np.zeros(0)]
        )
        xs, ys = [], []
        for lo, hi in itertools.pairwise(edges):
            b = (t >= lo) & (t < hi)
            if b.sum() >= 5:
                xs.append(float(np.median(t[b])))
                ys.append(float(np.median(w[b])))
        if xs:
            ax.plot(xs, ys, style, ms=4, label=names[src])
    z = np.linspace(0, 40, 2)
    ax.plot(z, z, ":", color="grey", label="theory (IR camera)")
    ax.plot(z, 0.5 * z, ":", color="black", label="half the theory")
    ax.set_xlabel("theory f·b·(1/z_near − 1/z_far), px")
    ax.set_ylabel("measured hole run beside the near surface, px (median)")
    ax.set_title("IR shadow width against the jump")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    p = out_dir / "kinect_shadow.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p


def write_results_md(section: str, path: Path) -> None:
    """Replace only the text between the KINECT markers (append them if missing)."""
    write_block(path, BEGIN, END, section)
