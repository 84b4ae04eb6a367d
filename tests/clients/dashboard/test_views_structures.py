"""The dashboard's rows for geometric detections: the source and the door's state and reason."""

from __future__ import annotations

from wheelchair_perception.clients.dashboard.views import detection_row
from wheelchair_perception.clients.tools.common import summarize
from wheelchair_perception.schemas.detections import Detection, DetectionSet, DoorInfo

QUAD = [(10.0, 10.0), (100.0, 10.0), (100.0, 200.0), (10.0, 200.0)]


def _door(state: str, reason: str | None, width: float) -> Detection:
    return Detection(
        label="door",
        score=0.9,
        source="geometry",
        corners_px=QUAD,
        door=DoorInfo(
            opening_width_m=width,
            required_width_m=1.0,
            passable=reason is None,
            closed=state == "closed",
            state=state,  # type: ignore[arg-type]
            reason=reason,
        ),
    )


def test_a_geometric_door_row_says_its_source_state_and_why_not() -> None:
    row = detection_row(_door("open", "blocked", 0.4), None)
    assert row["source"] == "geometry"
    aff = row["affordance"]
    assert aff["ok"] is False and aff["text"].startswith("open, opening 0.40 < 1.00 m")
    assert "(blocked)" in aff["text"]
    ok = detection_row(_door("ajar", None, 1.05), None)["affordance"]
    assert ok["ok"] is True and ok["text"] == "ajar, opening 1.05 ≥ 1.00 m"


def test_echo_line_names_the_source_and_the_door_state() -> None:
    line = summarize(DetectionSet(seq=1, stamp_ns=1, detections=[_door("closed", "closed", 0.9)]))
    assert "source=geometry" in line and "door closed=0.90m closed" in line
