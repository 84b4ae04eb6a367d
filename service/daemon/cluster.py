"""Scale-out: several ``perception serve`` members share one camera; one sequencer orders them."""

from __future__ import annotations

import asyncio
import contextlib
import functools
import io
import logging
import os
import re
import socket
import threading
import time
from collections import deque
from typing import TYPE_CHECKING, Any

import msgpack
import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from wheelchair_perception.plumbing.liveliness import apply_liveliness
from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.detections import Detection, DetectionSet
from wheelchair_perception.schemas.wire import StampError, WireError, check_stamp, decode, encode

from ..tracking import Track, Tracker
from .sequencer import Sequencer, TakeoverSlot, owner

if TYPE_CHECKING:
    from .loop import PerceptionService

log = logging.getLogger(__name__)

TICK_S = 0.05  # timeouts of the sequencer are checked this often


def default_member_id() -> str:
    """``<hostname>-<pid>``, reduced to the characters a key chunk allows (and 48 of them)."""
    host = re.sub(r"[^A-Za-z0-9_.\-]", "-", socket.gethostname())[:40] or "host"
    return f"{host}-{os.getpid()}"[: keys.MAX_MEMBER_ID]


class ClusterConfig(BaseModel):
    """Scale-out on the LAN: members, partition, ordering and takeover."""

    model_config = ConfigDict(extra="forbid")

    enabled: bool = Field(
        default=False,
        description="Share the camera's frames with the other live members of this robot.",
    )
    member_id: str = Field(
        default_factory=default_member_id,
        pattern=r"^[A-Za-z0-9_.\-]{1,48}$",
        description="This member's id (default <hostname>-<pid>); the lowest live id sequences. "
        "Its tokens are alive/serve-<id> and alive/serve-<id>-worker-<i>, its Metrics "
        "serve-<id>/metrics (component serve-<id>): at most 48 characters.",
    )
    reorder_timeout_ms: float = Field(
        default=1000.0,
        gt=0,
        description="How long the sequencer holds newer results waiting for a missing frame, "
        "ms; the wait restarts when a member leaves, so that takeover can fill the gap.",
    )
    ring_frames: int = Field(
        default=16,
        ge=0,
        le=256,
        description="Recent frames of the other members' shares kept for takeover (frames are "
        "also dropped from it when older than max_age_ms).",
    )
    max_buffered: int = Field(
        default=512,
        ge=8,
        description="Results and expected frames the sequencer keeps at most.",
    )


# ----------------------------------------------------------------------------- pure logic


def peek_frame(payload: bytes | memoryview) -> tuple[int, int] | None:
    """``(seq, stamp_ns)`` of an RgbdFrame payload without unpacking its images.

    ``schemas.wire.encode`` writes ``seq`` and ``stamp_ns`` before the bulk bytes, so this
    reads a few dozen bytes; a payload written in another order is read further, still without
    a full decode. Returns None when the payload is not such a map.
    """
    try:
        up = msgpack.Unpacker(io.BytesIO(payload), read_size=256, raw=False, max_bin_len=1 << 25)
        n = up.read_map_header()
        seq = stamp = None
        for _ in range(n):
            k = up.unpack()
            if k == "seq" or k == "stamp_ns":
                v = up.unpack()
                if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                    return None
                if k == "seq":
                    seq = v
                else:
                    stamp = v
                if seq is not None and stamp is not None:
                    return seq, stamp
            else:
                up.skip()
    except Exception:  # a malformed payload: the service's full decode will count it
        return None
    return None


def mirror_tracks(tracker: Tracker, ds: DetectionSet) -> None:
    """Make ``tracker`` hold the sequencer's tracks as published in one tracked DetectionSet.

    A follower keeps its tracker in step this way, so that on failover it goes on with the same
    ids and smoothed boxes instead of starting new tracks.
    """
    tracker.expire(ds.stamp_ns)
    for d in ds.detections:
        if d.id <= 0:
            continue
        t = tracker.tracks.get(d.id)
        if t is None:
            t = tracker.tracks[d.id] = Track(
                id=d.id, label=d.label, last=d, last_seen_ns=ds.stamp_ns, hits=0
            )
        t.last, t.last_seen_ns, t.hits = d, ds.stamp_ns, t.hits + 1
        t.seen_mono_s = time.monotonic()
        if d.center_m is not None and d.size_m is not None:
            t.center, t.size, t.yaw_deg = np.asarray(d.center_m), np.asarray(d.size_m), d.yaw_deg
        tracker._next_id = max(tracker._next_id, d.id + 1)


# ----------------------------------------------------------------------------- the collaborator


class _TrackerView:
    """What ``PerceptionService`` sees as its tracker in cluster mode.

    Members send untracked results: tracking happens once, in the sequencer, on the merged
    ordered stream. ``latest_by_label`` is the sequencer's view on the leader and empty on the
    others, so only the leader answers ``…/perception/latest/**``.
    """

    def __init__(self, cluster: Cluster) -> None:
        self._cluster = cluster

    def update(self, detections: list[Detection], stamp_ns: int) -> list[Detection]:
        return detections

    def expire(self, now_ns: int, future_tolerance_ns: int | None = None) -> list[Track]:
        return self._cluster.tracker.expire(now_ns, future_tolerance_ns)

    def latest_by_label(self) -> dict[str, Detection]:
        return self._cluster.tracker.latest_by_label() if self._cluster.leader else {}


class Cluster:
    """One member's share of the cluster: membership, the frame filter, the sequencer.

    Built by ``PerceptionService.run`` when ``cluster.enabled``; the service calls
    ``accept_frame`` for each camera sample (Zenoh thread) and ``send_result`` for each result.
    Everything else runs on the event loop.
    """

    def __init__(self, service: PerceptionService, config: ClusterConfig) -> None:
        self.service = service
        self.config = config
        self.me = config.member_id
        self.robot = service.robot
        if getattr(service.config, "mode", "full") != "full":
            # A member sees every n-th frame only: frame-to-frame modes have nothing to follow.
            log.info("event=cluster_mode_full was=%s", service.config.mode)
            service.config = service.config.model_copy(update={"mode": "full"})
        self.tracker = Tracker(service.config.tracker)
        service.tracker = _TrackerView(self)  # type: ignore[assignment]
        self.sequencer = Sequencer(config.reorder_timeout_ms, config.max_buffered)
        self.members: tuple[str, ...] = ()
        self.leader = False
        self._live: set[str] = set()
        self._lock = threading.Lock()
        self._ring: deque[tuple[int, int, bytes]] = deque(maxlen=max(config.ring_frames, 1))
        self._max_age_ns = int(service.config.max_age_ms * 1e6)
        self._token: Any = None
        self._subs: list[Any] = []
        self._shard_pub: Any = None
        self._task: asyncio.Task[None] | None = None
        self.slot: TakeoverSlot | None = None
        self._loop = asyncio.get_running_loop()  # built by PerceptionService.run
        self.published = 0
        self.taken_over = 0

    # -- life cycle ----------------------------------------------------------------------------

    def make_slot(self, loop: asyncio.AbstractEventLoop) -> TakeoverSlot:
        """The frame slot the service dispatches from."""
        self._loop = loop
        self.slot = TakeoverSlot(loop)
        return self.slot

    def start(self) -> None:
        """Declare the subscribers; the member token follows once the workers are ready."""
        session = self.service.session
        self._shard_pub = session.declare_publisher(keys.shard(self.robot, self.me))

        def on_shard(sample: Any) -> None:
            member = str(sample.key_expr).rsplit("/", 1)[-1]
            ds = self._checked(sample, "shard", member)
            if ds is not None:
                self._loop.call_soon_threadsafe(self._on_result, member, ds)

        def on_detections(sample: Any) -> None:
            ds = self._checked(sample, "detections", None)
            if ds is not None:
                self._loop.call_soon_threadsafe(self._on_published, ds)

        self._subs = [
            session.liveliness().declare_subscriber(
                keys.member(self.robot), self._on_member, history=True
            ),
            session.declare_subscriber(keys.shard(self.robot), on_shard),
            session.declare_subscriber(keys.detections(self.robot), on_detections),
        ]
        self._task = self._loop.create_task(self._tick())
        log.info("event=cluster_start member=%s", self.me)

    def close(self) -> None:
        """Leave first (the survivors take over at once), then undeclare the rest."""
        if self._token is not None:
            self._token.undeclare()
            self._token = None
        if self._task is not None:
            self._task.cancel()
        for s in self._subs:
            with contextlib.suppress(Exception):
                s.undeclare()
        self._subs = []
        if self._shard_pub is not None:
            self._shard_pub.undeclare()
            self._shard_pub = None
        log.info(
            "event=cluster_stop member=%s published=%d taken_over=%d counts=%s",
            self.me,
            self.published,
            self.taken_over,
            dict(self.sequencer.counts),
        )

    async def _tick(self) -> None:
        while True:
            await asyncio.sleep(TICK_S)
            if self._token is None and self._workers_ready():
                self._token = self.service.session.liveliness().declare_token(
                    keys.member(self.robot, self.me)
                )
                log.info("event=cluster_join member=%s", self.me)
            if self.leader:
                self._release()
            for k, v in self.sequencer.counts.items():
                self.service.stats.errors[f"cluster_{k}"] = v
            if self.taken_over:
                self.service.stats.errors["cluster_taken_over"] = self.taken_over

    def _workers_ready(self) -> bool:
        workers = self.service.workers
        return bool(workers) and all(w.ready for w in workers)

    # -- Zenoh threads -------------------------------------------------------------------------

    def _checked(self, sample: Any, source: str, member: str | None) -> DetectionSet | None:
        """A shard result or a published set (Zenoh thread), decoded; None: refused, counted.

        A set stamped ahead of this host's clock is refused like a frame: taken in, its stamp
        would become the sequencer's newest and hide a capture restart behind it.
        """
        from wheelchair_perception.plumbing.bus import payload_bytes

        try:
            ds = decode(payload_bytes(sample), DetectionSet)
            check_stamp(
                ds.stamp_ns,
                future_tolerance_s=self.service.config.future_tolerance_s,
                schema="DetectionSet",
            )
        except WireError as exc:
            kind = f"{source}_{'future_stamp' if isinstance(exc, StampError) else 'wire'}"
            fields = () if member is None else (("member", member),)
            self._loop.call_soon_threadsafe(
                functools.partial(self.service.bad_input, kind, exc, *fields)
            )
            return None
        return ds

    def accept_frame(self, payload: bytes, head: tuple[int, int] | None = None) -> bool:
        """A camera sample (Zenoh thread): True when it is this member's to process.

        Args:
            payload: the RgbdFrame payload.
            head: its ``(seq, stamp_ns)`` when the caller has read them (``peek_frame``).
        """
        head = head if head is not None else peek_frame(payload)
        if head is None:
            return self.leader  # malformed: counted once, by the leader
        seq, stamp_ns = head
        members = self.members  # one atomic read of the view
        mine = owner(members, seq)
        if mine != self.me and self.config.ring_frames:
            with self._lock:
                self._ring.append((seq, stamp_ns, payload))
        self._loop.call_soon_threadsafe(self.sequencer.expect, seq, stamp_ns, mine)
        return mine == self.me

    def _on_member(self, sample: Any) -> None:
        with self._lock:
            apply_liveliness(self._live, sample)
            old, new = self.members, tuple(sorted(self._live))
            self.members = new
        if old != new:
            self._loop.call_soon_threadsafe(self._on_view, old, new)

    # -- event loop ----------------------------------------------------------------------------

    def send_result(self, ds: DetectionSet) -> None:
        """This member's (untracked) result for one frame of its share."""
        if self._shard_pub is not None:
            self._shard_pub.put(encode(ds))

    def _on_result(self, member: str, ds: DetectionSet) -> None:
        self.sequencer.add(member, ds)
        if self.leader:
            self._release()

    def _on_published(self, ds: DetectionSet) -> None:
        if self.leader:
            return  # our own publication
        self.sequencer.sync(ds.seq, ds.stamp_ns)
        mirror_tracks(self.tracker, ds)

    def _on_view(self, old: tuple[str, ...], new: tuple[str, ...]) -> None:
        was = self.leader
        self.leader = bool(new) and new[0] == self.me
        departed = set(old) - set(new)
        log.info(
            "event=cluster_view members=%s leader=%s departed=%s",
            ",".join(new),
            new[0] if new else None,
            ",".join(sorted(departed)) or "-",
        )
        if departed:
            self._take_over(departed, new)
        if self.leader and not was:
            log.info(
                "event=cluster_sequencer member=%s released=%s",
                self.me,
                self.sequencer.released_seq,
            )
            self._release()
        self.service._latest = self.service.tracker.latest_by_label()

    def _take_over(self, departed: set[str], members: tuple[str, ...]) -> None:
        now = time.time_ns()
        # Every member moves the bookkeeping on; only members process (a joining one does not).
        todo = self.sequencer.reassign(departed, members, now, self._max_age_ns)
        if self.me not in members:
            return
        mine = {seq for seq, who in todo if who == self.me}
        with self._lock:
            frames = {seq: p for seq, stamp, p in self._ring if now - stamp <= self._max_age_ns}
        queued = [seq for seq in sorted(mine) if seq in frames]
        for seq in queued:
            assert self.slot is not None
            self.slot.put_takeover(frames[seq])
        self.taken_over += len(queued)
        log.info(
            "event=cluster_takeover member=%s departed=%s frames=%d seqs=%s",
            self.me,
            ",".join(sorted(departed)),
            len(queued),
            queued[:16],
        )

    def _release(self) -> None:
        # The reorder timeout runs on the monotonic clock: a wall clock set back while the
        # stream is held would hold it for as long again.
        ready = self.sequencer.release(time.monotonic_ns())
        for ds in ready:
            now = time.time_ns()
            if now - ds.stamp_ns > self._max_age_ns:
                # In order, but too old to act on: not published (the stream moves past it).
                self.service.stats.stale += 1
                self.service.stats.stale_results += 1
                log.debug(
                    "event=stale_result seq=%d age_ms=%.0f", ds.seq, (now - ds.stamp_ns) / 1e6
                )
                continue
            tracked = self.tracker.update(list(ds.detections), ds.stamp_ns)
            out = ds.model_copy(update={"detections": tracked, "published_ns": now})
            self.service._det_pub.put(encode(out))
            self.published += 1
        if ready:
            self.service._latest = self.tracker.latest_by_label()
