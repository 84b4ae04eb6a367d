"""Link cut between hosts: capture, service and controller in three network namespaces."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.helpers import REPO, stop, wait_for
from tests.reliability.soak import frames_published

CUT_S = 5.0
# 2 s: shorter than the cut, so the sessions really close and must be opened again. Zenoh's
# default, 10 s, outlives the cut: the sessions stay up and TCP delivers what it had queued.
LEASES_MS = [2000, pytest.param(10000, marks=pytest.mark.slow)]
RATE_HZ = 10.0
SUBNET = "10.77.0"  # only inside this test's own namespaces
ADDR = {"cap": f"{SUBNET}.1", "svc": f"{SUBNET}.2", "sub": f"{SUBNET}.3"}
PORT = 7447


def _netns_unavailable() -> str | None:
    if sys.platform != "linux":
        return "network namespaces are Linux-only"
    if os.geteuid() != 0:
        return "creating network namespaces needs root"
    if shutil.which("ip") is None:
        return "the ip command (iproute2) is not installed"
    probe = f"wcprobe{os.getpid() % 100000}"
    try:
        subprocess.run(["ip", "netns", "add", probe], check=True, capture_output=True, timeout=10)
    except (subprocess.SubprocessError, OSError) as exc:
        return f"ip netns add failed: {exc}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True, timeout=10)
    return None


_WHY = _netns_unavailable()
pytestmark = pytest.mark.skipif(_WHY is not None, reason=_WHY or "")


def ip(*args: str) -> None:
    """Run ``ip ARGS`` (bounded in time), failing loudly."""
    proc = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10)
    if proc.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {proc.stderr.strip()}")


class Lab:
    """Four namespaces: a bridge in ``hub`` and three hosts on veth pairs (cap, svc, sub)."""

    def __init__(self) -> None:
        tag = f"{os.getpid() % 100000}"
        self.ns = {h: f"wc{tag}{h}" for h in ("hub", "cap", "svc", "sub")}
        self.port = {h: f"p{tag}{h}" for h in ADDR}  # bridge-side ends, in hub
        self.created: list[str] = []

    def __enter__(self) -> Lab:
        try:
            for name in self.ns.values():
                ip("netns", "add", name)
                self.created.append(name)
                ip("-n", name, "link", "set", "lo", "up")
            hub = self.ns["hub"]
            ip("-n", hub, "link", "add", "br0", "type", "bridge")
            ip("-n", hub, "link", "set", "br0", "up")
            for host, addr in ADDR.items():
                ns, port = self.ns[host], self.port[host]
                ip(
                    "-n",
                    hub,
                    "link",
                    "add",
                    port,
                    "type",
                    "veth",
                    "peer",
                    "name",
                    "eth0",
                    "netns",
                    ns,
                )
                ip("-n", hub, "link", "set", port, "master", "br0")
                ip("-n", hub, "link", "set", port, "up")
                ip("-n", ns, "addr", "add", f"{addr}/24", "dev", "eth0")
                ip("-n", ns, "link", "set", "eth0", "up")
        except Exception:
            self.__exit__()
            raise
        return self

    def __exit__(self, *_: Any) -> None:
        for name in reversed(self.created):
            subprocess.run(["ip", "netns", "del", name], capture_output=True, timeout=10)
        self.created = []

    def link(self, host: str, up: bool) -> None:
        """Bring the bridge port of ``host`` up or down (its cable plugged or pulled)."""
        ip("-n", self.ns["hub"], "link", "set", self.port[host], "up" if up else "down")

    def run(
        self, host: str, *argv: str, log: Path, env: dict[str, str] | None = None
    ) -> subprocess.Popen[bytes]:
        """Start ``argv`` inside ``host``'s namespace."""
        with open(log, "wb") as out:
            return subprocess.Popen(
                ["ip", "netns", "exec", self.ns[host], *argv],
                cwd=REPO,
                stdout=out,
                stderr=subprocess.STDOUT,
                env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})},
                start_new_session=True,
            )  # its own group: the service and its workers


def _config(path: Path, *, listen: list[str], connect: list[str], lease_ms: int) -> Path:
    path.write_text(
        json.dumps(
            {
                "mode": "peer",
                "listen": {"endpoints": listen},
                "connect": {
                    "endpoints": connect,
                    "timeout_ms": 10000,
                    "exit_on_failure": True,
                    "retry": {
                        "period_init_ms": 250,
                        "period_max_ms": 1000,
                        "period_increase_factor": 2,
                    },
                },
                "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
                "transport": {
                    "link": {"tx": {"lease": lease_ms, "keep_alive": 4}},
                    "shared_memory": {"enabled": False},
                },  # separate hosts: no SHM
            }
        )
    )
    return path


def _events(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        with contextlib.suppress(json.JSONDecodeError):  # a line being written
            out.append(json.loads(line))
    return out


@pytest.fixture()
def lab() -> Iterator[Lab]:
    with Lab() as lab:
        yield lab


@pytest.mark.timeout(240)
@pytest.mark.parametrize("lease_ms", LEASES_MS)
def test_link_cut_and_restore(
    lab: Lab, room_model: Path, room_recording: Path, tmp_path: Path, lease_ms: int
) -> None:
    svc_ep = f"tcp/{ADDR['svc']}:{PORT}"
    py = [sys.executable, "-m", "wheelchair_perception.cli"]
    procs: dict[str, subprocess.Popen[bytes]] = {}
    logs = {n: tmp_path / f"{n}.log" for n in ("serve", "capture", "probe", "controller")}
    probe_out = tmp_path / "probe.jsonl"
    try:
        procs["serve"] = lab.run(
            "svc",
            *py,
            "serve",
            "--model",
            str(room_model),
            "--workers",
            "1",
            "--max-age-ms",
            "1000",
            "--zenoh-config",
            str(_config(tmp_path / "svc.json5", listen=[svc_ep], connect=[], lease_ms=lease_ms)),
            log=logs["serve"],
        )
        wait_for(
            lambda: (
                procs["serve"].poll() is None and "event=worker_ready" in logs["serve"].read_text()
            ),
            120,
            "the service in its namespace",
        )
        probe_ep = "tcp/127.0.0.1:7448"
        procs["probe"] = lab.run(
            "sub",
            sys.executable,
            "-m",
            "tests.reliability.netns_probe",
            "--zenoh-config",
            str(
                _config(
                    tmp_path / "probe.json5", listen=[probe_ep], connect=[svc_ep], lease_ms=lease_ms
                )
            ),
            "--out",
            str(probe_out),
            "--joystick-v",
            "0.3",
            log=logs["probe"],
        )
        procs["controller"] = lab.run(
            "sub",
            *py,
            "controller",
            "--no-depth",
            "--zenoh-config",
            str(
                _config(
                    tmp_path / "ctl.json5", listen=[], connect=[svc_ep, probe_ep], lease_ms=lease_ms
                )
            ),
            log=logs["controller"],
        )
        procs["capture"] = lab.run(
            "cap",
            *py,
            "capture",
            "replay",
            str(room_recording),
            "--rate",
            str(RATE_HZ),
            "--loop",
            "--zenoh-config",
            str(_config(tmp_path / "cap.json5", listen=[], connect=[svc_ep], lease_ms=lease_ms)),
            log=logs["capture"],
            env={"RUST_LOG": "zenoh::net::runtime=info,zenoh_transport=info"}
            if os.environ.get("LINK_CUT_ZENOH_LOG")
            else None,
        )

        def seen(kind: str, after: float, **match: Any) -> list[dict[str, Any]]:
            return [
                e
                for e in _events(probe_out)
                if e["kind"] == kind
                and e["t"] > after
                and all(e.get(k) == v for k, v in match.items())
            ]

        def alive() -> bool:
            for name, p in procs.items():
                assert p.poll() is None, f"{name} exited: {logs[name].read_text()[-2000:]}"
            return True

        t_start = time.time()
        wait_for(
            lambda: alive() and len(seen("detections", t_start)) >= 5,
            90,
            "detections across the namespaces",
        )
        wait_for(
            lambda: alive() and any(e["v"] > 0 for e in seen("cmd_vel", t_start)),
            30,
            "the controller to drive on fresh detections",
        )
        time.sleep(2.0)

        frames_before = max(
            e["frames_in"] for e in seen("metrics", t_start, component="perception")
        )
        t_cut = time.time()
        lab.link("svc", up=False)
        time.sleep(CUT_S)
        t_restore = time.time()
        lab.link("svc", up=True)
        wait_for(
            lambda: alive() and bool(seen("detections", t_restore)),
            60,
            "detections after the link is restored",
            step_s=0.05,
        )
        first_det = seen("detections", t_restore)[0]
        wait_for(
            lambda: alive() and any(e["v"] > 0 for e in seen("cmd_vel", t_restore)),
            30,
            "the controller to drive again",
        )
        first_drive = next(e for e in seen("cmd_vel", t_restore) if e["v"] > 0)
        time.sleep(2.0)
        assert stop(procs.pop("capture"), signal.SIGINT) == 0
        sent = frames_published(logs["capture"])
        time.sleep(2.0)  # the service's last metrics
        events = _events(probe_out)
        svc_metrics = [
            e for e in events if e["kind"] == "metrics" and e["component"] == "perception"
        ]
        frames_in = svc_metrics[-1]["frames_in"]
        before = [e for e in svc_metrics if e["t"] < t_cut]
        after = [e for e in svc_metrics if e["t"] > t_restore]
        # During the cut the controller has no fresh detections: it must stop, not coast.
        from wheelchair_perception.clients.controller.config import ControllerConfig

        timeout_s = ControllerConfig().detections_timeout_s + 0.2
        during = [
            e for e in events if e["kind"] == "cmd_vel" and t_cut + timeout_s < e["t"] < t_restore
        ]
        moving = [e for e in during if e["v"] != 0 or e["omega"] != 0]
        in_cut = [e for e in svc_metrics if t_cut < e["t"] < t_restore]
        # The probe's view of its peers (the service and the controller): the service's
        # session closes during the cut (lease expiry) and is opened again after it.
        peers = [e for e in events if e["kind"] == "peers"]
        n_full = max(len(e["zids"]) for e in peers if e["t"] < t_cut)
        lost = [e for e in peers if t_cut < e["t"] and len(e["zids"]) < n_full]
        back = [e for e in peers if lost and e["t"] > lost[0]["t"] and len(e["zids"]) == n_full]
        figures = {
            "cut_s": CUT_S,
            "lease_ms": lease_ms,
            "rate_hz": RATE_HZ,
            "frames_published": sent,
            "frames_in_service": frames_in,
            "frames_lost": sent - frames_in,
            "frames_in_before_cut": frames_before,
            "first_detection_after_restore_s": round(first_det["t"] - t_restore, 2),
            "first_service_metrics_after_restore_s": round(after[0]["t"] - t_restore, 2),
            "service_frames_in_last_before_cut": before[-1]["frames_in"],
            "service_frames_in_first_after_restore": after[0]["frames_in"],
            "controller_drives_again_after_s": round(first_drive["t"] - t_restore, 2),
            "probe_session_to_service_closed_after_cut_s": round(lost[0]["t"] - t_cut, 2)
            if lost
            else None,
            "probe_session_to_service_reopened_after_restore_s": round(back[0]["t"] - t_restore, 2)
            if back
            else None,
            "cmd_vel_during_cut": len(during),
            "moving_during_cut": len(moving),
            "service_metrics_seen_during_cut": len(in_cut),
            "bad_messages": sum(e["kind"] == "bad" for e in events),
        }
        print("\nlink-cut: " + json.dumps(figures))
        out_dir = REPO / "out" / "reliability"
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / f"link_cut_lease{lease_ms}.json").write_text(json.dumps(figures, indent=1))
        assert not moving, f"the chair moved on stale detections: {moving[:3]}"
        if lease_ms < CUT_S * 1000:
            assert lost and back, f"the session did not close and reopen: {peers}"
        else:
            assert not lost, f"the session closed within its lease: {peers}"
        assert figures["bad_messages"] == 0
        assert sent > frames_in > frames_before, figures
        # About CUT_S x RATE_HZ frames are lost (those published while the link was down).
        assert figures["frames_lost"] >= 0.5 * CUT_S * RATE_HZ, figures
        assert figures["first_detection_after_restore_s"] < 15, figures
    finally:
        for name, p in procs.items():
            if p.poll() is None:
                p.send_signal(signal.SIGINT if name != "serve" else signal.SIGTERM)
        for p in procs.values():
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)  # the group this test started
                p.wait()
