"""Per-stage CPU time of the structure detectors, for the benchmark's breakdown."""

from __future__ import annotations

import time
from types import TracebackType

#: The stages, in the order the detectors run them.
STAGES = ("cloud", "walls", "doorways", "doorframes", "desks", "surfaces", "beds")


class StageClock:
    """Thread CPU time (`time.thread_time`) per stage, each exclusive of the stages nested
    in it (the doorway search less its wall fits and closed-door profiles).

    Usage: ``with clock.stage("walls"): ...``; `ms` holds the milliseconds per stage name.
    A detector given no clock uses `NO_CLOCK`, which measures nothing.
    """

    __slots__ = ("_open", "ms")

    def __init__(self) -> None:
        self.ms: dict[str, float] = {}
        self._open: list[list[float | str]] = []  # [name, start s, nested s]

    def stage(self, name: str) -> _Stage:
        """A context manager that adds its body's CPU time to `name`."""
        return _Stage(self, name)

    def _start(self, name: str) -> None:
        self._open.append([name, time.thread_time(), 0.0])

    def _stop(self) -> None:
        name, start, nested = self._open.pop()
        spent = time.thread_time() - float(start)
        self.ms[str(name)] = self.ms.get(str(name), 0.0) + (spent - float(nested)) * 1e3
        if self._open:
            self._open[-1][2] = float(self._open[-1][2]) + spent


class _Stage:
    __slots__ = ("_clock", "_name")

    def __init__(self, clock: StageClock | None, name: str) -> None:
        self._clock, self._name = clock, name

    def __enter__(self) -> None:
        if self._clock is not None:
            self._clock._start(self._name)

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if self._clock is not None:
            self._clock._stop()


class _NoClock(StageClock):
    """Measures nothing (a detector run without a clock)."""

    __slots__ = ()

    def stage(self, name: str) -> _Stage:
        """A context manager that does nothing."""
        return _Stage(None, name)


NO_CLOCK = _NoClock()
