"""``perception bench BENCH``: routes to each benchmark (2d, 3d, pipeline, cluster, …)."""

from __future__ import annotations

import sys
from collections.abc import Callable

from wheelchair_perception.plumbing.cliopts import CommandParser


def _b2d() -> Callable[[list[str]], int]:
    from .vision2d import main

    return main


def _b3d() -> Callable[[list[str]], int]:
    from .vision3d import main

    return main


def _bpipeline() -> Callable[[list[str]], int]:
    from .pipeline import main

    return main


def _bcluster() -> Callable[[list[str]], int]:
    from .cluster import main

    return main


def _bcontroller() -> Callable[[list[str]], int]:
    from .controller import main

    return main


def _benroll() -> Callable[[list[str]], int]:
    from .enroll import main

    return main


def _bframes() -> Callable[[list[str]], int]:
    from .frames import main

    return main


def _bkinect() -> Callable[[list[str]], int]:
    from .kinect_stats import main

    return main


def _bstructures() -> Callable[[list[str]], int]:
    from .structures import main

    return main


# Each benchmark is imported only when asked for.
BENCHES: dict[str, Callable[[], Callable[[list[str]], int]]] = {
    "2d": _b2d,
    "speed2d": lambda: __import__(f"{__package__}.vision2d_speed", fromlist=["main"]).main,
    "3d": _b3d,
    "pipeline": _bpipeline,
    "cluster": _bcluster,
    "frames": _bframes,
    "controller": _bcontroller,
    "kinect": _bkinect,
    "enroll": _benroll,
    "structures": _bstructures,
    "memory": lambda: __import__(f"{__package__}.memory", fromlist=["main"]).main,
}

#: One line per benchmark for ``perception bench --help`` (kept here: the help must not
#: import the benchmarks, some of which import Open3D or the simulator).
SUMMARIES: dict[str, str] = {
    "2d": "the thesis's 2D evaluation (§6.2–6.3) on real photos: BoF error, detection, corners",
    "speed2d": "full 2D recognition's CPU ms per stage and P/R for feature/matching variants",
    "3d": "accuracy and time of the 3D stage on synthetic ground truth",
    "pipeline": "stage costs, the thesis baseline, and the service end to end",
    "cluster": "processed frames per second with one and with two serve members",
    "frames": "frame codecs for LAN links (bytes, time, depth error) and the .oni depth decoder",
    "controller": "the controller node's loop over real Zenoh with live inputs",
    "kinect": "Kinect v1 depth artefacts measured on real and synthetic frames",
    "enroll": "teach a model an object from a 10 s synthetic pass, then score it",
    "structures": "doorways, desks and beds found by their geometry: rates, errors, tilt sweep",
    "memory": "RSS, PSS and USS of each perception serve process, PSS by library",
}


def build_parser() -> CommandParser:
    """``perception bench BENCH``: the list of benchmarks (each parses its own options)."""
    ap = CommandParser(
        prog="perception bench",
        description="Benchmarks: each prints its figures, writes JSON (and PNGs) under --out "
        "and rewrites its own block of docs/RESULTS.md where it has one.",
        epilog="`perception bench BENCH --help` for a benchmark's options.",
    )
    sub = ap.add_subparsers(dest="bench", required=True, metavar="BENCH")
    for name in BENCHES:
        sub.add_parser(name, help=SUMMARIES[name], add_help=False)
    return ap


def main(argv: list[str] | None = None) -> int:
    """Run ``perception bench <which> [options]``."""
    args = sys.argv[1:] if argv is None else list(argv)
    if not args or args[0] not in BENCHES:
        build_parser().parse_args(args[:1])  # --help (exit 0) or a one-line error (exit 2)
        return 2  # not reached: a known name is dispatched below
    return int(BENCHES[args[0]]()(args[1:]) or 0)
