"""The ``perception`` command: routes each subcommand to the ``main`` of the package owning it."""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable

# subcommand → (module, function, one-line help). Imported lazily, so that `perception echo`
# does not import Open3D and the service never depends on the clients.
COMMANDS: dict[str, tuple[str, str, str]] = {
    "demo": ("service.demo", "main", "synthetic capture + service + console view (make demo)"),
    "capture": ("drivers.cli", "main", "publish RgbdFrames: openni2 | replay PATH | synthetic"),
    "serve": ("service.worker", "main", "the perception daemon"),
    "train": ("service.vision2d.cli", "train_main", "train a 2D model from DATASET/<label>/*"),
    "detect": ("service.vision2d.cli", "detect_main", "2D detection on one image"),
    "evaluate": ("service.vision2d.cli", "evaluate_main", "confusion matrix, error rate"),
    "locate": ("service.vision3d.cli", "locate_main", "2D + 3D on one color/depth pair"),
    "bench": ("service.bench", "main", "benchmarks: 2d | 3d | pipeline | cluster | controller"),
    "echo": ("clients.tools.echo", "main", "print decoded messages live"),
    "query": ("clients.tools.query", "main", "query the latest detections by label"),
    "record": ("clients.tools.record", "main", "record frames and detections for replay"),
    "controller": ("clients.controller.node", "main", "the wheelchair's shared controller"),
    "sim": ("clients.controller.sim", "main", "closed-loop door / desk / bed simulation"),
    "dashboard": ("clients.dashboard.server", "main", "live web dashboard fed from Zenoh"),
    "certs": ("service.certs", "main", "make a CA and per-node TLS certificates"),
    "router": ("service.router", "main", "Zenoh router of the secure LAN (TLS, access control)"),
    "schemas": ("schemas.export", "main", "export (or --check) the JSON Schemas"),
}


# Typed errors a command may let through to the dispatcher, which prints them as one line
# ``perception <command>: error: …`` with the exit status given here (module, class, status).
# Looked up only among modules already imported: an error of service.bus can only come from a
# command that imported it, and `perception certs` must not import Zenoh to handle its errors.
KNOWN_ERRORS: tuple[tuple[str, str, int], ...] = (
    ("service.bus", "ZenohConfigError", 2),
    ("service.bus", "SessionError", 1),
)


def _known_status(exc: BaseException) -> int | None:
    """The exit status of a known typed error, None for anything else (it propagates)."""
    for module, cls_name, status in KNOWN_ERRORS:
        cls = getattr(sys.modules.get(module), cls_name, None)
        if isinstance(cls, type) and isinstance(exc, cls):
            return status
    return None


def _usage() -> str:
    width = max(len(n) for n in COMMANDS)
    lines = ["usage: perception <command> [options]", "", "commands:"]
    lines += [f"  {n:<{width}}  {h}" for n, (_, _, h) in COMMANDS.items()]
    lines += ["", "`perception <command> --help` for a command's options."]
    return "\n".join(lines)


def resolve(name: str) -> Callable[[list[str]], int]:
    """The ``main(argv)`` function of a subcommand."""
    module, func, _ = COMMANDS[name]
    return getattr(importlib.import_module(module), func)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the console script."""
    args = sys.argv[1:] if argv is None else list(argv)
    if not args or args[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0 if args else 2
    name, rest = args[0], args[1:]
    if name not in COMMANDS:
        print(f"perception: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    return run(name, rest)


def run(name: str, argv: list[str]) -> int:
    """Run subcommand ``name`` with ``argv``; a known typed error becomes one line on stderr.

    Returns:
        The command's exit status (2 for a usage error such as a missing ``--zenoh-config``,
        130 after Ctrl-C).
    """
    try:
        return int(resolve(name)(argv) or 0)
    except KeyboardInterrupt:
        return 130
    except Exception as exc:
        status = _known_status(exc)
        if status is None:
            raise  # a bug: its traceback is the report
        print(f"perception {name}: error: {exc}", file=sys.stderr)
        return status


if __name__ == "__main__":
    sys.exit(main())
