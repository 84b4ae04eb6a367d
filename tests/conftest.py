"""Shared test fixtures."""

from __future__ import annotations

import os

# Keep the 2-core CI machine from oversubscribing: every library gets one thread per process.
for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "1")


import logging  # noqa: E402
import time  # noqa: E402
from collections.abc import Iterator  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from tests.helpers import Listener, free_port  # noqa: E402

# The ``linked`` fixture (two Zenoh sessions over a link a test can cut).
pytest_plugins = ["tests.plumbing.linkcut"]


@pytest.fixture(autouse=True)
def _root_logging_restored() -> Iterator[None]:
    """A command's main run in-process configures the root logger (logging.basicConfig with
    the test's captured stderr): its handler must not outlive the test, or a later test's log
    record goes to a closed stream and prints a 'Logging error' traceback on that test's
    stderr (seen in the whole suite: test_reach read it as extra warning lines)."""
    root = logging.getLogger()
    handlers, level = root.handlers[:], root.level
    yield
    for h in root.handlers[:]:
        if h not in handlers:
            root.removeHandler(h)
    for h in handlers:
        if h not in root.handlers:
            root.addHandler(h)
    root.setLevel(level)


def _crops(results, min_visible: float = 0.8):  # type: ignore[no-untyped-def]
    from wheelchair_perception.service.vision2d.model import TrainingImage

    images = []
    for rr in results:
        for o in rr.objects:
            if o.visible_fraction < min_visible:
                continue
            x0, y0 = np.floor(o.corners_px.min(0)).astype(int)
            x1, y1 = np.ceil(o.corners_px.max(0)).astype(int)
            if x0 < 0 or y0 < 0 or x1 > rr.color.shape[1] or y1 > rr.color.shape[0]:
                continue
            images.append(TrainingImage(image=rr.color[y0:y1, x0:x1].copy(), label=o.label))
    return images


@pytest.fixture(scope="session")
def room_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small 2D model of the room's furniture, trained on views the tests never see."""
    from wheelchair_perception.drivers.synthetic import Renderer, build_scene, camera_path
    from wheelchair_perception.service.vision2d.bof import BagOfFeatures
    from wheelchair_perception.service.vision2d.model import train_recognizer
    from wheelchair_perception.service.vision2d.store import save_model

    renderer = Renderer(build_scene("room"), seed=11)
    poses = camera_path("room_tour", 24, seed=5) + camera_path("drive_to_desk", 12, seed=5)
    results = [renderer.render(p, frame_index=i) for i, p in enumerate(poses)]
    recognizer, _ = train_recognizer(_crops(results), bof=BagOfFeatures(vocab_size=200))
    return save_model(recognizer, tmp_path_factory.mktemp("model") / "room")


@pytest.fixture(scope="session")
def room_recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A short TUM-layout recording of the room tour (with noise), written by the recorder."""
    from wheelchair_perception.clients.tools.record import RecordingWriter
    from wheelchair_perception.drivers.synthetic import Renderer, build_scene, camera_path

    renderer = Renderer(build_scene("room"), seed=0)
    out = tmp_path_factory.mktemp("rec") / "room"
    writer = RecordingWriter(out)
    t0 = time.time_ns()
    poses = camera_path("room_tour", 90)[30:90:2]
    for i, pose in enumerate(poses):
        writer.add_frame(renderer.render(pose, frame_index=i).frame(i, t0 + i * 33_333_333))
    return writer.close()


@pytest.fixture()
def hub() -> Iterator[Listener]:
    listener = Listener(free_port())
    yield listener
    listener.close()
