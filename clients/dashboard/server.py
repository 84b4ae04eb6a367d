"""``perception dashboard``: a live web page of the perception stream, fed from Zenoh."""

from __future__ import annotations

import argparse
import logging
import sys
import threading
from pathlib import Path
from typing import Any

from wheelchair_perception.schemas import keys

from .access import exposure_warning, is_wildcard
from .config import DashboardConfig, token_from_env
from .enroll import Enroller
from .errors import ConfigError, DashboardError
from .httpd import DashboardHTTPServer
from .state import DashboardState

log = logging.getLogger(__name__)


def metrics_key(robot: str) -> str:
    """Metrics of every component of a robot (``keys.metrics`` with ``*`` as the component)."""
    return f"{keys.robot_prefix(robot)}/*/metrics"


class Dashboard:
    """The running dashboard: Zenoh subscribers feeding a state, and the HTTP server.

    Args:
        config: settings.
        session: an open Zenoh session (owned by the caller, who closes it after `close`).
    """

    def __init__(self, config: DashboardConfig, session: Any) -> None:
        self.config = config
        self.session = session
        self.state = DashboardState(config)
        self.enroller = Enroller(config, self.state, session)
        self._subs: list[Any] = []
        self._http: DashboardHTTPServer | None = None
        self._thread: threading.Thread | None = None

    def start(self) -> Dashboard:
        """Declare the subscribers and start serving.

        Raises:
            DashboardError: the HTTP port cannot be bound.
        """
        try:
            self._http = DashboardHTTPServer(
                (self.config.host, self.config.port), self.state, self.enroller
            )
        except OSError as exc:
            raise DashboardError(
                f"cannot listen on {self.config.host}:{self.config.port} ({exc}); "
                "pick another --port"
            ) from None
        robot, st = self.config.robot, self.state
        alive_prefix = keys.alive(robot, "**")[: -len("**")]
        self._subs = [
            self._subscribe(keys.camera_rgbd(robot), st.on_frame, "camera_rgbd"),
            # Advanced: a page opened late shows the last detections, metrics and status at
            # once, and a gap the publishers' caches cannot fill is counted (samples_missed).
            self._subscribe(keys.detections(robot), st.on_detections, "detections", True),
            self._subscribe(metrics_key(robot), st.on_metrics, "metrics", True),
            self._subscribe(
                keys.controller_status(robot), st.on_controller_status, "controller_status", True
            ),
            self._subscribe(keys.cmd_vel(robot), st.on_velocity, "cmd_vel"),
        ]
        import zenoh

        def on_alive(sample: Any) -> None:
            try:
                token = str(sample.key_expr)[len(alive_prefix) :]
                st.on_liveliness(token, sample.kind == zenoh.SampleKind.PUT)
            except Exception as exc:  # Zenoh would swallow it silently
                st.count_error("liveliness", repr(exc))

        self._subs.append(
            self.session.liveliness().declare_subscriber(keys.alive(robot), on_alive, history=True)
        )
        self._thread = threading.Thread(
            target=self._http.serve_forever,
            kwargs={"poll_interval": 0.2},
            name="dashboard-http",
            daemon=True,
        )
        self._thread.start()
        log.info(
            "event=dashboard_start url=%s robot=%s token=%s",
            self.url,
            robot,
            "yes" if self.config.token is not None else "no",
        )
        warning = exposure_warning(self.config, self.port)
        if warning is not None:
            log.warning("event=unauthenticated_exposure host=%s %s", self.config.host, warning)
        return self

    def _subscribe(self, key: str, handler: Any, source: str, advanced: bool = False) -> Any:
        from wheelchair_perception.plumbing import bus

        st = self.state

        def on_payload(payload: bytes, _key: str = "") -> None:
            try:
                handler(payload)
            except Exception as exc:  # never let a callback die silently
                log.exception("event=callback_error key=%s", key)
                st.count_error(source, f"internal: {exc!r}")

        if advanced:
            return bus.subscribe_advanced(self.session, key, on_payload, st.misses)
        return self.session.declare_subscriber(key, lambda s: on_payload(bus.payload_bytes(s)))

    @property
    def port(self) -> int:
        """The HTTP port it serves on."""
        if self._http is None:
            raise DashboardError("the dashboard is not started")
        return self._http.port

    @property
    def url(self) -> str:
        """The page's address."""
        host = self.config.host.strip("[]")
        shown = "127.0.0.1" if is_wildcard(host) else host
        if ":" in shown:
            shown = f"[{shown}]"
        return f"http://{shown}:{self.port}/"

    def close(self) -> None:
        """Stop serving and undeclare the subscribers (the session stays open)."""
        self.enroller.close()
        if self._http is not None:
            self._http.stopping.set()
            self._http.shutdown()
            self._http.server_close()
            self._http = None
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:  # the session may already be closing
                log.debug("event=undeclare_failed", exc_info=True)
        self._subs = []
        log.info("event=dashboard_stop")

    def __enter__(self) -> Dashboard:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``perception dashboard``."""
    from wheelchair_perception.plumbing.cliopts import command_parser

    ap = command_parser("perception dashboard", __doc__, daemon=True, zenoh=True)
    ap.add_argument("--config", type=Path, default=None, help="DashboardConfig JSON file")
    ap.add_argument("--port", type=int, default=None, help="HTTP port (default 8080)")
    ap.add_argument(
        "--host",
        default=None,
        help="HTTP bind address (default 127.0.0.1; anything else warns unless a token is set)",
    )
    ap.add_argument(
        "--allow-host",
        action="append",
        default=[],
        metavar="NAME[:PORT]",
        help="also answer requests for this Host name (repeatable; localhost, 127.0.0.1, "
        "[::1] and --host always are; any other name is refused with 421 against DNS rebinding)",
    )
    ap.add_argument(
        "--token",
        default=None,
        help="access token of the API and event stream (visible in `ps`: prefer --token-file "
        "or the WHEELCHAIR_DASHBOARD_TOKEN environment variable)",
    )
    ap.add_argument(
        "--token-file",
        type=Path,
        default=None,
        help="file whose first line is the access token",
    )
    ap.add_argument("--robot", default=None, help=f"robot id (default {keys.DEFAULT_ROBOT})")
    ap.add_argument(
        "--update-hz",
        type=float,
        default=None,
        help="state pushes per second to each page (default 20)",
    )
    ap.add_argument(
        "--depth-max-m",
        type=float,
        default=None,
        help="far end of the depth colour map, metres (default 6)",
    )
    ap.add_argument(
        "--alias",
        action="append",
        default=[],
        metavar="TOKEN=COMPONENT",
        help="liveliness token name shown as a metrics component (repeatable; "
        "default serve=perception)",
    )
    ap.add_argument(
        "--enroll-model",
        type=Path,
        default=None,
        metavar="DIR",
        help="enrolment from the page (needs a token): the model folder it adds classes to "
        "and writes on confirm, the serve's --model folder on this machine (default: off)",
    )
    return ap


def main(argv: list[str] | None = None) -> int:
    """Serve the dashboard until SIGINT/SIGTERM."""
    from wheelchair_perception.plumbing.bus import open_session
    from wheelchair_perception.plumbing.children import install_stop_handlers
    from wheelchair_perception.plumbing.logs import setup_logging
    from wheelchair_perception.plumbing.reach import watch_reach

    args = build_parser().parse_args(argv)
    setup_logging(args.log_level)
    try:
        aliases = None
        if args.alias:
            aliases = dict(DashboardConfig().aliases)
            for a in args.alias:
                token, sep, comp = a.partition("=")
                if not sep or not token or not comp:
                    raise ConfigError(f"--alias {a!r}: expected TOKEN=COMPONENT")
                aliases[token] = comp
        secret = args.token
        if secret is None and args.token_file is None:
            secret = token_from_env()
        config = DashboardConfig.load(
            args.config,
            token=secret,
            token_file=args.token_file,
            host=args.host,
            port=args.port,
            robot=args.robot,
            update_hz=args.update_hz,
            depth_max_m=args.depth_max_m,
            aliases=aliases,
            allow_hosts=tuple(args.allow_host) or None,
            enroll_model=args.enroll_model,
        )
    except ConfigError as exc:
        log.error("event=bad_config error=%s", exc)
        print(f"perception dashboard: error: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    install_stop_handlers(stop)  # SIGINT and SIGTERM: a clean shutdown
    session = open_session(args)
    watch_reach(session, args, "perception dashboard")
    try:
        dashboard = Dashboard(config, session)
        try:
            dashboard.start()
        except DashboardError as exc:
            log.error("event=start_failed error=%s", exc)
            print(f"perception dashboard: error: {exc}", file=sys.stderr)
            return 1
        warning = exposure_warning(config, dashboard.port)
        if warning is not None:
            print(f"perception dashboard: warning: {warning}", file=sys.stderr, flush=True)
        print(f"dashboard: {dashboard.url}", flush=True)
        try:
            while not stop.wait(0.5):
                pass
        finally:
            dashboard.close()
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
