"""Closed-loop simulation of the chair at a door, a desk or a bed: `perception sim`."""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from collections.abc import Iterator
from dataclasses import asdict
from pathlib import Path
from typing import Any

from wheelchair_perception.clients.controller.config import ControllerConfig
from wheelchair_perception.plumbing.cliopts import CommandParser, add_log_arg
from wheelchair_perception.plumbing.logs import setup_logging

from .sim_report import (
    _update_docs,
    _update_service_docs,
    summarize,
)
from .sim_trial import TASKS, SimConfig, TrialResult, TrialSpec, run_trial, trial_specs
from .sim_variants import parse_variants

log = logging.getLogger(__name__)

# --------------------------------------------------------------------------------------------
# Runs
# --------------------------------------------------------------------------------------------


def _run_one(args: tuple[TrialSpec, dict[str, Any], dict[str, Any]]) -> TrialResult:
    spec, cfg_data, sim_data = args
    return run_trial(spec, ControllerConfig.model_validate(cfg_data), SimConfig(**sim_data))


def run_trials(
    specs: list[TrialSpec],
    cfg: ControllerConfig,
    sim: SimConfig,
    jobs: int = 1,
    progress: bool = True,
    desc: str = "",
) -> list[TrialResult]:
    """Run trials (in `jobs` processes) with a progress bar."""
    from tqdm import tqdm

    work = [(s, cfg.model_dump(), asdict(sim)) for s in specs]
    it: Iterator[TrialResult]
    if jobs > 1:
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        with ctx.Pool(jobs) as pool:
            it = pool.imap(_run_one, work)
            return list(tqdm(it, total=len(work), desc=desc, disable=not progress, file=sys.stderr))
    it = (_run_one(w) for w in work)
    return list(tqdm(it, total=len(work), desc=desc, disable=not progress, file=sys.stderr))


def _serve_mode(serve_args: list[str]) -> str:
    """The service's pipeline mode with these extra arguments (its default: tracked)."""
    mode = "tracked"
    for i, a in enumerate(serve_args):
        if a == "--pipeline-mode" and i + 1 < len(serve_args):
            mode = serve_args[i + 1]
        elif a.startswith("--pipeline-mode="):
            mode = a.split("=", 1)[1]
    return mode


def _demo_model() -> Path:
    from .demo import demo_model

    return demo_model()


def run_service_trials(
    specs: list[TrialSpec],
    cfg: ControllerConfig,
    sim: SimConfig,
    model: Path,
    log_path: Path,
    frame_timeout_s: float = 10.0,
    serve_args: list[str] | None = None,
    progress: bool = True,
    desc: str = "",
) -> list[TrialResult]:
    """Run trials one after another with detections from a real `perception serve`.

    Args:
        specs: the trials.
        cfg: controller configuration (recognition on).
        sim: simulation settings.
        model: the service's 2D model directory.
        log_path: the service's output.
        frame_timeout_s: lockstep timeout per frame (a missed frame after it), seconds.
        serve_args: extra `perception serve` arguments.
        progress: show a progress bar.
        desc: its label.

    Returns:
        The results, in the order of `specs`.
    """
    from tqdm import tqdm

    from .sim_service import ServiceDetections, ServiceLink

    out = []
    with ServiceLink(model, log_path, serve_args=serve_args) as link:
        src = ServiceDetections(link, timeout_s=frame_timeout_s)
        for spec in tqdm(specs, desc=desc, disable=not progress, file=sys.stderr):
            out.append(run_trial(spec, cfg, sim, source=src))
    return out


# --------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    """The `perception sim` options."""
    ap = CommandParser(
        prog="perception sim",
        description="Closed-loop simulation: the chair passes a door, docks at a desk or parks "
        "by a bed, with and without recognition (thesis Figs 6.20-6.22).",
    )
    ap.add_argument("task", choices=TASKS, help="scenario")
    ap.add_argument("--trials", type=int, default=20, help="randomized starts (default 20)")
    ap.add_argument("--out", type=Path, default=Path("out/sim"), help="output folder")
    ap.add_argument("--seed", type=int, default=0, help="seed of the randomized starts")
    g = ap.add_mutually_exclusive_group()
    g.add_argument(
        "--no-recognition", action="store_true", help="shared control alone (no target behaviours)"
    )
    g.add_argument(
        "--compare",
        action="store_true",
        help="run every start with and without recognition (the thesis comparison)",
    )
    ap.add_argument(
        "--detections",
        choices=("gt", "service"),
        default="gt",
        help="gt: ground truth with noise (default); service: frames rendered at the "
        "chair's pose by the synthetic driver through a real `perception serve` over Zenoh "
        "on loopback, in lockstep (a handful of trials: ~0.3 s a frame)",
    )
    ap.add_argument(
        "--model",
        type=Path,
        default=None,
        help="service mode: the 2D model (default: the demo's, trained on first use)",
    )
    ap.add_argument(
        "--serve-arg",
        action="append",
        default=[],
        metavar="ARG",
        help="service mode: extra `perception serve` argument (repeatable, e.g. "
        "--serve-arg=--config --serve-arg=serve.json)",
    )
    ap.add_argument(
        "--frame-timeout",
        type=float,
        default=10.0,
        metavar="S",
        help="service mode: seconds to wait for a frame's DetectionSet before counting it "
        "missed (default 10)",
    )
    ap.add_argument(
        "--variants",
        default=None,
        metavar="V[,V...]",
        help="scene variants dealt out in turn over the trials: door open, ajar (leaf "
        "25-60°), ajar_wide (76-88°), closed; desk plain, pedestal; bed printed, plain "
        "(default: door open, desk plain, bed printed)",
    )
    ap.add_argument("--jobs", type=int, default=1, help="worker processes")
    ap.add_argument("--config", type=Path, default=None, help="controller config JSON")
    ap.add_argument(
        "--docs",
        type=Path,
        default=None,
        metavar="DOCS_DIR",
        help="also write the PNGs as DOCS_DIR/sim_<task>.png and the SIM section "
        "of DOCS_DIR/RESULTS.md",
    )
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_log_arg(ap, daemon=False)
    return ap


def main(argv: list[str] | None = None) -> int:
    """`perception sim door|desk|bed [--trials N] [--out DIR] [--seed S] [--no-recognition]`."""
    ap = build_parser()
    args = ap.parse_args(argv)
    setup_logging(args.log_level)
    if args.trials < 1:
        ap.error("--trials must be >= 1")
    service = args.detections == "service"
    if service and args.no_recognition:
        ap.error("--detections service needs recognition (shared control uses no detections)")
    try:
        variants = parse_variants(args.task, args.variants) if args.variants else None
    except ValueError as e:
        ap.error(str(e))
    base = ControllerConfig.load(args.config)
    modes = [True, False] if args.compare else [not args.no_recognition]
    sim = SimConfig()
    specs = trial_specs(args.task, args.trials, args.seed, base, variants=variants)
    args.out.mkdir(parents=True, exist_ok=True)
    stem = f"sim_{args.task}_service" if service else f"sim_{args.task}"
    t0 = time.perf_counter()
    all_results: dict[str, list[TrialResult]] = {}
    summaries: dict[str, dict[str, Any]] = {}
    model: Path | None = None
    for rec in modes:
        name = "recognition" if rec else "shared"
        cfg = base.model_copy(update={"recognition": rec, "obstacles_from_boxes": rec})
        if service and rec:
            model = args.model or _demo_model()
            res = run_service_trials(
                specs,
                cfg,
                sim,
                model,
                args.out / f"serve_{args.task}.log",
                frame_timeout_s=args.frame_timeout,
                serve_args=args.serve_arg,
                progress=not args.no_progress,
                desc=f"{args.task} {name} (service)",
            )
        else:
            # Without recognition the controller gets empty sets: no service needed.
            res = run_trials(
                specs,
                cfg,
                sim,
                jobs=1 if service else args.jobs,
                progress=not args.no_progress,
                desc=f"{args.task} {name}",
            )
        all_results[name] = res
        summaries[name] = summarize(res)
    wall = time.perf_counter() - t0
    gt_same: dict[str, Any] | None = None
    if service:
        # The same starts with ground-truth detections, beside the service's figures.
        cfg = base.model_copy(update={"recognition": True, "obstacles_from_boxes": True})
        gt_same = summarize(
            run_trials(specs, cfg, sim, jobs=1, progress=not args.no_progress, desc="gt")
        )
    from .sim_plots import plot_task

    png = args.out / f"{stem}.png"
    plot_task(args.task, specs, all_results, base, png)
    pngs = [png]
    if args.task == "door" and not service:
        from .sim_plots import plot_door_stats

        stats_png = args.out / "sim_door_stats.png"
        plot_door_stats(all_results, stats_png)
        pngs.append(stats_png)
    command = "perception sim " + " ".join(argv if argv is not None else sys.argv[1:])
    report = {
        "command": command,
        "task": args.task,
        "trials": args.trials,
        "seed": args.seed,
        "wall_s": wall,
        "detections": args.detections,
        "variants": list(variants) if variants else None,
        "pipeline_mode": _serve_mode(args.serve_arg) if service else None,
        "model": str(model) if model else None,
        "sim": asdict(sim),
        "config": base.model_dump(),
        "summary": summaries,
        "gt_same_starts": gt_same,
        "results": {k: [asdict(r) for r in v] for k, v in all_results.items()},
    }
    report["pngs"] = [p.name for p in pngs]
    (args.out / f"{stem}.json").write_text(json.dumps(report, indent=1, default=float))
    for name, s in summaries.items():
        line = f"{args.task} {name}: trials={s['trials']} success={100 * s['success_rate']:.0f}%"
        if args.task == "door" and s.get("frame_clearance_m"):
            fc = s["frame_clearance_m"]
            line += (
                f" frame_clearance_min={100 * fc['min']:.1f}cm"
                f" median={100 * fc['median']:.1f}cm"
                f" clear>=5cm={100 * s['clearance_ge_5cm_rate']:.0f}%"
            )
        if args.task != "door" and s.get("final_position_error_m"):
            line += (
                f" pos_err_median={100 * s['final_position_error_m']['median']:.1f}cm"
                f" heading_err_median={s['final_heading_error_deg']['median']:.1f}deg"
                f" within_5cm_5deg={100 * s['within_5cm_5deg_rate']:.0f}%"
            )
        line += f" cpu_p95={s['cpu_ms_p95']:.1f}ms wall_p95={s['compute_ms_p95']:.1f}ms"
        if s.get("service"):
            sv = s["service"]
            line += (
                f" frames={sv['frames']} sets={sv['sets']} timeouts={sv['timeouts']}"
                f" target_seen={100 * sv['target_seen_rate']:.0f}%"
                f" target_usable={100 * sv['target_usable_rate']:.0f}%"
            )
        print(line)
    print(f"wrote {args.out / f'{stem}.json'} and {', '.join(str(p) for p in pngs)} ({wall:.0f} s)")
    if args.docs is not None:
        import shutil

        args.docs.mkdir(parents=True, exist_ok=True)
        for p in pngs:
            shutil.copyfile(p, args.docs / p.name)
        if service:
            _update_service_docs(args.docs, args.out)
        else:
            _update_docs(args.docs, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
