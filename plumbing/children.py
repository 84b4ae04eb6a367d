"""Child processes: the command line of a ``perception`` child, and stopping a child, once.

Every process that runs another (the daemon its workers and 3D helpers, the OpenNI2 driver its
device process, the benchmarks and the demo their ``perception`` commands) stops it the same
way: ask it to stop (a signal, or a closed pipe or a set event the child watches), wait a
bounded time, and kill what is still running. :func:`stop_child` is that sequence for both a
``subprocess.Popen`` and a ``multiprocessing`` process; :func:`stop_children` for several at
once. Standard library only.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import subprocess
import sys
import threading
from collections.abc import Iterable, Mapping, Sequence
from multiprocessing.process import BaseProcess
from typing import Any, TypeAlias

log = logging.getLogger(__name__)

Child: TypeAlias = "subprocess.Popen[Any] | BaseProcess"
"""A child this process started: a ``subprocess.Popen`` or a ``multiprocessing`` process."""

PERCEPTION_MODULE = "wheelchair_perception.cli"
"""The module that ``python -m`` runs as the ``perception`` command."""


def perception_argv(*args: str) -> list[str]:
    """The argv that runs ``perception ARGS…`` with this interpreter (no installed script needed).

    Args:
        args: the subcommand and its arguments.
    """
    return [sys.executable, "-m", PERCEPTION_MODULE, *args]


def unbuffered_env(extra: Mapping[str, str] | None = None) -> dict[str, str]:
    """This process's environment with ``PYTHONUNBUFFERED=1`` (a child's log lines arrive whole
    and at once, which the tests and benchmarks that read them rely on), plus ``extra``."""
    return {**os.environ, "PYTHONUNBUFFERED": "1", **(extra or {})}


def _exit_code(proc: Child) -> int | None:
    """The child's exit code, None while it runs (never blocks; reaps a Popen that ended)."""
    if isinstance(proc, subprocess.Popen):
        return proc.poll()
    return proc.exitcode


def _wait(proc: Child, timeout_s: float | None) -> int | None:
    """Wait up to ``timeout_s`` (None: without limit) for the child; its exit code or None."""
    if isinstance(proc, subprocess.Popen):
        try:
            return proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            return None
    proc.join(timeout_s)
    return proc.exitcode


def _send(proc: Child, sig: int) -> None:
    """Send ``sig`` to a child that still runs (one that has just ended is not an error)."""
    if _exit_code(proc) is not None:
        return
    if isinstance(proc, subprocess.Popen):
        proc.send_signal(sig)  # (Popen checks again that the pid is still its child's)
        return
    if proc.pid is not None:
        with contextlib.suppress(ProcessLookupError):
            os.kill(proc.pid, sig)


def _started(proc: Child) -> bool:
    """False for a ``multiprocessing`` process whose ``start()`` was never called."""
    return isinstance(proc, subprocess.Popen) or proc.pid is not None


def _escalate(
    proc: Child,
    steps: Sequence[int | None],
    timeout_s: float,
    kill: bool,
    kill_timeout_s: float | None,
    asked: Sequence[int],
) -> int | None:
    """Each step (a signal, or None: send nothing) then a wait of ``timeout_s``, then SIGKILL.

    ``asked``: the signals the child got in all (for the log line when it is killed).
    """
    code = _exit_code(proc)
    for sig in steps:
        if code is not None:
            return code
        if sig is not None:
            _send(proc, sig)
        code = _wait(proc, timeout_s)
    if code is None and kill:
        log.warning(
            "event=child_kill pid=%s signals=%s timeout_s=%.1f",
            proc.pid,
            ",".join(signal.Signals(s).name for s in asked) or "none",
            timeout_s,
        )
        _send(proc, signal.SIGKILL)
        code = _wait(proc, kill_timeout_s)
    return code


def stop_child(
    proc: Child,
    *,
    signals: Sequence[int] = (signal.SIGINT,),
    timeout_s: float = 10.0,
    kill: bool = True,
    kill_timeout_s: float | None = 5.0,
) -> int | None:
    """Stop a child: each signal of ``signals`` then a wait, and SIGKILL for what still runs.

    A child that has already exited is only reaped (nothing is sent); a ``multiprocessing``
    process that was never started is left alone.

    Args:
        proc: the child (``subprocess.Popen`` or ``multiprocessing`` process).
        signals: sent in order while the child runs, each followed by a wait of up to
            ``timeout_s``. Empty: the child was asked another way (its pipe closed, an event
            set), and is only waited for, ``timeout_s``.
        timeout_s: how long each step waits for the child to exit, seconds.
        kill: SIGKILL the child if it still runs after the last step.
        kill_timeout_s: how long to wait for it after SIGKILL, seconds (None: until it exits;
            0: reap it only if it is already gone).

    Returns:
        Its exit code (negative: the signal that ended it, as both Popen and multiprocessing
        report it), or None if it still runs (or was never started).
    """
    if not _started(proc):
        return None
    return _escalate(proc, tuple(signals) or (None,), timeout_s, kill, kill_timeout_s, signals)


def stop_children(
    procs: Iterable[Child],
    *,
    signals: Sequence[int] = (signal.SIGINT,),
    timeout_s: float = 10.0,
    kill: bool = True,
    kill_timeout_s: float | None = 5.0,
) -> list[int | None]:
    """Stop several children together: the first signal goes to all of them before any wait.

    So they shut down in parallel; given dependents first (a consumer before its producer),
    each is told to stop before what it depends on. Then each child in turn gets the rest of
    :func:`stop_child`'s sequence: a wait of up to ``timeout_s``, the further signals, SIGKILL.

    Returns:
        The exit codes (None: still running or never started), in the order of ``procs``.
    """
    children = list(procs)
    if signals:
        for p in children:
            if _started(p):
                _send(p, signals[0])
    steps = (None, *signals[1:])
    return [
        _escalate(p, steps, timeout_s, kill, kill_timeout_s, signals) if _started(p) else None
        for p in children
    ]


def install_stop_handlers(
    stop: threading.Event, signals: Sequence[int] = (signal.SIGINT, signal.SIGTERM)
) -> None:
    """The child's side: each of ``signals`` sets ``stop`` (a clean shutdown) and is logged.

    Call from the main thread (Python runs signal handlers there).
    """

    def _handler(signum: int, _frame: Any) -> None:
        log.info("event=signal signal=%s signum=%d", signal.Signals(signum).name, signum)
        stop.set()

    for sig in signals:
        signal.signal(sig, _handler)
