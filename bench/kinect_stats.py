"""``perception bench kinect``: Kinect v1 depth artefacts measured on real and synthetic frames.

What it measures on one depth image (uint16 millimetres, 0 = no reading):

- ``hole_fraction``: share of pixels without a reading, inside the field of view (the image
  less the empty margins that registration to the colour camera leaves, ``field_of_view``).
- Depth edges: a jump of more than ``jump_m_per_m2`` · z² (5 cm at 1 m, z the nearer side, in
  metres) between two readings that are neighbours along a row or a column, or that face each
  other across a run of at most ``max_gap_px`` holes. The hole run between them belongs to the
  edge (it is what the jump did to the sensor).
- ``edge_hole_fraction``: share of holes among the pixels within ``band_px`` (3) of an edge.
- IR shadow: the hole runs along a row that bridge a jump, by the side of the nearer surface
  they lie on. A structured-light sensor loses the far surface where the nearer one hides it
  from the projector, so shadows fall on one side (``shadow_side``: the side where near→far
  jumps have a hole run more often). Each run's width is set against the theory
  f·b·(1/z_near − 1/z_far) (b = ``baseline_m``), by z_near band.
- Edge speckle: within the edge band, the share of isolated readings (valid pixel, its 8
  neighbours all holes), of isolated holes (hole, 8 neighbours all valid) and of flying pixels
  (a reading between its row neighbours that differs from both by more than the jump threshold).

Run as ``perception bench kinect [--real DIR] [--out DIR] [--results-md PATH] [--quick]``: it
measures every frame under ``--real`` (folders with depth.png and intrinsics.json) and synthetic
frames of the same kinds of scene, writes ``kinect_stats.json`` and, with ``--results-md``, the
section "Kinect artefacts: real and synthetic" into docs/RESULTS.md.
"""

from __future__ import annotations

import argparse
import itertools
import json
import logging
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from wheelchair_perception.plumbing.logs import setup_logging

log = logging.getLogger(__name__)

BEGIN, END = "<!-- BEGIN KINECT -->", "<!-- END KINECT -->"
#: z_near bands of the shadow table, metres.
Z_BANDS: tuple[tuple[float, float], ...] = ((0.4, 1.0), (1.0, 1.5), (1.5, 2.5), (2.5, 8.0))
#: Jump-size bands of the shadow table: the theory's width f·b·(1/z_near − 1/z_far), pixels.
JUMP_BANDS: tuple[tuple[float, float], ...] = ((0.0, 3.0), (3.0, 6.0), (6.0, 12.0), (12.0, 200.0))
#: Hole runs kept per frame in the JSON (for the plot).
MAX_RUNS = 2000


@dataclass(frozen=True)
class StatsConfig:
    """Thresholds of the artefact measurement.

    Attributes:
        jump_m_per_m2: depth jump that marks an edge, metres per metre² of the nearer depth.
        max_gap_px: longest hole run along a row or column still taken as bridging a jump, px.
        band_px: half-width of the band around edges, pixels.
        baseline_m: projector-to-IR-camera baseline of the shadow theory, metres.
    """

    jump_m_per_m2: float = 0.05
    max_gap_px: int = 80
    band_px: int = 3
    baseline_m: float = 0.075


@dataclass(frozen=True)
class _Pairs:
    """Consecutive readings along the rows of an image: positions, depths, the holes between."""

    row: np.ndarray
    left: np.ndarray
    right: np.ndarray
    z_left: np.ndarray
    z_right: np.ndarray

    @property
    def gap(self) -> np.ndarray:
        return self.right - self.left - 1


def _row_pairs(z: np.ndarray) -> _Pairs:
    """Every pair of readings that are consecutive in their row (holes between them allowed).

    Args:
        z: (H, W) depth, metres; 0 = no reading.
    """
    rows, cols = np.nonzero(z > 0)
    same = rows[1:] == rows[:-1]
    a = np.flatnonzero(same)
    return _Pairs(rows[a], cols[a], cols[a + 1], z[rows[a], cols[a]], z[rows[a + 1], cols[a + 1]])


def _jumps(p: _Pairs, cfg: StatsConfig) -> np.ndarray:
    """Boolean per pair: a depth edge (jump over threshold, gap within max_gap_px)."""
    near = np.minimum(p.z_left, p.z_right)
    return (np.abs(p.z_left - p.z_right) > cfg.jump_m_per_m2 * near * near) & (
        p.gap <= cfg.max_gap_px
    )


def _mark(mask: np.ndarray, p: _Pairs, sel: np.ndarray) -> None:
    """Set the two readings and the hole run of each selected pair in mask (in place)."""
    row, lo, hi = p.row[sel], p.left[sel], p.right[sel]
    if row.size == 0:
        return
    n = hi - lo + 1
    starts = np.repeat(np.cumsum(n) - n, n)
    cols = np.repeat(lo, n) + (np.arange(int(n.sum())) - starts)
    mask[np.repeat(row, n), cols] = True


def edge_map(z: np.ndarray, cfg: StatsConfig = StatsConfig()) -> np.ndarray:
    """(H, W) bool: the readings on either side of every depth edge and the holes between them.

    Args:
        z: (H, W) depth, metres; 0 = no reading.
        cfg: thresholds.
    """
    mask = np.zeros(z.shape, bool)
    p = _row_pairs(z)
    _mark(mask, p, _jumps(p, cfg))
    zt = np.ascontiguousarray(z.T)
    pt = _row_pairs(zt)
    mt = np.zeros(zt.shape, bool)
    _mark(mt, pt, _jumps(pt, cfg))
    return mask | mt.T


def _speckle(z: np.ndarray, band: np.ndarray, cfg: StatsConfig) -> dict[str, float]:
    """Isolated readings, isolated holes and flying pixels as shares of the band's pixels."""
    valid = (z > 0).astype(np.uint8)
    k = np.ones((3, 3), np.float32)
    k[1, 1] = 0.0
    n_valid = cv2.filter2D(valid, cv2.CV_16S, k, borderType=cv2.BORDER_REPLICATE)
    inner = np.zeros(z.shape, bool)
    inner[1:-1, 1:-1] = True  # the frame's border has no full neighbourhood
    iso_valid = (valid == 1) & (n_valid == 0) & band & inner
    iso_hole = (valid == 0) & (n_valid == 8) & band & inner
    zl, zc, zr = z[:, :-2], z[:, 1:-1], z[:, 2:]
    thr = cfg.jump_m_per_m2 * zc * zc
    between = (np.minimum(zl, zr) < zc) & (zc < np.maximum(zl, zr))
    flying = np.zeros(z.shape, bool)
    flying[:, 1:-1] = (
        (zl > 0) & (zc > 0) & (zr > 0) & between & (np.abs(zc - zl) > thr) & (np.abs(zc - zr) > thr)
    )
    n_band = max(1, int(band.sum()))
    return {
        "isolated_valid_fraction": float(iso_valid.sum()) / n_band,
        "isolated_hole_fraction": float(iso_hole.sum()) / n_band,
        "flying_pixel_fraction": float((flying & band).sum()) / n_band,
    }


def _shadows(p: _Pairs, jump: np.ndarray, fx_px: float, cfg: StatsConfig) -> dict[str, Any]:
    """Hole runs bridging a jump, by the side of the near surface; widths against theory."""
    near_left = p.z_left < p.z_right
    sides: dict[str, Any] = {}
    for side, sel_side in (("right_of_near", near_left), ("left_of_near", ~near_left)):
        sel = jump & sel_side
        n_jumps = int(sel.sum())
        holed = sel & (p.gap > 0)
        sides[side] = {
            "n_jumps": n_jumps,
            "n_with_holes": int(holed.sum()),
            "holed_fraction": float(holed.sum()) / n_jumps if n_jumps else None,
        }
    fr = {k: (v["holed_fraction"] or 0.0) for k, v in sides.items()}
    side = max(fr, key=lambda k: fr[k])
    sel = jump & (p.gap > 0) & (near_left if side == "right_of_near" else ~near_left)
    z_near = np.minimum(p.z_left, p.z_right)[sel]
    z_far = np.maximum(p.z_left, p.z_right)[sel]
    width = p.gap[sel].astype(np.float64)
    theory = fx_px * cfg.baseline_m * (1.0 / z_near - 1.0 / z_far)

    def banded(key: str, value: np.ndarray, edges: tuple[tuple[float, float], ...]) -> list:
        out = []
        for lo, hi in edges:
            b = (value >= lo) & (value < hi)
            n = int(b.sum())
            out.append(
                {
                    key: [lo, hi],
                    "n": n,
                    "width_px_median": float(np.median(width[b])) if n else None,
                    "theory_px_median": float(np.median(theory[b])) if n else None,
                    "ratio_median": float(np.median(width[b] / theory[b])) if n else None,
                }
            )
        return out

    keep = slice(0, MAX_RUNS)
    return {
        "shadow_side": side,
        "sides": sides,
        "n_runs": int(sel.sum()),
        "width_px_median": float(np.median(width)) if width.size else None,
        "ratio_median": float(np.median(width / theory)) if width.size else None,
        "by_z_near": banded("z_near_m", z_near, Z_BANDS),
        "by_jump": banded("theory_px", theory, JUMP_BANDS),
        "runs": {
            "width_px": [int(v) for v in width[keep]],
            "theory_px": [round(float(v), 2) for v in theory[keep]],
            "z_near_m": [round(float(v), 3) for v in z_near[keep]],
        },
    }


def field_of_view(valid: np.ndarray, min_share: float = 0.05) -> np.ndarray:
    """(H, W) bool: the image without its empty margins (a registered depth image's border).

    Registration to the colour camera leaves columns and rows at the border with (almost) no
    reading; they say nothing about the sensor's artefacts. The field of view spans from the
    first to the last row and column with at least `min_share` readings.
    """
    fov = np.zeros(valid.shape, bool)
    rows = np.flatnonzero(valid.mean(axis=1) >= min_share)
    cols = np.flatnonzero(valid.mean(axis=0) >= min_share)
    if rows.size and cols.size:
        fov[rows[0] : rows[-1] + 1, cols[0] : cols[-1] + 1] = True
    return fov


def measure(
    depth: np.ndarray, fx_px: float, depth_scale: float = 1000.0, cfg: StatsConfig = StatsConfig()
) -> dict[str, Any]:
    """The artefact statistics of one depth image.

    Args:
        depth: (H, W) uint16 depth in 1/depth_scale m; 0 = no reading.
        fx_px: horizontal focal length of the depth image, pixels (for the shadow theory).
        depth_scale: depth units per metre.
        cfg: thresholds.

    Returns:
        JSON-ready dict: hole_fraction, edge_fraction, edge_band_fraction, edge_hole_fraction,
        the speckle shares and the shadow statistics (see the module docstring).

    Raises:
        ValueError: not a 2-D integer image, or no reading at all.
    """
    d = np.asarray(depth)
    if d.ndim != 2 or not np.issubdtype(d.dtype, np.integer):
        raise ValueError(f"depth: expected a 2-D integer image, got {d.dtype} {d.shape}")
    if not np.any(d > 0):
        raise ValueError("depth: no pixel has a reading")
    z = d.astype(np.float64) / float(depth_scale)
    edges = edge_map(z, cfg)
    k = 2 * cfg.band_px + 1
    band = cv2.dilate(edges.view(np.uint8), np.ones((k, k), np.uint8)).astype(bool)
    n_band = max(1, int(band.sum()))
    p = _row_pairs(z)
    jump = _jumps(p, cfg)
    valid = z > 0
    fov = field_of_view(valid)
    n_fov = max(1, int(fov.sum()))
    off = fov & ~band
    return {
        "fov_fraction": float(fov.mean()),
        "hole_fraction": float((~valid & fov).sum()) / n_fov,
        "edge_fraction": float((edges & fov).sum()) / n_fov,
        "edge_band_fraction": float((band & fov).sum()) / n_fov,
        "edge_hole_fraction": float((~valid & band).sum()) / n_band,
        "hole_fraction_off_edges": float((~valid & off).sum()) / max(1, int(off.sum())),
        **_speckle(z, band, cfg),
        "shadow": _shadows(p, jump, fx_px, cfg),
        "depth_m_p5_p95": [float(v) for v in np.percentile(z[valid], [5, 95])],
    }


# --------------------------------------------------------------------------------------------
# Real and synthetic frames
# --------------------------------------------------------------------------------------------


def read_real(folder: Path) -> tuple[np.ndarray, dict[str, Any]]:
    """depth.png (uint16) and intrinsics.json of one real-frame folder.

    Raises:
        ValueError: a file is missing, unreadable or not what it should be.
    """
    dpath, kpath = folder / "depth.png", folder / "intrinsics.json"
    depth = cv2.imread(str(dpath), cv2.IMREAD_UNCHANGED)
    if depth is None:
        raise ValueError(f"{dpath}: not readable as an image")
    if depth.dtype != np.uint16 or depth.ndim != 2:
        raise ValueError(f"{dpath}: expected 16-bit single-channel depth, got {depth.dtype}")
    try:
        intr = json.loads(kpath.read_text(encoding="utf-8"))
        float(intr["fx"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{kpath}: {exc}") from exc
    return depth, intr


def synthetic_frames(quick: bool, fitted: bool) -> list[tuple[str, str, np.ndarray, float]]:
    """(name, kind, depth, fx) of synthetic frames like the real ones.

    Kinds: 'floor' (objects on a floor seen from above, like objects_on_floor and
    laptop_and_box), 'clutter' (the clutter scenes, objects 1.2-2.8 m in front of shelves,
    people, a wall) and 'people' (people standing 1.8-5 m away, like people_corridor).

    Args:
        quick: one frame of each kind.
        fitted: KinectNoise.fitted_to_real() (else the original model, KinectNoise()).
    """
    from wheelchair_perception.drivers.synthetic.clutter import clutter_scene, people_scene
    from wheelchair_perception.drivers.synthetic.noise import KinectNoise
    from wheelchair_perception.drivers.synthetic.render import Renderer
    from wheelchair_perception.drivers.synthetic.single import single_object_scene
    from wheelchair_perception.schemas.frames import CameraMount

    noise = KinectNoise.fitted_to_real() if fitted else KinectNoise()
    out: list[tuple[str, str, np.ndarray, float]] = []
    down = CameraMount(height_m=1.1, tilt_deg=40.0)
    n = 1 if quick else 3
    for i in range(n):
        label = ("box", "cabinet", "box")[i]
        sc = single_object_scene(
            label, 0.9 + 0.3 * i, 20.0 * i - 20.0, seed=100 + i, mount=down, back_wall_gap_m=None
        )
        res = Renderer(sc, mount=down, noise=noise, seed=100 + i).render((0.0, 0.0, 0.0))
        out.append((f"floor_{label}_{i}", "floor", res.depth, res.intrinsics.fx))
    for i in range(n):
        label = ("box", "cabinet", "desk")[i]
        sc = clutter_scene(label, 1.2 + 0.8 * i, 30.0 - 25.0 * i, seed=200 + i)
        res = Renderer(sc, noise=noise, seed=200 + i).render((0.0, 0.0, 0.0))
        out.append((f"clutter_{label}_{i}", "clutter", res.depth, res.intrinsics.fx))
    for i in range(1 if quick else 2):
        sc = people_scene(seed=300 + i)
        res = Renderer(sc, noise=noise, seed=300 + i).render((0.0, 0.0, 0.0))
        out.append((f"people_{i}", "people", res.depth, res.intrinsics.fx))
    return out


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


def markdown(data: dict[str, Any]) -> str:
    """The docs/RESULTS.md section: real and synthetic statistics side by side."""
    frames = data["frames"]
    names = [n for n, f in frames.items() if f["source"] in ("real", "synthetic_fitted")]
    lines = [
        "## Kinect artefacts: real and synthetic",
        "",
        f"`{data['command']}`. Real: the PCL frames of `../shared/data/real` (BSD-3); "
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
    lines += [
        "",
        "Shadow width against z_near (median px measured / theory, number of hole runs):",
        "",
        "| frame | " + " | ".join(f"z_near {lo}–{hi} m" for lo, hi in Z_BANDS) + " |",
        "|---|" + "---|" * len(Z_BANDS),
    ]
    for n in names:
        bands = frames[n]["shadow"]["by_z_near"]
        cells = [
            "–"
            if not b["n"]
            else f"{b['width_px_median']:.0f} / {b['theory_px_median']:.1f} ({b['n']})"
            for b in bands
        ]
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "Shadow width against the jump (bands of the theory's width f·b·(1/z_near − 1/z_far); "
        "median px measured / theory, number of hole runs):",
        "",
        "| frame | " + " | ".join(f"theory {lo:g}–{hi:g} px" for lo, hi in JUMP_BANDS) + " |",
        "|---|" + "---|" * len(JUMP_BANDS),
    ]
    for n in names:
        bands = frames[n]["shadow"]["by_jump"]
        cells = [
            "–"
            if not b["n"]
            else f"{b['width_px_median']:.0f} / {b['theory_px_median']:.1f} ({b['n']})"
            for b in bands
        ]
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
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
    text = path.read_text(encoding="utf-8") if path.exists() else ""
    if BEGIN not in text or END not in text:
        text = text.rstrip("\n") + f"\n\n{BEGIN}\n{END}\n"
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    path.write_text(f"{head}{BEGIN}\n{section}\n{END}{tail}", encoding="utf-8")


def run(real_dir: Path | None, quick: bool) -> dict[str, Any]:
    """Measure the real frames under real_dir (if any) and the synthetic frames."""
    frames: dict[str, Any] = {}
    if real_dir is not None:
        for folder in sorted(p for p in real_dir.iterdir() if (p / "depth.png").exists()):
            depth, intr = read_real(folder)
            sensor = "stereo" if "stereo" in folder.name else "kinect"
            st = measure(depth, float(intr["fx"]), float(intr.get("depth_scale", 1000.0)))
            frames[folder.name] = {
                "source": "real",
                "sensor": sensor,
                "kind": "real " + sensor,
                **st,
            }
            log.info("event=kinect_stats frame=%s holes=%.3f", folder.name, st["hole_fraction"])
    for fitted in (False, True):
        src = "synthetic_fitted" if fitted else "synthetic"
        for name, kind, depth, fx in synthetic_frames(quick, fitted):
            st = measure(depth, fx)
            key = f"{name}{'_fit' if fitted else ''}"
            frames[key] = {"source": src, "sensor": "kinect", "kind": "syn " + kind, **st}
            log.info("event=kinect_stats frame=%s holes=%.3f", key, st["hole_fraction"])
    return {"frames": frames, "comparison": compare(frames)}


def main(argv: list[str] | None = None) -> int:
    """``perception bench kinect [--real DIR] [--out DIR] [--results-md PATH] [--quick]``."""
    ap = argparse.ArgumentParser(prog="perception bench kinect", description=__doc__.split("\n")[0])
    ap.add_argument(
        "--real",
        type=Path,
        default=Path("../shared/data/real"),
        help="folder of real frames (each with depth.png, intrinsics.json)",
    )
    ap.add_argument("--out", type=Path, default=Path("out/bench"))
    ap.add_argument("--results-md", type=Path, default=None)
    ap.add_argument("--quick", action="store_true", help="fewer synthetic frames")
    ap.add_argument("--log-level", default="WARNING")
    args = ap.parse_args(argv)
    setup_logging(args.log_level, fmt="%(levelname)s %(name)s %(message)s")
    real = args.real if args.real.is_dir() else None
    if real is None:
        log.warning("event=kinect_no_real_frames path=%s", args.real)
    try:
        data = run(real, args.quick)
    except ValueError as exc:
        print(f"perception bench kinect: error: {exc}", file=sys.stderr)
        return 2
    cmd = "perception bench kinect" + (" --quick" if args.quick else "")
    data["command"] = cmd
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "kinect_stats.json").write_text(json.dumps(data, indent=1), encoding="utf-8")
    png = shadow_plot(data["frames"], args.out)
    section = markdown(data)
    if args.results_md is not None:
        write_results_md(section, args.results_md)
        if png.parent.resolve() != args.results_md.parent.resolve():
            (args.results_md.parent / png.name).write_bytes(png.read_bytes())
    print(section)
    return 0


if __name__ == "__main__":
    sys.exit(main())
