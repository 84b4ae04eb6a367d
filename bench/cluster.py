"""``perception bench cluster``: processed frames per second with one and with two members."""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from wheelchair_perception.plumbing.children import perception_argv, stop_child, unbuffered_env
from wheelchair_perception.plumbing.liveliness import apply_liveliness
from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.detections import DetectionSet
from wheelchair_perception.schemas.wire import decode

log = logging.getLogger(__name__)

NOTE = (
    "each host is pinned to one core with taskset (host A: core 0, the capture and member m-a; "
    "host B: core 1, member m-b), so two hosts on this 2-core machine stand in for two machines; "
    "the capture shares host A's core in both runs"
)


@dataclass
class Host:
    """Where a process runs: a network namespace (or none) and one CPU core."""

    name: str
    core: int
    address: str = "127.0.0.1"
    netns: str | None = None

    def prefix(self) -> list[str]:
        ns = ["ip", "netns", "exec", self.netns] if self.netns else []
        return [*ns, "taskset", "-c", str(self.core)]


class NetnsError(RuntimeError):
    """The two network namespaces could not be built (names the command and its error)."""


@contextlib.contextmanager
def network_namespaces(tag: str, subnet: int = 214) -> Iterator[tuple[str, str, str, str]]:
    """Two namespaces joined by a veth pair: ``(ns_a, ns_b, addr_a, addr_b)``; removed after.

    Addresses are ``10.<subnet>.x.1`` and ``.2``. A failing step raises NetnsError, after
    whatever was built is removed.
    """
    ns_a, ns_b = f"{tag}a", f"{tag}b"
    x = os.getpid() % 250 + 1
    addr_a, addr_b = f"10.{subnet}.{x}.1", f"10.{subnet}.{x}.2"
    steps = [
        ["ip", "netns", "add", ns_a],
        ["ip", "netns", "add", ns_b],
        ["ip", "link", "add", f"{tag}va", "type", "veth", "peer", "name", f"{tag}vb"],
        ["ip", "link", "set", f"{tag}va", "netns", ns_a],
        ["ip", "link", "set", f"{tag}vb", "netns", ns_b],
        ["ip", "-n", ns_a, "addr", "add", f"{addr_a}/24", "dev", f"{tag}va"],
        ["ip", "-n", ns_b, "addr", "add", f"{addr_b}/24", "dev", f"{tag}vb"],
        ["ip", "-n", ns_a, "link", "set", f"{tag}va", "up"],
        ["ip", "-n", ns_b, "link", "set", f"{tag}vb", "up"],
        ["ip", "-n", ns_a, "link", "set", "lo", "up"],
        ["ip", "-n", ns_b, "link", "set", "lo", "up"],
    ]
    try:
        for cmd in steps:
            r = subprocess.run(cmd, capture_output=True, text=True)
            if r.returncode != 0:
                raise NetnsError(f"{' '.join(cmd)}: {r.stderr.strip()}")
        yield ns_a, ns_b, addr_a, addr_b
    finally:
        for ns in (ns_a, ns_b):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)


@dataclass
class Tally:
    """What the benchmark's subscriber saw."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    sets: list[tuple[int, float]] = field(default_factory=list)  # (seq, latency ms)
    shards: Counter[str] = field(default_factory=Counter)
    members: set[str] = field(default_factory=set)
    camera_bytes: int = 0  # RgbdFrame payload bytes seen (loopback runs)
    camera_frames: int = 0


def member_args(name: str, model: Path, max_age_ms: float, hub: str, listen: str) -> list[str]:
    """``perception serve`` arguments of one cluster member with one worker."""
    return [
        "serve",
        "--cluster",
        "--member-id",
        name,
        "--model",
        str(model),
        "--workers",
        "1",
        "--max-age-ms",
        str(max_age_ms),
        "--connect",
        hub,
        "--listen",
        listen,
    ]


def _cpu_seconds(pid: int) -> float:
    import psutil

    total = 0.0
    try:
        procs = [psutil.Process(pid), *psutil.Process(pid).children(recursive=True)]
    except psutil.NoSuchProcess:
        return 0.0
    for p in procs:
        with contextlib.suppress(psutil.Error):
            t = p.cpu_times()
            total += t.user + t.system
    return total


def run_members(
    model: Path,
    recording: Path,
    hosts: list[Host],
    *,
    duration_s: float,
    warmup_s: float,
    rate_hz: float | None,
    workdir: Path,
    max_age_ms: float = 1000.0,
    encoding: str = "raw",
) -> dict[str, Any]:
    """Capture + one member per host; this process subscribes on host A's side.

    ``encoding``: the capture's ``--encoding`` (raw, or lan: png depth + JPEG colour).
    """
    import zenoh
    from wheelchair_perception.plumbing.bus import close_session, zenoh_config

    from .demo import free_port

    port = free_port() if hosts[0].netns is None else 7447
    hub = f"tcp/{hosts[0].address}:{port}"
    tally = Tally()

    def on_set(sample: Any) -> None:
        ds = decode(bytes(sample.payload.to_bytes()), DetectionSet)
        with tally.lock:
            tally.sets.append((ds.seq, (time.time_ns() - ds.stamp_ns) / 1e6))

    def on_shard(sample: Any) -> None:
        with tally.lock:
            tally.shards[str(sample.key_expr).rsplit("/", 1)[-1]] += 1

    def on_member(sample: Any) -> None:
        with tally.lock:
            apply_liveliness(tally.members, sample)

    def on_frame(sample: Any) -> None:
        with tally.lock:
            tally.camera_bytes += len(sample.payload)
            tally.camera_frames += 1

    procs: list[subprocess.Popen[bytes]] = []
    env = unbuffered_env()

    def start(host: Host, args: list[str], name: str) -> subprocess.Popen[bytes]:
        out = open(workdir / f"{name}.log", "wb")  # noqa: SIM115 - owned by the child
        p = subprocess.Popen(
            [*host.prefix(), *perception_argv(*args)], env=env, stdout=out, stderr=out
        )
        procs.append(p)
        return p

    # The subscriber listens on host A's address; with namespaces it runs inside ns A.
    session = None
    sub_proc = None
    if hosts[0].netns is None:
        session = zenoh.open(zenoh_config(listen=[hub]))
        subs = [
            session.declare_subscriber(keys.detections(), on_set),
            session.declare_subscriber(keys.shard(), on_shard),
            session.liveliness().declare_subscriber(keys.member(), on_member, history=True),
            session.declare_subscriber(keys.camera_rgbd(), on_frame),
        ]
    else:
        stream = workdir / "stream.jsonl"
        sub_proc = subprocess.Popen(
            [
                *hosts[0].prefix(),
                sys.executable,
                "-m",
                f"{__package__}.cluster_subscriber",
                hub,
                str(stream),
            ],
            env=env,
        )
        procs.append(sub_proc)
    try:
        members = []
        for i, host in enumerate(hosts):
            name = f"m-{chr(ord('a') + i)}"
            members.append(
                start(
                    host,
                    [
                        *member_args(name, model, max_age_ms, hub, f"tcp/{host.address}:0"),
                        "--log-level",
                        "WARNING",
                    ],
                    name,
                )
            )
        want = {f"m-{chr(ord('a') + i)}" for i in range(len(hosts))}
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline:
            if sub_proc is not None:
                _read_stream(workdir / "stream.jsonl", tally)
            with tally.lock:
                if want <= tally.members:
                    break
            if any(p.poll() is not None for p in members):
                raise RuntimeError(f"a member exited; see {workdir}")
            time.sleep(0.2)
        else:
            raise RuntimeError(f"members did not join; see {workdir}")
        rate = ["--rate", str(rate_hz)] if rate_hz else ["--fast"]
        capture = start(
            hosts[0],
            [
                "capture",
                "replay",
                str(recording),
                *rate,
                "--loop",
                "--encoding",
                encoding,
                "--connect",
                hub,
                "--listen",
                f"tcp/{hosts[0].address}:0",
                "--log-level",
                "WARNING",
            ],
            "capture",
        )
        time.sleep(warmup_s)
        if sub_proc is not None:
            _read_stream(workdir / "stream.jsonl", tally)
        with tally.lock:
            n0, shards0 = len(tally.sets), Counter(tally.shards)
            bytes0, frames0 = tally.camera_bytes, tally.camera_frames
        cpu0 = {p.pid: _cpu_seconds(p.pid) for p in [*members, capture]}
        t0 = time.monotonic()
        time.sleep(duration_s)
        elapsed = time.monotonic() - t0
        cpu = {pid: (_cpu_seconds(pid) - c) / elapsed * 100 for pid, c in cpu0.items()}
        if sub_proc is not None:
            _read_stream(workdir / "stream.jsonl", tally)
        with tally.lock:
            window = tally.sets[n0:]
            shards = tally.shards - shards0
            wire = (tally.camera_bytes - bytes0, tally.camera_frames - frames0)
    finally:
        for p in reversed(procs):
            sig = signal.SIGINT if p is not sub_proc else signal.SIGTERM
            stop_child(p, signals=(sig,), timeout_s=20, kill_timeout_s=None)
        if session is not None:
            close_session(session, subs)
    seqs = [s for s, _ in window]
    lat = np.asarray([x for _, x in window] or [np.nan])
    return {
        "members": len(hosts),
        "hosts": [{"name": h.name, "core": h.core, "netns": h.netns} for h in hosts],
        "duration_s": elapsed,
        "fps_out": len(window) / elapsed,
        "per_member_fps": {m: n / elapsed for m, n in sorted(shards.items())},
        "ordered": seqs == sorted(seqs) and len(set(seqs)) == len(seqs),
        "seq_span": (seqs[-1] - seqs[0] + 1) if seqs else 0,
        "latency_ms": {
            "p50": float(np.nanpercentile(lat, 50)),
            "p95": float(np.nanpercentile(lat, 95)),
        },
        "cpu_percent": {
            **{f"m-{chr(ord('a') + i)}": cpu[p.pid] for i, p in enumerate(members)},
            "capture": cpu[capture.pid],
        },
        "encoding": encoding,
        # The camera stream as this subscriber saw it (loopback runs only), and what it would
        # be at 30 Hz: every member receives every frame.
        "camera": None
        if session is None or not wire[1]
        else {
            "fps": wire[1] / elapsed,
            "mb_s": wire[0] / elapsed / 1e6,
            "bytes_per_frame": wire[0] / wire[1],
            "mb_s_at_30hz": wire[0] / wire[1] * 30 / 1e6,
        },
    }


def _read_stream(path: Path, tally: Tally) -> None:
    """Rebuild the tally from the namespace subscriber's file (it only grows)."""
    if not path.exists():
        return
    sets: list[tuple[int, float]] = []
    shards: Counter[str] = Counter()
    live: set[str] = set()
    for line in path.read_text().splitlines():
        if not line.endswith("}"):
            continue
        r = json.loads(line)
        if r["k"] == "det":
            sets.append((r["seq"], float(r.get("latency_ms", np.nan))))
        elif r["k"] == "shard":
            shards[r["m"]] += 1
        elif r["k"] == "member":
            (live.add if r["put"] else live.discard)(r["m"])
    with tally.lock:
        tally.sets, tally.shards, tally.members = sets, shards, live


def report(r: dict[str, Any]) -> str:
    """The figures as a Markdown table."""
    lines = [
        "| members | processed fps | per member fps | p50 ms | p95 ms | CPU % per member | "
        "capture CPU % | ordered |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for x in r["runs"]:
        per = ", ".join(f"{m} {v:.2f}" for m, v in x["per_member_fps"].items())
        cpu = ", ".join(f"{m} {v:.0f}" for m, v in x["cpu_percent"].items() if m != "capture")
        lines.append(
            f"| {x['members']} | {x['fps_out']:.2f} | {per} | {x['latency_ms']['p50']:.0f} | "
            f"{x['latency_ms']['p95']:.0f} | {cpu} | {x['cpu_percent']['capture']:.0f} | "
            f"{'yes' if x['ordered'] else 'NO'} |"
        )
    cams = [x["camera"] for x in r["runs"] if x.get("camera")]
    if cams:
        c = cams[-1]
        lines += [
            "",
            f"camera stream: {c['bytes_per_frame'] / 1e3:.0f} KB a frame, {c['fps']:.1f} fps, "
            f"{c['mb_s']:.1f} MB/s ({c['mb_s_at_30hz']:.1f} MB/s at 30 Hz) to every member",
        ]
    m = r["machine"]
    lines += [
        "",
        f"two members / one member: {r['speedup']:.2f}×",
        f"offered: {r['offered']}; transport: {r['transport']}; frames: {r.get('encoding', 'raw')}",
        f"{NOTE}.",
        f"load average before: {m['load_before']}; after: {m['load_after']} ({m['cpus']} CPUs)",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Run the scale-out benchmark; writes DIR/cluster.json and prints the table."""
    from wheelchair_perception.plumbing.cliopts import CommandParser, add_log_arg
    from wheelchair_perception.plumbing.logs import setup_logging

    ap = CommandParser(prog="perception bench cluster", description=__doc__)
    ap.add_argument("--out", type=Path, required=True, help="output directory")
    ap.add_argument("--model", type=Path, help="2D model (default: the demo's)")
    ap.add_argument("--recording", type=Path, help="recording (default: the demo's room tour)")
    ap.add_argument("--duration", type=float, default=60.0, help="measured seconds per run")
    ap.add_argument("--warmup", type=float, default=8.0, help="seconds before measuring")
    ap.add_argument(
        "--rate",
        type=float,
        default=None,
        help="replay rate, Hz (default: as fast as possible)",
    )
    ap.add_argument(
        "--netns", action="store_true", help="each host in its own network namespace (root)"
    )
    ap.add_argument(
        "--encoding",
        choices=("raw", "lan"),
        default="raw",
        help="the capture's frame encoding (lan: png depth + JPEG colour)",
    )
    ap.add_argument("--quick", action="store_true", help="a bounded smoke version")
    ap.add_argument(
        "--max-age-ms",
        type=float,
        default=1000.0,
        help="the members' max_age_ms: older results are not published (default 1000)",
    )
    add_log_arg(ap, daemon=False)
    args = ap.parse_args(argv)
    setup_logging(args.log_level)
    from .demo import demo_model, demo_recording

    model = args.model or demo_model()
    recording = args.recording or demo_recording()
    duration, warmup = (3.0, 2.0) if args.quick else (args.duration, args.warmup)
    args.out.mkdir(parents=True, exist_ok=True)
    cores = sorted(os.sched_getaffinity(0))
    core_b = cores[1] if len(cores) > 1 else cores[0]
    load_before = _uptime()
    runs = []
    with contextlib.ExitStack() as stack:
        if args.netns:
            ns_a, ns_b, addr_a, addr_b = stack.enter_context(
                network_namespaces(f"wcb{os.getpid() % 100000}")
            )
            a = Host("A", cores[0], addr_a, ns_a)
            b = Host("B", core_b, addr_b, ns_b)
        else:
            a, b = Host("A", cores[0]), Host("B", core_b)
        for n, hosts in ((1, [a]), (2, [a, b])):
            print(f"{n} member(s) …", flush=True)
            work = args.out / f"members{n}"
            work.mkdir(exist_ok=True)
            runs.append(
                run_members(
                    model,
                    recording,
                    hosts,
                    duration_s=duration,
                    warmup_s=warmup,
                    rate_hz=args.rate,
                    workdir=work,
                    max_age_ms=args.max_age_ms,
                    encoding=args.encoding,
                )
            )
    results = {
        "machine": {
            "cpus": os.cpu_count(),
            "python": sys.version.split()[0],
            "load_before": load_before,
            "load_after": _uptime(),
        },
        "note": NOTE,
        "offered": f"{args.rate} Hz replay" if args.rate else "replay as fast as possible",
        "transport": "veth between two network namespaces" if args.netns else "loopback",
        "encoding": args.encoding,
        "runs": runs,
        "speedup": runs[1]["fps_out"] / runs[0]["fps_out"] if runs[0]["fps_out"] else 0.0,
    }
    (args.out / "cluster.json").write_text(json.dumps(results, indent=2))
    print(report(results))
    return 0


def _uptime() -> str:
    load = os.getloadavg()
    return ", ".join(f"{x:.2f}" for x in load)
