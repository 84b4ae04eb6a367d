"""Logging of every process: :func:`setup_logging`, rate-limited bad input.

``--log-level`` itself (INFO for daemons, WARNING for tools) is in ``plumbing.cliopts``.
"""

from __future__ import annotations

import logging
import threading
import time

#: The line format of every command (one line per event, key=value fields).
LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s %(message)s"


def setup_logging(level: str | int, *, fmt: str = LOG_FORMAT, force: bool = False) -> None:
    """One line per event, key=value fields on stderr: journald-friendly.

    ``level`` is a name (``"INFO"``, any case) or a ``logging`` level; ``fmt`` the line format;
    ``force`` replaces handlers already installed.
    """
    if isinstance(level, str):
        level = getattr(logging, level.upper())
    logging.basicConfig(level=level, format=fmt, force=force)


class BadInputLog:
    """Rate-limited logging of bad input: one line per kind per interval, with counts.

    A flood of malformed messages must not drown real errors (journald rate-limits a unit that
    logs too much): the first occurrence of a kind is logged at once, later ones within
    ``interval_s`` are only counted, and the next line of that kind says how many were
    suppressed. ``counts`` holds every occurrence since start. Thread-safe (Zenoh callbacks).

    Args:
        logger: where the lines go.
        interval_s: at most one line per kind per this many seconds.
        level: the logging level of the lines.
    """

    def __init__(
        self, logger: logging.Logger, interval_s: float = 10.0, level: int = logging.WARNING
    ) -> None:
        self._logger = logger
        self.interval_s = interval_s
        self._level = level
        self._lock = threading.Lock()
        self.counts: dict[str, int] = {}
        self._suppressed: dict[str, int] = {}
        self._last_s: dict[str, float] = {}

    def report(self, kind: str, detail: object, **fields: object) -> bool:
        """Count one bad input of ``kind``; log it unless one was logged within the interval.

        Returns:
            True when a line was written.
        """
        now = time.monotonic()
        with self._lock:
            self.counts[kind] = self.counts.get(kind, 0) + 1
            last = self._last_s.get(kind)
            if last is not None and now - last < self.interval_s:
                self._suppressed[kind] = self._suppressed.get(kind, 0) + 1
                return False
            suppressed = self._suppressed.pop(kind, 0)
            self._last_s[kind] = now
            total = self.counts[kind]
        extra = "".join(f" {k}={v}" for k, v in fields.items())
        self._logger.log(
            self._level,
            "event=bad_input kind=%s error=%s count=%d suppressed=%d%s",
            kind,
            detail,
            total,
            suppressed,
            extra,
        )
        return True
