"""Per-class search structure of the multi-view detector: one FLANN index over all views."""

from __future__ import annotations

import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from .errors import DatasetError
from .features import quantize_rootsift
from .geometry import points_in_quad

if TYPE_CHECKING:
    from .detector import View

# FLANN algorithm ids (flann/defines.h): randomized kd-trees and multi-probe LSH.
_FLANN_KDTREE = 1
_FLANN_LSH = 6


@dataclass
class ClassIndex:
    """Search structure of one class: every view's descriptors in one FLANN index."""

    index: Any
    view_of: np.ndarray  # (M,) int32 view of every indexed descriptor
    xy: np.ndarray  # (M, 2) float32 keypoint position in its view
    group_of: np.ndarray  # (M,) int32 reference frame (photo) of every descriptor
    ref_xy: np.ndarray  # (M, 2) float32 keypoint position in its reference frame
    view_corners: list[np.ndarray]  # per view (4, 2)
    view_group: np.ndarray  # (V,) int32
    view_to_group: np.ndarray  # (V, 3, 3) float64 view → reference frame
    group_corners: np.ndarray  # (G, 4, 2) float32 object corners in each reference frame
    descriptors: list[np.ndarray]  # per view (m_v, D) indexed descriptors
    keypoints: list[np.ndarray]  # per view (m_v, 2)
    binary: bool


def group_ids(sources: Sequence[int], pool_views: bool) -> np.ndarray:
    """Reference frame of each view: shared by views of one source photo when pooling."""
    keys: dict[tuple[str, int], int] = {}
    out = []
    for i, src in enumerate(sources):
        key = ("s", int(src)) if (pool_views and src >= 0) else ("v", i)
        out.append(keys.setdefault(key, len(keys)))
    return np.asarray(out, np.int32)


def build_class_index(
    label: str,
    descs: list[np.ndarray],
    kps: list[np.ndarray],
    corners: list[np.ndarray],
    view_of: list[np.ndarray],
    view_group: np.ndarray,
    view_to_group: np.ndarray,
    *,
    min_inliers: int,
    trees: int,
) -> ClassIndex:
    """One class's FLANN index over all its views, with every view's geometry.

    Raises:
        DatasetError: fewer than ``min_inliers`` usable features.
    """
    all_desc = np.concatenate(descs, axis=0) if descs else np.zeros((0, 128), np.float32)
    if all_desc.shape[0] < min_inliers:
        raise DatasetError(
            f"class {label!r} has {all_desc.shape[0]} usable features in its views (need at "
            f"least {min_inliers}): use sharper, more textured images of it"
        )
    binary = all_desc.dtype == np.uint8
    params: dict[str, bool | int | float | str]
    if binary:
        params = {
            "algorithm": _FLANN_LSH,
            "table_number": 6,
            "key_size": 12,
            "multi_probe_level": 1,
        }
    else:
        all_desc = all_desc.astype(np.float32, copy=False)
        params = {"algorithm": _FLANN_KDTREE, "trees": int(trees)}
    # Randomized trees draw from OpenCV's per-thread RNG: seed it from the label so the same
    # data always gives the same trees (a saved and reloaded model detects identically).
    cv2.setRNGSeed(zlib.crc32(label.encode("utf-8")) & 0x7FFFFFFF)
    # Built once here; cv2.flann.Index.knnSearch returns numpy arrays (no DMatch objects).
    index = cv2.flann.Index(np.ascontiguousarray(all_desc), params)
    ref = []
    for v, xy in enumerate(kps):
        if xy.shape[0] == 0:
            ref.append(xy)
            continue
        pts = cv2.perspectiveTransform(xy.reshape(-1, 1, 2).astype(np.float64), view_to_group[v])
        ref.append(pts.reshape(-1, 2).astype(np.float32))
    n_groups = int(view_group.max()) + 1
    group_corners = np.zeros((n_groups, 4, 2), np.float32)
    for g in range(n_groups):
        v = int(np.flatnonzero(view_group == g)[0])
        gc = cv2.perspectiveTransform(
            corners[v].reshape(-1, 1, 2).astype(np.float64), view_to_group[v]
        )
        group_corners[g] = gc.reshape(4, 2)
    vo = np.concatenate(view_of).astype(np.int32)
    return ClassIndex(
        index=index,
        view_of=vo,
        xy=np.concatenate(kps, axis=0).astype(np.float32),
        group_of=view_group[vo].astype(np.int32),
        ref_xy=np.concatenate(ref, axis=0).astype(np.float32),
        view_corners=[np.asarray(c, np.float32) for c in corners],
        view_group=view_group.astype(np.int32),
        view_to_group=view_to_group,
        group_corners=group_corners,
        descriptors=descs,
        keypoints=kps,
        binary=binary,
    )


def index_views(
    label: str, vs: Sequence[View], *, pool_views: bool, min_inliers: int, trees: int
) -> ClassIndex:
    """The index of one class from its views: only keypoints inside each view's corners."""
    descs, kps, view_of = [], [], []
    for i, v in enumerate(vs):
        keep = points_in_quad(v.features.xy, v.corners_px, margin_px=1.0)
        d = v.features.descriptors[keep]
        if v.features.descriptor == "rootsift":
            d = quantize_rootsift(d)
        descs.append(np.ascontiguousarray(d))
        kps.append(np.ascontiguousarray(v.features.xy[keep], np.float32))
        view_of.append(np.full(int(keep.sum()), i, np.int32))
    groups = group_ids([v.source for v in vs], pool_views)
    to_group = np.stack(
        [np.eye(3) if v.to_source is None or not pool_views else v.to_source for v in vs]
    ).astype(np.float64)
    corners = [np.asarray(v.corners_px, np.float32) for v in vs]
    return build_class_index(
        label,
        descs,
        kps,
        corners,
        view_of,
        groups,
        to_group,
        min_inliers=min_inliers,
        trees=trees,
    )
