"""Multi-view detection (thesis §4.3): one FLANN index per class, ratio tests, RANSAC homography."""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import cv2
import numpy as np

from .classindex import ClassIndex, build_class_index, index_views
from .errors import DatasetError, NotFittedError
from .features import FeatureConfig, Features, extract_features
from .geometry import (
    points_in_quad,
    polygon_area,
    quad_iou,
    quad_problem,
    rect_corners,
    signed_area,
)
from .refine import DEFAULT_REFINE, RefineConfig, refine_all

logger = logging.getLogger(__name__)

HomographyMethod = Literal["ransac", "magsac", "prosac", "usac", "rho"]
_METHODS = {
    "ransac": cv2.RANSAC,
    "magsac": cv2.USAC_MAGSAC,
    "prosac": cv2.USAC_PROSAC,
    "usac": cv2.USAC_DEFAULT,
    "rho": cv2.RHO,
}


@dataclass(frozen=True)
class View:
    """One model view of an object: its features and where the object's 4 corners are.

    Views synthesised from one photo share that photo's reference frame: ``source`` names the
    photo (same id, same frame) and ``to_source`` maps the view's pixels into it. The detector
    then pools their matches into one homography (see :class:`MultiViewDetector`).

    Attributes:
        features: features of the view image (only those inside ``corners_px`` are indexed).
        corners_px: (4, 2) float32 object corners TL, TR, BR, BL in the view image, pixels.
        name: free text for logs (e.g. ``"p+15_y+0"``).
        source: id of the photo the view was made from, ≥ 0; -1: the view is its own photo.
        to_source: (3, 3) homography view pixels → source photo pixels (None: identity).
    """

    features: Features
    corners_px: np.ndarray
    name: str = ""
    source: int = -1
    to_source: np.ndarray | None = None


ViewLike = View | Features | np.ndarray | tuple[Any, Any]


@dataclass
class Detection2D:
    """One verified object instance in a frame.

    Attributes:
        label: class name.
        score: confidence in [0, 1] (see :meth:`MultiViewDetector.inlier_confidence` and
            :class:`service.vision2d.model.Recognizer` for the combined score).
        corners_px: (4, 2) float64 object corners TL, TR, BR, BL in the frame, pixels; they may lie
            outside the image.
        inliers: RANSAC inlier count.
        view: index of the model view that verified it, within the class.
        homography: (3, 3) float64 homography from the reference frame of the verified view
            (its source photo when views are pooled, else the view itself) to the frame.
        probability: BoF probability of the class (NaN when recognition was not run).
        matches: ratio-test matches that went into RANSAC.
        inlier_xy: (n, 2) float32 frame positions of the inlier keypoints.
        inlier_rows: (n,) indices of the inlier keypoints in the frame's Features.
        inlier_ref_xy: (n, 2) float32 the inliers' positions in the reference frame.
        known_size_m: the instance's (length, width, height) in metres, from enrolment, or None.
    """

    label: str
    score: float
    corners_px: np.ndarray
    inliers: int
    view: int
    homography: np.ndarray
    probability: float = float("nan")
    matches: int = 0
    inlier_xy: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.float32), repr=False)
    inlier_rows: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64), repr=False)
    inlier_ref_xy: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)), repr=False)
    known_size_m: tuple[float, float, float] | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary: label, score, corners_px ([[u, v] × 4]), inliers, view."""
        return {
            "label": self.label,
            "score": round(float(self.score), 4),
            "corners_px": [[round(float(u), 2), round(float(v), 2)] for u, v in self.corners_px],
            "inliers": int(self.inliers),
            "view": int(self.view),
        }


def _as_view(item: ViewLike, config: FeatureConfig | None) -> View:
    corners: Any = None
    obj: Any = item
    if isinstance(item, View):
        return item
    if isinstance(item, tuple):
        if len(item) != 2:
            raise ValueError("a view tuple is (image or Features, corners_px (4, 2))")
        obj, corners = item
    feats = obj if isinstance(obj, Features) else extract_features(np.asarray(obj), config)
    if corners is None:
        corners = rect_corners(*feats.image_size)
    c = np.asarray(corners, np.float32).reshape(4, 2)
    return View(features=feats, corners_px=c)


class MultiViewDetector:
    """Detect and localise planar(ish) objects from a multi-view model database (thesis §4.3).

    Per class, the descriptors of all its views go into ONE FLANN index (randomized kd-trees for
    float descriptors, multi-probe LSH for binary ones), built once in :meth:`fit`. For a frame,
    each class is queried with one k-NN search, then:

    1. **Ratio test** (Lowe, ``ratio``): the nearest neighbour against the second nearest
       *distinct* point of the same reference frame. Views synthesised from one photo hold
       near-copies of the same physical point 15° apart; with the thesis's plain k = 2 test the
       second neighbour is usually such a copy and almost every true match fails. Here neighbours
       that map (by ``View.to_source``) to within ``duplicate_px`` of the first one in the same
       photo are skipped. When none of the k is distinct, the k-th distance bounds the true one
       from below, which can only make the test stricter. ``knn=2, pool_views=False`` is
       exactly the thesis's test.
    2. **Best view**: matches are counted per reference frame — the photo with all its synthetic
       views (``pool_views=True``), or per view as in the thesis (``pool_views=False``) — and the
       best ``views_to_try`` are verified, their matches re-filtered with ``strict_ratio``.
    3. **Verification**: a RANSAC (or MAGSAC) homography from the reference frame to the frame,
       at least ``min_inliers`` inliers spread over the object, and a plausible quadrilateral
       (finite, convex hence not self-intersecting, not mirrored, plausible area, side scale
       ratios and angles). Corners are the reference corners through the homography; they may
       lie outside the image.
    4. **Repeated instances**: the inliers and every keypoint inside the found quadrilateral are
       removed and the class is verified again, at most ``max_instances`` times.

    Detections of all classes overlapping by more than ``overlap_iou`` are reduced to the one
    with most inliers.

    Args:
        ratio: Lowe ratio for counting matches.
        strict_ratio: stricter ratio on the chosen view's matches (None: same as ``ratio``); when
            it leaves fewer than ``min_inliers`` matches, the ``ratio`` matches are used.
        min_inliers: homography inliers needed to accept a detection.
        ransac_reproj_px: RANSAC reprojection threshold, pixels.
        trees: randomized kd-trees in each FLANN index.
        checks: leaves FLANN visits per query (64: same recall, +33 ms; docs/PERFORMANCE.md).
        knn: neighbours per query (≥ 2).
        pool_views: pool synthetic views of one photo into one reference frame.
        duplicate_px: neighbours closer than this in the reference frame are the same point.
        method: homography estimator: ``"magsac"`` (USAC_MAGSAC, default: as accurate as RANSAC
            and ≈ 7× faster on clutter, see docs/RESULTS.md), ``"ransac"``, ``"prosac"`` (matches
            ranked by distance ratio), ``"usac"`` (USAC_DEFAULT) or ``"rho"``.
        ransac_iters: maximum RANSAC iterations.
        views_to_try: best-ranked views (reference frames) verified per class and instance.
        max_instances: detections per class per frame (repeated instances).
        min_area_px2: smallest plausible projected area.
        max_area_factor: largest plausible projected area, in multiples of the frame area.
        max_side_ratio: bound on the spread of per-side scale factors (see ``quad_problem``).
        min_angle_deg: smallest interior angle of the projected quadrilateral.
        min_inlier_spread: inliers' convex hull must cover this fraction of the object's area
            (in the reference frame).
        overlap_iou: detections overlapping more than this are the same object.
        inlier_scale: ``n0`` in the inlier confidence ``n / (n + n0)``.
        refine: sub-pixel refinement of each reported homography (None: off; not saved).
        feature_config: used to extract features when :meth:`fit` receives images.
    """

    def __init__(
        self,
        *,
        ratio: float = 0.8,
        strict_ratio: float | None = 0.7,
        min_inliers: int = 12,
        ransac_reproj_px: float = 5.0,
        trees: int = 4,
        checks: int = 16,
        knn: int = 8,
        pool_views: bool = True,
        duplicate_px: float = 4.0,
        method: HomographyMethod = "magsac",
        ransac_iters: int = 2000,
        views_to_try: int = 2,
        max_instances: int = 3,
        min_area_px2: float = 400.0,
        max_area_factor: float = 16.0,
        max_side_ratio: float = 8.0,
        min_angle_deg: float = 15.0,
        min_inlier_spread: float = 0.02,
        overlap_iou: float = 0.4,
        inlier_scale: float = 20.0,
        refine: RefineConfig | None = DEFAULT_REFINE,
        feature_config: FeatureConfig | None = None,
    ) -> None:
        self.ratio = ratio
        self.strict_ratio = strict_ratio
        self.min_inliers = min_inliers
        self.ransac_reproj_px = ransac_reproj_px
        self.trees = trees
        self.checks = checks
        self.knn = knn
        self.pool_views = pool_views
        self.duplicate_px = duplicate_px
        self.method = method
        self.ransac_iters = ransac_iters
        self.views_to_try = views_to_try
        self.max_instances = max_instances
        self.min_area_px2 = min_area_px2
        self.max_area_factor = max_area_factor
        self.max_side_ratio = max_side_ratio
        self.min_angle_deg = min_angle_deg
        self.min_inlier_spread = min_inlier_spread
        self.overlap_iou = overlap_iou
        self.inlier_scale = inlier_scale
        self.refine = refine
        self.feature_config = feature_config

    _PARAMS = (
        "ratio",
        "strict_ratio",
        "min_inliers",
        "ransac_reproj_px",
        "trees",
        "checks",
        "knn",
        "pool_views",
        "duplicate_px",
        "method",
        "ransac_iters",
        "views_to_try",
        "max_instances",
        "min_area_px2",
        "max_area_factor",
        "max_side_ratio",
        "min_angle_deg",
        "min_inlier_spread",
        "overlap_iou",
        "inlier_scale",
    )

    def get_params(self) -> dict[str, Any]:
        """Constructor parameters (except ``feature_config``), JSON-compatible."""
        return {name: getattr(self, name) for name in self._PARAMS}

    def _validate_params(self) -> None:
        if not 0 < self.ratio <= 1:
            raise ValueError(f"ratio={self.ratio}: use a value in (0, 1]")
        if self.strict_ratio is not None and not 0 < self.strict_ratio <= 1:
            raise ValueError(f"strict_ratio={self.strict_ratio}: use a value in (0, 1] or None")
        if self.min_inliers < 4:
            raise ValueError(f"min_inliers={self.min_inliers}: a homography needs at least 4")
        if self.knn < 2:
            raise ValueError(f"knn={self.knn}: the ratio test needs at least 2 neighbours")
        if self.method not in _METHODS:
            raise ValueError(f"method={self.method!r}: use one of {sorted(_METHODS)}")

    # ------------------------------------------------------------------ fit
    def fit(self, views: Mapping[str, Sequence[ViewLike]]) -> MultiViewDetector:
        """Build one search structure per class from its views.

        Args:
            views: per class label, its views: each a :class:`View`, a :class:`Features`, an
                image, or a tuple ``(image or Features, corners_px (4, 2))``; without corners the
                whole image is the object. Only keypoints inside a view's corners are indexed.

        Returns:
            self.

        Raises:
            DatasetError: no classes, a class without views, or a class without usable features.
        """
        self._validate_params()
        if not views:
            raise DatasetError("no classes to build the detector from")
        t0 = time.perf_counter()
        self.views_: dict[str, list[View]] = {}
        self._indexes: dict[str, ClassIndex] = {}
        descriptor: str | None = None
        for label in sorted(views):
            items = list(views[label])
            if not items:
                raise DatasetError(f"class {label!r} has no views")
            vs = [_as_view(v, self.feature_config) for v in items]
            for v in vs:
                if descriptor is None:
                    descriptor = v.features.descriptor
                elif v.features.descriptor != descriptor:
                    raise DatasetError(
                        f"class {label!r}: views mix descriptors {descriptor!r} and "
                        f"{v.features.descriptor!r}; extract every view with one FeatureConfig"
                    )
            self.views_[label] = vs
            self._indexes[label] = index_views(
                label,
                vs,
                pool_views=self.pool_views,
                min_inliers=self.min_inliers,
                trees=self.trees,
            )
        self.classes_ = np.array(sorted(views), dtype=str)
        self.descriptor_ = descriptor or "sift"
        logger.info(
            "event=detector_fit classes=%d views=%d descriptors=%d build_ms=%.1f",
            len(self.classes_),
            sum(len(v) for v in self.views_.values()),
            sum(int(ix.view_of.size) for ix in self._indexes.values()),
            (time.perf_counter() - t0) * 1e3,
        )
        return self

    def _check_fitted(self) -> None:
        if not hasattr(self, "_indexes"):
            raise NotFittedError("MultiViewDetector is not fitted: call fit() or load a model")

    # ------------------------------------------------------------------ state
    def state_arrays(self) -> dict[str, np.ndarray]:
        """Per class the indexed descriptors, keypoints, views' corners and frames, as arrays."""
        self._check_fitted()
        out: dict[str, np.ndarray] = {"classes": self.classes_.astype(str)}
        for ci, label in enumerate(self.classes_):
            ix = self._indexes[str(label)]
            out[f"c{ci}_descriptors"] = np.concatenate(ix.descriptors, axis=0)
            out[f"c{ci}_keypoints"] = ix.xy
            out[f"c{ci}_view_of"] = ix.view_of
            out[f"c{ci}_corners"] = np.stack(ix.view_corners).astype(np.float32)
            out[f"c{ci}_view_group"] = ix.view_group
            out[f"c{ci}_view_to_group"] = ix.view_to_group
        return out

    @classmethod
    def from_state(
        cls, params: dict[str, Any], arrays: Mapping[str, np.ndarray], descriptor: str
    ) -> MultiViewDetector:
        """Rebuild a fitted detector (indexes rebuilt from the stored descriptors)."""
        det = cls(**params)
        det._validate_params()
        det.classes_ = np.asarray(arrays["classes"]).astype(str)
        det.descriptor_ = descriptor
        det.views_ = {}
        det._indexes = {}
        for ci, label in enumerate(det.classes_):
            desc = np.asarray(arrays[f"c{ci}_descriptors"])
            xy = np.asarray(arrays[f"c{ci}_keypoints"], np.float32)
            view_of = np.asarray(arrays[f"c{ci}_view_of"], np.int32)
            corners = np.asarray(arrays[f"c{ci}_corners"], np.float32)
            groups = np.asarray(arrays[f"c{ci}_view_group"], np.int32)
            to_group = np.asarray(arrays[f"c{ci}_view_to_group"], np.float64)
            n_views = corners.shape[0]
            if groups.shape != (n_views,) or to_group.shape != (n_views, 3, 3):
                raise ValueError(f"class {label!r}: view arrays disagree on the number of views")
            if view_of.size and (view_of.min() < 0 or view_of.max() >= n_views):
                raise ValueError(f"class {label!r}: keypoint view index out of range")
            descs = [desc[view_of == v] for v in range(n_views)]
            kps = [xy[view_of == v] for v in range(n_views)]
            vo = [view_of[view_of == v] for v in range(n_views)]
            det._indexes[str(label)] = build_class_index(
                str(label),
                descs,
                kps,
                list(corners),
                vo,
                groups,
                to_group,
                min_inliers=det.min_inliers,
                trees=det.trees,
            )
        return det

    # ------------------------------------------------------------------ detect
    def inlier_confidence(self, inliers: int) -> float:
        """Geometric confidence ``n / (n + n0)`` of a verification with ``n`` inliers, in [0, 1)."""
        return float(inliers / (inliers + self.inlier_scale))

    def search(self, features: Features, label: str) -> tuple[np.ndarray, np.ndarray]:
        """k-NN search of a frame's descriptors in one class's index.

        Returns:
            (indices (N, k) int64 into the class's indexed descriptors, -1 for none;
            distances (N, k) float32, Euclidean for float descriptors, Hamming for binary).
        """
        self._check_fitted()
        ix = self._indexes[label]
        n_db = int(ix.view_of.size)
        k = min(self.knn, n_db)
        q = features.descriptors
        if ix.binary:
            if q.dtype != np.uint8:
                raise ValueError("binary model but float query descriptors")
        else:
            q = q.astype(np.float32, copy=False)
        idx, dist = ix.index.knnSearch(np.ascontiguousarray(q), k, params={"checks": self.checks})
        idx = np.asarray(idx, np.int64).reshape(q.shape[0], k)
        dist = np.asarray(dist, np.float32).reshape(q.shape[0], k)
        bad = (idx < 0) | (idx >= n_db)
        idx[bad] = -1
        if not ix.binary:
            # FLANN's L2 returns squared distances.
            dist = np.sqrt(np.maximum(dist, 0.0))
        dist[bad] = np.inf
        return idx, dist

    def detect(
        self,
        features: Features,
        labels: Sequence[str] | None = None,
        *,
        timings: dict[str, float] | None = None,
    ) -> list[Detection2D]:
        """Every verified instance of the given classes in a frame.

        Args:
            features: the frame's features (same descriptor as the model).
            labels: classes to look for (default: all).
            timings: when given, ``matching``, ``homography`` and ``refine`` ms are added to it.

        Returns:
            Detections, most inliers first; empty when nothing verifies.
        """
        self._check_fitted()
        if features.descriptor != self.descriptor_:
            raise ValueError(
                f"frame features are {features.descriptor!r} but the model is "
                f"{self.descriptor_!r}: extract with the model's FeatureConfig"
            )
        todo = [str(x) for x in (self.classes_ if labels is None else labels)]
        t_match = t_geom = 0.0
        found: list[Detection2D] = []
        if len(features) >= self.min_inliers:
            for label in todo:
                if label not in self._indexes:
                    raise KeyError(f"unknown class {label!r}; known: {list(self.classes_)}")
                t0 = time.perf_counter()
                idx, dist = self.search(features, label)
                t_match += time.perf_counter() - t0
                dets, tg = self._verify_class(features, label, idx, dist)
                t_geom += tg
                found.extend(dets)
        found = self._suppress(found)
        found = refine_all(found, self.refine, features.sizes, timings)
        if timings is not None:
            timings["matching"] = timings.get("matching", 0.0) + t_match * 1e3
            timings["homography"] = timings.get("homography", 0.0) + t_geom * 1e3
        return found

    def ratio_test(self, label: str, idx: np.ndarray, dist: np.ndarray) -> np.ndarray:
        """Distance ratio of every query: nearest / second nearest distinct point (same frame).

        Args:
            label: class searched.
            idx: (N, k) neighbour indices from :meth:`search`.
            dist: (N, k) distances.

        Returns:
            (N,) ratios (inf where the query has no neighbour).
        """
        ix = self._indexes[label]
        n, _k = idx.shape
        valid = idx >= 0
        j = np.maximum(idx, 0)
        grp = np.where(valid, ix.group_of[j], -1)
        ref = ix.ref_xy[j]
        same_frame = grp == grp[:, :1]
        near = np.linalg.norm(ref - ref[:, :1, :], axis=2) < self.duplicate_px
        distinct = valid & same_frame & ~near
        distinct[:, 0] = False
        has2 = distinct.any(axis=1)
        j2 = distinct.argmax(axis=1)
        rows = np.arange(n)
        d1 = dist[:, 0]
        d2 = np.where(has2, dist[rows, j2], dist[:, -1])
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.where(d2 > 0, d1 / d2, np.where(d1 > 0, np.inf, 1.0))
        r[~valid[:, 0]] = np.inf
        return np.asarray(r)

    def _verify_class(
        self, features: Features, label: str, idx: np.ndarray, dist: np.ndarray
    ) -> tuple[list[Detection2D], float]:
        t0 = time.perf_counter()
        ix = self._indexes[label]
        r = self.ratio_test(label, idx, dist)
        nn = np.maximum(idx[:, 0], 0)
        g1 = np.where(idx[:, 0] >= 0, ix.group_of[nn], -1)
        active = np.ones(idx.shape[0], bool)
        frame_w, frame_h = features.image_size
        max_area = self.max_area_factor * max(frame_w * frame_h, 1)
        strict = self.ratio if self.strict_ratio is None else self.strict_ratio
        n_groups = ix.group_corners.shape[0]
        dets: list[Detection2D] = []
        for _instance in range(self.max_instances):
            passing = active & (r < self.ratio) & (g1 >= 0)
            counts = np.bincount(g1[passing], minlength=n_groups)
            order = np.argsort(-counts, kind="stable")[: self.views_to_try]
            det: Detection2D | None = None
            for g in order:
                if counts[g] < self.min_inliers:
                    break
                loose = np.flatnonzero(passing & (g1 == g))
                sel = loose[r[loose] < strict]
                if sel.size < self.min_inliers:
                    sel = loose
                det = self._fit_homography(label, ix, int(g), sel, nn, features.xy, max_area, r)
                if det is not None:
                    break
            if det is None:
                break
            dets.append(det)
            # Repeated instances: drop this one's inliers and everything inside it, search again.
            active &= ~points_in_quad(features.xy, det.corners_px, margin_px=-2.0)
            active[det.inlier_rows] = False
            if int(active.sum()) < self.min_inliers:
                break
        return dets, time.perf_counter() - t0

    def _fit_homography(
        self,
        label: str,
        ix: ClassIndex,
        group: int,
        rows: np.ndarray,
        nn: np.ndarray,
        frame_xy: np.ndarray,
        max_area: float,
        ratios: np.ndarray,
    ) -> Detection2D | None:
        if self.method == "prosac":
            # PROSAC samples the best-ranked matches first: rank by distance ratio.
            rows = rows[np.argsort(ratios[rows], kind="stable")]
        src = ix.ref_xy[nn[rows]]
        dst = frame_xy[rows]
        H, mask = cv2.findHomography(
            src.reshape(-1, 1, 2),
            dst.reshape(-1, 1, 2),
            _METHODS[self.method],
            self.ransac_reproj_px,
            maxIters=self.ransac_iters,
            confidence=0.995,
        )
        if H is None or mask is None:
            return None
        inl = mask.ravel().astype(bool)
        n_in = int(inl.sum())
        if n_in < self.min_inliers:
            logger.debug("event=reject label=%s group=%d reason=inliers n=%d", label, group, n_in)
            return None
        corners = ix.group_corners[group]
        quad = cv2.perspectiveTransform(corners.reshape(-1, 1, 2).astype(float), H).reshape(4, 2)
        why = quad_problem(
            quad,
            corners,
            min_area_px2=self.min_area_px2,
            max_area_px2=max_area,
            max_side_ratio=self.max_side_ratio,
            min_angle_deg=self.min_angle_deg,
        )
        if why is None:
            spread = polygon_area(src[inl]) / max(abs(signed_area(corners)), 1e-9)
            if spread < self.min_inlier_spread:
                why = "inlier_spread"
        if why is not None:
            logger.debug("event=reject label=%s group=%d reason=%s n=%d", label, group, why, n_in)
            return None
        views = ix.view_of[nn[rows[inl]]]
        return Detection2D(
            label=label,
            score=self.inlier_confidence(n_in),
            corners_px=quad,
            inliers=n_in,
            view=int(np.bincount(views).argmax()),
            homography=H,
            matches=int(rows.size),
            inlier_xy=dst[inl].astype(np.float32),
            inlier_rows=rows[inl],
            inlier_ref_xy=src[inl].astype(np.float32),
        )

    def _suppress(self, dets: list[Detection2D]) -> list[Detection2D]:
        """Keep the strongest of overlapping detections (one object found twice or by 2 classes)."""
        kept: list[Detection2D] = []
        for d in sorted(dets, key=lambda d: (-d.inliers, d.label)):
            if all(quad_iou(d.corners_px, k.corners_px) <= self.overlap_iou for k in kept):
                kept.append(d)
        return kept
