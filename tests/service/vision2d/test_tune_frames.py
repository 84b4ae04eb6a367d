"""Frame-side speed options: the live frames' features and the FLANN checks, views unchanged."""

from __future__ import annotations

import copy

import numpy as np
import pytest
from wheelchair_perception.service.pipeline import Pipeline, PipelineConfig
from wheelchair_perception.service.vision2d.datasets import render_scene
from wheelchair_perception.service.vision2d.model import Recognizer

FAST = {"pyramid_scale": 0.5, "sift_sigma": 1.0, "max_features": 480}


def _copy(model: Recognizer) -> Recognizer:
    rec = copy.copy(model)
    rec.detector = copy.copy(model.detector)
    return rec


def test_frame_features_apply_to_frames_only(model: Recognizer, photos) -> None:
    rec = _copy(model)
    views_before = rec.feature_config
    checks_before = model.detector.checks
    Pipeline(rec, PipelineConfig(frame_features=FAST, flann_checks=8))
    assert rec.feature_config == views_before  # the views' features are the model's
    assert rec.frame_feature_config is not None
    assert rec.frame_feature_config.pyramid_scale == 0.5
    assert rec.frame_feature_config.sift_sigma == 1.0
    assert rec.detector.checks == 8
    assert model.detector.checks == checks_before  # the copy's detector was tuned, not the model's
    scene = render_scene(
        photos["coffee"], "coffee", np.random.default_rng(3), pitch_deg=15.0, yaw_deg=-20.0,
        occlusion_prob=0.0,
    )  # fmt: skip
    feats = rec.extract(scene.image)
    assert 0 < len(feats) <= 480  # the frame budget, not the model's 600
    assert [d.label for d in rec.detect(scene.image)] == ["coffee"]


def test_no_frame_features_keeps_the_models(model: Recognizer) -> None:
    rec = _copy(model)
    checks = rec.detector.checks
    Pipeline(rec, PipelineConfig())
    assert rec.frame_feature_config is None and rec.detector.checks == checks


@pytest.mark.parametrize(
    "bad", [{"descriptor": "orb"}, {"no_such_field": 1}, {"pyramid_scale": -1.0}]
)
def test_bad_frame_features_are_refused(model: Recognizer, bad: dict) -> None:
    with pytest.raises(ValueError):
        Pipeline(_copy(model), PipelineConfig(frame_features=bad))


def test_a_pipeline_without_a_2d_model_takes_the_options() -> None:
    # The tracking worker of `serve` has no 2D model: the serve config's frame options are the
    # recognizers' (it failed to start with them before).
    pipe = Pipeline(None, PipelineConfig(frame_features=FAST, flann_checks=8))
    assert pipe.recognizer is None
