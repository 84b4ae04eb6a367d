"""Tracking: a stable id per physical object across frames, box smoothing, time-to-live."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from wheelchair_perception.schemas.detections import Detection


class TrackerConfig(BaseModel):
    """Association gates, smoothing and time-to-live."""

    model_config = ConfigDict(extra="forbid")

    gate_m: float = Field(default=0.5, gt=0, description="Max 3D centre jump between frames, m.")
    gate_px: float = Field(default=80.0, gt=0, description="Max 2D centre jump without 3D, px.")
    apparent_speed_mps: float = Field(
        default=1.5,
        ge=0,
        description="Gate growth per second since last seen, m/s: the chair's own motion "
        "(driving and turning) moves objects in the camera frame.",
    )
    apparent_speed_pxps: float = Field(
        default=400.0, ge=0, description="The same for 2D-only association, px/s."
    )
    alpha: float = Field(default=0.4, gt=0, le=1, description="EMA weight of a new measurement.")
    ttl_s: float = Field(default=1.5, gt=0, description="Withdraw a track unseen for this long.")


@dataclass
class Track:
    """One physical object followed across frames."""

    id: int
    label: str
    last: Detection
    last_seen_ns: int
    hits: int = 1
    center: np.ndarray | None = None
    size: np.ndarray | None = None
    yaw_deg: float | None = None
    history: list[int] = field(default_factory=list)
    #: When it was last updated, by this host's monotonic clock, s: the age of a track whose
    #: stamp is ahead of the wall clock (the clock was set back) cannot be read from stamps.
    seen_mono_s: float = field(default_factory=time.monotonic)


def _center_px(d: Detection) -> np.ndarray:
    return np.asarray(d.corners_px, dtype=np.float64).mean(axis=0)


def _yaw_blend(old: float, new: float, alpha: float) -> float:
    # Box yaw is defined modulo 180°: blend along the shorter way round.
    diff = (new - old + 90.0) % 180.0 - 90.0
    out = old + alpha * diff
    return (out + 90.0) % 180.0 - 90.0 if not -90.0 < out <= 90.0 else out


class Tracker:
    """Greedy nearest-neighbour association per label, by 3D box centre and by 2D quad centre."""

    def __init__(
        self, config: TrackerConfig | None = None, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.config = config or TrackerConfig()
        self.tracks: dict[int, Track] = {}
        self._next_id = 1
        self._clock = clock

    def _distance(self, t: Track, d: Detection, stamp_ns: int) -> float:
        """Distance in units of the gate (≤ 1 may associate)."""
        dt_s = max(0.0, (stamp_ns - t.last_seen_ns) / 1e9)
        c = self.config
        dist_px = float(np.linalg.norm(_center_px(t.last) - _center_px(d)))
        cost = dist_px / (c.gate_px + c.apparent_speed_pxps * dt_s)
        if t.center is not None and d.center_m is not None:
            # Either cue may carry the association: a bad depth estimate on one frame must
            # not split a track that the image still follows.
            dist = float(np.linalg.norm(t.center - np.asarray(d.center_m)))
            cost = min(cost, dist / (c.gate_m + c.apparent_speed_mps * dt_s))
        return cost

    def update(self, detections: list[Detection], stamp_ns: int) -> list[Detection]:
        """Assign ids (and smoothed boxes) to one frame's detections.

        Args:
            detections: the frame's detections, any order.
            stamp_ns: the frame's capture time.

        Returns:
            The detections with ``id`` set and 3D fields smoothed, in the input order.
        """
        self.expire(stamp_ns)
        pairs: list[tuple[float, int, int]] = []
        for i, d in enumerate(detections):
            for tid, t in self.tracks.items():
                if t.label == d.label:
                    cost = self._distance(t, d, stamp_ns)
                    if cost <= 1.0:
                        pairs.append((cost, i, tid))
        pairs.sort()
        assigned: dict[int, int] = {}
        used: set[int] = set()
        for _, i, tid in pairs:
            if i in assigned or tid in used:
                continue
            assigned[i] = tid
            used.add(tid)
        out: list[Detection] = []
        for i, d in enumerate(detections):
            found = assigned.get(i)
            if found is None:
                tid = self._next_id
                self._next_id += 1
                self.tracks[tid] = Track(
                    id=tid, label=d.label, last=d, last_seen_ns=stamp_ns, hits=0
                )
            else:
                tid = found
            out.append(self._absorb(self.tracks[tid], d, stamp_ns))
        return out

    def _absorb(self, t: Track, d: Detection, stamp_ns: int) -> Detection:
        a = self.config.alpha
        update: dict[str, object] = {"id": t.id}
        if d.center_m is not None and d.size_m is not None:
            c, s = np.asarray(d.center_m), np.asarray(d.size_m)
            if t.center is None or t.size is None:
                t.center, t.size, t.yaw_deg = c, s, d.yaw_deg
            else:
                shift = (1 - a) * (t.center - c)
                t.center = c + shift
                t.size = a * s + (1 - a) * t.size
                if d.yaw_deg is not None and t.yaw_deg is not None:
                    t.yaw_deg = _yaw_blend(t.yaw_deg, d.yaw_deg, a)
                update["center_m"] = tuple(float(v) for v in t.center)
                update["size_m"] = tuple(float(v) for v in t.size)
                if t.yaw_deg is not None and math.isfinite(t.yaw_deg):
                    update["yaw_deg"] = float(t.yaw_deg)
                if d.corners_m is not None:
                    update["corners_m"] = [
                        tuple(float(x) for x in np.asarray(p) + shift) for p in d.corners_m
                    ]
        smoothed = d.model_copy(update=update)
        t.last, t.last_seen_ns = smoothed, stamp_ns
        t.seen_mono_s = self._clock()
        t.hits += 1
        return smoothed

    def expire(self, now_ns: int, future_tolerance_ns: int | None = None) -> list[Track]:
        """Withdraw tracks unseen for ``ttl_s``; returns them.

        Args:
            now_ns: the time to judge by, ns since epoch: a frame's stamp (the stream's own
                timeline) or this host's wall clock.
            future_tolerance_ns: given with the wall clock: a track last seen more than this
                ahead of ``now_ns`` (the clock was set back after it was seen) is judged by the
                monotonic clock instead, so that it is withdrawn ``ttl_s`` after its last update
                and does not outlive the jump.
        """
        ttl_ns = int(self.config.ttl_s * 1e9)
        mono = self._clock()

        def unseen(t: Track) -> bool:
            if future_tolerance_ns is not None and t.last_seen_ns - now_ns > future_tolerance_ns:
                return mono - t.seen_mono_s > self.config.ttl_s
            return now_ns - t.last_seen_ns > ttl_ns

        gone = [t for t in self.tracks.values() if unseen(t)]
        for t in gone:
            del self.tracks[t.id]
        return gone

    def latest_by_label(self) -> dict[str, Detection]:
        """The most recently seen live detection of each label."""
        best: dict[str, Track] = {}
        for t in self.tracks.values():
            if t.label not in best or t.last_seen_ns > best[t.label].last_seen_ns:
                best[t.label] = t
        return {label: t.last for label, t in best.items()}
