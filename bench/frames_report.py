"""Tables of ``perception bench frames`` (stdout) and its docs/RESULTS.md block."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from .results_md import write_block

BEGIN, END = "<!-- BEGIN FRAMES -->", "<!-- END FRAMES -->"


def _ms(s: dict[str, float]) -> str:
    return f"{s['median']:.1f} / {s['max']:.1f}"


def _kb(s: dict[str, float]) -> str:
    return f"{s['mean'] / 1e3:.0f} / {s['max'] / 1e3:.0f}"


def _set_tables(name: str, r: dict[str, Any]) -> list[str]:
    w, h = r["size"]
    lines = [
        f"**{name}** ({r['frames']} frames, {w}×{h}); ms: median / max over frames; KB: mean / max",
        "",
        "| depth | encode ms | decode ms | KB / frame | lossless |",
        "|---|---|---|---|---|",
    ]
    for codec, row in r["depth"].items():
        enc = "—" if codec == "raw" else _ms(row["encode_ms"])
        lines.append(
            f"| {codec} | {enc} | {_ms(row['decode_ms'])} | {_kb(row['bytes'])} | "
            f"{'yes' if row['lossless'] else '**no**'} |"
        )
    lines += [
        "",
        "| colour | encode ms | decode ms | KB / frame | PSNR dB (median) | 2D found again "
        "| corner shift px (median / max) |",
        "|---|---|---|---|---|---|---|",
    ]
    for codec, row in r["color"].items():
        rec = row.get("recognition") or {}
        if codec == "bgr8" and rec and rec.get("kept") is not None:
            kept = f"{100 * rec['kept']:.0f} % of {rec['raw_detections']} (run again)"
        elif rec.get("kept") is not None:
            kept = f"{100 * rec['kept']:.0f} %"
        else:
            kept = "—"
        shift = rec.get("corner_shift_px")
        top = rec.get("corner_shift_px_max")
        shift = "—" if shift is None else f"{shift:.2f} / {top:.1f}"
        enc = "—" if codec == "bgr8" else _ms(row["encode_ms"])
        psnr = "exact" if codec == "bgr8" else f"{row['psnr_db']['median']:.1f}"
        lines.append(
            f"| {codec} | {enc} | {_ms(row['decode_ms'])} | {_kb(row['bytes'])} | {psnr} | "
            f"{kept} | {shift} |"
        )
    lines += ["", "| on the wire | bytes / frame (mean, max) | MB/s at 30 Hz (mean, max) |"]
    lines.append("|---|---|---|")
    for codec, row in r["wire"].items():
        lines.append(
            f"| {codec} | {row['bytes_mean'] / 1e3:.0f} KB, {row['bytes_max'] / 1e3:.0f} KB | "
            f"{row['mb_s_at_30hz']:.1f}, {row['mb_s_at_30hz_max']:.1f} |"
        )
    if r.get("oni"):
        lines += [
            "",
            "| .oni depth | KB / frame | vectorized decode ms | former loop ms "
            "| bit-exact with the former | frames the encoder changed |",
            "|---|---|---|---|---|---|",
        ]
        for codec, row in r["oni"].items():
            if not row["frames"]:
                continue
            lines.append(
                f"| {codec} ({row['frames']} frames) | {_kb(row['bytes'])} | "
                f"{_ms(row['vectorized_ms'])} | {_ms(row['former_loop_ms'])} | "
                f"{'yes' if row['bit_exact'] else '**no**'} | "
                f"{row.get('frames_changed_by_the_encoder', 0)} |"
            )
        lines += [
            "",
            "(OpenNI2's 16z encoder, ported for the tests, flushes a last pending nibble before "
            "a last run of zero pairs, so a frame that ends that way comes back with its last "
            "pixels changed; both decoders read such a stream the same way.)",
        ]
    return [*lines, ""]


def report(results: dict[str, Any]) -> str:
    """The tables, as markdown (printed and written to docs/RESULTS.md)."""
    m = results["machine"]
    lan = results["lan"]
    lines = [
        "### Frames on the wire and .oni playback (`perception bench frames`)",
        "",
        f"`{results['command']}` on {m['cpus']} CPUs, Python {m['python']}, load average "
        f"{m['load_before']} before and {m['load_after']} after (other processes ran: "
        "timings are noisy, compare only rows of one run). `--encoding lan` = "
        f"{lan['depth']} depth + JPEG quality {lan['jpeg_quality']}; target "
        f'≤ {results["target_mb_s"]:g} MB/s at 30 Hz. "2D found again": detections of the '
        "demo model on the raw colour that it finds again on the decoded JPEG, and how far "
        "their corners moved (each detection: mean over its four corners); the bgr8 row runs "
        "recognition on the raw colour a second time: the noise floor of both.",
        "",
    ]
    for name, r in results["sets"].items():
        lines += _set_tables(name, r)
    return "\n".join(lines).rstrip() + "\n"


def write_results(path: Path, results: dict[str, Any]) -> None:
    """Rewrite the FRAMES block of docs/RESULTS.md."""
    write_block(path, BEGIN, END, report(results).rstrip())
