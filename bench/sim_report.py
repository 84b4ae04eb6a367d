"""Closed-loop simulation figures: summaries, markdown and the SIM section of docs/RESULTS.md."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np

from .sim_trial import TASKS, TrialResult
from .stats import describe

RESULTS_BEGIN = "<!-- BEGIN SIM -->"
RESULTS_END = "<!-- END SIM -->"


# --------------------------------------------------------------------------------------------
# Summaries
# --------------------------------------------------------------------------------------------


def _stats(xs: list[float]) -> dict[str, float] | None:
    return describe(xs, ("min", "p5", "median", "mean", "p90", "p95", "max")) if xs else None


def _clear(r: TrialResult) -> float:
    """A door trial's clear width (an ajar leaf's passage, else the opening), metres."""
    return float(r.params.get("clear_width_m", r.params["opening_width_m"]))


def _by_variant(results: list[TrialResult]) -> dict[str, Any]:
    """Trials and successes per scene variant, and over the starts that saw the target."""
    out: dict[str, Any] = {}
    if any("variant" in r.params for r in results):
        by: dict[str, dict[str, Any]] = {}
        for r in results:
            b = by.setdefault(str(r.params.get("variant")), {"n": 0, "success": 0, "outcomes": {}})
            b["n"] += 1
            b["success"] += int(r.success)
            b["outcomes"][r.outcome] = b["outcomes"].get(r.outcome, 0) + 1
        out["by_variant"] = by
    seen = [r for r in results if r.target_in_view]
    out["in_view"] = {"n": len(seen), "success": sum(r.success for r in seen)}
    return out


def summarize(results: list[TrialResult]) -> dict[str, Any]:
    """Figures of a set of trials (one task, one mode)."""
    if not results:
        return {}
    task = results[0].task
    n = len(results)
    out: dict[str, Any] = {
        "task": task,
        "recognition": results[0].recognition,
        "trials": n,
        "success_rate": sum(r.success for r in results) / n,
        "collision_rate": sum(r.outcome == "collision" for r in results) / n,
        "outcomes": {
            k: sum(r.outcome == k for r in results) for k in sorted({r.outcome for r in results})
        },
        "engaged_rate": sum(r.behaviour_engaged for r in results) / n,
        "time_s": _stats([r.time_s for r in results if r.success]),
        "compute_ms_p50": float(np.median([r.compute_ms[0] for r in results])),
        "compute_ms_p95": float(np.percentile([r.compute_ms[1] for r in results], 95)),
        "compute_ms_max": float(max(r.compute_ms[2] for r in results)),
        "cpu_ms_p50": float(np.median([r.cpu_ms[0] for r in results])),
        "cpu_ms_p95": float(np.percentile([r.cpu_ms[1] for r in results], 95)),
        "cpu_ms_max": float(max(r.cpu_ms[2] for r in results)),
        "mean_user_weight": float(np.mean([r.mean_k for r in results])),
    }
    out.update(_by_variant(results))
    if task == "door":
        passed = [r for r in results if r.outcome == "passed"]
        fr = [r.min_frame_clearance_m for r in passed if r.min_frame_clearance_m is not None]
        out["frame_clearance_m"] = _stats(fr)
        out["clearance_ge_5cm_rate"] = (
            sum(r.success and (r.min_frame_clearance_m or 0) >= 0.05 for r in passed) / n
        )
        # The best a 0.90 m chair can do is (clear width - 0.90) / 2 a side.
        eff = [
            r.min_frame_clearance_m / ((_clear(r) - 0.90) / 2)
            for r in passed
            if r.success and r.min_frame_clearance_m is not None and _clear(r) > 0.90
        ]
        out["clearance_of_ideal"] = _stats(eff)
        lat = [abs(r.lateral_offset_m) for r in results if r.lateral_offset_m is not None]
        out["abs_lateral_offset_m"] = _stats(lat)
        hd = [abs(r.crossing_heading_deg) for r in results if r.crossing_heading_deg is not None]
        out["abs_crossing_heading_deg"] = _stats(hd)
        bins = [(1.0, 1.1), (1.1, 1.2), (1.2, 1.3), (1.3, 1.41)]
        by = {}
        for lo, hi in bins:
            sel = [r for r in results if lo <= r.params["opening_width_m"] < hi]
            if sel:
                by[f"{lo:.1f}-{min(hi, 1.4):.1f}"] = {
                    "n": len(sel),
                    "success_rate": sum(r.success for r in sel) / len(sel),
                    "median_frame_clearance_m": float(
                        np.median([r.min_frame_clearance_m or 0.0 for r in sel])
                    ),
                }
        out["by_opening"] = by
    else:
        pe = [r.final_position_error_m for r in results if r.final_position_error_m is not None]
        he = [
            abs(r.final_heading_error_deg) for r in results if r.final_heading_error_deg is not None
        ]
        out["final_position_error_m"] = _stats(pe)
        out["final_heading_error_deg"] = _stats(he)
        out["within_5cm_5deg_rate"] = sum(r.success for r in results) / n
        out["min_clearance_m"] = _stats([r.min_clearance_m for r in results])
    det = [r.detection_stats for r in results if r.detection_stats.get("frames")]
    if det:
        frames = sum(d["frames"] for d in det)
        sets = sum(d["sets"] for d in det)

        def med(key: str) -> float | None:
            xs = [d[key] for d in det if d.get(key) is not None]
            return float(np.median(xs)) if xs else None

        def merged(key: str) -> dict[str, int]:
            m: dict[str, int] = {}
            for d in det:
                for k, v in d.get(key, {}).items():
                    m[k] = m.get(k, 0) + int(v)
            return m

        out["service"] = {
            "frames": frames,
            "sets": sets,
            "sources": merged("sources"),
            "door_states": merged("door_states"),
            "timeouts": sum(d["timeouts"] for d in det),
            "target_seen_rate": sum(d["with_target"] for d in det) / max(sets, 1),
            "target_usable_rate": sum(d["target_usable"] for d in det) / max(sets, 1),
            "render_ms_p50": med("render_ms_p50"),
            "round_trip_ms_p50": med("round_trip_ms_p50"),
            "round_trip_ms_p95": med("round_trip_ms_p95"),
        }
    return out


# --------------------------------------------------------------------------------------------
# Markdown
# --------------------------------------------------------------------------------------------


def _fmt(x: float | None, scale: float = 1.0, nd: int = 1) -> str:
    return "–" if x is None else f"{x * scale:.{nd}f}"


def _table(rows: list[tuple[str, Any]], rec: dict[str, Any], sh: dict[str, Any]) -> list[str]:
    """Markdown rows `| name | recognition | shared |` from (name, formatter) pairs."""
    out = ["| | recognition | shared |", "|---|---|---|"]
    for name, f in rows:
        out.append(f"| {name} | {f(rec) if rec else '–'} | {f(sh) if sh else '–'} |")
    return out


def _trio(d: dict[str, Any] | None, keys3: tuple[str, str, str], scale: float = 1.0) -> str:
    if not d:
        return "–"
    return " / ".join(_fmt(d[k], scale) for k in keys3)


def _pct(x: float) -> str:
    return f"{100 * x:.0f} %"


def _compute(d: dict[str, Any]) -> str:
    return f"{d['compute_ms_p50']:.1f} / {d['compute_ms_p95']:.1f} / {d['compute_ms_max']:.1f}"


def _cpu(d: dict[str, Any]) -> str:
    return f"{d['cpu_ms_p50']:.1f} / {d['cpu_ms_p95']:.1f} / {d['cpu_ms_max']:.1f}"


def _outcomes(d: dict[str, Any]) -> str:
    return ", ".join(f"{k} {v}" for k, v in d["outcomes"].items())


Row = tuple[str, Any]
"""A table row: its label, and the function giving its cell from one summary."""

_TICK_ROWS: list[Row] = [
    ("controller CPU time per tick, p50 / p95 / max (ms)", _cpu),
    ("controller wall time per tick, p50 / p95 / max (ms)", _compute),
]


def _head_rows(success_label: str, success_key: str) -> list[Row]:
    """The first rows of every task's table: trials, the task's success rate, collisions,
    outcomes."""
    return [
        ("trials", lambda d: str(d["trials"])),
        (success_label, lambda d: _pct(d[success_key])),
        ("collisions", lambda d: _pct(d["collision_rate"])),
        ("outcomes", _outcomes),
    ]


def _markdown(lines: list[str], pngs: list[str]) -> str:
    """``lines`` then each figure of ``pngs`` (paths relative to docs/), as one Markdown text."""
    for p in pngs:
        lines += [f"![{Path(p).stem}]({p})", ""]
    return "\n".join(lines).rstrip() + "\n"


def results_markdown(
    summaries: dict[str, dict[str, dict[str, Any]]], command: str, pngs: list[str]
) -> str:
    """The SIM section of docs/RESULTS.md."""
    lines = [
        "## Closed-loop simulation (controller)",
        "",
        f"Produced by `{command}`. Ground-truth detections from the synthetic scenes with "
        "noise (1.5 cm + 1 cm/m, 2° per frame; a per-trial bias of 1 % range, 0.3° "
        "bearing, 0.5° yaw; 5 % missed frames), the camera's 57° × 43° view and 0.5–4.5 m "
        "range, 5 Hz detections delivered 0.25 s late, a 10 Hz depth scan, perfect "
        "odometry, a scripted noisy user who cuts corners. Chair 1.10 × 0.90 m, "
        "rotation centre on the rear axle. *shared* = shared control alone (no "
        "recognition), *recognition* = with the target behaviours; the same starts for "
        "both.",
        "",
    ]
    door = summaries.get("door")
    if door:
        rec, sh = door.get("recognition", {}), door.get("shared", {})
        rows: list[Row] = [
            *_head_rows("passed without collision", "success_rate"),
            (
                "clearance to the frame, min / p5 / median (cm)",
                lambda d: _trio(d["frame_clearance_m"], ("min", "p5", "median"), 100),
            ),
            ("passed with clearance ≥ 5 cm", lambda d: _pct(d["clearance_ge_5cm_rate"])),
            (
                "clearance ÷ ideal (opening − 0.90)/2, median",
                lambda d: _fmt(d["clearance_of_ideal"] and d["clearance_of_ideal"]["median"], 1, 2),
            ),
            (
                r"\|lateral offset\| at the door, median / p95 / max (cm)",
                lambda d: _trio(d["abs_lateral_offset_m"], ("median", "p95", "max"), 100),
            ),
            (
                r"\|heading error\| at the door, median / p95 / max (°)",
                lambda d: _trio(d["abs_crossing_heading_deg"], ("median", "p95", "max")),
            ),
        ]
        for b in (rec or sh).get("by_opening", {}):
            rows.append(
                (
                    f"passed, opening {b} m",
                    lambda d, b=b: (
                        f"{_pct(d['by_opening'][b]['success_rate'])} of {d['by_opening'][b]['n']}"
                        if b in d.get("by_opening", {})
                        else "–"
                    ),
                )
            )
        rows += [
            ("mean user weight k while moving", lambda d: f"{d['mean_user_weight']:.2f}"),
            *_TICK_ROWS,
        ]
        lines += ["### Door passing (opening 1.0–1.4 m, start 2–5 m, heading ±30°)", ""]
        lines += [*_table(rows, rec, sh), ""]
    for task, title in (("desk", "Desk docking"), ("bed", "Bed accosting")):
        dd = summaries.get(task)
        if not dd:
            continue
        rec, sh = dd.get("recognition", {}), dd.get("shared", {})
        rows = [
            *_head_rows("final error ≤ 5 cm and ≤ 5°", "within_5cm_5deg_rate"),
            (
                "final position error, median / p90 / max (cm)",
                lambda d: _trio(d["final_position_error_m"], ("median", "p90", "max"), 100),
            ),
            (
                "final heading error, median / p90 / max (°)",
                lambda d: _trio(d["final_heading_error_deg"], ("median", "p90", "max")),
            ),
            *_TICK_ROWS,
        ]
        dist = "2–4 m" if task == "desk" else "2.5–4 m from the parking spot"
        lines += [f"### {title} (start {dist}, heading ±30°)", ""]
        lines += [*_table(rows, rec, sh), ""]
    lines += [
        "Reading the figures:",
        "",
        "- A 0.90 m chair has at most (opening − 0.90)/2 a side: 5 cm at a 1.00 m door. "
        "Clearance ≥ 5 cm at the narrowest doors needs centring within millimetres; the "
        "behaviour gets there by re-measuring the door's centre line from the depth points of "
        "the wall and the jambs while it lines up (the 57° camera loses the whole door about "
        "1.5 m before it).",
        "- A door whose measured opening is below the chair's 1.00 m requirement (0.90 m + "
        "2 × 5 cm) is refused with a message; near 1.00 m the measurement noise decides.",
        "- Without recognition the chair has the same camera and the same 15 s obstacle memory. "
        "Its VFH-style shared control steers for the opening but keeps only its 3 cm planning "
        "margin from what it sees, so it passes close to one side and at an angle (the "
        "thesis's Fig 6.20). Most of its collisions (17 of the first 19 examined in the "
        "100-start door run) are its front corner meeting a side wall of the 2 m wide corridor "
        "behind the door while its rear is still in the frame: the reactive command turns "
        "toward space the camera has not seen or that is nearer than its 0.5 m minimum range. "
        "Stalls are the speed governor stopping before a jamb the user keeps aiming at. "
        "Without recognition the desk top is an obstacle like any other: the chair stops in "
        "front of the desk (Fig 6.22).",
        "- Bed: of the 18 failures in the 40-start run (seed 0), 13 are starts from which the "
        "bed is never ≥ 90 % inside the camera's 57° view along the whole drive (the user "
        "heads down the parking lane beside the bed, which stays off to the side): nothing is "
        "detected, the behaviour never engages, and the user stops on their own; the other 5 "
        "engaged and ended 5–7 cm along the bed from the spot (3: beside the bed, at the end, "
        "the chair no longer sees it, so the stop rests on earlier sightings) or were "
        "blocked (2). Not a controller bug; a wider view or a sighting from further back "
        "would change it.",
        "- CPU time is the controller's own cost per 50 ms tick; wall times were taken on a "
        "2-core machine shared with other jobs (load 5–10) while two simulations ran, and "
        "include waiting for a core.",
        "",
    ]
    return _markdown(lines, pngs)


_NESTED = re.compile(r"<!-- BEGIN (SIM-[A-Z0-9-]+) -->.*?<!-- END \1 -->", re.DOTALL)
"""A block inside the SIM section written by another command (service mode, the loop bench)."""


def _sim_section(path: Path) -> tuple[str, int, int]:
    """(file text, start, end) of the SIM section's inside (created when missing)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if not path.exists():
        path.write_text(f"{RESULTS_BEGIN}\n{RESULTS_END}\n")
    body = path.read_text()
    if RESULTS_BEGIN not in body or RESULTS_END not in body:
        body = body.rstrip("\n") + f"\n\n{RESULTS_BEGIN}\n{RESULTS_END}\n"
    return body, body.index(RESULTS_BEGIN) + len(RESULTS_BEGIN), body.index(RESULTS_END)


def write_results_section(path: Path, text: str) -> None:
    """Replace the text between the SIM markers of docs/RESULTS.md (create the file if needed).

    Nested blocks (`<!-- BEGIN SIM-… -->`) that other commands wrote are kept, after `text`.
    """
    body, a, b = _sim_section(path)
    kept = [m.group(0) for m in _NESTED.finditer(body[a:b])]
    tail = "".join(f"\n{k}\n" for k in kept)
    path.write_text(body[:a] + "\n" + text + tail + body[b:])


def write_results_block(path: Path, name: str, text: str) -> None:
    """Replace (or append) the nested block `name` inside the SIM section of docs/RESULTS.md."""
    body, a, b = _sim_section(path)
    begin, end = f"<!-- BEGIN {name} -->", f"<!-- END {name} -->"
    block = f"{begin}\n{text.rstrip()}\n{end}"
    sec = body[a:b]
    if begin in sec and end in sec:
        sec = sec[: sec.index(begin)] + block + sec[sec.index(end) + len(end) :]
    else:
        sec = sec.rstrip("\n") + "\n\n" + block + "\n"
    path.write_text(body[:a] + sec + body[b:])


SERVICE_BLOCK = "SIM-SERVICE"
USABLE = {"door": "passable", "desk": "dockable", "bed": "accostable"}


def _service_row(task: str, name: str, d: dict[str, Any]) -> str:
    """One row of the service table (a task's service or ground-truth summary)."""
    crit = "passed or refused" if task == "door" else "≤ 5 cm, ≤ 5°"
    x = d.get("service")
    seen = f"{_pct(x['target_seen_rate'])} of {x['sets']}" if x else "–"
    usable = _pct(x["target_usable_rate"]) if x else "–"
    missed = f"{x['timeouts']} of {x['frames']}" if x else "–"
    times = f"{_fmt(x['render_ms_p50'], 1, 0)} / {_fmt(x['round_trip_ms_p50'], 1, 0)}" if x else "–"
    by = d.get("by_variant") or {}
    variants = ", ".join(f"{v} {b['success']}/{b['n']}" for v, b in by.items()) or "–"
    if task == "bed":
        iv = d.get("in_view") or {"n": 0, "success": 0}
        variants += f"; bed in view: {iv['success']}/{iv['n']}"
    succ = f"{round(d['success_rate'] * d['trials'])}/{d['trials']} {crit}"
    return (
        f"| {task} | {name} | {succ} | {variants} | {_outcomes(d)} | {seen} | {usable} | "
        f"{missed} | {times} |"
    )


def _service_note(r: dict[str, Any]) -> str:
    """What the service saw in one task's trials, from its report (no figure typed in)."""
    task = r["task"]
    res = r["results"].get("recognition", [])
    refusals: dict[str, int] = {}
    for t in res:  # trials that heard each kind of refusal
        for key in {m.split(":")[0] for m in t.get("refused", [])}:
            refusals[key] = refusals.get(key, 0) + 1
    engaged = sum(bool(t.get("behaviour_engaged")) for t in res)
    sv = (r["summary"].get("recognition") or {}).get("service") or {}
    sources = sv.get("sources") or {}
    by_source = ", ".join(f"{k} {v}" for k, v in sorted(sources.items())) or "none"
    line = (
        f"- {task}: the service detected the {task} in {_pct(sv.get('target_seen_rate', 0.0))} "
        f"of {sv.get('sets', 0)} frames (by source: {by_source}), {USABLE[task]} in "
        f"{_pct(sv.get('target_usable_rate', 0.0))}; the behaviour engaged in {engaged} of "
        f"{len(res)} trials"
    )
    if task == "door" and sv.get("door_states"):
        line += "; door states reported: " + ", ".join(
            f"{k} {v}" for k, v in sorted(sv["door_states"].items())
        )
    if refusals:
        line += "; trials with a refusal: " + ", ".join(f"{k} ({n})" for k, n in refusals.items())
    return line + "."


def service_markdown(reports: list[dict[str, Any]], pngs: list[str]) -> str:
    """The service-mode block of the SIM section: each task with the real service beside
    ground-truth detections on the same starts."""
    modes = sorted({str(r.get("pipeline_mode") or "tracked") for r in reports})
    lines = [
        "### With the real service (`--detections service`)",
        "",
        "Produced by `"
        + "`; `".join(r["command"] for r in reports)
        + "`. Every 5 Hz detection frame is rendered at the chair's pose by the synthetic driver "
        "(Kinect v1 noise, the sim's camera mount) and run through a real `perception serve` "
        f"(mode {', '.join(modes)}; tracked: two workers, one tracking every frame and doing "
        "its per-frame 3D work, one recognizing the newest frame whenever it is free; model `"
        + str(Path(reports[0].get("model") or "?").name)
        + "`: the demo's) over Zenoh on loopback, in lockstep: the sim waits for each frame's "
        "DetectionSet (a set not back within the frame timeout counts as missed), and the "
        "frames carry a virtual clock that advances with simulated time, so the service's "
        "tracker sees the simulated 0.2 s between frames. In tracked mode a recognition "
        "started on one frame reaches the tracker a frame or more later, as on the chair; "
        "which frames get recognized depends on the machine's speed. The rendered scene is the "
        "one the sim world is built from (an open door without its leaf, an ajar or closed "
        "one with it). Obstacles still come from the sim's 10 Hz scan. *gt* = the same starts "
        "with ground-truth detections. A door the chair must not take (closed, or a passage "
        "under the 1.00 m it needs) succeeds when it is refused with the reason in "
        "ControllerStatus and the chair's front stays out of the frame while the user pushes "
        "(outcome *refused*).",
        "",
        "| task | detections | success | by variant | outcomes | frames with the target "
        "detected | … passable / dockable / accostable | missed (timeout) | render / "
        "service round trip p50 (ms) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in reports:
        for name, d in (
            ("service", r["summary"].get("recognition", {})),
            ("gt", r.get("gt_same_starts") or {}),
        ):
            if d:
                lines.append(_service_row(r["task"], name, d))
    lines += ["", "What the service saw:", ""]
    lines += [_service_note(r) for r in reports]
    lines.append("")
    return _markdown(lines, pngs)


def _update_service_docs(docs: Path, out: Path) -> None:
    """Rebuild the service block of DOCS/RESULTS.md from every sim_<task>_service.json."""
    reps, pngs = [], []
    for task in TASKS:
        f = out / f"sim_{task}_service.json"
        if f.exists():
            rep = json.loads(f.read_text())
            reps.append(rep)
            pngs += [p for p in rep.get("pngs", []) if (docs / p).exists()]
    if reps:
        write_results_block(docs / "RESULTS.md", SERVICE_BLOCK, service_markdown(reps, pngs))


def _update_docs(docs: Path, out: Path) -> None:
    """Rebuild the SIM section of DOCS/RESULTS.md from every sim_<task>.json in `out`."""
    sums: dict[str, dict[str, Any]] = {}
    cmds, pngs = [], []
    for task in TASKS:
        f = out / f"sim_{task}.json"
        if not f.exists():
            continue
        rep = json.loads(f.read_text())
        sums[task] = rep["summary"]
        cmds.append(rep["command"])
        pngs += [p for p in rep.get("pngs", []) if (docs / p).exists()]
    write_results_section(docs / "RESULTS.md", results_markdown(sums, "`; `".join(cmds), pngs))
