"""``perception bench 2d|3d|pipeline|cluster|controller|kinect|structures``: routes to each."""

from __future__ import annotations

import sys
from collections.abc import Callable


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
    "3d": _b3d,
    "pipeline": _bpipeline,
    "cluster": _bcluster,
    "frames": _bframes,
    "controller": _bcontroller,
    "kinect": _bkinect,
    "enroll": _benroll,
    "structures": _bstructures,
}


def main(argv: list[str] | None = None) -> int:
    """Run ``perception bench <which> [options]``."""
    args = sys.argv[1:] if argv is None else list(argv)
    if not args or args[0] not in BENCHES:
        print(
            f"usage: perception bench {{{'|'.join(BENCHES)}}} [--out DIR] [--quick]",
            file=sys.stderr,
        )
        return 2
    return int(BENCHES[args[0]]()(args[1:]) or 0)
