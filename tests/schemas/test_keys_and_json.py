"""Key layout and the exported JSON Schemas."""

from __future__ import annotations

import pytest
from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.export import stale_files, wire_schema
from wheelchair_perception.schemas.wire import MESSAGES


def test_key_layout() -> None:
    assert keys.camera_rgbd() == "wheelchair/jiaolong/camera/rgbd"
    assert keys.detections("chair2") == "wheelchair/chair2/perception/detections"
    assert keys.latest(label="door") == "wheelchair/jiaolong/perception/latest/door"
    assert keys.latest() == "wheelchair/jiaolong/perception/latest/**"
    assert keys.metrics() == "wheelchair/jiaolong/perception/metrics"
    assert keys.metrics_all() == "wheelchair/jiaolong/*/metrics"
    assert keys.alive(component="serve") == "wheelchair/jiaolong/alive/serve"
    assert keys.latest_label(keys.latest(label="desk")) == "desk"


@pytest.mark.parametrize("bad", ["", "a/b", "*", "x$", "a b", "x" * 65, "**"])
def test_bad_robot_ids_are_refused(bad: str) -> None:
    with pytest.raises(ValueError, match="robot id"):
        keys.camera_rgbd(bad)


def test_layout_table_matches_functions() -> None:
    built = {
        keys.camera_rgbd("<robot>".strip("<>")).replace("robot", "<robot>"),
    }
    patterns = {p for p, _, _ in keys.LAYOUT}
    assert built <= patterns
    assert {m for _, m, _ in keys.LAYOUT} - {"liveliness"} <= set(MESSAGES)


def test_json_schemas_are_current() -> None:
    assert stale_files() == [], "run `perception schemas` (make schemas) and commit schemas/json"


def test_json_schema_documents_every_field() -> None:
    for name in MESSAGES:
        schema = wire_schema(name)
        for field, spec in schema["properties"].items():
            assert spec.get("description"), f"{name}.{field} has no description"
