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

import json
import logging
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from wheelchair_perception.plumbing.cliopts import CommandParser, add_log_arg
from wheelchair_perception.plumbing.logs import setup_logging

from .kinect_report import JUMP_BANDS, Z_BANDS, compare, markdown, shadow_plot, write_results_md

log = logging.getLogger(__name__)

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
    ap = CommandParser(prog="perception bench kinect", description=__doc__.split("\n")[0])
    ap.add_argument(
        "--real",
        type=Path,
        default=Path("tests/data/real"),
        help="folder of real frames (each with depth.png, intrinsics.json; default: the "
        "repository's copy of the PCL frames)",
    )
    ap.add_argument("--out", type=Path, default=Path("out/bench"))
    ap.add_argument("--results-md", type=Path, default=None)
    ap.add_argument("--quick", action="store_true", help="fewer synthetic frames")
    add_log_arg(ap, daemon=False)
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
