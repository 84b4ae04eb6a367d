"""Partition, sequencer, takeover bookkeeping and tracker mirroring, without Zenoh."""

from __future__ import annotations

import asyncio
import time
from collections import Counter
from pathlib import Path
from types import SimpleNamespace

import msgpack
import numpy as np
from wheelchair_perception.schemas.detections import Detection, DetectionSet
from wheelchair_perception.schemas.frames import CameraIntrinsics, RgbdFrame
from wheelchair_perception.schemas.wire import decode, encode
from wheelchair_perception.service.daemon.cluster import (
    Cluster,
    ClusterConfig,
    mirror_tracks,
    peek_frame,
)
from wheelchair_perception.service.daemon.config import ServeConfig
from wheelchair_perception.service.daemon.sequencer import Sequencer, TakeoverSlot, owner
from wheelchair_perception.service.tracking import Tracker

MS = 1_000_000
A, B = "a-host-1", "b-host-2"


def ds(seq: int, *dets: Detection) -> DetectionSet:
    return DetectionSet(seq=seq, stamp_ns=1_000 * MS + seq * 33 * MS, detections=list(dets))


def det(label: str, x: float) -> Detection:
    quad = [(100 + x, 100), (200 + x, 100), (200 + x, 200), (100 + x, 200)]
    return Detection(
        label=label, score=0.9, corners_px=quad, center_m=(x / 100, 0.0, 2.0), size_m=(1, 0.5, 1)
    )


def feed(seq: Sequencer, members: tuple[str, ...], frames: range) -> None:
    for s in frames:
        seq.expect(s, ds(s).stamp_ns, owner(members, s))


def test_peek_reads_seq_and_stamp_without_decoding_the_images() -> None:
    k = CameraIntrinsics.kinect_v1(64, 48)
    frame = RgbdFrame(
        seq=1234,
        stamp_ns=5_000_000_123,
        intrinsics=k,
        color=np.zeros((48, 64, 3), np.uint8).tobytes(),
        color_shape=(48, 64, 3),
        depth=np.zeros((48, 64), np.uint16).tobytes(),
        depth_shape=(48, 64),
    )
    assert peek_frame(encode(frame)) == (1234, 5_000_000_123)
    # Another encoder's key order: the images first. Still read, still without a decode.
    other = msgpack.packb({"color": b"\0" * 5000, "stamp_ns": 7, "seq": 3}, use_bin_type=True)
    assert peek_frame(other) == (3, 7)
    assert peek_frame(b"\x01\x02garbage") is None
    assert peek_frame(msgpack.packb({"seq": -1, "stamp_ns": 1})) is None
    assert peek_frame(msgpack.packb({"seq": 1})) is None


def test_partition_is_deterministic_and_even() -> None:
    members = (A, B, "c")
    shares = [owner(members, s) for s in range(300)]
    assert shares == [owner(tuple(members), s) for s in range(300)]
    assert {m: shares.count(m) for m in members} == {A: 100, B: 100, "c": 100}
    assert owner((), 5) is None


def test_results_leave_in_frame_order_once() -> None:
    q = Sequencer(reorder_timeout_ms=1000)
    members = (A, B)
    feed(q, members, range(10, 16))
    # B is faster: its results arrive before A's older ones.
    q.add(B, ds(11))
    assert q.release(0) == []
    q.add(B, ds(13))
    q.add(A, ds(10))
    assert [d.seq for d in q.release(0)] == [10, 11]
    q.add(A, ds(12))
    q.add(A, ds(12))  # twice
    q.add(B, ds(11))  # after its release
    assert [d.seq for d in q.release(0)] == [12, 13]
    assert q.counts["duplicate"] == 2
    assert q.waiting() == 0


def test_a_frame_its_owner_moved_past_is_skipped_without_waiting() -> None:
    q = Sequencer(reorder_timeout_ms=1000)
    feed(q, (A, B), range(0, 6))
    q.add(B, ds(1))
    q.add(B, ds(3))
    assert q.release(0) == []  # 0 (A's) may still come
    q.add(A, ds(2))  # A went on to 2: it dropped 0 (latest-frame-wins)
    assert [d.seq for d in q.release(0)] == [1, 2, 3]
    assert q.counts["passed"] == 1 and q.counts["gap"] == 0
    q.add(A, ds(0))
    assert q.counts["late"] == 1


def test_a_lost_frame_is_given_up_after_the_reorder_timeout() -> None:
    q = Sequencer(reorder_timeout_ms=200)
    feed(q, (A, B), range(0, 4))
    q.add(B, ds(1))
    assert q.release(5 * MS) == []
    assert q.release(150 * MS) == []
    assert [d.seq for d in q.release(206 * MS)] == [1]
    assert q.counts["gap"] == 1


def test_takeover_frames_wait_for_the_survivor_and_fill_the_gap() -> None:
    q = Sequencer(reorder_timeout_ms=500)
    feed(q, (A, B), range(0, 8))
    q.add(A, ds(0))
    q.add(A, ds(2))
    q.add(A, ds(4))
    assert [d.seq for d in q.release(0)] == [0]
    # B leaves without delivering 1, 3, 5, 7; A takes them over (it is ahead on its own share).
    now = ds(8).stamp_ns
    todo = q.reassign({B}, (A,), now, max_age_ns=10_000 * MS)
    assert todo == [(1, A), (3, A), (5, A), (7, A)]
    q.add(A, ds(6))
    assert q.release(now) == []  # A's watermark (6) does not skip the taken-over frames
    q.add(A, ds(1))
    q.add(A, ds(3))
    assert [d.seq for d in q.release(now)] == [1, 2, 3, 4]
    q.add(A, ds(5))
    assert [d.seq for d in q.release(now)] == [5, 6]
    assert q.counts["gap"] == 0


def test_takeover_gives_up_frames_too_old_to_process() -> None:
    q = Sequencer()
    feed(q, (A, B), range(0, 6))
    todo = q.reassign({B}, (A,), ds(5).stamp_ns, max_age_ns=70 * MS)
    assert todo == [(3, A), (5, A)]  # 1 is 132 ms old
    assert q.counts["gap"] == 1


def test_follower_keeps_in_step_and_continues_after_failover() -> None:
    leader, follower = Sequencer(), Sequencer()
    for q in (leader, follower):
        feed(q, (A, B), range(0, 6))
    for s, m in ((0, A), (1, B), (2, A), (3, B)):
        for q in (leader, follower):
            q.add(m, ds(s))
    published = leader.release(0)
    assert [d.seq for d in published] == [0, 1, 2, 3]
    for d in published[:3]:  # the last publication never reached the follower
        follower.sync(d.seq, d.stamp_ns)
    assert follower.released_seq == 2 and follower.waiting() == 1
    # A (the leader) leaves; B sequences from where the published stream stopped.
    follower.reassign({A}, (B,), ds(6).stamp_ns, max_age_ns=10_000 * MS)
    follower.add(B, ds(5))
    follower.add(B, ds(4))
    assert [d.seq for d in follower.release(0)] == [3, 4, 5]


def test_a_restarted_capture_starts_a_new_stream() -> None:
    q = Sequencer()
    feed(q, (A,), range(50, 53))
    for s in range(50, 53):
        q.add(A, ds(s))
    assert [d.seq for d in q.release(0)] == [50, 51, 52]
    restart = DetectionSet(seq=0, stamp_ns=ds(60).stamp_ns)
    q.expect(0, restart.stamp_ns, A)
    q.add(A, restart)
    assert [d.seq for d in q.release(0)] == [0]
    assert q.counts["restart"] == 1


def test_a_member_joining_mid_stream_sees_late_frames_as_late_not_as_a_restart() -> None:
    q = Sequencer()
    q.add("a", ds(59))  # a result overtakes the (large, slower) frames on the way in
    q.sync(60, ds(60).stamp_ns)
    q.expect(55, ds(55).stamp_ns, "a")
    assert q.counts["restart"] == 0 and q.released_seq == 60 and not q.expected


def test_mirrored_tracker_keeps_the_ids_after_failover() -> None:
    leader, follower = Tracker(), Tracker()
    for s in range(5):
        tracked = leader.update([det("desk", 2.0 * s), det("door", 300.0)], ds(s).stamp_ns)
        mirror_tracks(follower, ds(s).model_copy(update={"detections": tracked}))
    ids = {d.label: d.id for d in tracked}
    # The follower becomes the sequencer: the same objects keep their ids.
    after = follower.update([det("door", 301.0), det("desk", 10.0)], ds(5).stamp_ns)
    assert {d.label: d.id for d in after} == ids
    assert follower.update([det("bed", 0.0)], ds(6).stamp_ns)[0].id not in ids.values()


def test_takeover_slot_serves_taken_over_frames_first_then_the_newest() -> None:
    async def go() -> list[str]:
        slot = TakeoverSlot(asyncio.get_running_loop())
        slot.put_threadsafe("f1")
        slot.put_threadsafe("f2")
        await asyncio.sleep(0)
        slot.put_takeover("old1")
        slot.put_takeover("old2")
        assert slot.depth == 3
        got = [await slot.get() for _ in range(3)]
        assert slot.dropped == 1 and slot.received == 2
        return got

    assert asyncio.run(go()) == ["old1", "old2", "f2"]


def test_cluster_config_defaults_and_refusals() -> None:
    c = ClusterConfig()
    assert not c.enabled and c.member_id
    assert ClusterConfig(member_id="lab-2").member_id == "lab-2"
    for bad in ({"member_id": "a/b"}, {"reorder_timeout_ms": 0}, {"nope": 1}):
        try:
            ClusterConfig.model_validate(bad)
        except ValueError:
            continue
        raise AssertionError(f"accepted {bad}")


def test_cluster_keys() -> None:
    from wheelchair_perception.schemas import keys

    assert keys.member("r2", "m-a") == "wheelchair/r2/perception/member/m-a"
    assert keys.member() == "wheelchair/jiaolong/perception/member/*"
    assert keys.shard(member_id="lab.1") == "wheelchair/jiaolong/perception/shard/lab.1"
    assert keys.shard() == "wheelchair/jiaolong/perception/shard/*"
    try:
        keys.shard(member_id="a/b")
    except ValueError as exc:
        assert "member id" in str(exc)
    else:
        raise AssertionError("a '/' in a member id was accepted")


class _Sample:
    def __init__(self, key: str, payload: bytes) -> None:
        self.key_expr = key

        class _P:
            def to_bytes(self) -> bytes:
                return payload

        self.payload = _P()


class _Pub:
    def __init__(self) -> None:
        self.sent: list[DetectionSet] = []

    def put(self, payload: bytes) -> None:
        self.sent.append(decode(payload, DetectionSet))


def _cluster() -> tuple[Cluster, SimpleNamespace]:
    """A Cluster on a stand-in service (no Zenoh: only what these paths touch)."""
    config = ServeConfig(model=Path("m"), workers=1, mode="full", max_age_ms=500)
    service = SimpleNamespace(
        config=config,
        robot="jiaolong",
        stats=SimpleNamespace(errors=Counter(), stale=0, stale_results=0),
        _det_pub=_Pub(),
        _latest={},
    )
    service.bad_input = lambda kind, detail, *fields: service.stats.errors.update([kind])
    return Cluster(service, ClusterConfig(member_id=A)), service  # type: ignore[arg-type]


def test_cluster_refuses_sets_stamped_in_the_future_and_malformed_ones() -> None:
    async def run() -> tuple[list[DetectionSet | None], Counter[str]]:
        cluster, service = _cluster()
        now = time.time_ns()
        good = DetectionSet(seq=1, stamp_ns=now)
        ahead = DetectionSet(seq=2, stamp_ns=now + 3600 * 10**9)
        got = [
            cluster._checked(_Sample("x/shard/b", encode(good)), "shard", B),
            cluster._checked(_Sample("x/shard/b", encode(ahead)), "shard", B),
            cluster._checked(_Sample("x/detections", encode(ahead)), "detections", None),
            cluster._checked(_Sample("x/detections", b"\xc1"), "detections", None),
        ]
        await asyncio.sleep(0)  # the counts are handed to the loop
        await asyncio.sleep(0)
        return got, service.stats.errors

    got, errors = asyncio.run(run())
    assert got[0] is not None and got[0].seq == 1 and got[1:] == [None, None, None]
    assert errors == {"shard_future_stamp": 1, "detections_future_stamp": 1, "detections_wire": 1}


def test_the_sequencer_drops_a_result_too_old_to_publish_and_goes_on() -> None:
    async def run() -> tuple[list[int], SimpleNamespace, int | None]:
        cluster, service = _cluster()
        cluster.leader = True
        now = time.time_ns()
        old = DetectionSet(seq=1, stamp_ns=now - 2 * 10**9)  # max_age_ms 500
        fresh = DetectionSet(seq=2, stamp_ns=now)
        cluster.sequencer.add(A, old)
        cluster.sequencer.add(A, fresh)
        cluster._release()
        return [d.seq for d in service._det_pub.sent], service.stats, cluster.sequencer.released_seq

    sent, stats, released = asyncio.run(run())
    assert sent == [2] and released == 2
    assert stats.stale == 1 and stats.stale_results == 1 and not stats.errors
