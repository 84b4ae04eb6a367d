"""The 3D stage says ``too_many_points`` when the point cap (``max_cluster_size``) is the cause."""

from __future__ import annotations

import numpy as np
import pytest
from wheelchair_perception.service.vision3d.extraction_config import ExtractionConfig
from wheelchair_perception.service.vision3d.locate import FrameArrays, LocateConfig, locate
from wheelchair_perception.service.vision3d.selection import no_cluster_reason

from tests.service.vision3d.scenes import box_scene


def test_the_reason_names_the_side_of_the_size_test_that_failed() -> None:
    cfg = ExtractionConfig(min_cluster_size=100, max_cluster_size=1000)
    assert no_cluster_reason(np.array([5000.0, 20.0]), cfg) == "too_many_points"
    assert no_cluster_reason(np.array([20.0, 50.0]), cfg) == "too_few_points"
    assert no_cluster_reason(np.array([]), cfg) == "too_few_points"
    # An admissible cluster the selection declined: not the cap's doing.
    assert no_cluster_reason(np.array([5000.0, 500.0]), cfg) == "too_few_points"


@pytest.mark.parametrize("method", ["image", "open3d"])
def test_an_object_over_the_cap_is_too_many_points(render, method: str) -> None:
    r = render(box_scene(1.5, 0.0))
    dets = [{"label": "box", "score": 1.0, "corners_px": r.quad}]
    frame = FrameArrays(r.depth_m, r.intrinsics, r.mount)
    [ok] = locate(frame, dets, config=LocateConfig(extraction=ExtractionConfig(method=method)))
    assert ok.reason is None and ok.n_points > 150  # the same box is found under the default cap
    capped = LocateConfig(
        extraction=ExtractionConfig(method=method, min_cluster_size=10, max_cluster_size=50)
    )
    [d] = locate(frame, dets, config=capped)
    assert d.size_m is None and d.reason is not None
    assert d.reason.startswith("too_many_points"), d.reason
