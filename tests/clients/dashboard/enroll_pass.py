"""A short synthetic pass round a printed cabinet, for the dashboard's enrolment tests."""

from __future__ import annotations

import functools
import threading
import time
from collections.abc import Callable

from wheelchair_perception.bench.enroll_pass import PassRenderer, object_scene, orbit
from wheelchair_perception.schemas.frames import RgbdFrame

#: Where the cabinet stands in the pass's first frame (u1, v1, u2, v2), image pixels (the
#: enroll command's own tests enrol it with this box).
CABINET_BOX = (225, 100, 420, 380)


@functools.lru_cache(maxsize=1)
def cabinet_frames() -> tuple[RgbdFrame, ...]:
    """24 noisy frames of a camera swinging ±40° round a printed cabinet at 2.5 m."""
    renderer = PassRenderer(object_scene("cabinet"), seed=3)
    return tuple(renderer.render(p, i)[0] for i, p in enumerate(orbit(6.0, 4.0, 40.0, 15.0, 2.5)))


class Player:
    """Hands the pass's frames, freshly stamped, to ``put`` at ``rate_hz`` from a thread.

    The first frame is repeated until `go` is called (the page's live image while the user
    draws the box); then the pass plays once and its last frame is repeated.
    """

    def __init__(self, put: Callable[[RgbdFrame], None], rate_hz: float = 10.0) -> None:
        self.put = put
        self.rate_hz = rate_hz
        self.index = 0
        self._go = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> Player:
        self._thread.start()
        return self

    def go(self) -> None:
        """Start the pass (from its first frame)."""
        self._go.set()

    def _run(self) -> None:
        frames = cabinet_frames()
        seq = 0
        while not self._stop.is_set():
            frame = frames[min(self.index, len(frames) - 1)]
            self.put(frame.model_copy(update={"seq": seq, "stamp_ns": time.time_ns()}))
            seq += 1
            if self._go.is_set():
                self.index += 1
            self._stop.wait(1.0 / self.rate_hz)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
