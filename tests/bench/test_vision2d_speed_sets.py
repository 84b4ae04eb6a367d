"""perception bench speed2d: the variant sets, and a trained model saved once and reused."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
from wheelchair_perception.bench import vision2d_speed as speed
from wheelchair_perception.service.vision2d.features import FeatureConfig
from wheelchair_perception.service.vision2d.store import is_model_dir


@pytest.mark.parametrize("name", sorted(speed.VARIANT_SETS))
def test_each_set_starts_with_today_and_changes_frame_fields_only(name: str) -> None:
    variants = speed.VARIANT_SETS[name](1000)
    names = [v.name for v in variants]
    assert len(set(names)) == len(names), names
    assert variants[0].name == "today"
    assert variants[0].features == {} and variants[0].detector == speed.TODAY_DETECTOR
    fields = set(FeatureConfig.model_fields)
    today = FeatureConfig()
    for v in variants:
        assert set(v.features) <= fields, v.name
        # Every variant's settings are valid, and each listed field really differs.
        cfg = today.model_copy(update=v.features)
        FeatureConfig.model_validate(cfg.model_dump(mode="json"))
        assert all(getattr(today, k) != val for k, val in v.features.items()), v.name
        assert set(v.detector) <= {"checks", "trees", "knn"}, v.name
    # The first session's rows keep checks 64 unless they say otherwise.
    if name == "levers":
        assert all("checks" in v.detector for v in variants)


def test_model_folder_is_saved_then_reused(tmp_path: Path) -> None:
    s = speed.settings(True)
    variants = speed.default_variants(s.max_features)[:2]
    folder = tmp_path / "model"
    first = speed.run_speed(s, variants, folder)
    assert is_model_dir(folder)
    again = speed.run_speed(s, variants, folder)
    # The reloaded model detects exactly as the trained one on the same frames.
    for a, b in zip(first["variants"], again["variants"], strict=True):
        for k in (
            "keypoints_mean",
            "precision",
            "recall",
            "correct",
            "false_detections_on_negatives",
        ):
            assert a[k] == b[k], (a["name"], k)
    assert again["train_s"] < first["train_s"]
    other = dataclasses.replace(s, vocab_size=s.vocab_size + 1)
    with pytest.raises(ValueError, match="other classes or vocabulary size"):
        speed.run_speed(other, variants, folder)
