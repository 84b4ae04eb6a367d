"""Fixtures of the enrolment tests: a short synthetic pass around one object."""

from __future__ import annotations

from dataclasses import dataclass

import pytest
from wheelchair_perception.bench.enroll_pass import PassRenderer, Pose, object_scene, orbit
from wheelchair_perception.schemas.frames import RgbdFrame


@dataclass
class Pass:
    """A rendered pass: its poses, frames and the renderer (for held-out views)."""

    label: str
    poses: list[Pose]
    frames: list[RgbdFrame]
    renderer: PassRenderer


@pytest.fixture(scope="session")
def cabinet_pass() -> Pass:
    """24 noisy frames of a camera swinging ±40° round a printed cabinet at 2.5 m."""
    renderer = PassRenderer(object_scene("cabinet"), seed=3)
    poses = orbit(6.0, 4.0, 40.0, 15.0, 2.5)
    frames = [renderer.render(p, i)[0] for i, p in enumerate(poses)]
    return Pass("cabinet", poses, frames, renderer)
