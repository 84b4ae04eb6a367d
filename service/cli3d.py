"""``perception locate``: 2D + 3D on one color/depth pair, printed as a table or JSON."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path
from typing import Any

import numpy as np
from wheelchair_perception.plumbing.cliopts import command_parser, first_paragraph
from wheelchair_perception.plumbing.logs import setup_logging
from wheelchair_perception.schemas.detections import Detection
from wheelchair_perception.schemas.frames import CameraIntrinsics, CameraMount
from wheelchair_perception.schemas.images import ImageHeaderError, ImageTooLarge, check_image_pixels

from .structures import detect_structures
from .structures.fusion import fuse, one_per_object
from .vision3d.extraction_config import ExtractionConfig
from .vision3d.locate import (
    FrameArrays,
    LocateConfig,
    LocatedObject,
    locate_object_full,
    prepare_frame,
)
from .vision3d.transforms import project

log = logging.getLogger(__name__)

INTRINSICS_KEYS = {"fx", "fy", "cx", "cy", "width", "height"}
INTRINSICS_OPTIONAL = {"depth_scale"}
#: Box edges as corner index pairs: bottom ring, top ring, verticals.
BOX_EDGES = [(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4),
             (0, 4), (1, 5), (2, 6), (3, 7)]  # fmt: skip


class CliError(Exception):
    """A bad input file or argument; the message names it. Exit status 2."""


def _read_json(path: Path, what: str) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise CliError(f"{what} {path}: no such file") from exc
    except (OSError, ValueError) as exc:
        raise CliError(f"{what} {path}: not readable JSON ({exc})") from exc
    if not isinstance(data, dict):
        raise CliError(f"{what} {path}: expected a JSON object")
    return data


def load_intrinsics(path: Path) -> CameraIntrinsics:
    """K.json = {"fx", "fy", "cx", "cy", "width", "height", "depth_scale"} (depth units per m)."""
    data = _read_json(path, "intrinsics")
    missing = INTRINSICS_KEYS - set(data)
    unknown = set(data) - INTRINSICS_KEYS - INTRINSICS_OPTIONAL
    if missing or unknown:
        raise CliError(
            f"intrinsics {path}: expected keys {sorted(INTRINSICS_KEYS | INTRINSICS_OPTIONAL)}"
            + (f"; missing {sorted(missing)}" if missing else "")
            + (f"; unknown {sorted(unknown)}" if unknown else "")
        )
    try:
        return CameraIntrinsics.model_validate(data)
    except ValueError as exc:
        raise CliError(f"intrinsics {path}: {exc}") from exc


def load_mount(path: Path) -> CameraMount:
    """M.json = CameraMount fields (height_m, tilt_deg, x_m, y_m)."""
    try:
        return CameraMount.model_validate(_read_json(path, "mount"))
    except ValueError as exc:
        raise CliError(f"mount {path}: {exc}") from exc


def _image_header(path: Path, what: str, intrinsics: CameraIntrinsics) -> None:
    """Check an image's size from its header, before decoding: the pixel cap, then the size."""
    try:
        width, height = check_image_pixels(path)
    except ImageTooLarge as exc:
        raise CliError(f"{what} {path}: too large: {exc}") from exc
    except ImageHeaderError as exc:
        raise CliError(f"{what} {path}: not a readable image ({exc})") from exc
    except OSError as exc:
        raise CliError(f"{what} {path}: cannot read ({exc.strerror or exc})") from exc
    if (width, height) != (intrinsics.width, intrinsics.height):
        raise CliError(
            f"{what} {path}: {width}x{height} does not match the intrinsics "
            f"{intrinsics.width}x{intrinsics.height}"
        )


def load_images(
    color_path: Path, depth_path: Path, intrinsics: CameraIntrinsics
) -> tuple[np.ndarray, np.ndarray]:
    """The BGR color image and the 16-bit depth image, checked against the intrinsics.

    Both sizes are read from the file headers first (:func:`schemas.images.check_image_pixels`),
    so an image claiming a huge size is refused before it is decoded.
    """
    import cv2

    if not color_path.is_file():
        raise CliError(f"color {color_path}: no such file")
    if not depth_path.is_file():
        raise CliError(f"depth {depth_path}: no such file")
    _image_header(color_path, "color", intrinsics)
    _image_header(depth_path, "depth", intrinsics)
    color = cv2.imread(str(color_path), cv2.IMREAD_COLOR)
    if color is None:
        raise CliError(f"color {color_path}: not a readable image")
    depth = cv2.imread(str(depth_path), cv2.IMREAD_UNCHANGED)
    if depth is None:
        raise CliError(f"depth {depth_path}: not a readable image")
    if depth.dtype != np.uint16 or depth.ndim != 2:
        raise CliError(
            f"depth {depth_path}: expected a single-channel 16-bit PNG, got "
            f"{depth.dtype} with shape {depth.shape}"
        )
    size = (intrinsics.height, intrinsics.width)
    if depth.shape != size:
        raise CliError(
            f"depth {depth_path}: {depth.shape[1]}x{depth.shape[0]} does not match "
            f"the intrinsics {size[1]}x{size[0]}"
        )
    if color.shape[:2] != size:
        raise CliError(
            f"color {color_path}: {color.shape[1]}x{color.shape[0]} does not match "
            f"the intrinsics {size[1]}x{size[0]}"
        )
    return color, depth


def parse_corners(spec: str) -> dict[str, Any]:
    """``LABEL:u1,v1,u2,v2,u3,v3,u4,v4`` (TL, TR, BR, BL pixels) → a 2D result dict."""
    label, sep, nums = spec.rpartition(":")
    try:
        values = [float(x) for x in nums.split(",")]
    except ValueError:
        values = []
    if not sep or not label or len(values) != 8:
        raise CliError(f"--corners {spec!r}: expected LABEL:u1,v1,u2,v2,u3,v3,u4,v4")
    return {
        "label": label,
        "score": 1.0,
        "corners_px": np.asarray(values).reshape(4, 2),
        "inliers": 0,
    }


def _seed_list(value: Any, where: str) -> list[list[float]]:
    """One entry of a seeds file: a list of [u, v] pixel pairs."""
    if not isinstance(value, list) or not all(
        isinstance(p, list)
        and len(p) == 2
        and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in p)
        for p in value
    ):
        raise CliError(f"{where}: expected a list of [u, v] pixel pairs")
    return [[float(x) for x in p] for p in value]


def load_seeds(path: Path, dets2d: list[dict[str, Any]]) -> None:
    """Add a seeds file's pixels to the --corners results, in place (``seeds_px``).

    The file is a JSON list with one list of [u, v] pixels per --corners entry, in order, or
    an object label → list of [u, v] (a label of no --corners entry is an error; an entry
    whose label is absent gets no seeds, and its quadrilateral decides alone).
    """
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise CliError(f"--seeds {path}: no such file") from exc
    except (OSError, ValueError) as exc:
        raise CliError(f"--seeds {path}: not readable JSON ({exc})") from exc
    if isinstance(data, list):
        if len(data) != len(dets2d):
            raise CliError(
                f"--seeds {path}: {len(data)} seed lists for {len(dets2d)} --corners entries"
            )
        for i, (d, v) in enumerate(zip(dets2d, data, strict=True)):
            d["seeds_px"] = _seed_list(v, f"--seeds {path}: entry {i}")
    elif isinstance(data, dict):
        labels = {d["label"] for d in dets2d}
        unknown = sorted(set(data) - labels)
        if unknown:
            raise CliError(f"--seeds {path}: labels {unknown} name no --corners entry")
        for d in dets2d:
            if d["label"] in data:
                d["seeds_px"] = _seed_list(data[d["label"]], f"--seeds {path}: {d['label']!r}")
    else:
        raise CliError(f"--seeds {path}: expected a JSON list or object")


def auto_seeds(color: np.ndarray, dets2d: list[dict[str, Any]]) -> None:
    """Seeds for the --corners results, in place: the 2D module's feature keypoints inside
    each quadrilateral (what its homography's inliers would be; over a quadrilateral with a
    margin, the margin's keypoints too)."""
    import cv2

    from .vision2d.features import extract_features

    xy = extract_features(color).xy.astype(np.float32)
    for d in dets2d:
        quad = np.asarray(d["corners_px"], np.float32).reshape(-1, 1, 2)
        inside = [cv2.pointPolygonTest(quad, (float(u), float(v)), False) >= 0 for u, v in xy]
        d["seeds_px"] = xy[np.asarray(inside, bool)].astype(np.float64).reshape(-1, 2).tolist()
        log.info("event=auto_seeds label=%s seeds=%d", d["label"], len(d["seeds_px"]))


def detect_2d(model_dir: Path, color: np.ndarray) -> list[Any]:
    """Run the 2D stage of `service.vision2d` (imported lazily)."""
    try:
        from .vision2d.store import load_model
    except ImportError as exc:
        raise CliError(
            f"--model {model_dir}: service.vision2d.store is not available ({exc}); give the "
            "2D part with --corners LABEL:u1,v1,...,v4"
        ) from exc
    if not model_dir.exists():
        raise CliError(f"--model {model_dir}: no such model")
    try:
        model = load_model(model_dir)
    except Exception as exc:
        raise CliError(f"--model {model_dir}: cannot load the model ({exc})") from exc
    timings: dict[str, float] = {}
    return list(model.detect(color, timings=timings))


def write_ply(path: Path, located: list[LocatedObject], color: np.ndarray) -> None:
    """ASCII PLY: each object's cloud (its image colours) and its box (red edges + corners)."""
    verts: list[tuple[float, float, float, int, int, int]] = []
    edges: list[tuple[int, int]] = []
    for lo in located:
        ex = lo.extracted
        if ex is not None and ex.ok:
            rgb = color[ex.pixels_uv[:, 1], ex.pixels_uv[:, 0]][:, ::-1]
            verts += [
                (float(p[0]), float(p[1]), float(p[2]), int(c[0]), int(c[1]), int(c[2]))
                for p, c in zip(ex.points_cam, rgb, strict=True)
            ]
        if lo.box is not None and lo.box.corners_cam is not None:
            base = len(verts)
            verts += [
                (float(c[0]), float(c[1]), float(c[2]), 255, 0, 0) for c in lo.box.corners_cam
            ]
            edges += [(base + a, base + b) for a, b in BOX_EDGES]
    with path.open("w", encoding="ascii") as f:
        f.write("ply\nformat ascii 1.0\ncomment camera optical frame, metres\n")
        f.write(
            f"element vertex {len(verts)}\nproperty float x\nproperty float y\n"
            "property float z\nproperty uchar red\nproperty uchar green\n"
            "property uchar blue\n"
        )
        f.write(
            f"element edge {len(edges)}\nproperty int vertex1\nproperty int vertex2\n"
            "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
        )
        for v in verts:
            f.write(f"{v[0]:.4f} {v[1]:.4f} {v[2]:.4f} {v[3]} {v[4]} {v[5]}\n")
        for a, b in edges:
            f.write(f"{a} {b} 255 0 0\n")


def annotate(
    path: Path, color: np.ndarray, located: list[LocatedObject], intrinsics: CameraIntrinsics
) -> None:
    """Draw each quadrilateral (green) and projected 3D box (red bottom, blue top)."""
    import cv2

    img = color.copy()
    for lo in located:
        d = lo.detection
        q = np.round(np.asarray(d.corners_px)).astype(np.int32)
        cv2.polylines(img, [q], True, (0, 200, 0), 1, cv2.LINE_AA)
        text = d.label if d.distance_m is None else f"{d.label} {d.distance_m:.2f} m"
        if d.corners_m is not None:
            c = np.asarray(d.corners_m)
            if np.all(c[:, 2] > 0.05):
                uv = np.round(project(c, intrinsics)).astype(np.int32)
                for a, b in BOX_EDGES:
                    col = (0, 0, 255) if a < 4 and b < 4 else (255, 0, 0)
                    cv2.line(
                        img,
                        tuple(int(x) for x in uv[a]),
                        tuple(int(x) for x in uv[b]),
                        col,
                        2,
                        cv2.LINE_AA,
                    )
        elif d.reason:
            text += f" ({d.reason.split(':')[0]})"
        org = (int(q[:, 0].min()), max(12, int(q[:, 1].min()) - 4))
        cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 2, cv2.LINE_AA)
        cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    if not cv2.imwrite(str(path), img):
        raise CliError(f"--annotate {path}: cannot write the image")


def _table(dets: list[Detection]) -> str:
    head = (
        f"{'label':<10} {'score':>5} {'dist m':>7} {'l x w x h m':>17} {'yaw°':>6} "
        f"{'centre (x, y, z) m':>22} {'points':>6}  note"
    )
    lines = [head, "-" * len(head)]
    for d in dets:
        if d.size_m is None or d.center_m is None:
            lines.append(
                f"{d.label:<10} {d.score:5.2f} {'-':>7} {'-':>17} {'-':>6} {'-':>22} "
                f"{d.n_points:6d}  {d.reason}"
            )
            continue
        size = "x".join(f"{v:.2f}" for v in d.size_m)
        centre = ", ".join(f"{v:+.2f}" for v in d.center_m)
        note = "" if d.source == "appearance" else f"[{d.source}] "
        if d.door is not None:
            if d.door.closed:
                note += f"door closed (frame clear width {d.door.opening_width_m:.2f} m)"
            else:
                state = d.door.state if d.door.state != "unknown" else "open"
                note += (
                    f"door {state}, clear {d.door.opening_width_m:.2f} m "
                    f"passable={d.door.passable}" + (f" ({d.door.reason})" if d.door.reason else "")
                )
        elif d.desk is not None:
            note += (
                f"knee h {d.desk.knee_height_m:.2f} w {d.desk.knee_width_m:.2f} m "
                f"dockable={d.desk.dockable}"
            )
        elif d.bed is not None:
            note += f"free side {d.bed.free_side} {d.bed.free_space_m:.2f} m"
        lines.append(
            f"{d.label:<10} {d.score:5.2f} {d.distance_m:7.2f} {size:>17} "
            f"{d.yaw_deg:6.1f} {centre:>22} {d.n_points:6d}  {note}"
        )
    return "\n".join(lines)


def _inputs_2d(args: argparse.Namespace, color: np.ndarray) -> list[Any]:
    """The 2D results: --corners (with --seeds), else the --model's detections."""
    dets2d: list[Any] = [parse_corners(s) for s in args.corners]
    if args.seeds is not None and not dets2d:
        raise CliError("--seeds: give the quadrilaterals with --corners")
    if args.seeds == "auto":
        auto_seeds(color, dets2d)
    elif args.seeds is not None:
        load_seeds(Path(args.seeds), dets2d)
    if not dets2d and args.model is not None:
        dets2d = detect_2d(args.model, color)
    elif not dets2d and not args.structures:
        raise CliError("give --model MODEL, --corners, or leave --structures on")
    return dets2d


def _locate_parser() -> argparse.ArgumentParser:
    ap = command_parser(
        "perception locate",
        first_paragraph(__doc__),
        daemon=False,
        zenoh=False,
        epilog="Output: a table on stdout, one row a detection; with --json one document "
        '{"detections": [Detection, ...]} (schemas/json/Detection.json) on stdout.',
    )
    ap.add_argument("--model", type=Path, help="2D model folder (service.vision2d)")
    ap.add_argument("--color", type=Path, required=True, help="color image (PNG/JPEG, BGR)")
    ap.add_argument("--depth", type=Path, required=True, help="16-bit depth PNG, registered")
    ap.add_argument(
        "--intrinsics",
        type=Path,
        required=True,
        help='K.json {"fx","fy","cx","cy","width","height","depth_scale"}',
    )
    ap.add_argument("--mount", type=Path, help="M.json: CameraMount (height_m, tilt_deg, ...)")
    ap.add_argument(
        "--corners",
        action="append",
        default=[],
        metavar="LABEL:u1,v1,...,v4",
        help="a 2D result by hand (TL, TR, BR, BL pixels); repeatable",
    )
    ap.add_argument(
        "--seeds",
        metavar="FILE|auto",
        help="seeds (pixels on the object) for the --corners quads: a JSON list with one list "
        "of [u, v] per --corners entry, or an object label → [[u, v], ...]; 'auto': the 2D "
        "module's feature keypoints inside each quad (without seeds the quad decides alone)",
    )
    ap.add_argument(
        "--method",
        choices=["image", "open3d"],
        default=None,
        help="extraction path (default: image)",
    )
    ap.add_argument(
        "--structures",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="also run the doorway, desk and bed detectors on the depth (as the service "
        "does), fused with the 2D results; without --model and --corners they run alone "
        "(default: on)",
    )
    ap.add_argument(
        "--json", action="store_true", help="machine-readable: one JSON document on stdout"
    )
    ap.add_argument("--annotate", type=Path, help="write the color image with quads and boxes")
    ap.add_argument("--cloud", type=Path, help="write the object clouds and boxes as PLY")
    return ap


def locate_main(argv: list[str] | None = None) -> int:
    """``perception locate``: returns 0, or 2 on bad input (the message names the file)."""
    args = _locate_parser().parse_args(argv)
    setup_logging(args.log_level, fmt="%(levelname)s %(name)s %(message)s")
    try:
        intr = load_intrinsics(args.intrinsics)
        mount = load_mount(args.mount) if args.mount else None
        color, depth = load_images(args.color, args.depth, intr)
        dets2d = _inputs_2d(args, color)
    except CliError as exc:
        print(f"perception locate: error: {exc}", file=sys.stderr)
        return 2
    config = LocateConfig()
    if args.method:
        config = LocateConfig(extraction=ExtractionConfig(method=args.method))
    prepared = prepare_frame(FrameArrays(depth, intr, mount, color), config=config)
    located = [locate_object_full(prepared, d, config=config) for d in dets2d]
    dets = [lo.detection for lo in located]
    if args.structures:
        found = detect_structures(prepared, chair=config.chair)
        dets = fuse(dets, found)
    dets = one_per_object(dets)
    try:
        if args.cloud:
            write_ply(args.cloud, located, color)
        if args.annotate:
            annotate(args.annotate, color, located, intr)
    except (OSError, CliError) as exc:
        print(f"perception locate: error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps({"detections": [d.model_dump(mode="json") for d in dets]}, indent=1))
    else:
        print(_table(dets))
    return 0


if __name__ == "__main__":
    sys.exit(locate_main())
