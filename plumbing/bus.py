"""Zenoh adapter: session options shared by every command, and the bridge into asyncio.

Two ways to publish and subscribe. State-like keys (detections, metrics, the controller's
status) go through zenoh-ext's advanced publisher and subscriber
(`declare_advanced_publisher`, `subscribe_advanced`): the publisher keeps its last samples
in a cache, so that a subscriber opened late gets them at once, and numbers its samples, so
that a gap is recovered from that cache or, when the cache no longer holds it, counted
(`MissCounter`). High-rate bulk keys (camera frames) stay plain (`session.declare_publisher`,
`subscribe_threadsafe`): a cache of full frames would hold megabytes per frame, and a late
frame is worthless to every reader (latest-frame-wins), so neither history nor recovery
would help.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import logging
import re
import socket
import threading
import time
from collections.abc import Callable, Iterable
from importlib.resources import files
from pathlib import Path
from typing import Any, TypeVar

import zenoh
import zenoh.ext
from wheelchair_perception.schemas.base import WireModel
from wheelchair_perception.schemas.wire import WireError, decode

log = logging.getLogger(__name__)

DEPLOY_DIR = Path(str(files("wheelchair_perception.deploy") / "zenoh"))
DEFAULT_CONFIG = DEPLOY_DIR / "local.json5"
LOCAL_PORT = 7447
MAX_MESSAGE_BYTES = 32 * 1024 * 1024
#: Samples an advanced publisher keeps (per key) for late joiners and for recovering gaps: at
#: 30 Hz a third of a second of detections; DetectionSets are a few KiB (at most 1 MiB).
ADVANCED_CACHE_SAMPLES = 10
#: Period of an advanced publisher's heartbeat, s: its last sequence number, sent every period
#: (a few bytes), so that a subscriber notices a lost *last* sample within this time, also after
#: a link came back. (The sporadic heartbeat, sent only when the number changed, was tried: a
#: burst published while the link was down left no heartbeat after it came back, and the gap
#: stayed unseen until the next sample.)
HEARTBEAT_S = 1.0
#: At most one ``event=samples_missed`` line per key and source per this many seconds.
MISS_LOG_INTERVAL_S = 10.0
#: Publishers whose key an advanced subscriber remembers (to name the key of a miss).
MAX_TRACKED_SOURCES = 256

_log_started = False

M = TypeVar("M", bound=WireModel)


class BusError(RuntimeError):
    """A Zenoh session could not be set up; the message says why (one line for the user)."""


class ZenohConfigError(BusError):
    """The Zenoh options are unusable: a config file missing or invalid, a malformed endpoint.

    The ``perception`` dispatcher prints it as ``perception <command>: error: …`` and exits 2.
    """


class SessionError(BusError):
    """Zenoh refused to open the session (router unreachable, a certificate refused, port busy).

    The ``perception`` dispatcher prints it as ``perception <command>: error: …`` and exits 1
    (a runtime failure, not a usage error: systemd restarts the unit).
    """


def _endpoint_host(endpoint: str) -> str:
    """The host part of ``proto/host:port[?meta][#cfg]`` (brackets of an IPv6 address removed)."""
    locator = endpoint.split("?", 1)[0].split("#", 1)[0]
    address = locator.split("/", 1)[1] if "/" in locator else locator
    if address.startswith("["):
        return address[1:].split("]", 1)[0]
    return address.rsplit(":", 1)[0] if ":" in address else address


def is_loopback_endpoint(endpoint: str) -> bool:
    """True when ``endpoint`` names a literal loopback address (127.0.0.0/8 or ``::1``).

    A host *name* (``localhost`` included) is not loopback here: it may resolve to anything.
    """
    try:
        return ipaddress.ip_address(_endpoint_host(endpoint)).is_loopback
    except ValueError:
        return False


def _insert(conf: zenoh.Config, key: str, value: str, what: str) -> None:
    try:
        conf.insert_json5(key, value)
    except zenoh.ZError as exc:
        raise ZenohConfigError(f"{what}: {_zenoh_message(exc)}") from exc


def _zenoh_message(exc: BaseException) -> str:
    # Zenoh appends " at /root/.cargo/…/file.rs:86." to its messages and wraps JSON5 errors in
    # a Rust debug print: keep the part meant for the user.
    text = str(exc)
    inner = re.search(r'msg: "((?:[^"\\]|\\.)*)"', text)
    if inner:
        text = inner.group(1)
    text = re.sub(r"\s+at \S+\.rs:\d+\.?", "", text)
    return " ".join(text.split())  # one line: parse errors come with a multi-line excerpt


def zenoh_config(
    config_file: Path | None = None,
    *,
    mode: str | None = None,
    connect: list[str] | None = None,
    listen: list[str] | None = None,
) -> zenoh.Config:
    """Build a Zenoh config: a file (or the loopback default), then command-line overrides.

    With no file and no endpoints, the session is a loopback peer with multicast scouting off
    that listens on ``tcp/127.0.0.1:7447`` when that port is free and connects to it otherwise,
    so that processes started on one machine find each other without any configuration.

    Never listen beyond what was asked: with ``connect`` endpoints, no ``listen`` and no file,
    the session listens on an ephemeral loopback port when every endpoint is a literal loopback
    address (so that gossip can link local peers directly) and nowhere otherwise. Zenoh's own
    default (``tcp/[::]:0``, every interface) is never left in place by this function.

    Raises:
        ZenohConfigError: the file does not exist or Zenoh cannot read it, or an endpoint or
            mode is malformed.
    """
    if config_file is not None:
        if not config_file.exists():
            raise ZenohConfigError(f"zenoh config {config_file} does not exist")
        if not config_file.is_file():
            raise ZenohConfigError(f"zenoh config {config_file} is not a file")
        try:
            conf = zenoh.Config.from_file(str(config_file))
        except zenoh.ZError as exc:
            raise ZenohConfigError(f"zenoh config {config_file}: {_zenoh_message(exc)}") from exc
    else:
        conf = zenoh.Config()
        conf.insert_json5("scouting/multicast/enabled", "false")
        # Zenoh reassembles a message before our size checks run: cap it near the largest
        # frame we accept (16 MiB) instead of Zenoh's 1 GiB default.
        conf.insert_json5("transport/link/rx/max_message_size", str(MAX_MESSAGE_BYTES))
        _insert(conf, "mode", json.dumps(mode or "peer"), f"--mode {mode}")
        if not connect and not listen:
            hub = f"tcp/127.0.0.1:{LOCAL_PORT}"
            if _port_free(LOCAL_PORT):
                conf.insert_json5("listen/endpoints", json.dumps([hub]))
            else:
                # Someone holds the hub: join it, and listen on an ephemeral loopback port so
                # that gossip can link the peers directly.
                conf.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"]))
                conf.insert_json5("connect/endpoints", json.dumps([hub]))
    if mode:
        _insert(conf, "mode", json.dumps(mode), f"--mode {mode}")
    if connect:
        _insert(
            conf, "connect/endpoints", json.dumps(list(connect)), "--connect " + " ".join(connect)
        )
        if not listen and config_file is None:
            # Nobody asked this process to accept connections: Zenoh's default would listen on
            # every interface (an unauthenticated endpoint on the LAN). Loopback-only setups keep
            # a loopback listener (peers link directly); anything else listens nowhere.
            local = all(is_loopback_endpoint(e) for e in connect)
            conf.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"] if local else []))
    if listen:
        _insert(conf, "listen/endpoints", json.dumps(list(listen)), "--listen " + " ".join(listen))
    if config_file is not None and not listen:
        _warn_default_listener(conf, config_file)
    return conf


def _warn_default_listener(conf: zenoh.Config, config_file: Path) -> None:
    """Warn when a file sets no listener, so Zenoh's every-interface default applies."""
    try:
        mode = json.loads(conf.get_json("mode"))
        endpoints = json.loads(conf.get_json("listen/endpoints"))
    except (zenoh.ZError, ValueError):
        return
    if not isinstance(endpoints, dict):  # the file names its listeners: what was asked
        return
    # Not set by the file: Zenoh's per-mode default applies (every interface for a peer or a
    # router). Kept (the file is the user's), but said, since nobody asked for it.
    wide = [e for e in endpoints.get(mode, []) if _endpoint_host(e) in ("0.0.0.0", "::", "")]
    if wide:
        log.warning(
            "event=zenoh_listen_all_interfaces config=%s mode=%s endpoints=%s "
            "hint=set listen/endpoints in the file to what this node must accept",
            config_file,
            mode,
            ",".join(wide),
        )


def _port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def open_session(args: argparse.Namespace) -> zenoh.Session:
    """Open a Zenoh session from parsed ``plumbing.cliopts.add_zenoh_args`` options.

    Raises:
        ZenohConfigError: the options are unusable (see ``zenoh_config``).
        SessionError: Zenoh could not open the session.
    """
    global _log_started
    if not _log_started:
        zenoh.init_log_from_env_or("error")
        _log_started = True
    conf = zenoh_config(args.zenoh_config, mode=args.mode, connect=args.connect, listen=args.listen)
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        raise SessionError(f"cannot open the Zenoh session: {_zenoh_message(exc)}") from exc
    log.info("event=zenoh_open zid=%s", session.info.zid())
    return session


def close_session(session: zenoh.Session, declared: Iterable[Any]) -> None:
    """Undeclare each subscriber, publisher or token of ``declared``, then close ``session``."""
    for entity in declared:
        entity.undeclare()
    session.close()


def payload_bytes(sample: Any) -> bytes:
    """The payload of a sample or reply as bytes."""
    return bytes(sample.payload.to_bytes())


def decode_sample(sample: Any, cls: type[M]) -> M | None:
    """A sample's payload as a ``cls`` message; None when it is malformed (the caller counts it).

    For subscribers that only count bad input (tests, benchmarks); the daemons log the
    WireError's reason instead.
    """
    try:
        return decode(payload_bytes(sample), cls)
    except WireError:
        return None


def subscribe_threadsafe(
    session: zenoh.Session, key: str, on_payload: Callable[[bytes, str], None]
) -> Any:
    """Declare a subscriber whose callback hands ``(payload, key)`` on without blocking.

    Exceptions in Zenoh callbacks are swallowed by Zenoh; this wrapper logs them instead.
    """

    def _cb(sample: Any) -> None:
        try:
            on_payload(payload_bytes(sample), str(sample.key_expr))
        except Exception:  # never let a callback die silently
            log.exception("event=callback_error key=%s", key)

    return session.declare_subscriber(key, _cb)


def declare_advanced_publisher(
    session: zenoh.Session,
    key: str,
    *,
    cache_samples: int = ADVANCED_CACHE_SAMPLES,
    heartbeat_s: float = HEARTBEAT_S,
) -> Any:
    """Declare a zenoh-ext advanced publisher on ``key``: cached, detectable, gap-checked.

    The publisher keeps its last ``cache_samples`` samples (late joiners' history, recovery of
    gaps), declares a liveliness token so that subscribers opened before it query its cache
    when it appears (publisher detection), numbers its samples and sends its last sequence
    number every ``heartbeat_s`` (heartbeat: sample-miss detection).
    Plain subscribers receive its samples unchanged. Not for camera frames (see the module
    docstring): the cache would hold ``cache_samples`` full frames.

    Args:
        session: an open session.
        key: the key expression published on (no wildcard).
        cache_samples: samples kept for history and recovery (>= 1).
        heartbeat_s: heartbeat period, s (> 0).

    Returns:
        The ``zenoh.ext.AdvancedPublisher`` (``put`` and ``undeclare`` as a plain publisher).
    """
    if cache_samples < 1 or heartbeat_s <= 0:
        raise ValueError(f"cache_samples {cache_samples} must be >= 1 and heartbeat_s > 0")
    return zenoh.ext.declare_advanced_publisher(
        session,
        key,
        cache=zenoh.ext.CacheConfig(max_samples=cache_samples),
        sample_miss_detection=zenoh.ext.MissDetectionConfig(
            heartbeat=heartbeat_s, sporadic_heartbeat=None
        ),
        publisher_detection=True,
    )


class MissCounter:
    """Samples that advanced subscribers reported missed, by key and source; thread-safe.

    A miss is a gap in a publisher's sequence numbers that its cache could no longer fill
    (the link was down longer than the cache lasts, or samples were dropped under
    congestion). Each is counted and logged as ``event=samples_missed key=… source=… n=…``:
    the first for a key and source at once, later ones within ``interval_s`` only counted and
    summed into the next line, so that a lossy link never floods the journal.

    Args:
        logger: where the lines go.
        interval_s: at most one line per key and source per this many seconds.
    """

    def __init__(
        self, logger: logging.Logger = log, interval_s: float = MISS_LOG_INTERVAL_S
    ) -> None:
        self._logger = logger
        self.interval_s = interval_s
        self._lock = threading.Lock()
        self._counts: dict[tuple[str, str], int] = {}
        self._pending: dict[tuple[str, str], int] = {}
        self._last_s: dict[tuple[str, str], float] = {}

    def add(self, key: str, source: str, n: int) -> None:
        """Count ``n`` samples of ``key`` missed from publisher ``source``; log, rate-limited."""
        k = (key, source)
        now = time.monotonic()
        with self._lock:
            self._counts[k] = self._counts.get(k, 0) + n
            self._pending[k] = self._pending.get(k, 0) + n
            last = self._last_s.get(k)
            if last is not None and now - last < self.interval_s:
                return
            self._last_s[k] = now
            pending, total = self._pending.pop(k), self._counts[k]
        self._logger.warning(
            "event=samples_missed key=%s source=%s n=%d total=%d", key, source, pending, total
        )

    @property
    def total(self) -> int:
        """Samples missed since start, every key and source."""
        with self._lock:
            return sum(self._counts.values())

    def by_key(self) -> dict[str, int]:
        """Samples missed since start, by key (every source of a key summed)."""
        out: dict[str, int] = {}
        with self._lock:
            for (key, _source), n in self._counts.items():
                out[key] = out.get(key, 0) + n
        return out


def _source_name(entity: Any) -> str:
    """``<zid>/<eid>``: an advanced publisher's global id (its session, its entity number)."""
    return f"{entity.zid}/{entity.eid}"


class AdvancedSubscription:
    """An advanced subscriber and its sample-miss listener, undeclared together."""

    def __init__(self, subscriber: Any, miss_listener: Any) -> None:
        self.subscriber = subscriber
        self.miss_listener = miss_listener

    def undeclare(self) -> None:
        """Undeclare the miss listener, then the subscriber."""
        self.miss_listener.undeclare()
        self.subscriber.undeclare()


def subscribe_advanced(
    session: zenoh.Session,
    key: str,
    on_payload: Callable[[bytes, str], None],
    misses: MissCounter,
    *,
    history: int | None = 1,
) -> AdvancedSubscription:
    """Declare a zenoh-ext advanced subscriber whose callback hands ``(payload, key)`` on.

    With ``history``, the last ``history`` cached samples of every matching advanced
    publisher are delivered at once (a late joiner sees the state without waiting for the
    next sample), also from a publisher that appears later. Gaps are recovered from the
    publishers' caches (heartbeat recovery); what cannot be recovered is counted in
    ``misses``. Samples of plain publishers arrive as on a plain subscriber (no history, no
    gap check). The callback runs on a Zenoh thread and must not block; its exceptions are
    logged.

    Args:
        session: an open session.
        key: key expression (wildcards allowed).
        on_payload: called with each sample's payload and key.
        misses: where missed samples are counted, by the key they were published on (this
            ``key`` for a publisher not yet heard from) and the publisher's id.
        history: cached samples fetched per publisher on joining; None for none (the
            first heartbeat's recovery may still bring what the publisher cached just before).

    Returns:
        The subscription; ``undeclare()`` ends it.
    """

    # The key each publisher was last heard on: a Miss names its source only, and under a
    # wildcard the subscribed expression would not say which key lost samples.
    key_of: dict[str, str] = {}
    lock = threading.Lock()  # Zenoh may call the two callbacks from different threads

    def _cb(sample: Any) -> None:
        try:
            k = str(sample.key_expr)
            info = sample.source_info
            if info is not None:
                source = _source_name(info.source_id)
                with lock:
                    if source not in key_of:
                        if len(key_of) >= MAX_TRACKED_SOURCES:  # a publisher restarted often
                            key_of.pop(next(iter(key_of)))
                        key_of[source] = k
            on_payload(payload_bytes(sample), k)
        except Exception:  # never let a callback die silently
            log.exception("event=callback_error key=%s", key)

    def _on_miss(miss: Any) -> None:
        try:
            source = _source_name(miss.source)
            with lock:
                where = key_of.get(source, key)
            misses.add(where, source, int(miss.nb))
        except Exception:
            log.exception("event=callback_error key=%s what=sample_miss", key)

    hist = None
    if history is not None:
        hist = zenoh.ext.HistoryConfig(detect_late_publishers=True, max_samples=history)
    sub = zenoh.ext.declare_advanced_subscriber(
        session,
        key,
        _cb,
        history=hist,
        recovery=zenoh.ext.RecoveryConfig(periodic_queries=None, heartbeat=True),
    )
    return AdvancedSubscription(sub, sub.sample_miss_listener(_on_miss))
