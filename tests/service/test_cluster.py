"""Scale-out: two ``perception serve --cluster`` members, one capture, one ordered stream.

Real processes and real Zenoh sessions: on loopback, and on two "hosts" in network namespaces
(a veth pair) created by the test.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import psutil
import pytest
from wheelchair_perception.bench.cluster import member_args
from wheelchair_perception.plumbing.children import perception_argv, stop_child, unbuffered_env
from wheelchair_perception.service.daemon.config import ServeConfig

from tests.helpers import REPO, children_of, free_port, stop, wait_for

LABELS = {"desk", "door", "bed", "cabinet", "box"}
#: A worker answers each frame within this (or it is replaced), s; so it also sees its parent
#: gone within it (it reads the pipe between frames).
RESULT_TIMEOUT_S = ServeConfig().result_timeout_s
#: Zenoh's default lease, s: a peer that vanished without closing its links is dropped after it.
ZENOH_LEASE_S = 10.0


class Stream:
    """What the subscriber process wrote: detections, shard results, member tokens."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def records(self) -> list[dict[str, Any]]:
        if not self.path.exists():
            return []
        lines = self.path.read_text().splitlines()
        return [json.loads(line) for line in lines if line.endswith("}")]

    def dets(self) -> list[dict[str, Any]]:
        return [r for r in self.records() if r["k"] == "det"]

    def members(self) -> set[str]:
        live: set[str] = set()
        for r in self.records():
            if r["k"] == "member":
                (live.add if r["put"] else live.discard)(r["m"])
        return live

    def shard(self, member: str) -> list[int]:
        return [r["seq"] for r in self.records() if r["k"] == "shard" and r["m"] == member]


def launch(prefix: list[str], args: list[str], log: Path) -> subprocess.Popen[bytes]:
    """``PREFIX perception ARGS`` (PREFIX: ``ip netns exec NS`` or nothing)."""
    return subprocess.Popen(
        [*prefix, *perception_argv(*args)],
        cwd=REPO,
        env=unbuffered_env(),
        stdout=open(log, "wb"),
        stderr=subprocess.STDOUT,
    )


def subscriber(prefix: list[str], endpoint: str, out: Path, log: Path) -> subprocess.Popen[bytes]:
    script = "wheelchair_perception.bench.cluster_subscriber"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(
        [*prefix, sys.executable, "-m", script, endpoint, str(out)],
        cwd=REPO,
        env=env,
        stdout=open(log, "wb"),  # noqa: SIM115 - owned by the child
        stderr=subprocess.STDOUT,
    )
    wait_for(lambda: out.exists() and "ready" in out.read_text(), 30, "the subscriber")
    return proc


def member(
    prefix: list[str], model: Path, name: str, hub: str, listen: str, log: Path
) -> subprocess.Popen[bytes]:
    return launch(prefix, member_args(name, model, 3000, hub, listen), log)


def workers_of(proc: subprocess.Popen[bytes]) -> list[int]:
    out = []
    for p in children_of(proc.pid):
        with contextlib.suppress(psutil.Error):
            if "spawn_main" in " ".join(psutil.Process(p).cmdline()):
                out.append(p)
    return out


def gone(pids: list[int]) -> bool:
    def dead(p: int) -> bool:
        try:
            return psutil.Process(p).status() == psutil.STATUS_ZOMBIE
        except psutil.NoSuchProcess:
            return True

    return all(dead(p) for p in pids)


def log_of(path: Path) -> str:
    return path.read_text(errors="replace")[-3000:] if path.exists() else "(no log)"


def check_stream(dets: list[dict[str, Any]]) -> None:
    seqs = [d["seq"] for d in dets]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs), (
        f"one ordered stream: strictly increasing seq, no duplicates: {seqs}"
    )
    labels = {label for d in dets for label, _ in d["dets"]}
    assert {"door", "desk"} <= labels <= LABELS, labels
    assert all(i > 0 for d in dets for _, i in d["dets"]), "tracked once, in the sequencer"


def continues_after(stream: Stream, seq: int, n: int) -> bool:
    return len([d for d in stream.dets() if d["seq"] > seq]) >= n


def processes_share_of(stream: Stream, member: str, parity: int, after: int) -> bool:
    """``member`` has processed a frame of the other member's share (``seq % 2 == parity``).

    Its own share has the other parity, so any such frame after ``after`` was taken over
    from the ring or is its own under the new view. Waited for, not checked once: with a
    single worker taking the newest frame, the seqs it picks advance by how many frames its
    processing took, and a run of 2, 2, 2 (or 4…) keeps to one parity for a while.
    """
    return any(s % 2 == parity and s > after for s in stream.shard(member))


def check_taken_over(stream: Stream, last: int, member: str, left: str, parity: int) -> None:
    """After ``left`` left at seq ``last``: the stream goes on, ``member`` processes the share
    ``left`` had (``seq % 2 == parity``), and the stream stays one ordered stream."""
    wait_for(lambda: continues_after(stream, last, 6), 60, f"the stream to go on without {left}")
    wait_for(
        lambda: processes_share_of(stream, member, parity, last),
        5 * RESULT_TIMEOUT_S,
        f"{member} to process {left}'s share (seq % 2 == {parity})",
    )
    check_stream(stream.dets())


def run_scenario(
    model: Path,
    recording: Path,
    tmp: Path,
    *,
    ns_a: list[str],
    ns_b: list[str],
    hub: str,
    listen_a: str,
    listen_b: str,
    restart_b: bool,
) -> None:
    """capture + member m-a (+ the subscriber) on host A, member m-b on host B."""
    procs: list[subprocess.Popen[bytes]] = []
    stream = Stream(tmp / "stream.jsonl")
    try:
        procs.append(subscriber(ns_a, hub, stream.path, tmp / "sub.log"))
        a = member(ns_a, model, "m-a", hub, listen_a, tmp / "a.log")
        b = member(ns_b, model, "m-b", hub, listen_b, tmp / "b.log")
        procs += [a, b]

        def both() -> bool:
            assert a.poll() is None, log_of(tmp / "a.log")
            assert b.poll() is None, log_of(tmp / "b.log")
            return {"m-a", "m-b"} <= stream.members()

        wait_for(both, 120, "both members to join")
        capture = launch(
            ns_a,
            [
                "capture",
                "replay",
                str(recording),
                "--rate",
                "6",
                "--loop",
                "--connect",
                hub,
                "--listen",
                listen_a,
            ],
            tmp / "capture.log",
        )
        procs.append(capture)
        wait_for(
            lambda: len(stream.shard("m-a")) >= 4 and len(stream.shard("m-b")) >= 4,
            120,
            f"both members to process frames:\n{log_of(tmp / 'b.log')}",
        )
        wait_for(lambda: len(stream.dets()) >= 10, 60, "the sequenced stream")
        check_stream(stream.dets())
        assert set(stream.shard("m-a")).isdisjoint(stream.shard("m-b")), "frames are partitioned"

        if restart_b:
            # A follower leaves cleanly: the leader takes its share over.
            workers = workers_of(b)
            last = stream.dets()[-1]["seq"]
            assert stop(b, signal.SIGTERM) == 0, log_of(tmp / "b.log")
            wait_for(lambda: gone(workers), 10, "m-b's workers to exit")
            wait_for(lambda: stream.members() == {"m-a"}, 10, "m-b's token to go")
            # m-b had the odd frames (members sorted: m-a, m-b; seq % 2).
            check_taken_over(stream, last, "m-a", "m-b", parity=1)
            b = member(ns_b, model, "m-b", hub, listen_b, tmp / "b2.log")
            procs.append(b)
            wait_for(lambda: "m-b" in stream.members(), 120, "m-b to join again")
            n_b = len(stream.shard("m-b"))
            wait_for(lambda: len(stream.shard("m-b")) >= n_b + 3, 60, "m-b to process again")

        # The leader (lowest id) dies: m-b takes over its share and the sequencing.
        workers = workers_of(a)
        last = stream.dets()[-1]["seq"]
        a.send_signal(signal.SIGKILL)
        a.wait(timeout=10)
        wait_for(lambda: gone(workers), RESULT_TIMEOUT_S + 5, "m-a's workers to exit (no orphans)")
        wait_for(lambda: "m-a" not in stream.members(), ZENOH_LEASE_S + 5, "m-a's token to go")
        check_taken_over(stream, last, "m-b", "m-a", parity=0)
        b_log = tmp / ("b2.log" if restart_b else "b.log")
        assert "event=cluster_sequencer member=m-b" in b_log.read_text(), log_of(b_log)

        workers = workers_of(b)
        assert stop(capture, signal.SIGINT) == 0, log_of(tmp / "capture.log")
        assert stop(b, signal.SIGTERM) == 0, log_of(b_log)
        wait_for(lambda: gone(workers), 10, "m-b's workers to exit")
        text = b_log.read_text()
        taken = [int(x.split("=")[1]) for x in text.split() if x.startswith("taken_over=")]
        assert "event=cluster_takeover member=m-b" in text and taken, log_of(b_log)
    finally:
        for p in reversed(procs):
            stop_child(p, signals=(signal.SIGTERM,), timeout_s=15, kill_timeout_s=None)


def test_two_members_on_loopback_one_ordered_stream_takeover_and_failover(
    room_model: Path, room_recording: Path, tmp_path: Path
) -> None:
    hub = f"tcp/127.0.0.1:{free_port()}"
    run_scenario(
        room_model,
        room_recording,
        tmp_path,
        ns_a=[],
        ns_b=[],
        hub=hub,
        listen_a="tcp/127.0.0.1:0",
        listen_b="tcp/127.0.0.1:0",
        restart_b=True,
    )


@contextlib.contextmanager
def two_hosts() -> Iterator[tuple[str, str, str, str]]:
    """Network namespaces ``…a`` and ``…b`` joined by a veth pair (10.213.x.1 and .2)."""
    from wheelchair_perception.bench.cluster import NetnsError, network_namespaces

    if os.geteuid() != 0:
        pytest.skip("network namespaces need root (ip netns add)")
    with contextlib.ExitStack() as stack:
        try:
            built = stack.enter_context(
                network_namespaces(f"wcp{os.getpid() % 100000}", subnet=213)
            )
        except NetnsError as exc:
            pytest.skip(f"cannot build the two hosts: {exc}")
        yield built


def test_two_hosts_in_network_namespaces(
    room_model: Path, room_recording: Path, tmp_path: Path
) -> None:
    with two_hosts() as (ns_a, ns_b, addr_a, addr_b):
        run_scenario(
            room_model,
            room_recording,
            tmp_path,
            ns_a=["ip", "netns", "exec", ns_a],
            ns_b=["ip", "netns", "exec", ns_b],
            hub=f"tcp/{addr_a}:7447",
            listen_a=f"tcp/{addr_a}:0",
            listen_b=f"tcp/{addr_b}:0",
            restart_b=False,
        )
    listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    assert ns_a not in listed and ns_b not in listed, "namespaces cleaned up"


def _bench(model: Path, recording: Path, out: Path, *extra: str) -> dict[str, Any]:
    from wheelchair_perception.bench.cluster import main

    args = ["--out", str(out), "--model", str(model), "--recording", str(recording)]
    assert main([*args, "--log-level", "WARNING", *extra]) == 0
    r: dict[str, Any] = json.loads((out / "cluster.json").read_text())
    one, two = r["runs"]
    assert one["members"] == 1 and two["members"] == 2
    assert one["ordered"] and two["ordered"]
    assert one["fps_out"] > 0 and set(one["per_member_fps"]) == {"m-a"}
    assert set(two["per_member_fps"]) == {"m-a", "m-b"}
    assert all(v > 0 for v in two["per_member_fps"].values()), two
    assert "taskset" in r["note"] and r["machine"]["load_before"]
    return r


def test_bench_cluster_quick(room_model: Path, room_recording: Path, tmp_path: Path) -> None:
    # A smoke run of the benchmark: every result a member answers in time (result_timeout_s)
    # is published. With the benchmark's max_age_ms of 1000, members pinned to one core each
    # beside other work published nothing in the 3 s window (load average 10: every result
    # older than 1 s, so not published).
    max_age_ms = str(RESULT_TIMEOUT_S * 1e3)
    quick = ("--quick", "--max-age-ms", max_age_ms)
    raw = _bench(room_model, room_recording, tmp_path / "raw", *quick)
    lan = _bench(room_model, room_recording, tmp_path / "lan", *quick, "--encoding", "lan")
    # Loopback: the bench sees the camera stream. LAN frames (png + JPEG) are a fraction of raw.
    cam_raw, cam_lan = raw["runs"][0]["camera"], lan["runs"][0]["camera"]
    assert cam_raw["bytes_per_frame"] > 1.4e6 and lan["encoding"] == "lan"
    assert cam_lan["bytes_per_frame"] < cam_raw["bytes_per_frame"] / 4


@pytest.mark.slow
def test_bench_cluster_full_on_two_namespaces(
    room_model: Path, room_recording: Path, tmp_path: Path
) -> None:
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root (ip netns add)")
    r = _bench(room_model, room_recording, tmp_path / "bench", "--netns", "--duration", "30")
    assert r["transport"].startswith("veth")
