"""``perception bench 2d|3d|pipeline|cluster|controller``: routes to each module's benchmark."""

from __future__ import annotations

import importlib
import sys

BENCHES = {
    "2d": "service.vision2d.bench",
    "3d": "service.vision3d.bench",
    "pipeline": "service.bench_pipeline",
    "cluster": "service.bench_cluster",
    # Imported only when asked for: the service does not depend on the clients.
    "controller": "clients.controller.bench",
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
    module = importlib.import_module(BENCHES[args[0]])
    return int(module.main(args[1:]) or 0)
