"""What a worker process imports: only what its role uses (Open3D only for its backend)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from wheelchair_perception.service.daemon.config import ServeConfig
from wheelchair_perception.service.daemon.workers import uses_open3d

# The start of a worker and of a 3D helper (workers.worker_main / locate_helper_main) up to
# where it says it is ready, in a fresh interpreter; prints the heavy modules it imported.
_PROBE = """
import json, sys
from wheelchair_perception.service.daemon.config import ServeConfig
from wheelchair_perception.service.daemon import workers
from wheelchair_perception.service.pipeline import Pipeline, TrackedPipeline
from wheelchair_perception.service.vision2d.quadtrack import QuadTracker
config = ServeConfig.model_validate_json(sys.argv[1])
workers._limit_threads(config)
pipeline = Pipeline(None, config.pipeline)
TrackedPipeline(pipeline, QuadTracker(config.quadtrack))
print(json.dumps(sorted(m for m in ("open3d", "zenoh", "matplotlib") if m in sys.modules)))
"""


def _imported(config: ServeConfig) -> list[str]:
    out = subprocess.run(
        [sys.executable, "-c", _PROBE, config.model_dump_json()],
        capture_output=True,
        text=True,
        check=True,
        timeout=120,
    )
    return list(json.loads(out.stdout.strip().splitlines()[-1]))


def test_uses_open3d_follows_the_backend_and_its_overrides() -> None:
    assert not uses_open3d(ServeConfig())
    on = ServeConfig.model_validate({"pipeline": {"locate": {"extraction": {"method": "open3d"}}}})
    assert uses_open3d(on)
    one = ServeConfig.model_validate(
        {
            "pipeline": {
                "locate": {"extraction": {"class_overrides": {"door": {"method": "open3d"}}}}
            }
        }
    )
    assert uses_open3d(one)


def test_tracking_worker_and_helper_start_without_open3d() -> None:
    """The default (image-space) 3D stage: no Open3D, no Zenoh in the worker processes."""
    assert _imported(ServeConfig()) == []


def test_open3d_backend_still_gets_its_thread_limit() -> None:
    pytest.importorskip("open3d")
    config = ServeConfig.model_validate(
        {"pipeline": {"locate": {"extraction": {"method": "open3d"}}}}
    )
    assert _imported(config) == ["open3d"]


def test_a_named_process_shows_its_role_in_ps() -> None:
    code = (
        "from wheelchair_perception.service.daemon.handles import name_process;"
        "name_process('perception-w0'); print(open('/proc/self/comm').read().strip())"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.stdout.strip() == "perception-w0", out.stderr
