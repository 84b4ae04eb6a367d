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
    from wheelchair_perception.plumbing.bus import add_zenoh_args
    from wheelchair_perception.plumbing.logs import add_log_arg

    ap = argparse.ArgumentParser(prog="perception serve", description=__doc__)
    ap.add_argument("--model", type=Path, help="2D model directory (perception train --out)")
    ap.add_argument("--config", type=Path, help="JSON file of ServeConfig fields")
    ap.add_argument("--robot", help=f"robot id (default {keys.DEFAULT_ROBOT})")
    ap.add_argument("--workers", type=int, help="worker processes (default 2)")
    ap.add_argument("--max-age-ms", type=float, help="skip frames older than this (500)")
    ap.add_argument(
        "--future-tolerance-s",
        type=float,
        help="refuse frames stamped more than this ahead of this host's clock "
        f"(default {DEFAULT_FUTURE_TOLERANCE_S:g})",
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
    ap.add_argument("--member-id", help="cluster member id (default <hostname>-<pid>)")
    add_zenoh_args(ap)
    add_log_arg(ap)
    return ap


def config_from_args(args: argparse.Namespace) -> ServeConfig:
    """The file config with the command-line flags applied."""
    config = ServeConfig.load(args.config)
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
    return ServeConfig.model_validate({**config.model_dump(), **update})


def main(argv: list[str] | None = None) -> int:
    """``perception serve --model MODEL [--config FILE]``."""
    from wheelchair_perception.plumbing.bus import open_session
    from wheelchair_perception.plumbing.logs import setup_logging

    args = build_parser().parse_args(argv)
    setup_logging(args.log_level)
    try:
        config = config_from_args(args)
    except ValidationError as exc:
        print(f"perception serve: invalid option: {exc}", file=sys.stderr)
        return 2
    if config.model is None or not Path(config.model).is_dir():
        print(
            f"perception serve: model directory {config.model} not found "
            "(train one with `perception train DATASET --out MODEL`)",
            file=sys.stderr,
        )
        return 2
    session = open_session(args)
    try:
        return asyncio.run(PerceptionService(session, config).run())
    finally:
        session.close()
