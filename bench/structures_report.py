"""Summary, table, plots and the RESULTS.md block of ``perception bench structures``."""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

from .results_md import write_block
from .stats import describe
from .structures_sets import LABELS, MEASURED, TILTS_DEG

BEGIN, END = "<!-- BEGIN STRUCTURES -->", "<!-- END STRUCTURES -->"
ERR = ("median", "p95", "max")
#: Vertical half field of view of the Kinect v1 above the optical axis (cy 239.5, fy 525), °.
HALF_FOV_DEG = math.degrees(math.atan(239.5 / 525.0))
CAMERA_HEIGHT_M = 1.0
DOOR_HEIGHT_M = 2.0

Row = dict[str, Any]


def _measured(r: Row) -> bool:
    d = r.get("nominal_m")
    return d is not None and MEASURED[0] - 1e-6 <= d <= MEASURED[1] + 1e-6


def _scored(rows: Iterable[Row]) -> list[Row]:
    """Frames whose structure is in view (truth present)."""
    return [r for r in rows if r.get("truth") is not None]


def _rate(sel: list[Row]) -> dict[str, Any]:
    n = len(sel)
    k = sum(bool(r["detected"]) for r in sel)
    return {"n": n, "detected": k, "rate": k / n if n else None}


def _by_distance(sel: list[Row]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for d in sorted({r["nominal_m"] for r in sel}):
        out[f"{d:g}"] = _rate([r for r in sel if r["nominal_m"] == d])
    return out


def _approaches(sel: list[Row]) -> dict[str, Any]:
    """An approach is found when detected in at least half of its measured-range frames."""
    groups: dict[str, list[Row]] = {}
    for r in sel:
        if _measured(r):
            groups.setdefault(r["approach"], []).append(r)
    ok = sum(2 * sum(bool(r["detected"]) for r in g) >= len(g) for g in groups.values())
    n = len(groups)
    return {"n": n, "found": ok, "rate": ok / n if n else None}


def _abs_cm(sel: list[Row], key: str) -> dict[str, float]:
    return describe([abs(r[key]) * 100 for r in sel if r.get(key) is not None], ERR)


def _signed_cm(sel: list[Row], key: str) -> float | None:
    v = [r[key] * 100 for r in sel if r.get(key) is not None]
    return float(np.median(v)) if v else None


def _agreement(sel: list[Row], det_key: str, truth: Callable[[Row], Any]) -> dict[str, Any]:
    pairs = [(r[det_key], truth(r)) for r in sel if r.get(det_key) is not None]
    k = sum(a == b for a, b in pairs)
    return {"n": len(pairs), "agree": k, "rate": k / len(pairs) if pairs else None}


def _confusion(sel: list[Row], det_key: str, truth: Callable[[Row], str]) -> dict[str, Any]:
    conf: dict[str, Counter[str]] = {}
    for r in sel:
        conf.setdefault(truth(r), Counter())[str(r.get(det_key))] += 1
    return {t: dict(c) for t, c in sorted(conf.items())}


def _group_rates(sel: list[Row], key: Callable[[Row], str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for g in sorted({key(r) for r in sel}):
        part = [r for r in sel if key(r) == g]
        out[g] = {
            "measured": _rate([r for r in part if _measured(r)]),
            "in_image": _rate([r for r in part if _measured(r) and r["truth"].get("in_image")]),
            "approaches": _approaches(part),
            "by_distance": _by_distance(part),
        }
    return out


def _door(rows: list[Row]) -> dict[str, Any]:
    sel = _scored(r for r in rows if r["set"] == "door")
    meas = [r for r in sel if _measured(r) and r["detected"]]
    state = lambda r: r["truth"]["door"]["state"]  # noqa: E731
    return {
        "n_frames": sum(r["set"] == "door" for r in rows),
        "n_in_view": len(sel),
        "by_state": _group_rates(sel, state),
        "all": {
            "measured": _rate([r for r in sel if _measured(r)]),
            "approaches": _approaches(sel),
        },
        "state_accuracy": _agreement(meas, "state", state),
        "state_confusion": _confusion(meas, "state", state),
        "width_err_cm": {
            s: _abs_cm([r for r in meas if state(r) == s], "width_err")
            for s in ("open", "ajar", "closed")
        }
        | {"all": _abs_cm(meas, "width_err")},
        "width_bias_cm": _signed_cm(meas, "width_err"),
        # The head is in view only from about 4 m at the default tilt: every distance counts.
        "height_err_cm": _abs_cm([r for r in sel if r["detected"]], "height_err"),
        "height_reported_out_of_view": sum(
            bool(r.get("height_reported")) and not r["truth"]["door"]["head_in_view"] for r in meas
        ),
        "head_out_of_view": sum(not r["truth"]["door"]["head_in_view"] for r in meas),
        "passable": _agreement(meas, "passable", lambda r: r["truth"]["door"]["passable"]),
    }


def _desk(rows: list[Row]) -> dict[str, Any]:
    sel = _scored(r for r in rows if r["set"] == "desk")
    meas = [r for r in sel if _measured(r) and r["detected"]]
    kind = lambda r: "pedestal" if r.get("pedestal") else "legs"  # noqa: E731
    return {
        "n_frames": sum(r["set"] == "desk" for r in rows),
        "n_in_view": len(sel),
        "by_kind": _group_rates(sel, kind),
        "all": {
            "measured": _rate([r for r in sel if _measured(r)]),
            "approaches": _approaches(sel),
        },
        **{
            f"{k}_cm": _abs_cm(meas, k)
            for k in ("top_err", "knee_h_err", "knee_w_err", "knee_d_err")
        },
        **{
            f"{k}_bias_cm": _signed_cm(meas, k)
            for k in ("top_err", "knee_h_err", "knee_w_err", "knee_d_err")
        },
        "dockable": _agreement(meas, "dockable", lambda r: r["truth"]["desk"]["dockable"]),
    }


def _bed(rows: list[Row]) -> dict[str, Any]:
    sel = _scored(r for r in rows if r["set"] == "bed")
    meas = [r for r in sel if _measured(r) and r["detected"]]
    side = lambda r: r["truth"]["bed"]["free_side"]  # noqa: E731
    return {
        "n_frames": sum(r["set"] == "bed" for r in rows),
        "n_in_view": len(sel),
        "by_cover": _group_rates(sel, lambda r: str(r.get("cover"))),
        "all": {
            "measured": _rate([r for r in sel if _measured(r)]),
            "approaches": _approaches(sel),
        },
        "top_err_cm": _abs_cm(meas, "top_err"),
        "top_err_bias_cm": _signed_cm(meas, "top_err"),
        "free_side": _agreement(meas, "free_side", side),
        "free_side_confusion": _confusion(meas, "free_side", side),
        "truth_sides": dict(Counter(side(r) for r in sel if _measured(r))),
        "free_err_cm": _abs_cm(meas, "free_err"),
        "accostable": _agreement(meas, "accostable", lambda r: r["truth"]["bed"]["accostable"]),
    }


def _negatives(rows: list[Row]) -> dict[str, Any]:
    neg = [r for r in rows if r["set"] == "negative"]
    kinds: dict[str, Any] = {}
    for k in sorted({str(r.get("kind")) for r in neg}):
        part = [r for r in neg if str(r.get("kind")) == k]
        kinds[k] = {
            "n": len(part),
            "frames_with_false": sum(bool(r["false_labels"]) for r in part),
            "false_dets": sum(len(r["false_labels"]) for r in part),
            "by_label": dict(Counter(lab for r in part for lab in r["false_labels"])),
        }
    n = len(neg)
    false = sum(len(r["false_labels"]) for r in neg)
    # Frames without a structure of each label: every frame of another label's set, the
    # negatives, and frames whose own structure is out of view.
    without: dict[str, Any] = {}
    for lab in LABELS:
        part = [
            r for r in rows if r["set"] != "tilt" and (r["label"] != lab or r.get("truth") is None)
        ]
        hits = sum(lab in r["false_labels"] for r in part)
        without[lab] = {
            "n": len(part),
            "reporting": hits,
            "rate": hits / len(part) if part else None,
        }
    return {
        "n_frames": n,
        "false_per_frame": false / n if n else None,
        "frames_with_false": sum(bool(r["false_labels"]) for r in neg),
        "by_kind": kinds,
        "without_label": without,
        "extra_by_set": {
            st: dict(Counter(lab for r in rows if r["set"] == st for lab in r["false_labels"]))
            for st in (*LABELS, "tilt")
        },
        "extra_on_positives": sum(len(r["false_labels"]) for r in rows if r["set"] in LABELS),
    }


def door_top_from_m(
    tilt_deg: float, door_h: float = DOOR_HEIGHT_M, cam_h: float = CAMERA_HEIGHT_M
) -> float | None:
    """Nearest distance at which a door's head (door_h high) is inside the image; None: never."""
    up = math.radians(HALF_FOV_DEG - tilt_deg)
    return None if up <= 0 else (door_h - cam_h) / math.tan(up)


def floor_from_m(tilt_deg: float, cam_h: float = CAMERA_HEIGHT_M) -> float:
    """Nearest floor distance in the image (its bottom row) for a camera cam_h high."""
    return cam_h / math.tan(math.radians(HALF_FOV_DEG + tilt_deg))


def _tilt(rows: list[Row]) -> dict[str, Any]:
    sel = _scored(r for r in rows if r["set"] == "tilt")
    out: dict[str, Any] = {
        "door": {},
        "door_by_state": {},
        "desk": {},
        "head_in_view": {},
        "height_err_cm": {},
        "geometry": {},
    }
    for t in sorted({r["tilt_deg"] for r in sel}):
        for lab in ("door", "desk"):
            part = [r for r in sel if r["label"] == lab and r["tilt_deg"] == t]
            if part:
                out[lab][f"{t:g}"] = {
                    "measured": _rate([r for r in part if _measured(r)]),
                    "all": _rate(part),
                    "by_distance": _by_distance(part),
                }
        doors = [r for r in sel if r["label"] == "door" and r["tilt_deg"] == t]
        seen = sorted({r["nominal_m"] for r in doors if r["truth"]["door"]["head_in_view"]})
        out["head_in_view"][f"{t:g}"] = seen[0] if seen else None
        out["door_by_state"][f"{t:g}"] = {
            st: _rate([r for r in doors if _measured(r) and r["truth"]["door"]["state"] == st])
            for st in ("open", "ajar", "closed")
        }
        found = [r for r in doors if r["detected"]]
        out["height_err_cm"][f"{t:g}"] = {
            "error": _abs_cm(found, "height_err"),
            "head_in_view": sum(r["truth"]["door"]["head_in_view"] for r in found),
            "reported": sum(bool(r.get("height_reported")) for r in found),
        }
    for t in TILTS_DEG:
        out["geometry"][f"{t:g}"] = {
            "door_top_from_m": door_top_from_m(t),
            "floor_from_m": floor_from_m(t),
        }
    return out


def summarize(rows: list[Row]) -> dict[str, Any]:
    """Every figure of the benchmark from its rows."""
    synth = [r for r in rows if r.get("kind") != "real"]
    time_sets = {
        s: [r for r in synth if r["set"] == s] for s in ("door", "desk", "bed", "negative", "tilt")
    }
    return {
        "door": _door(rows),
        "desk": _desk(rows),
        "bed": _bed(rows),
        "negative": _negatives(rows),
        "tilt": _tilt(rows),
        "time": {
            "wall_ms": describe([r["ms"] for r in synth], ("median", "p95", "max")),
            "cpu_ms": describe([r["cpu_ms"] for r in synth], ("median", "p95", "max")),
            "prepare_ms": describe(
                [r["prepare_ms"] for r in synth if r.get("prepare_ms")], ("median", "p95")
            ),
            "cpu_ms_by_set": {
                s: describe([r["cpu_ms"] for r in v], ("median", "p95"))
                for s, v in time_sets.items()
                if v
            },
        },
        "detector_errors": sum(r.get("error") is not None for r in rows),
        "n_rows": len(rows),
    }


# --------------------------------------------------------------------------------------------
# Text
# --------------------------------------------------------------------------------------------


def _pct(x: dict[str, Any] | None) -> str:
    if not x or x.get("rate") is None:
        return "–"
    return f"{x['rate']:.0%} ({x.get('detected', x.get('found', x.get('agree')))}/{x['n']})"


def _cm(d: dict[str, Any] | None) -> str:
    if not d or not d.get("n"):
        return "–"
    return f"{d['median']:.1f} / {d['p95']:.1f}"


def _rate_rows(groups: dict[str, Any], name: str) -> list[str]:
    out = []
    for g, v in groups.items():
        dist = " ".join(
            f"{d}:" + ("–" if x["rate"] is None else f"{x['rate']:.0%}")
            for d, x in v["by_distance"].items()
        )
        out.append(
            f"| {name} {g} | {_pct(v['measured'])} | {_pct(v.get('in_image'))} "
            f"| {_pct(v['approaches'])} | {dist} |"
        )
    return out


def table(summary: dict[str, Any], meta: dict[str, Any]) -> str:
    """The markdown tables (printed, and the body of the RESULTS.md block)."""
    d, k, b, n, t = (summary[x] for x in ("door", "desk", "bed", "negative", "time"))
    lines = [
        "| set | frames 1–3.5 m | of them, whole in the image | approaches "
        "| rate by nominal distance (m) |",
        "|---|---|---|---|---|",
        *_rate_rows(d["by_state"], "door"),
        *_rate_rows(k["by_kind"], "desk"),
        *_rate_rows(b["by_cover"], "bed"),
        "",
        "| measure (detected frames at 1–3.5 m) | median / p95 | n |",
        "|---|---|---|",
        f"| door clear width error, cm (all) | {_cm(d['width_err_cm']['all'])} "
        f"| {d['width_err_cm']['all'].get('n', 0)} |",
        *(
            f"| door clear width error, cm ({s}) | {_cm(d['width_err_cm'][s])} "
            f"| {d['width_err_cm'][s].get('n', 0)} |"
            for s in ("open", "ajar", "closed")
        ),
        f"| door opening height error, cm (head in view, any distance) | {_cm(d['height_err_cm'])} "
        f"| {d['height_err_cm'].get('n', 0)} |",
        f"| desk top height error, cm | {_cm(k['top_err_cm'])} | {k['top_err_cm'].get('n', 0)} |",
        f"| desk knee height error, cm | {_cm(k['knee_h_err_cm'])} "
        f"| {k['knee_h_err_cm'].get('n', 0)} |",
        f"| desk knee width error, cm | {_cm(k['knee_w_err_cm'])} "
        f"| {k['knee_w_err_cm'].get('n', 0)} |",
        f"| desk knee depth error, cm | {_cm(k['knee_d_err_cm'])} "
        f"| {k['knee_d_err_cm'].get('n', 0)} |",
        f"| bed top height error, cm | {_cm(b['top_err_cm'])} | {b['top_err_cm'].get('n', 0)} |",
        f"| bed free width error, cm (same free side) | {_cm(b['free_err_cm'])} "
        f"| {b['free_err_cm'].get('n', 0)} |",
        "",
        f"Door state accuracy {_pct(d['state_accuracy'])}; passable agrees "
        f"{_pct(d['passable'])}; opening height reported with the head out of view: "
        f"{d['height_reported_out_of_view']} of {d['head_out_of_view']} frames. Desk dockable "
        f"agrees {_pct(k['dockable'])}. Bed free side {_pct(b['free_side'])} (truth sides "
        f"{b['truth_sides']}), accostable agrees {_pct(b['accostable'])}.",
        "",
        f"Negatives: {n['n_frames']} frames, {n['false_per_frame'] or 0:.3f} false detections "
        f"per frame ({n['frames_with_false']} frames with one); by kind: "
        + "; ".join(f"{kk} {v['frames_with_false']}/{v['n']}" for kk, v in n["by_kind"].items())
        + ". Frames without a structure that report one: "
        + "; ".join(
            f"{lab} {_pct({'rate': v['rate'], 'n': v['n'], 'detected': v['reporting']})}"
            for lab, v in n["without_label"].items()
        )
        + ". Detections other than the structure's own match, by set: "
        + "; ".join(
            f"{st} {'sweep' if st == 'tilt' else 'set'} "
            + (", ".join(f"{c} {lab}" for lab, c in v.items()) or "none")
            for st, v in n.get("extra_by_set", {}).items()
        )
        + ".",
        "",
        f"Time per frame of detect_structures (one thread, {meta.get('machine', '?')}, load "
        f"{meta.get('load_avg', '?')}): CPU {_cm(t['cpu_ms']).replace(' / ', ' ms median / ')}"
        f" ms p95, wall {_cm(t['wall_ms']).replace(' / ', ' ms median / ')} ms p95 "
        f"(prepare_frame {_cm(t['prepare_ms']).split(' / ')[0]} ms median). Detector "
        f"exceptions: {summary['detector_errors']}.",
    ]
    return "\n".join(lines)


def tilt_table(summary: dict[str, Any]) -> str:
    """Detection rate against camera tilt (1 m high) and where the door's top leaves the view."""
    tl = summary["tilt"]
    lines = [
        "| tilt | door 1–3.5 m | open / ajar / closed | door all (0.8–5.5 m) | desk 1–3.5 m "
        "| desk all (0.8–3.5 m) "
        "| door head in view from (frames) | head in view from (geometry) | floor seen from "
        "| opening height: reported / head in view (detected doors), error median / p95 cm |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for t in TILTS_DEG:
        key = f"{t:g}"
        door, desk = tl["door"].get(key, {}), tl["desk"].get(key, {})
        if not door and not desk:
            continue
        g = tl["geometry"][key]
        head = tl["head_in_view"].get(key)
        hh = tl.get("height_err_cm", {}).get(key, {})
        by_state = tl.get("door_by_state", {}).get(key, {})
        states = " / ".join(
            "–" if not (x := by_state.get(st)) or x["rate"] is None else f"{x['rate']:.0%}"
            for st in ("open", "ajar", "closed")
        )
        top = g["door_top_from_m"]
        lines.append(
            f"| {key}° | {_pct(door.get('measured'))} | {states} | {_pct(door.get('all'))} "
            f"| {_pct(desk.get('measured'))} | {_pct(desk.get('all'))} "
            f"| {'not in the set' if head is None else f'{head:g} m'} "
            f"| {'never' if top is None else f'{top:.1f} m'} | {g['floor_from_m']:.2f} m "
            f"| {hh.get('reported', 0)} / {hh.get('head_in_view', 0)}, {_cm(hh.get('error'))} |"
        )
    return "\n".join(lines)


def _rate_at(tl: dict[str, Any], lab: str, t: float) -> float | None:
    m = tl[lab].get(f"{t:g}", {}).get("measured") or {}
    return m.get("rate")


def tilt_paragraph(summary: dict[str, Any]) -> str:
    """The mount-tilt trade-off in words, from the sweep's figures and the view's geometry."""
    tl = summary["tilt"]
    tilts = [t for t in TILTS_DEG if f"{t:g}" in tl["door"] or f"{t:g}" in tl["desk"]]
    if not tilts:
        return "No tilt sweep in this run."

    def pct(x: float | None) -> str:
        return "–" if x is None else f"{x:.0%}"

    geo = tl["geometry"]
    top = ", ".join(
        f"{t:g}°: "
        + ("never" if (d := geo[f"{t:g}"]["door_top_from_m"]) is None or d > 20 else f"{d:.1f} m")
        for t in tilts
    )
    floor = ", ".join(f"{t:g}°: {geo[f'{t:g}']['floor_from_m']:.2f} m" for t in tilts)
    doors = " / ".join(pct(_rate_at(tl, "door", t)) for t in tilts)
    by_state = "; ".join(
        f"{st} "
        + " / ".join(
            pct((tl["door_by_state"].get(f"{t:g}", {}).get(st) or {}).get("rate")) for t in tilts
        )
        for st in ("open", "ajar", "closed")
    )
    desks = " / ".join(pct(_rate_at(tl, "desk", t)) for t in tilts)
    both = {t: (_rate_at(tl, "door", t) or 0.0) + (_rate_at(tl, "desk", t) or 0.0) for t in tilts}
    best = max(tilts, key=lambda t: (round(both[t], 6), -abs(t - 10.0)))
    counts = [
        (tl["door"].get(f"{t:g}", {}).get("measured") or {}).get("detected", 0) for t in tilts
    ]
    n_door = max(
        ((tl["door"].get(f"{t:g}", {}).get("measured") or {}).get("n", 0) for t in tilts),
        default=0,
    )
    heights = ", ".join(
        f"{t:g}°: {(tl['height_err_cm'].get(f'{t:g}') or {}).get('reported', 0)}" for t in tilts
    )
    names = "/".join(f"{t:g}" for t in tilts)
    return (
        f"A Kinect v1 1 m above the floor sees {2 * HALF_FOV_DEG:.0f}° vertically, so its "
        "tilt trades the top of the view against the floor before the chair. A 2 m doorway's "
        f"head is in the image only from this distance on ({top}) and the floor only from "
        f"this one ({floor}). Level, the floor under a desk or beside a bed nearer than "
        "about 2 m is out of the image; tilted down, the near floor comes into view and the "
        "head leaves it over more of the approach, where the opening height can only be "
        "unknown. "
        f"Measured on approaches centred, offset and turned (doors 0.9 m open, ajar, closed; "
        "desks with and without a pedestal), frames detected at 1–3.5 m at "
        f"{names}° down: doors {doors} ({by_state}), "
        f"desks {desks}. Highest door + desk rate at 1–3.5 m: {best:g}° down; the tilts differ "
        f"by at most {max(counts) - min(counts)} of {n_door} door frames, so the rates alone "
        "hardly choose. What the tilt does decide is the opening height: detected doors with "
        f"their height measured, {heights}."
    )


def markdown(summary: dict[str, Any], meta: dict[str, Any]) -> str:
    """The structures block of docs/RESULTS.md."""
    return "\n".join(
        [
            "## Doorways, desks and beds by their geometry (issue 15)",
            "",
            f"`{meta.get('command', 'perception bench structures')}`"
            + (f" (detectors and bench at commit {meta['commit']})" if meta.get("commit") else "")
            + f" — {meta.get('n_frames')} frames rendered with the Kinect artefacts fitted to "
            "the real frames "
            "(`KinectNoise.fitted_to_real()`), camera 1 m high, 10° down unless stated; "
            "`detect_structures` on the prepared depth alone. Doors 0.8–1.0 m wide, open (90°), "
            "ajar (25–60°), closed; desks with and without a pedestal, tops 0.65–0.90 m; beds "
            "under a printed cover and a plain sheet, tops 0.4–0.7 m, against the left or right "
            "wall or free. Approaches centred, off to a side and turned ±15°. Detected: a "
            "Detection of the label within max(0.3 m, 15 % of the distance) of the truth centre "
            "on the ground plane; an approach is found when detected in ≥ 1/2 of its 1–3.5 m "
            "frames. Clear width truth: the swung leaf's passage (open, ajar), the frame's "
            "inner width (closed); bed free width truth: floor seen free beside the bed "
            "(`truth.bed_free_width`).",
            "",
            table(summary, meta),
            "",
            "### Camera tilt (issue 15, point 4)",
            "",
            tilt_table(summary),
            "",
            tilt_paragraph(summary),
            "",
            "![rate against distance](results_structures_rate.png) "
            "![errors against distance](results_structures_errors.png)",
            "![tilt sweep](results_structures_tilt.png) "
            "![time per frame](results_structures_time.png)",
        ]
    )


def write_md(section: str, path: Path) -> None:
    """Replace only the structures block (added after the 3D clutter block when new)."""
    write_block(path, BEGIN, END, section, after="<!-- END 3D CLUTTER -->")
