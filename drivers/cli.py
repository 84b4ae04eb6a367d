"""`perception capture <driver>`: record, render training views or publish a camera's frames."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable

from wheelchair_perception.plumbing.cliopts import (
    DAEMON_LOG_LEVEL,
    CommandParser,
    add_zenoh_args,
    common_parser,
)
from wheelchair_perception.plumbing.logs import setup_logging

from .errors import DriverError

log = logging.getLogger(__name__)

DRIVERS: tuple[str, ...] = ("synthetic", "replay", "openni2", "ros2")


def _common() -> CommandParser:
    """Options every level accepts (so `--log-level` may follow any subcommand)."""
    return common_parser(daemon=True, zenoh=False, nested=True)


def _publish_opts() -> CommandParser:
    """Options of publishing drivers: robot id, rate and the Zenoh session."""
    from .publish import add_encoding_args

    p = CommandParser(add_help=False)
    p.add_argument("--robot", default="jiaolong", help="robot id in the key space")
    add_encoding_args(p)
    add_zenoh_args(p)
    return p


def _add_replay(sub: argparse._SubParsersAction[CommandParser]) -> None:
    p = sub.add_parser(
        "replay",
        parents=[_common(), _publish_opts()],
        help="a TUM RGB-D folder, a recording of `perception record`, or a ROS 1/2 bag",
        description="Publish a recorded sequence as if it came from the camera.",
    )
    p.add_argument("path", help="recording folder (rgb.txt + depth.txt) or bag")
    p.add_argument(
        "--rate",
        type=float,
        default=None,
        help="publish at this rate, Hz (default: the recorded timing)",
    )
    p.add_argument("--fast", action="store_true", help="as fast as possible (capacity tests)")
    p.add_argument("--loop", action="store_true", help="start again at the end")
    p.add_argument("--frames", type=int, default=None, help="stop after N frames")
    p.add_argument(
        "--preload",
        action="store_true",
        help="decode every image once at start and replay from memory (benchmarks: PNG "
        "decoding costs ~12 ms a 640x480 pair, which a camera driver does not spend)",
    )
    p.set_defaults(run=_run_replay)


def _run_replay(args: argparse.Namespace) -> int:
    from .publish import publish_source
    from .replay import ReplaySource

    # Pacing: --rate → the publisher paces; --fast → nobody does; else the recorded timing.
    realtime = args.rate is None and not args.fast
    source = ReplaySource(
        args.path, realtime=realtime, loop=args.loop, robot=args.robot, preload=args.preload
    )
    rc = int(publish_source(source, args, pace=args.rate is not None and not args.fast))
    if source.failure is not None:
        # The publisher ends on it like on the end of the recording: say why, and fail.
        print(f"perception capture replay: error: {source.failure}", file=sys.stderr)
        return 2
    if source.skipped:
        log.warning("event=replay_skipped_pairs count=%d", source.skipped)
    if source.bad_messages:
        log.warning("event=replay_bad_bag_messages counts=%s", source.bad_messages)
    return rc


def _add_openni2(sub: argparse._SubParsersAction[CommandParser]) -> None:
    p = sub.add_parser(
        "openni2",
        parents=[_common(), _publish_opts()],
        help="Kinect / Xtion / Astra through OpenNI2 (or an .oni file)",
        description="Publish registered, synchronized color + depth pairs from an OpenNI2 "
        "device (run in a child process) or from an .oni recording (--file).",
    )
    p.add_argument("--uri", default=None, help="device URI (default: the first device)")
    p.add_argument(
        "--file",
        "--oni",
        dest="oni",
        default=None,
        metavar="X.oni",
        help="play an .oni recording (read by drivers/oni.py, not OpenNI2's player)",
    )
    p.add_argument(
        "--fast", action="store_true", help="with --file: as fast as possible (default: real time)"
    )
    p.add_argument(
        "--speed", type=float, default=1.0, help="with --file: playback speed factor (real time)"
    )
    p.add_argument("--loop", action="store_true", help="with --file: start again at the end")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--rate", type=float, default=30.0, help="device frame rate, Hz")
    p.add_argument("--calibration", default=None, help="intrinsics JSON (fx, fy, cx, cy, …)")
    p.add_argument(
        "--mount",
        default=None,
        help="camera mount JSON (height_m, tilt_deg, …): required for a live device, since "
        "the controller turns depth into obstacles only with the camera's pose on the chair",
    )
    p.add_argument(
        "--no-mount",
        action="store_true",
        help="publish a live device's frames without a mount (no depth obstacles downstream: "
        "a controller with depth obstacles on will stop)",
    )
    p.add_argument("--frames", type=int, default=None, help="stop after N frames")
    p.set_defaults(run=_run_openni2)


def _run_openni2(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from wheelchair_perception.schemas.frames import CameraMount

    from .openni2 import OpenNI2Source
    from .publish import publish_source

    mount = None
    if args.mount:
        try:
            mount = CameraMount(**json.loads(Path(args.mount).read_text()))
        except (OSError, ValueError, TypeError) as exc:
            why = " ".join(str(exc).split())  # pydantic's message spans several lines
            print(
                f"perception capture openni2: error: --mount {args.mount}: {why}", file=sys.stderr
            )
            return 2
    elif args.oni is None and not args.no_mount:
        # A live camera without its mount publishes frames the controller cannot turn into
        # obstacles: refuse, instead of a chair whose depth layer silently does nothing.
        print(
            "perception capture openni2: error: --mount FILE is required for a live device "
            "(the camera's height and tilt on the chair; /etc/wheelchair/mount.json when "
            "installed), or --no-mount to publish frames without it",
            file=sys.stderr,
        )
        return 2
    source = OpenNI2Source(
        args.uri,
        oni_file=args.oni,
        width=args.width,
        height=args.height,
        fps=int(args.rate),
        calibration=args.calibration,
        mount=mount,
        robot=args.robot,
        realtime=not args.fast,
        speed=args.speed,
        loop=args.loop,
    )
    # The device (or the recording's own timing) paces: the publisher forwards frames as they come.
    return int(publish_source(source, args, pace=False))


def _add_synthetic(sub: argparse._SubParsersAction[CommandParser]) -> None:
    from .synthetic.furniture import LABELS
    from .synthetic.paths import PATH_NAMES
    from .synthetic.scene import SCENE_NAMES

    p = sub.add_parser(
        "synthetic",
        parents=[_common(), _publish_opts()],
        help="ray-cast indoor scenes with ground truth and Kinect v1 noise",
        description="Render a synthetic scene along a chair path: record it (TUM layout + "
        "ground truth), write training views, or publish it like a camera.",
    )
    p.add_argument("--scene", default="room", choices=SCENE_NAMES, help="scene name")
    p.add_argument("--path", default="room_tour", choices=PATH_NAMES, help="camera path")
    p.add_argument("--seed", type=int, default=0, help="scene, path and noise seed")
    p.add_argument("--frames", type=int, default=None, help="frames (default 300, record 90)")
    p.add_argument("--rate", type=float, default=30.0, help="frame rate, Hz")
    p.add_argument("--no-noise", action="store_true", help="exact depth (no Kinect noise)")
    p.add_argument("--loop", action="store_true", help="restart the path at its end")
    p.add_argument("--record", metavar="DIR", help="write a TUM RGB-D recording to DIR")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --record DIR")
    p.add_argument("--montage", metavar="PNG", help="with --record: also write a preview PNG")
    p.add_argument("--training-views", metavar="DIR", help="write per-class training views")
    p.add_argument("--labels", nargs="+", default=list(LABELS), help="classes for --training-views")
    p.add_argument("--size", type=int, default=360, help="training-view long side, pixels")
    p.add_argument("--yaw-step", type=float, default=15.0, help="training-view yaw step, degrees")
    p.set_defaults(run=_run_synthetic)


def _run_synthetic(args: argparse.Namespace) -> int:
    if args.training_views:
        from tqdm import tqdm

        from .synthetic.views import write_training_views

        with tqdm(desc="rendering training views", unit="view", file=sys.stderr) as bar:
            recs = write_training_views(
                args.training_views,
                labels=args.labels,
                yaw_step_deg=args.yaw_step,
                size_px=args.size,
                seed=args.seed,
                progress=bar.update,
            )
        print(f"wrote {len(recs)} training views to {args.training_views}")
        return 0
    if args.record:
        from tqdm import tqdm

        from .synthetic.record import make_montage, write_recording

        frames = args.frames if args.frames is not None else 90
        with tqdm(total=frames, desc="rendering", unit="frame", file=sys.stderr) as bar:
            out = write_recording(
                args.record,
                scene=args.scene,
                path=args.path,
                seed=args.seed,
                frames=frames,
                noise=not args.no_noise,
                rate_hz=args.rate,
                overwrite=args.overwrite,
                progress=bar.update,
            )
        print(f"wrote {frames} frames to {out}")
        if args.montage:
            print(f"wrote montage {make_montage(out, args.montage)}")
        return 0
    if args.montage:
        print("perception capture synthetic: error: --montage needs --record", file=sys.stderr)
        return 2
    from .publish import publish_source
    from .synthetic.source import SyntheticSource

    source = SyntheticSource(
        args.scene,
        args.path,
        n_frames=args.frames if args.frames is not None else 300,
        rate_hz=args.rate,
        seed=args.seed,
        loop=args.loop,
        noise=not args.no_noise,
        realtime=False,  # publish_source paces the reads at --rate
    )
    return int(publish_source(source, args))


def _add_ros2(sub: argparse._SubParsersAction[CommandParser]) -> None:
    p = sub.add_parser(
        "ros2",
        parents=[_common(), _publish_opts()],
        help="a ROS 2 camera driver's topics through zenoh-bridge-ros2dds",
        description="Publish RgbdFrames made from a ROS 2 RGB-D driver's colour Image (rgb8/bgr8), "
        "registered depth Image (16UC1 mm or 32FC1 m) and CameraInfo, received as CDR on the "
        "Zenoh keys zenoh-bridge-ros2dds maps the topics to; colour and depth paired by stamp.",
    )
    p.add_argument("--color", required=True, metavar="TOPIC", help="colour sensor_msgs/Image")
    p.add_argument(
        "--depth", required=True, metavar="TOPIC", help="depth Image registered to the colour"
    )
    p.add_argument("--info", required=True, metavar="TOPIC", help="the colour CameraInfo")
    p.add_argument(
        "--namespace", default="/", help="the namespace set on zenoh-bridge-ros2dds (default /)"
    )
    p.add_argument(
        "--max-dt-ms",
        type=float,
        default=None,
        help="pairing window, ms (default: half the measured colour frame period)",
    )
    p.add_argument(
        "--read-timeout",
        type=float,
        default=5.0,
        help="log what is missing after this many seconds without a frame (default 5)",
    )
    p.add_argument("--mount", default=None, help="camera mount JSON (required, or --no-mount)")
    p.add_argument(
        "--no-mount", action="store_true", help="publish frames without a mount (no obstacles)"
    )
    p.add_argument("--frames", type=int, default=None, help="stop after N frames")
    p.set_defaults(run=_run_ros2)


def _run_ros2(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from wheelchair_perception.schemas.frames import CameraMount

    from .ros2 import capture

    mount = None
    if args.mount:
        try:
            mount = CameraMount(**json.loads(Path(args.mount).read_text()))
        except (OSError, ValueError, TypeError) as exc:
            why = " ".join(str(exc).split())
            print(f"perception capture ros2: error: --mount {args.mount}: {why}", file=sys.stderr)
            return 2
    elif not args.no_mount:
        # A live camera, like openni2: without its mount the controller has no depth obstacles.
        print(
            "perception capture ros2: error: --mount FILE is required (the camera's height and "
            "tilt on the chair), or --no-mount to publish frames without it",
            file=sys.stderr,
        )
        return 2
    return capture(args, mount)


_ADDERS: dict[str, Callable[[argparse._SubParsersAction[CommandParser]], None]] = {
    "synthetic": _add_synthetic,
    "replay": _add_replay,
    "openni2": _add_openni2,
    "ros2": _add_ros2,
}


def build_parser() -> argparse.ArgumentParser:
    """The `capture` command line: one subparser per driver."""
    parser = CommandParser(
        prog="perception", description="RGB-D capture drivers.", parents=[_common()]
    )
    commands = parser.add_subparsers(dest="command", required=True)
    capture = commands.add_parser(
        "capture",
        help="run a capture driver",
        description="Publish RgbdFrames on wheelchair/<robot>/camera/rgbd from a driver "
        "(`perception capture DRIVER --help` for its options), or write a synthetic recording.",
        parents=[_common()],
    )
    drivers = capture.add_subparsers(dest="driver", required=True, metavar="DRIVER")
    for name in DRIVERS:
        _ADDERS[name](drivers)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point: `capture synthetic --scene room --record DIR …`.

    The leading "capture" may be left out (the `perception` dispatcher has consumed it):
    ``perception capture --help`` is then the capture level's help, listing the drivers.

    Returns:
        Process exit status.
    """
    args_in = list(sys.argv[1:] if argv is None else argv)
    if not args_in or args_in[0] != "capture":
        args_in.insert(0, "capture")
    args = build_parser().parse_args(args_in)
    setup_logging(getattr(args, "log_level", DAEMON_LOG_LEVEL))
    try:
        return int(args.run(args))
    except (FileExistsError, ValueError, DriverError) as exc:
        log.error("event=capture_failed error=%r", str(exc))
        print(f"perception capture: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
