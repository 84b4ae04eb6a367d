"""plumbing.children: stopping real child processes (Popen and multiprocessing).

No test bounds how long a step takes: each waits on the configured timeouts (which a loaded
machine only makes later), and the only time figure asserted is a lower one (a child that
ignores the signal is given ``timeout_s`` before it is killed).
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import select
import signal
import subprocess
import sys
import threading
import time
from typing import Any

import pytest
from wheelchair_perception.plumbing.children import (
    PERCEPTION_MODULE,
    install_stop_handlers,
    perception_argv,
    stop_child,
    stop_children,
    unbuffered_env,
)

READY_TIMEOUT_S = 120.0  # a guard against a hung test, not an expectation

# Each child says "ready" once its handlers are in place, so a signal never lands during its
# interpreter's start-up (where the default action would end it instead of the handler).
EXITS_ON_SIGINT = """
import signal, sys, time
signal.signal(signal.SIGINT, lambda *_: sys.exit(0))
print("ready", flush=True)
while True:
    time.sleep(0.05)
"""
IGNORES_SIGTERM = """
import signal, time
signal.signal(signal.SIGTERM, signal.SIG_IGN)
signal.signal(signal.SIGINT, signal.SIG_IGN)
print("ready", flush=True)
while True:
    time.sleep(0.05)
"""
TELLS_SIGINT = """
import signal, sys, time
def _got(*_):
    print(time.monotonic(), flush=True)
    sys.exit(0)
signal.signal(signal.SIGINT, _got)
print("ready", flush=True)
while True:
    time.sleep(0.05)
"""
STOPS_ON_HANDLERS = """
import sys, threading
from wheelchair_perception.plumbing.children import install_stop_handlers
stop = threading.Event()
install_stop_handlers(stop)
print("ready", flush=True)
stop.wait()
sys.exit(7)
"""


def _python(code: str) -> subprocess.Popen[bytes]:
    """A Python child running ``code``, started and ready (it printed its line)."""
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE)
    assert proc.stdout is not None
    ready, _, _ = select.select([proc.stdout], [], [], READY_TIMEOUT_S)
    assert ready and proc.stdout.readline() == b"ready\n", "the child did not start"
    return proc


@pytest.fixture
def reap() -> Any:
    """Kill whatever a test leaves running (so a failing test leaves no child behind)."""
    procs: list[Any] = []
    yield procs.append
    for p in procs:
        if isinstance(p, subprocess.Popen):
            if p.poll() is None:
                p.kill()
                p.wait()
        elif p.pid is not None and p.is_alive():
            p.kill()
            p.join()


def test_a_child_that_exits_on_sigint_stops_with_its_own_code(reap: Any) -> None:
    proc = _python(EXITS_ON_SIGINT)
    reap(proc)
    assert stop_child(proc, signals=(signal.SIGINT,), timeout_s=60.0) == 0


def test_a_child_ignoring_sigterm_is_killed_after_the_timeout(
    reap: Any, caplog: pytest.LogCaptureFixture
) -> None:
    proc = _python(IGNORES_SIGTERM)
    reap(proc)
    t0 = time.monotonic()
    with caplog.at_level(logging.WARNING, logger="wheelchair_perception.plumbing.children"):
        code = stop_child(proc, signals=(signal.SIGTERM,), timeout_s=0.5, kill_timeout_s=60.0)
    assert code == -signal.SIGKILL
    assert time.monotonic() - t0 >= 0.5  # it was given its timeout first
    assert f"event=child_kill pid={proc.pid} signals=SIGTERM" in caplog.text


def test_each_signal_gets_its_wait_before_the_next(reap: Any) -> None:
    proc = _python(IGNORES_SIGTERM)
    reap(proc)
    t0 = time.monotonic()
    code = stop_child(
        proc, signals=(signal.SIGINT, signal.SIGTERM), timeout_s=0.3, kill_timeout_s=60.0
    )
    assert code == -signal.SIGKILL
    assert time.monotonic() - t0 >= 0.6


def test_without_kill_a_stubborn_child_is_left_running(reap: Any) -> None:
    proc = _python(IGNORES_SIGTERM)
    reap(proc)
    assert stop_child(proc, signals=(signal.SIGTERM,), timeout_s=0.2, kill=False) is None
    assert proc.poll() is None


def test_an_already_dead_child_is_only_reaped() -> None:
    proc = subprocess.Popen([sys.executable, "-c", "raise SystemExit(3)"])
    proc.wait()
    assert stop_child(proc, signals=(signal.SIGINT,), timeout_s=0.1) == 3
    # Not reaped yet by the caller: stop_child reaps it (no zombie left).
    proc2 = subprocess.Popen([sys.executable, "-c", "raise SystemExit(4)"])
    os.waitid(os.P_PID, proc2.pid, os.WEXITED | os.WNOWAIT)  # it has exited, still a zombie
    assert stop_child(proc2, timeout_s=60.0) == 4
    assert proc2.returncode == 4


def test_the_child_side_handlers_turn_sigterm_and_sigint_into_a_clean_stop(reap: Any) -> None:
    for sig in (signal.SIGTERM, signal.SIGINT):
        proc = _python(STOPS_ON_HANDLERS)
        reap(proc)
        assert stop_child(proc, signals=(sig,), timeout_s=60.0) == 7


def test_stop_children_signals_all_before_waiting(reap: Any) -> None:
    stubborn = _python(IGNORES_SIGTERM)
    polite = _python(TELLS_SIGINT)
    reap(stubborn)
    reap(polite)
    wait_s = 3.0
    t0 = time.monotonic()
    codes = stop_children(
        [stubborn, polite], signals=(signal.SIGINT,), timeout_s=wait_s, kill_timeout_s=60.0
    )
    assert codes == [-signal.SIGKILL, 0]
    assert polite.stdout is not None
    got = float(polite.stdout.readline())  # its CLOCK_MONOTONIC (shared by all processes)
    # Its SIGINT went out before the stubborn child's wait of wait_s, not after it (the margin
    # is that wait: how late a loaded machine may deliver and handle a signal).
    assert got - t0 < wait_s


# -- multiprocessing children (spawned: these functions are imported by the child) ------------


def _wait_for_event(stop: Any, code: int) -> None:
    stop.wait()
    sys.exit(code)


def _ignore_term(ready: Any) -> None:
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    ready.set()
    while True:
        time.sleep(0.05)


def test_a_multiprocessing_child_asked_by_an_event_is_waited_for() -> None:
    ctx = mp.get_context("spawn")
    stop = ctx.Event()
    proc = ctx.Process(target=_wait_for_event, args=(stop, 5), daemon=True)
    proc.start()
    stop.set()
    assert stop_child(proc, signals=(), timeout_s=READY_TIMEOUT_S) == 5


def test_a_multiprocessing_child_ignoring_sigterm_is_killed(reap: Any) -> None:
    ctx = mp.get_context("spawn")
    ready = ctx.Event()
    proc = ctx.Process(target=_ignore_term, args=(ready,), daemon=True)
    proc.start()
    reap(proc)
    assert ready.wait(READY_TIMEOUT_S)
    code = stop_child(proc, signals=(signal.SIGTERM,), timeout_s=0.3, kill_timeout_s=60.0)
    assert code == -signal.SIGKILL
    assert not proc.is_alive()


def test_a_multiprocessing_child_never_started_is_left_alone() -> None:
    proc = mp.get_context("spawn").Process(target=_wait_for_event, args=(None, 0))
    assert stop_child(proc, timeout_s=0.1) is None
    assert stop_children([proc], timeout_s=0.1) == [None]


def test_a_dead_multiprocessing_child_gives_its_exit_code() -> None:
    ctx = mp.get_context("spawn")
    stop = ctx.Event()
    stop.set()
    proc = ctx.Process(target=_wait_for_event, args=(stop, 2), daemon=True)
    proc.start()
    proc.join(READY_TIMEOUT_S)
    assert stop_child(proc, signals=(signal.SIGINT,), timeout_s=0.1) == 2


def test_install_stop_handlers_sets_the_event_in_this_process() -> None:
    stop = threading.Event()
    old = signal.getsignal(signal.SIGUSR1)
    try:
        install_stop_handlers(stop, signals=(signal.SIGUSR1,))
        os.kill(os.getpid(), signal.SIGUSR1)
        assert stop.wait(READY_TIMEOUT_S)
    finally:
        signal.signal(signal.SIGUSR1, old)


def test_perception_argv_and_env() -> None:
    assert perception_argv("serve", "--help") == [
        sys.executable,
        "-m",
        PERCEPTION_MODULE,
        "serve",
        "--help",
    ]
    env = unbuffered_env({"X_TEST": "1"})
    assert env["PYTHONUNBUFFERED"] == "1" and env["X_TEST"] == "1"
    assert env["PATH"] == os.environ["PATH"]
    r = subprocess.run(perception_argv("--help"), capture_output=True, timeout=READY_TIMEOUT_S)
    assert r.returncode == 0 and b"serve" in r.stdout
