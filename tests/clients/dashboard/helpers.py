"""Helpers of the dashboard tests that start ``perception dashboard`` as a process."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

from tests.helpers import wait_for


def wait_for_url(proc: subprocess.Popen[bytes], log: Path, timeout_s: float) -> str:
    """Wait for a started dashboard to print its address (it must keep running); the address."""
    url: list[str] = []

    def started() -> bool:
        assert proc.poll() is None, log.read_text()[-3000:]
        m = re.search(r"dashboard: (http://\S+/)", log.read_text())
        if m:
            url.append(m.group(1))
        return bool(url)

    wait_for(started, timeout_s, "the dashboard to print its address")
    return url[0]
