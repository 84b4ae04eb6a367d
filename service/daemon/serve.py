"""``perception serve``: the asyncio daemon — Zenoh in, a worker-process pool, detections out."""

from __future__ import annotations

import argparse
import asyncio
import logging
import sys
from pathlib import Path

from pydantic import ValidationError
from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.wire import (
    DEFAULT_FUTURE_TOLERANCE_S,
)

from .config import ServeConfig
from .loop import PerceptionService

log = logging.getLogger(__name__)


def build_parser() -> argparse.ArgumentParser:
    """Options of ``perception serve``."""
    from wheelchair_perception.plumbing.cliopts import command_parser

    ap = command_parser("perception serve", __doc__, daemon=True, zenoh=True, epilog=_EPILOG)
    ap.add_argument(
        "--model",
        type=Path,
        metavar="DIR",
        help="2D model directory (perception train --out); required unless --config sets model",
    )
    ap.add_argument("--config", type=Path, metavar="FILE", help="JSON file of ServeConfig fields")
    fields = ServeConfig.model_fields  # the flags' defaults are the config's
    ap.add_argument("--robot", help=f"robot id (default: {keys.DEFAULT_ROBOT})")
    ap.add_argument(
        "--workers", type=int, help=f"worker processes (default: {fields['workers'].default})"
    )
    ap.add_argument(
        "--max-age-ms",
        type=float,
        help=f"skip frames older than this, ms (default: {fields['max_age_ms'].default:g})",
    )
    ap.add_argument(
        "--future-tolerance-s",
        type=float,
        help="refuse frames stamped more than this ahead of this host's clock "
        f"(default: {DEFAULT_FUTURE_TOLERANCE_S:g} s)",
    )
    ap.add_argument(
        "--pipeline-mode",
        choices=("auto", "tracked", "full"),
        help="tracked: recognize when free, track every frame; full: every frame; "
        "auto (default): tracked with 2+ workers",
    )
    ap.add_argument(
        "--cluster",
        action="store_true",
        default=None,
        help="share the camera with the other live members (scale-out; mode full)",
    )
    ap.add_argument("--member-id", help="cluster member id (default: <hostname>-<pid>)")
    return ap


# ServeConfig field → the flag that sets it: an invalid value is reported under the flag's name.
_FLAGS = {
    "model": "--model",
    "robot": "--robot",
    "workers": "--workers",
    "max_age_ms": "--max-age-ms",
    "future_tolerance_s": "--future-tolerance-s",
    "mode": "--pipeline-mode",
    "cluster.member_id": "--member-id",
}

_EPILOG = (
    "Output: DetectionSet messages on wheelchair/<robot>/perception/detections, Metrics about "
    "1 Hz on …/perception/metrics, the latest Detection per label queryable on "
    "…/perception/latest/<label> (schemas/json/); at INFO, one event=serve_summary log line "
    "every 10 s with the rate, drops and latency."
)


def _read_config(path: Path | None) -> dict[str, object]:
    """The ``--config`` file as a dict (its fields checked by ServeConfig later).

    Raises:
        SystemExit: 2, after one line naming the file and what is wrong with it.
    """
    import json

    from wheelchair_perception.plumbing.cliopts import fail

    if path is None:
        return {}
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        fail("perception serve", f"--config {path}: cannot read it: {exc}")
    if not isinstance(data, dict):
        fail("perception serve", f"--config {path}: not a JSON object of ServeConfig fields")
    return data


def config_from_args(args: argparse.Namespace) -> ServeConfig:
    """The file config with the command-line flags applied.

    Raises:
        SystemExit: 2, after one line ``perception serve: error: …`` naming the bad field of
            the ``--config`` file or the bad flag.
    """
    from wheelchair_perception.plumbing.cliopts import fail, validation_summary

    raw = _read_config(args.config)
    try:
        config = ServeConfig.model_validate(raw)
    except ValidationError as exc:
        fail("perception serve", f"--config {args.config}: {validation_summary(exc)}")
    update = {
        k: v
        for k, v in {
            "model": args.model,
            "robot": args.robot,
            "workers": args.workers,
            "max_age_ms": args.max_age_ms,
            "future_tolerance_s": args.future_tolerance_s,
            "mode": args.pipeline_mode,
        }.items()
        if v is not None
    }
    cluster = {"enabled": args.cluster, "member_id": args.member_id}
    if any(v is not None for v in cluster.values()):
        update["cluster"] = {
            **config.cluster.model_dump(),
            **{k: v for k, v in cluster.items() if v is not None},
        }
        if args.cluster and "mode" in ServeConfig.model_fields:
            update.setdefault("mode", "full")  # scale-out runs the whole pipeline on each frame
    try:
        return ServeConfig.model_validate({**config.model_dump(), **update})
    except ValidationError as exc:
        fail("perception serve", validation_summary(exc, _FLAGS))


def main(argv: list[str] | None = None) -> int:
    """``perception serve --model MODEL [--config FILE]``."""
    from wheelchair_perception.plumbing.bus import open_session
    from wheelchair_perception.plumbing.logs import setup_logging
    from wheelchair_perception.plumbing.reach import watch_reach

    parser = build_parser()
    args = parser.parse_args(argv)
    setup_logging(args.log_level)
    config = config_from_args(args)
    if config.model is None:
        parser.error("the following arguments are required: --model (or model in --config)")
    if not Path(config.model).is_dir():
        print(
            f"perception serve: error: --model: model directory {config.model} not found "
            "(train one with `perception train DATASET --out MODEL`)",
            file=sys.stderr,
        )
        return 2
    session = open_session(args)
    watch_reach(session, args, "perception serve")
    try:
        return asyncio.run(PerceptionService(session, config).run())
    finally:
        session.close()
