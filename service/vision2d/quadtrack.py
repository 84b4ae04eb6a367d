"""Between two recognitions: carry each recognized quadrilateral forward with optical flow.

Full recognition (features → BoF → multi-view verification) costs 100–200 ms a frame; the
camera delivers a frame every 33 ms. :class:`QuadTracker` keeps every recognized object alive
in the frames in between: corners are tracked with pyramidal Lucas–Kanade on a reduced-size
gray image (a few ms per frame for all objects), and each recognition result — which arrives
several frames after the frame it was computed on — is carried forward through the frames kept
since then and merged with the live tracks.

Per track, the points seeded inside the quadrilateral in its *anchor* frame are followed frame
to frame (forward-backward checked); the quadrilateral in the current frame is the anchor's
mapped by the RANSAC homography anchor points → current points, so errors do not compound from
frame to frame. A track is re-anchored when it has lost half of its points, and dropped when
too few points survive, when its quadrilateral stops being plausible, or when recognition misses
it ``miss_limit`` times in a row while it was in view.

The points are of two kinds. Generic corners (``goodFeaturesToTrack`` over the whole
quadrilateral) keep the track alive, but a quadrilateral grown by a training photo's margin
puts many of them on the background. The recognition's homography inliers (``seeds_px``, else
``inlier_xy``) are pixels known to lie on the object: they join the track's points, marked
(``Track2D.is_seed``), are carried by the same flow and checks, survive re-anchoring (only the
generic corners are re-seeded), and are what :func:`as_dicts` gives the 3D stage as
``seeds_px``. They thin out as points are lost, until the next recognition brings new ones.
"""

from __future__ import annotations

import itertools
import logging
from collections import OrderedDict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from .geometry import interior_angles_deg, is_convex_quad

log = logging.getLogger(__name__)


class QuadTrackerConfig(BaseModel):
    """Tuning of the optical-flow tracker."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    scale: float = Field(default=0.5, gt=0.1, le=1.0, description="Working image scale.")
    max_points: int = Field(
        default=80, ge=8, le=1000, description="Generic corner points seeded per object."
    )
    # 100: in the clutter set (bench/tracked_seeds.py) the 3D results equal those with all
    # 200 the recognizer sends, at about 2 ms less per object and frame; 50 began to leave
    # objects with too few seeds.
    max_seeds: int = Field(
        default=100,
        ge=0,
        le=2000,
        description="Recognition inliers carried per object (evenly taken when more); 0: none.",
    )
    min_points: int = Field(
        default=10, ge=4, le=500, description="Fewer tracked points than this: the track is lost."
    )
    reseed_fraction: float = Field(
        default=0.5, gt=0, le=1, description="Re-anchor when this fraction of points is left."
    )
    quality: float = Field(default=0.005, gt=0, lt=1, description="goodFeaturesToTrack quality.")
    min_distance_px: float = Field(
        default=4.0, ge=1, description="Spacing of seeded points, working pixels."
    )
    window_px: int = Field(default=15, ge=5, le=61, description="Lucas–Kanade window, pixels.")
    levels: int = Field(default=3, ge=0, le=6, description="Pyramid levels above the base.")
    fb_max_px: float = Field(
        default=1.0, gt=0, description="Forward-backward error above which a point is dropped."
    )
    ransac_px: float = Field(default=2.0, gt=0, description="Homography RANSAC threshold, px.")
    history: int = Field(
        default=60, ge=2, le=600, description="Frames kept to carry late recognitions forward."
    )
    miss_limit: int = Field(
        default=2, ge=0, le=100, description="Recognitions in a row that may miss a live track."
    )
    match_iou: float = Field(
        default=0.3, gt=0, le=1, description="Box IoU for a recognition to confirm a track."
    )
    max_tracks: int = Field(default=16, ge=1, le=256, description="Live tracks at most.")
    min_angle_deg: float = Field(
        default=20.0, ge=0, lt=90, description="Smallest interior angle of a tracked quad."
    )
    max_area_change: float = Field(
        default=4.0, gt=1, description="Quadrilateral area may change this much from its anchor."
    )


@dataclass
class Track2D:
    """One object carried by the tracker.

    Attributes:
        key: tracker-internal identity (stable while the track lives).
        label: class name.
        score: the score of the recognition that confirmed it last.
        corners_px: (4, 2) corners TL, TR, BR, BL in the current frame, full-size pixels.
        inliers: points that agreed with the last homography.
        recognized_seq: frame whose recognition confirmed it last.
        seq: frame of the current corners.
        misses: recognitions in a row that did not find it.
        pts: (N, 2) tracked points in the current frame, working pixels (generic corners and
            the recognition's inliers).
        is_seed: (N,) bool, which of `pts` are the recognition's inliers (on the object).
        ids: (N,) int64, each point's identity: kept while the point is tracked, through a
            re-anchoring with its own seeds, and across a recognition's new seeds where one
            lands on an old seed (what lets the 3D stage carry a box by its points' motion).
        has_seeds: the recognition that started it gave inliers (without them, the 3D stage
            gets no seeds).
        known_size_m: the instance's size as its model knows it (the recognition's), or None.
    """

    key: int
    label: str
    score: float
    corners_px: np.ndarray
    inliers: int
    recognized_seq: int
    seq: int
    misses: int = 0
    anchor_corners: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((4, 2)))
    anchor_pts: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((0, 2)))
    pts: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((0, 2)))
    is_seed: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0, bool))
    ids: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0, np.int64))
    has_seeds: bool = False
    seeded: int = 0
    known_size_m: tuple[float, float, float] | None = None

    def keep(self, mask: np.ndarray) -> None:
        """Keep only the points `mask` selects (anchor, current and their marks together)."""
        self.anchor_pts, self.pts, self.is_seed, self.ids = (
            self.anchor_pts[mask],
            self.pts[mask],
            self.is_seed[mask],
            self.ids[mask],
        )

    @property
    def seeds(self) -> np.ndarray:
        """(M, 2) the recognition's inliers still tracked, working pixels."""
        return self.pts[self.is_seed]

    @property
    def seed_ids(self) -> np.ndarray:
        """(M,) the identities of :attr:`seeds`."""
        return self.ids[self.is_seed]


def _quad_bbox(c: np.ndarray) -> tuple[float, float, float, float]:
    return float(c[:, 0].min()), float(c[:, 1].min()), float(c[:, 0].max()), float(c[:, 1].max())


def box_iou(a: np.ndarray, b: np.ndarray) -> float:
    """IoU of the axis-aligned boxes around two quadrilaterals."""
    ax0, ay0, ax1, ay1 = _quad_bbox(a)
    bx0, by0, bx1, by1 = _quad_bbox(b)
    iw = max(0.0, min(ax1, bx1) - max(ax0, bx0))
    ih = max(0.0, min(ay1, by1) - max(ay0, by0))
    inter = iw * ih
    union = (ax1 - ax0) * (ay1 - ay0) + (bx1 - bx0) * (by1 - by0) - inter
    return inter / union if union > 0 else 0.0


def _plausible(corners: np.ndarray, shape: tuple[float, float], min_angle_deg: float) -> bool:
    """Convex, no sliver angle, and at least partly in the image."""
    if not is_convex_quad(corners) or float(interior_angles_deg(corners).min()) < min_angle_deg:
        return False
    h, w = shape
    x0, y0, x1, y1 = _quad_bbox(corners)
    return x1 > 0 and y1 > 0 and x0 < w and y0 < h


def _centre_inside(a: np.ndarray, b: np.ndarray) -> bool:
    """Either quadrilateral's centre lies in the other's box (the same object, re-measured)."""

    def inside(p: np.ndarray, c: np.ndarray) -> bool:
        x0, y0, x1, y1 = _quad_bbox(c)
        return x0 <= p[0] <= x1 and y0 <= p[1] <= y1

    return inside(a.mean(axis=0), b) or inside(b.mean(axis=0), a)


def _area(c: np.ndarray) -> float:
    return float(abs(cv2.contourArea(c.astype(np.float32))))


class QuadTracker:
    """Object quadrilaterals carried from frame to frame between recognitions.

    Call :meth:`step` with every frame in order, and :meth:`recognized` whenever a recognition
    result arrives (for a frame at or before the last stepped one).

    Args:
        config: tuning.
    """

    def __init__(self, config: QuadTrackerConfig | None = None) -> None:
        self.config = config or QuadTrackerConfig()
        self.tracks: list[Track2D] = []
        self._grays: OrderedDict[int, np.ndarray] = OrderedDict()
        self._keys = itertools.count(1)
        self._point_ids = itertools.count(1)
        self.seq: int | None = None
        self.stats = {
            "lost_points": 0,
            "lost_shape": 0,
            "lost_missed": 0,
            "late_dropped": 0,
            "lost_resized": 0,
            "bad_seeds": 0,
        }

    # -- images ------------------------------------------------------------------------------

    def _gray(self, image: np.ndarray) -> np.ndarray:
        g = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        s = self.config.scale
        h, w = g.shape[:2]
        if s != 1.0 and min(h, w) * s < 1.0:
            # A degenerate frame (1 px high): OpenCV refuses a 0-pixel output size.
            g = cv2.resize(g, (max(1, round(w * s)), max(1, round(h * s))))
        elif s != 1.0:
            g = cv2.resize(g, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
        return g

    def _flow(
        self, g0: np.ndarray, g1: np.ndarray, p0: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Points p0 (working px) of g0 found in g1, and which of them are good."""
        if len(p0) == 0:
            return p0, np.zeros(0, bool)
        c = self.config
        lk: dict[str, Any] = {
            "winSize": (c.window_px, c.window_px),
            "maxLevel": c.levels,
            "criteria": (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.03),
        }
        q0 = p0.reshape(-1, 1, 2).astype(np.float32)
        p1, st1, _ = cv2.calcOpticalFlowPyrLK(g0, g1, q0, None, **lk)
        back, st2, _ = cv2.calcOpticalFlowPyrLK(g1, g0, p1, None, **lk)
        fb = np.linalg.norm(back.reshape(-1, 2) - p0.reshape(-1, 2), axis=1)
        good = (st1.ravel() == 1) & (st2.ravel() == 1) & (fb < c.fb_max_px)
        return p1.reshape(-1, 2), good

    def _seed(self, gray: np.ndarray, corners_full: np.ndarray) -> np.ndarray:
        """Trackable points inside a quadrilateral (working px)."""
        c = self.config
        h, w = gray.shape
        mask = np.zeros((h, w), np.uint8)
        quad = np.round(corners_full * c.scale).astype(np.int32)
        cv2.fillConvexPoly(mask, quad, 255)
        pts = cv2.goodFeaturesToTrack(
            gray,
            maxCorners=c.max_points,
            qualityLevel=c.quality,
            minDistance=c.min_distance_px,
            mask=mask,
            blockSize=5,
        )
        return np.zeros((0, 2), np.float32) if pts is None else pts.reshape(-1, 2)

    def _anchor(
        self,
        t: Track2D,
        gray: np.ndarray,
        corners_full: np.ndarray,
        seeds: np.ndarray | None = None,
    ) -> bool:
        """Anchor the track in this frame: fresh generic corners, and the inliers `seeds`
        (working px; default: the track's surviving ones, carried over)."""
        generic = self._seed(gray, corners_full).astype(np.float32)
        kept = (t.seeds if seeds is None else seeds).astype(np.float32).reshape(-1, 2)
        pts = np.concatenate([kept, generic])
        if len(pts) < self.config.min_points:
            return False
        kept_ids = t.seed_ids if seeds is None else self._new_ids(len(kept))
        t.ids = np.concatenate([kept_ids, self._new_ids(len(generic))])
        t.anchor_corners = corners_full.astype(np.float64).copy()
        t.corners_px = t.anchor_corners.copy()
        t.anchor_pts = pts.copy()
        t.pts = pts.copy()
        t.is_seed = np.arange(len(pts)) < len(kept)
        t.seeded = len(pts)
        t.inliers = len(pts)
        return True

    def _new_ids(self, n: int) -> np.ndarray:
        return np.fromiter(itertools.islice(self._point_ids, n), np.int64, n)

    @staticmethod
    def _inherit_ids(new: Track2D, old: Track2D, radius_px: float = 1.0) -> None:
        """A recognition's seeds that land (within ``radius_px`` working pixels, mutually
        nearest) on the seeds of the track they replace take those seeds' identities: the
        same model keypoints found again, the same points on the object."""
        a, b = new.seeds, old.seeds
        if len(a) == 0 or len(b) == 0:
            return
        d2 = ((a[:, None, :] - b[None, :, :]) ** 2).sum(axis=2)
        ab, ba = d2.argmin(axis=1), d2.argmin(axis=0)
        ia = np.flatnonzero(
            (ba[ab] == np.arange(len(a))) & (d2[np.arange(len(a)), ab] <= radius_px**2)
        )
        if ia.size:
            seed_idx = np.flatnonzero(new.is_seed)
            new.ids[seed_idx[ia]] = old.seed_ids[ab[ia]]

    def _seeds_of(self, d: Any, shape: tuple[int, ...]) -> np.ndarray | None:
        """A recognition's inliers in working pixels (at most `max_seeds`, those inside the
        image), or None when it gave none; malformed ones are counted and ignored."""
        raw = _get(d, "seeds_px")
        if raw is None:
            raw = _get(d, "inlier_xy")
        if raw is None or self.config.max_seeds == 0:
            return None
        try:
            s = np.asarray(raw, np.float64).reshape(-1, 2)
        except (TypeError, ValueError) as exc:
            self.stats["bad_seeds"] += 1
            log.warning("event=bad_seeds label=%s error=%r", _get(d, "label"), str(exc))
            return None
        s = s[np.all(np.isfinite(s), axis=1)] * self.config.scale
        h, w = shape[:2]
        s = s[(s[:, 0] >= 0) & (s[:, 0] <= w - 1) & (s[:, 1] >= 0) & (s[:, 1] <= h - 1)]
        if len(s) > self.config.max_seeds:
            s = s[np.linspace(0, len(s) - 1, self.config.max_seeds).astype(np.int64)]
        return s

    def _fit(self, t: Track2D, frame_shape: tuple[int, int]) -> bool:
        """Corners from the anchor → current homography; False when implausible."""
        c = self.config
        if len(t.pts) < c.min_points:
            self.stats["lost_points"] += 1
            return False
        H, inl = cv2.findHomography(
            t.anchor_pts.astype(np.float32), t.pts.astype(np.float32), cv2.RANSAC, c.ransac_px
        )
        if H is None or inl is None or int(inl.sum()) < c.min_points:
            self.stats["lost_points"] += 1
            return False
        keep = inl.ravel().astype(bool)
        t.keep(keep)
        # H maps working pixels; corners are full-size: S⁻¹ H S.
        s = c.scale
        S = np.diag([s, s, 1.0])
        Hf = np.linalg.inv(S) @ H @ S
        corners = cv2.perspectiveTransform(t.anchor_corners.reshape(1, 4, 2), Hf).reshape(4, 2)
        a0, a1 = _area(t.anchor_corners), _area(corners)
        h, w = frame_shape
        if (
            not np.all(np.isfinite(corners))
            or a0 <= 0
            or not (1.0 / c.max_area_change <= a1 / a0 <= c.max_area_change)
            or not _plausible(corners, (h / s, w / s), c.min_angle_deg)
        ):
            self.stats["lost_shape"] += 1
            return False
        t.corners_px = corners
        t.inliers = int(keep.sum())
        return True

    # -- the two entry points ----------------------------------------------------------------

    def step(self, seq: int, image: np.ndarray) -> list[Track2D]:
        """Move every live track into frame ``seq`` (the next frame, BGR or gray, full size)."""
        gray = self._gray(image)
        prev = self._grays.get(self.seq) if self.seq is not None else None
        if prev is not None and prev.shape != gray.shape:
            # The image size changed (a new camera mode, a malformed frame): nothing carries
            # over, neither the tracks nor the kept images a late recognition would use.
            self.stats["lost_resized"] += len(self.tracks)
            self.tracks = []
            self._grays.clear()
            prev = None
        self._grays[seq] = gray
        while len(self._grays) > self.config.history:
            self._grays.popitem(last=False)
        self.seq = seq
        alive: list[Track2D] = []
        for t in self.tracks:
            if prev is None:
                continue
            p1, good = self._flow(prev, gray, t.pts)
            t.pts = p1
            t.keep(good)
            t.seq = seq
            if not self._fit(t, gray.shape):
                continue
            if len(t.pts) < self.config.reseed_fraction * t.seeded and not self._anchor(
                t, gray, t.corners_px
            ):
                self.stats["lost_points"] += 1
                continue
            alive.append(t)
        self.tracks = alive
        return list(self.tracks)

    def recognized(self, seq: int, detections: Iterable[Any]) -> None:
        """Merge a recognition result of frame ``seq`` (≤ the last stepped frame).

        Each detection (anything with ``label``, ``score``, ``corners_px``, and optionally its
        homography inliers ``seeds_px`` or ``inlier_xy``, full-size pixels of frame ``seq``) is
        carried from frame ``seq`` to the current frame through the kept images; one that
        overlaps a live track of its label re-anchors that track (its inliers replace the old
        ones), the others start new tracks. Live tracks in view at ``seq`` that the recognition
        did not find count a miss.
        """
        if self.seq is None or seq not in self._grays:
            self.stats["late_dropped"] += 1
            return
        frames = [s for s in self._grays if s >= seq]
        current = self._grays[self.seq]
        found: list[Track2D] = []
        for d in detections:
            corners = np.asarray(_get(d, "corners_px"), np.float64).reshape(4, 2)
            t = Track2D(
                key=0,
                label=str(_get(d, "label")),
                score=float(_get(d, "score")),
                corners_px=corners,
                inliers=int(_get(d, "inliers", 0) or 0),
                recognized_seq=seq,
                seq=seq,
                known_size_m=_get(d, "known_size_m"),
            )
            seeds = self._seeds_of(d, self._grays[seq].shape)
            t.has_seeds = seeds is not None
            if not self._anchor(t, self._grays[seq], corners, seeds):
                continue
            for a, b in itertools.pairwise(frames):
                p1, good = self._flow(self._grays[a], self._grays[b], t.pts)
                t.pts = p1
                t.keep(good)
                if len(t.pts) < self.config.min_points:
                    break
            t.seq = self.seq
            if not self._fit(t, current.shape) or not self._anchor(t, current, t.corners_px):
                continue
            found.append(t)
        matched: set[int] = set()
        for t in found:
            best, best_iou = None, self.config.match_iou
            for live in self.tracks:
                if live.label != t.label or live.key in matched:
                    continue
                iou = box_iou(live.corners_px, t.corners_px)
                if _centre_inside(live.corners_px, t.corners_px):
                    iou = max(iou, self.config.match_iou)
                if iou >= best_iou:
                    best, best_iou = live, iou
            if best is not None:
                matched.add(best.key)
                t.key = best.key
                self._inherit_ids(t, best)
                self.tracks[self.tracks.index(best)] = t
            elif len(self.tracks) < self.config.max_tracks:
                t.key = next(self._keys)
                matched.add(t.key)
                self.tracks.append(t)
        alive = []
        for live in self.tracks:
            if live.key not in matched and live.recognized_seq < seq:
                live.misses += 1
                if live.misses > self.config.miss_limit:
                    self.stats["lost_missed"] += 1
                    continue
            elif live.key in matched:
                live.misses = 0
            alive.append(live)
        self.tracks = alive


def _get(d: Any, name: str, default: Any = None) -> Any:
    return d.get(name, default) if isinstance(d, dict) else getattr(d, name, default)


def as_dicts(tracks: Sequence[Track2D], scale: float = 0.5) -> list[dict[str, Any]]:
    """Tracks as the 2D results the 3D stage takes.

    Each has label, score, corners_px, inliers, recognized_seq, track_key (the tracker's
    identity of the object), seed_ids (each seed's point identity), known_size_m (the
    recognition's, or None) and seeds_px: the
    recognition's inliers still tracked, full-size pixels (fewer as points are lost; the 3D
    stage says ``too_few_seeds`` below its ``min_seeds``), or None when the recognition gave
    none (the quadrilateral-based selection then decides alone, as for a quad by hand). The
    generic corners are never seeds: over a grown quadrilateral many lie on the background.

    Args:
        tracks: the live tracks.
        scale: the tracker's working scale.
    """
    return [
        {
            "label": t.label,
            "score": t.score,
            "corners_px": t.corners_px,
            "inliers": t.inliers,
            "recognized_seq": t.recognized_seq,
            "seeds_px": np.round(t.seeds / scale, 1).tolist() if t.has_seeds else None,
            "track_key": t.key,
            "seed_ids": t.seed_ids.tolist() if t.has_seeds else None,
            "known_size_m": t.known_size_m,
        }
        for t in tracks
    ]
