"""``perception bench frames``: frame codecs for LAN links, and the .oni depth decoder.

For each depth codec (raw, rvl, png at zlib levels 1 and 3) and colour codec (bgr8, JPEG at
several qualities) on the synthetic room tour (the demo's recording, Kinect noise) and on the
real Kinect frames of tests/data/real: encode and decode milliseconds per frame (each frame's
best of ``--repeat``, then the median over frames), bytes per frame, and the wire rate at 30 Hz
(whole RgbdFrame payloads, as ``perception capture --encoding`` sends them). Depth codecs are
checked lossless on every frame. For JPEG also the PSNR and what 2D recognition (the demo's
model) still finds: the share of the detections on raw colour found again on the JPEG, and how
far their corners moved.

The .oni part decodes every depth frame coded as 16z and 16zT (OpenNI2's codecs, written by the
port of its encoder in tests/drivers/oni16z_reference.py, which tests check against OpenNI2's
own recorder) with ``drivers/oni16z.decode_16z`` and, in the same run, with the former per-byte
decoder (the same file), bit-exact. That file is read from the checkout: in an installed copy
without the tests the .oni part is skipped.

Writes DIR/frames.json; with ``--results-md`` the "Frames on the wire" block of docs/RESULTS.md.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import statistics
import sys
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
from wheelchair_perception.drivers.publish import DEFAULT_LAN_DEPTH
from wheelchair_perception.plumbing.cliopts import CommandParser
from wheelchair_perception.schemas.framecodec import DEFAULT_JPEG_QUALITY
from wheelchair_perception.schemas.frames import CameraIntrinsics, RgbdFrame
from wheelchair_perception.schemas.wire import encode

DEPTH_CODECS: dict[str, dict[str, Any]] = {
    "raw": {"depth_encoding": "raw"},
    "rvl": {"depth_encoding": "rvl"},
    "png1": {"depth_encoding": "png", "png_level": 1},
    "png3": {"depth_encoding": "png", "png_level": 3},
}
JPEG_QUALITIES = (60, 70, 80, 90)
RATE_HZ = 30.0
TARGET_MB_S = 8.0
REFERENCE = Path("tests/drivers/oni16z_reference.py")


def _best_ms(fn: Callable[[], Any], repeat: int) -> tuple[float, Any]:
    best, out = float("inf"), None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, (time.perf_counter() - t) * 1e3)
    return best, out


def _summary(values: list[float]) -> dict[str, float]:
    return {
        "median": float(statistics.median(values)),
        "max": float(max(values)),
        "mean": float(statistics.fmean(values)),
    }


def synthetic_frames(n: int, recording: Path | None = None) -> list[RgbdFrame]:
    """``n`` frames spread over a recording (default: the demo's room tour, cached)."""
    from wheelchair_perception.drivers.replay import ReplaySource

    from .demo import demo_recording

    src = ReplaySource(recording or demo_recording(), realtime=False)
    with src:
        total = len(src)
        keep = set(np.linspace(0, total - 1, n).astype(int).tolist())
        return [f for i in range(total) if (f := src.read()) is not None and i in keep]


def real_frames(folder: Path) -> list[RgbdFrame]:
    """The real Kinect frames (color.png, depth.png, intrinsics.json per folder)."""
    import cv2

    out: list[RgbdFrame] = []
    for d in sorted(p for p in folder.iterdir() if (p / "depth.png").exists()):
        depth = np.asarray(cv2.imread(str(d / "depth.png"), cv2.IMREAD_UNCHANGED))
        color = np.asarray(cv2.imread(str(d / "color.png"), cv2.IMREAD_COLOR))
        intr = CameraIntrinsics(**json.loads((d / "intrinsics.json").read_text()))
        out.append(RgbdFrame.from_arrays(color, depth, intr, seq=len(out), stamp_ns=0))
    return out


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return 99.0 if mse == 0 else 10 * float(np.log10(255.0**2 / mse))


def depth_codecs(frames: list[RgbdFrame], repeat: int) -> dict[str, Any]:
    """Per depth codec: encode/decode ms, bytes, lossless on every frame."""
    out: dict[str, Any] = {}
    for name, opts in DEPTH_CODECS.items():
        enc, dec, size, exact = [], [], [], True
        for f in frames:
            t_e, coded = _best_ms(partial(f.encoded, **opts), repeat)

            def decode_once(c: RgbdFrame = coded) -> np.ndarray:
                c._decoded.clear()  # time the decoding, not the cache
                return c.depth_array()

            t_d, depth = _best_ms(decode_once, repeat)
            exact &= bool(np.array_equal(depth, f.depth_array()))
            enc.append(t_e if name != "raw" else 0.0)
            dec.append(t_d)
            size.append(float(len(coded.depth)))
        out[name] = {
            "encode_ms": _summary(enc),
            "decode_ms": _summary(dec),
            "bytes": _summary(size),
            "lossless": exact,
        }
    return out


def _detections(recognizer: Any, image: np.ndarray) -> dict[str, np.ndarray]:
    return {d.label: np.asarray(d.corners_px, np.float64) for d in recognizer.detect(image)}


def color_codecs(frames: list[RgbdFrame], repeat: int, recognizer: Any | None) -> dict[str, Any]:
    """Per colour codec: encode/decode ms, bytes, PSNR and (with a model) what 2D still finds."""
    out: dict[str, Any] = {}
    raw_dets = [_detections(recognizer, f.color_array()) for f in frames] if recognizer else []
    for q in (None, *JPEG_QUALITIES):
        name = "bgr8" if q is None else f"jpeg{q}"
        enc: list[float] = []
        dec: list[float] = []
        size: list[float] = []
        psnr: list[float] = []
        shift: list[float] = []
        kept = found = 0
        for i, f in enumerate(frames):
            if q is None:
                t_e, coded = 0.0, f
            else:
                t_e, coded = _best_ms(partial(f.encoded, "raw", "jpeg", jpeg_quality=q), repeat)

            def decode_once(c: RgbdFrame = coded) -> np.ndarray:
                c._decoded.clear()
                return c.color_array()

            t_d, color = _best_ms(decode_once, repeat)
            enc.append(t_e)
            dec.append(t_d)
            size.append(float(len(coded.color)))
            psnr.append(_psnr(color, f.color_array()))
            if recognizer is not None:
                # bgr8: recognition run again on the same raw image, the noise floor of the
                # comparison (RANSAC and the FLANN search are randomized).
                again = _detections(recognizer, color)
                found += len(raw_dets[i])
                for label, corners in raw_dets[i].items():
                    if label in again:
                        kept += 1
                        shift.append(float(np.linalg.norm(again[label] - corners, axis=1).mean()))
        row: dict[str, Any] = {
            "encode_ms": _summary(enc),
            "decode_ms": _summary(dec),
            "bytes": _summary(size),
            "psnr_db": _summary(psnr),
        }
        if recognizer is not None:
            row["recognition"] = {
                "raw_detections": found,
                "kept": kept / found if found else None,
                "corner_shift_px": float(np.median(shift)) if shift else None,
                "corner_shift_px_max": float(np.max(shift)) if shift else None,
            }
        out[name] = row
    return out


def wire_rates(frames: list[RgbdFrame]) -> dict[str, dict[str, float]]:
    """Whole payload bytes per frame and MB/s at 30 Hz: raw, and each lossless depth codec
    with each JPEG quality (what ``perception capture --encoding lan`` can send)."""
    codings: dict[str, dict[str, Any]] = {"raw": {}}
    for depth in ("rvl", "png1"):
        for q in JPEG_QUALITIES:
            codings[f"{depth}+jpeg{q}"] = {
                **DEPTH_CODECS[depth],
                "color_encoding": "jpeg",
                "jpeg_quality": q,
            }
    rows = {}
    for name, coding in codings.items():
        sizes = [len(encode(f.encoded(**coding))) for f in frames]
        rows[name] = {
            "bytes_mean": float(np.mean(sizes)),
            "bytes_max": float(max(sizes)),
            "mb_s_at_30hz": float(np.mean(sizes)) * RATE_HZ / 1e6,
            "mb_s_at_30hz_max": float(max(sizes)) * RATE_HZ / 1e6,
        }
    return rows


def _reference() -> ModuleType | None:
    """The test oracle (the former decoder and the encoder port), when running from a checkout."""
    if not REFERENCE.exists():
        return None
    spec = importlib.util.spec_from_file_location("oni16z_reference", REFERENCE)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def oni_decoder(frames: list[RgbdFrame], repeat: int) -> dict[str, Any] | None:
    """16z and 16zT decode ms per frame: the vectorized decoder and the former loop."""
    from wheelchair_perception.drivers.oni16z import decode_16z

    ref = _reference()
    if ref is None:
        return None
    out: dict[str, Any] = {}
    for codec, table in (("16z", False), ("16zT", True)):
        new, old, size, exact, changed = [], [], [], True, 0
        for f in frames:
            depth = f.depth_array()
            if not table and int(depth.max()) >= 0x8000:
                continue  # plain 16z holds 15-bit values only
            data = ref.encode_16z(depth, with_table=table)
            n = depth.size
            t_new, a = _best_ms(partial(decode_16z, data, n, with_table=table), repeat)
            t_old, b = _best_ms(partial(ref.decode_16z_loop, data, n, with_table=table), 1)
            exact &= bool(np.array_equal(a, b))
            # OpenNI2's encoder writes a last pending nibble before a last run of zero pairs:
            # a frame ending that way does not come back as it went in (both decoders agree).
            changed += not np.array_equal(b, depth.ravel())
            new.append(t_new)
            old.append(t_old)
            size.append(float(len(data)))
        out[codec] = {
            "vectorized_ms": _summary(new),
            "former_loop_ms": _summary(old),
            "bytes": _summary(size),
            "bit_exact": exact,
            "frames_changed_by_the_encoder": changed,
            "frames": len(new),
        }
    return out


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Every measurement; the JSON document."""
    load_before = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    n = 4 if args.quick else args.frames
    sets = {"synthetic room tour": synthetic_frames(n, args.recording)}
    if args.real.exists():
        sets["real Kinect (tests/data/real)"] = real_frames(args.real)
    recognizer = None
    if not args.no_recognition:
        from wheelchair_perception.service.vision2d.store import load_model

        from .demo import demo_model

        recognizer = load_model(demo_model())
    repeat = 1 if args.quick else args.repeat
    results: dict[str, Any] = {"sets": {}}
    for name, frames in sets.items():
        print(f"{name}: {len(frames)} frames …", flush=True)
        shape = frames[0].depth_shape
        results["sets"][name] = {
            "frames": len(frames),
            "size": [shape[1], shape[0]],
            "depth": depth_codecs(frames, repeat),
            "color": color_codecs(frames, repeat, recognizer),
            "wire": wire_rates(frames),
            "oni": oni_decoder(frames, repeat),
        }
    results["machine"] = {
        "cpus": os.cpu_count(),
        "python": sys.version.split()[0],
        "load_before": load_before,
        "load_after": ", ".join(f"{x:.2f}" for x in os.getloadavg()),
    }
    results["command"] = "perception bench frames " + " ".join(args.argv)
    results["lan"] = {"depth": DEFAULT_LAN_DEPTH, "jpeg_quality": DEFAULT_JPEG_QUALITY}
    results["target_mb_s"] = TARGET_MB_S
    return results


def main(argv: list[str] | None = None) -> int:
    """``perception bench frames [--out DIR] [--results-md PATH] [--quick] …``."""
    from .frames_report import report, write_results

    ap = CommandParser(prog="perception bench frames", description=__doc__)
    ap.add_argument("--out", type=Path, default=Path("bench_out/frames"), help="output folder")
    ap.add_argument("--results-md", type=Path, default=None, help="docs/RESULTS.md to update")
    ap.add_argument("--frames", type=int, default=20, help="synthetic frames (default 20)")
    ap.add_argument("--repeat", type=int, default=3, help="timings: best of N per frame")
    ap.add_argument("--recording", type=Path, help="synthetic frames (default: the demo's)")
    ap.add_argument("--real", type=Path, default=Path("tests/data/real"), help="real frames")
    ap.add_argument("--no-recognition", action="store_true", help="skip the 2D check of JPEG")
    ap.add_argument("--quick", action="store_true", help="a bounded smoke version")
    args = ap.parse_args(argv)
    args.argv = list(argv if argv is not None else sys.argv[1:])
    results = run(args)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "frames.json").write_text(json.dumps(results, indent=2))
    print(report(results))
    if args.results_md is not None:
        write_results(args.results_md, results)
    return 0
