"""The structure detectors' per-stage CPU clock (the benchmark's breakdown, issue 15)."""

from __future__ import annotations

import pytest
from wheelchair_perception.service.structures import detect_structures
from wheelchair_perception.service.structures import stages as stages_mod
from wheelchair_perception.service.structures.stages import NO_CLOCK, STAGES, StageClock

from .conftest import render


def test_nested_stages_are_exclusive(monkeypatch: pytest.MonkeyPatch) -> None:
    now = [0.0]
    monkeypatch.setattr(stages_mod.time, "thread_time", lambda: now[0])
    clock = StageClock()

    def spend(s: float) -> None:
        now[0] += s

    with clock.stage("doorways"):
        spend(0.002)
        with clock.stage("walls"):
            spend(0.003)
        spend(0.001)
        with clock.stage("doorframes"):
            spend(0.004)
            with clock.stage("walls"):  # a stage met again adds up
                spend(0.0005)
    with clock.stage("walls"):
        spend(0.001)
    assert clock.ms == pytest.approx({"doorways": 3.0, "walls": 4.5, "doorframes": 4.0})
    # An exception inside a stage still closes it.
    with pytest.raises(RuntimeError), clock.stage("beds"):
        spend(0.002)
        raise RuntimeError("boom")
    assert clock.ms["beds"] == pytest.approx(2.0) and not clock._open


def test_detect_structures_reports_its_stages_and_the_same_detections() -> None:
    prepared, _ = render("door", opening_width_m=0.9, open_angle_deg=90.0, distance_m=2.0)
    plain = detect_structures(prepared)
    clock = StageClock()
    timed = detect_structures(prepared, clock=clock)
    assert [d.model_dump() for d in timed] == [d.model_dump() for d in plain]
    assert [d.label for d in plain] == ["door"]
    assert set(clock.ms) == set(STAGES) and all(v >= 0 for v in clock.ms.values())
    assert NO_CLOCK.ms == {}  # the default clock measures nothing
