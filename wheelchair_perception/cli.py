"""The ``perception`` command: routes each subcommand to the ``main`` of the package owning it."""

from __future__ import annotations

import sys
from collections.abc import Callable

# subcommand → one-line help; `resolve` imports each lazily, so that `perception echo`
# does not import Open3D and the service never depends on the clients.
COMMANDS: dict[str, str] = {
    "demo": "synthetic capture + service + console view (make demo)",
    "capture": "publish RgbdFrames: openni2 | replay PATH | synthetic",
    "serve": "the perception daemon",
    "train": "train a 2D model from DATASET/<label>/*",
    "enroll": "teach the 2D model a new object from a camera pass around it",
    "detect": "2D detection on one image",
    "evaluate": "confusion matrix, error rate",
    "locate": "2D + 3D on one color/depth pair",
    "bench": "benchmarks: 2d | 3d | pipeline | cluster | controller",
    "echo": "print decoded messages live",
    "query": "query the latest detections by label",
    "reload": "ask the running service to swap its model (control key)",
    "record": "record frames and detections for replay",
    "controller": "the wheelchair's shared controller",
    "sim": "closed-loop door / desk / bed simulation",
    "dashboard": "live web dashboard fed from Zenoh",
    "certs": "make a CA and per-node TLS certificates",
    "router": "Zenoh router of the secure LAN (TLS, access control)",
    "ros-bridge": "detections (and frames) as ROS 2 messages for zenoh-bridge-ros2dds",
    "schemas": "export (or --check) the JSON Schemas",
}


# Typed errors a command may let through to the dispatcher, which prints them as one line
# ``perception <command>: error: …`` with the exit status given here (module, class, status).
# Looked up only among modules already imported: an error of plumbing.bus can only come from a
# command that imported it, and `perception certs` must not import Zenoh to handle its errors.
KNOWN_ERRORS: tuple[tuple[str, str, int], ...] = (
    ("wheelchair_perception.plumbing.bus", "ZenohConfigError", 2),
    ("wheelchair_perception.plumbing.bus", "SessionError", 1),
)


#: Top-level modules of the bench extra (matplotlib, scikit-image): a command that needs them,
#: run on the chair's install (requirements.lock, no extra), says so in one line, exit 2.
BENCH_EXTRA_MODULES = frozenset({"matplotlib", "mpl_toolkits", "pylab", "skimage"})


def _missing_extra(exc: BaseException) -> str | None:
    """The bench-extra module whose absence caused ``exc`` (itself or a cause), else None."""
    seen: BaseException | None = exc
    for _ in range(8):  # a cause chain is short; bounded against cycles
        if seen is None:
            break
        root = (seen.name or "").partition(".")[0] if isinstance(seen, ImportError) else ""
        if isinstance(seen, ModuleNotFoundError) and root in BENCH_EXTRA_MODULES:
            return seen.name
        seen = seen.__cause__ or seen.__context__
    return None


def _known_status(exc: BaseException) -> int | None:
    """The exit status of a known typed error, None for anything else (it propagates)."""
    for module, cls_name, status in KNOWN_ERRORS:
        cls = getattr(sys.modules.get(module), cls_name, None)
        if isinstance(cls, type) and isinstance(exc, cls):
            return status
    return None


def _usage() -> str:
    width = max(len(n) for n in COMMANDS)
    lines = ["usage: perception <command> [options]", "       perception --version"]
    lines += ["", "commands:"]
    lines += [f"  {n:<{width}}  {h}" for n, h in COMMANDS.items()]
    lines += ["", "`perception <command> --help` for a command's options."]
    return "\n".join(lines)


def version() -> str:
    """The installed distribution's version (package metadata), the one pip and the lock see."""
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as dist_version

    try:
        return dist_version("wheelchair-perception")
    except PackageNotFoundError:  # a source tree on sys.path that was never installed
        return "unknown (not installed)"


# ``enroll`` is handed the recording reader here: the service may not import the drivers.
def resolve(name: str) -> Callable[[list[str]], int]:
    """The ``main(argv)`` function of a subcommand, imported on first use."""
    if name == "demo":
        from .bench.demo import main as run_demo

        return run_demo
    if name == "capture":
        from .drivers.cli import main as run_capture

        return run_capture
    if name == "serve":
        from .service.daemon.serve import main as run_serve

        return run_serve
    if name == "train":
        from .service.cli2d import train_main as run_train

        return run_train
    if name == "enroll":
        from .drivers.replay import ReplaySource
        from .service.enroll.cli import main as run_enroll

        return lambda argv: run_enroll(argv, open_recording=ReplaySource)
    if name == "detect":
        from .service.cli2d import detect_main as run_detect

        return run_detect
    if name == "evaluate":
        from .service.cli2d import evaluate_main as run_evaluate

        return run_evaluate
    if name == "locate":
        from .service.cli3d import locate_main as run_locate

        return run_locate
    if name == "bench":
        from .bench.cli import main as run_bench

        return run_bench
    if name == "echo":
        from .clients.tools.echo import main as run_echo

        return run_echo
    if name in ("query", "reload"):  # the service's queryables
        from .clients.tools import query, reload

        return query.main if name == "query" else reload.main
    if name == "record":
        from .clients.tools.record import main as run_record

        return run_record
    if name == "controller":
        from .clients.controller.node import main as run_controller

        return run_controller
    if name == "sim":
        from .bench.sim import main as run_sim

        return run_sim
    if name == "dashboard":
        from .clients.dashboard.server import main as run_dashboard

        return run_dashboard
    if name == "certs":
        from .service.certs import main as run_certs

        return run_certs
    if name == "router":
        from .service.router import main as run_router

        return run_router
    if name == "ros-bridge":
        from .clients.ros2.bridge import main as run_ros_bridge

        return run_ros_bridge
    if name == "schemas":
        from .schemas.export import main as run_schemas

        return run_schemas
    raise KeyError(name)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the console script."""
    args = sys.argv[1:] if argv is None else list(argv)
    if not args or args[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0 if args else 2
    if args[0] in ("-V", "--version"):
        print(f"perception {version()}")
        return 0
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
        missing = _missing_extra(exc) if status is None else None
        if missing is not None:
            print(
                f"perception {name}: error: needs the bench extra ({missing} is not installed): "
                "pip install 'wheelchair-perception[bench]'",
                file=sys.stderr,
            )
            return 2
        if status is None:
            raise  # a bug: its traceback is the report
        print(f"perception {name}: error: {exc}", file=sys.stderr)
        return status


if __name__ == "__main__":
    sys.exit(main())
