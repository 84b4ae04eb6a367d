"""RgbdSource: the one camera interface every driver implements."""

from __future__ import annotations

import abc
import time
from collections.abc import Iterator
from types import TracebackType

from wheelchair_perception.schemas.frames import RgbdFrame

from .errors import EndOfStream, StaleFrame


class RgbdSource(abc.ABC):
    """A source of synchronized, registered color + depth frames.

    Subclasses implement ``connect``, ``read`` and ``disconnect``; ``read_latest`` and the
    context-manager and iterator protocols come for free.
    """

    @abc.abstractmethod
    def connect(self) -> None:
        """Open the device or recording. Raises DeviceNotFound when it can't."""

    @abc.abstractmethod
    def read(self) -> RgbdFrame:
        """The next frame, blocking. Raises EndOfStream at the end of a finite source."""

    @abc.abstractmethod
    def disconnect(self) -> None:
        """Release the device; safe to call twice."""

    @property
    def rate_hz(self) -> float | None:
        """The source's nominal frame rate, when it has one."""
        return None

    def read_latest(self, max_age_ms: float) -> RgbdFrame:
        """The next frame, refused when its capture stamp is older than ``max_age_ms``.

        Raises:
            StaleFrame: the frame is too old to act on.
        """
        frame = self.read()
        age_ms = (time.time_ns() - frame.stamp_ns) / 1e6
        if age_ms > max_age_ms:
            raise StaleFrame(f"frame seq={frame.seq} is {age_ms:.0f} ms old (max {max_age_ms})")
        return frame

    def __enter__(self) -> RgbdSource:
        self.connect()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.disconnect()

    def __iter__(self) -> Iterator[RgbdFrame]:
        while True:
            try:
                yield self.read()
            except EndOfStream:
                return
