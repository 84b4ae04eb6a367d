"""One chair geometry: the controller and the 3D module share schemas.chair.ChairConfig."""

from __future__ import annotations

import pytest
from pydantic import ValidationError
from wheelchair_perception.clients.controller.config import ControllerConfig
from wheelchair_perception.schemas.chair import ChairConfig
from wheelchair_perception.service.vision3d.locate import LocateConfig


def test_one_class_for_both_users() -> None:
    assert type(ControllerConfig().chair) is ChairConfig
    assert type(LocateConfig().chair) is ChairConfig


def test_defaults_and_derived_lengths() -> None:
    c = ChairConfig()
    assert (c.width_m, c.length_m, c.height_m) == (0.90, 1.10, 1.05)
    assert c.required_width_m == pytest.approx(1.0)
    assert c.front_m == pytest.approx(0.80)
    assert c.centre_offset_m == pytest.approx(0.25)


def test_json_shape_and_checks() -> None:
    c = ChairConfig.model_validate({"width_m": 0.8, "side_margin_m": 0.1})
    assert c.required_width_m == pytest.approx(1.0)
    with pytest.raises(ValidationError):
        ChairConfig.model_validate({"wheel_m": 1.0})
    with pytest.raises(ValidationError):
        ChairConfig(rear_overhang_m=1.2)
    with pytest.raises(ValidationError):
        ChairConfig(width_m=float("inf"))
