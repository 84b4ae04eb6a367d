"""One frame in, one DetectionSet out: the 2D and 3D modules composed; pure, no transport."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from concurrent.futures import Executor
from pathlib import Path
from typing import Any, Protocol

from pydantic import BaseModel, ConfigDict, Field
from wheelchair_perception.schemas.detections import Detection, DetectionSet
from wheelchair_perception.schemas.frames import RgbdFrame

log = logging.getLogger(__name__)


class Detector2D(Protocol):
    """What the pipeline needs from the 2D module (``service.vision2d.model.Recognizer``)."""

    @property
    def classes(self) -> list[str]: ...

    def detect(self, image_bgr: Any, *, timings: dict[str, float] | None = None) -> list[Any]: ...


class PipelineConfig(BaseModel):
    """Per-frame processing options."""

    model_config = ConfigDict(extra="forbid")

    max_objects: int = Field(default=8, ge=0, le=64, description="3D work for at most N objects.")
    min_score: float = Field(default=0.0, ge=0, le=1, description="Drop 2D results below this.")
    locate: dict[str, Any] = Field(
        default_factory=dict, description="service.vision3d LocateConfig fields (overrides)."
    )
    structures: dict[str, Any] | None = Field(
        default_factory=dict,
        description="service.structures StructuresConfig fields (overrides): the doorway, "
        "desk and bed detectors run on every frame; None turns them off.",
    )
    structures_hz: float = Field(
        default=5.0,
        ge=0,
        description="The structure detectors run on at most this many frames a second (by "
        "the frames' stamps; 0 = every frame): at 30 Hz input every sixth frame, at 5 Hz or "
        "less every frame. They cost 11-22 ms a frame on one core: on every frame of a 30 Hz "
        "stream they took the tracking worker past its frame period (bench pipeline, 10 "
        "classes: 176 of 900 frames lost, p95 360 ms; at 10 Hz 43 lost, p95 323 ms); doors, "
        "desks and beds do not move, and the controller votes over sightings at 5 Hz.",
    )
    locate_hz: float = Field(
        default=10.0,
        ge=0,
        description="Tracked mode: the 3D stage of each tracked object runs at most this many "
        "times a second (by the frames' stamps; 0 = every frame); between, its box is carried "
        "by the planar rigid motion of its tracked seeds (service.vision3d.carry), or measured "
        "when they do not agree on one.",
    )
    carry: dict[str, Any] = Field(
        default_factory=dict,
        description="service.vision3d.carry CarryConfig fields (overrides): when a box may be "
        "carried by its points.",
    )
    frame_features: dict[str, Any] | None = Field(
        default=None,
        description="FeatureConfig fields for the live frames' features only (the model's "
        'views keep theirs), e.g. {"pyramid_scale": 0.5, "sift_sigma": 1.0, '
        '"max_features": 800}: full recognition 37-45 ms instead of 115-150 ms a frame at '
        "recall -0.5 points on the speed bench, corners 0.24 % of the diagonal instead of "
        "0.09 %, time to first detection p95 about 200 ms instead of 280-380 ms; but the room "
        "tour's far door is lost: the service's recall there 0.60-0.63 instead of 0.80-0.82 "
        "(docs/PERFORMANCE.md). None: the model's.",
    )
    flann_checks: int | None = Field(
        default=None,
        ge=1,
        description="FLANN checks of the multi-view verification (None: the model's; models "
        "trained before 18 Dec 2026 say 64, later ones 16).",
    )
    structure_kinds: dict[str, str] = Field(
        default_factory=lambda: {"door": "door", "desk": "desk", "bed": "bed"},
        description="The structure kind of each 2D label that is one: a 2D detection and a "
        "geometric one of that kind and place are published as one Detection.",
    )


class Pipeline:
    """Recognition, detection, extraction and estimation for one frame.

    Args:
        recognizer: the 2D module (features → BoF → multi-view verification); None for a
            pipeline that only runs the 3D stage of 2D results it is given (the tracked path).
        config: pipeline options.
    """

    def __init__(self, recognizer: Detector2D | None, config: PipelineConfig | None = None) -> None:
        from .structures import StructuresConfig
        from .vision3d.locate import LocateConfig

        self.recognizer = recognizer
        self.config = config or PipelineConfig()
        tune = getattr(recognizer, "tune_frames", None)
        if tune is not None:
            tune(self.config.frame_features, self.config.flann_checks)
        elif recognizer is not None and (self.config.frame_features or self.config.flann_checks):
            raise ValueError("frame_features / flann_checks: this 2D module has no tune_frames")
        self.locate_config = LocateConfig(**self.config.locate)
        st = self.config.structures
        self.structures_config = None if st is None else StructuresConfig(**st)
        self._structures_stamp_ns: int | None = None

    @classmethod
    def from_model(cls, model_dir: Path | str, config: PipelineConfig | None = None) -> Pipeline:
        """Load a trained 2D model directory (``perception train``) into a pipeline."""
        from .vision2d.store import load_model

        return cls(load_model(Path(model_dir)), config)

    def detect_2d(self, frame: RgbdFrame, timings: dict[str, float]) -> list[Any]:
        """The 2D stage: every trained object verified in the color image."""
        stage: dict[str, float] = {}
        if self.recognizer is None:
            raise RuntimeError("this pipeline has no 2D model (it only runs the 3D stage)")
        dets = self.recognizer.detect(frame.color_array(), timings=stage)
        for k, v in stage.items():
            timings[f"2d.{k}"] = v
        dets = [d for d in dets if d.score >= self.config.min_score]
        return dets[: self.config.max_objects]

    def prepare_3d(self, frame: RgbdFrame) -> Any:
        """The per-frame part of the 3D stage (depth in metres, level frame)."""
        from .vision3d.locate import prepare_frame

        return prepare_frame(frame, config=self.locate_config)

    def locate_one(self, prepared: Any, det2d: Any) -> tuple[Detection, dict[str, float]]:
        """The per-object part of the 3D stage; never raises (a reason instead)."""
        from .vision3d.locate import locate_object

        timings: dict[str, float] = {}
        return locate_object(prepared, det2d, config=self.locate_config, timings=timings), timings

    @property
    def geometry(self) -> bool:
        """True when the structure detectors run (on every `structures_every`-th frame)."""
        return self.structures_config is not None

    def geometry_on(self, frame: RgbdFrame) -> bool:
        """True when the structure detectors run on this frame: at most `structures_hz` times a
        second of the frames' stamps (every frame of a slower stream, or an earlier stamp)."""
        if self.structures_config is None:
            return False
        hz = self.config.structures_hz
        last = self._structures_stamp_ns
        due = hz <= 0 or last is None or not 0 <= frame.stamp_ns - last < 1e9 / hz * 0.95
        if due:
            self._structures_stamp_ns = frame.stamp_ns
        return due

    def detect_structures(self, prepared: Any) -> tuple[list[Detection], dict[str, float]]:
        """The geometric detectors on a prepared frame; never raises (nothing instead)."""
        from .structures import detect_structures

        timings: dict[str, float] = {}
        if self.structures_config is None:
            return [], timings
        t = time.perf_counter()
        try:
            found = detect_structures(
                prepared,
                config=self.structures_config,
                chair=self.locate_config.chair,
                timings=timings,
            )
        except Exception as exc:  # the 2D detections of the frame still go out
            log.warning("event=structures_failed error=%r", exc)
            found = []
        timings["structures"] = (time.perf_counter() - t) * 1e3
        return found, timings

    def process(self, frame: RgbdFrame, executor: Executor | None = None) -> DetectionSet:
        """Process one frame.

        Args:
            frame: a color + registered depth pair.
            executor: when given, the 3D frame preparation overlaps the 2D stage and the
                objects are located in parallel (OpenCV and numpy release the GIL).

        Returns:
            The DetectionSet of the frame (empty when none of the trained objects is seen).
        """
        t0 = time.perf_counter()
        timings: dict[str, float] = {}
        if executor is not None:
            prep_future = executor.submit(self._timed_prepare, frame)
            dets2d = self.detect_2d(frame, timings)
            prepared, t_prep = prep_future.result()
        else:
            dets2d = self.detect_2d(frame, timings)
            need = dets2d or self.geometry_on(frame)
            prepared, t_prep = self._timed_prepare(frame) if need else (None, 0.0)
        timings["3d.prepare"] = t_prep
        return self.finish(frame, dets2d, timings, t0, executor, prepared)

    def finish(
        self,
        frame: RgbdFrame,
        dets2d: list[Any],
        timings: dict[str, float],
        t0: float,
        executor: Executor | None = None,
        prepared: Any = None,
        carried: dict[int, Detection] | None = None,
        on_located: Callable[[int, Detection], None] | None = None,
    ) -> DetectionSet:
        """The 3D stage of a frame's 2D results and its structures, and its DetectionSet.

        ``carried`` holds the results, by index, of the objects the 3D stage is not run on
        (boxes carried from an earlier frame); ``on_located(i, detection)`` is told each of
        the others' results."""
        carried = carried or {}
        todo = [i for i in range(len(dets2d)) if i not in carried]
        geometry = self.geometry_on(frame)
        if (todo or geometry) and prepared is None:
            prepared, timings["3d.prepare"] = self._timed_prepare(frame)
        timings.setdefault("3d.prepare", 0.0)
        t3 = time.perf_counter()
        located: list[tuple[Detection, dict[str, float]]]
        structures: tuple[list[Detection], dict[str, float]] = ([], {})
        if executor is not None and (len(todo) > 1 or (todo and geometry)):
            future = executor.submit(self.detect_structures, prepared) if geometry else None
            located = list(executor.map(lambda i: self.locate_one(prepared, dets2d[i]), todo))
            if future is not None:
                structures = future.result()
        else:
            located = [self.locate_one(prepared, dets2d[i]) for i in todo]
            if geometry:
                structures = self.detect_structures(prepared)
        mine = dict(zip(todo, located, strict=True))
        if on_located is not None:
            for i, (det, _) in mine.items():
                on_located(i, det)
        results = [mine[i] if i in mine else (carried[i], {}) for i in range(len(dets2d))]
        return self.assemble(frame, results, timings, t0, t3, structures)

    def assemble(
        self,
        frame: RgbdFrame,
        results: list[tuple[Detection, dict[str, float]]],
        timings: dict[str, float],
        t0: float,
        t3: float,
        structures: tuple[list[Detection], dict[str, float]] | None = None,
    ) -> DetectionSet:
        """The DetectionSet of located objects and the frame's structures (fused with them
        where they are the same object): ``3d.objects`` is the time since ``t3`` (the 3D
        stage's start, wherever the objects were located), ``total`` since ``t0``."""
        from .structures.fusion import fuse, one_per_object

        now = time.perf_counter()
        located: list[Detection] = []
        for det, obj_t in results:
            located.append(det)
            for k, v in obj_t.items():
                timings[f"3d.{k}"] = timings.get(f"3d.{k}", 0.0) + v
        found, st_t = structures or ([], {})
        timings.update(st_t)
        detections = one_per_object(fuse(located, found, kinds=self.config.structure_kinds))
        timings["3d.objects"] = (now - t3) * 1e3
        timings["total"] = (now - t0) * 1e3
        return DetectionSet(
            robot=frame.robot,
            frame_id=frame.frame_id,
            seq=frame.seq,
            stamp_ns=frame.stamp_ns,
            detections=detections,
            timings_ms={k: round(v, 3) for k, v in timings.items()},
        )

    def _timed_prepare(self, frame: RgbdFrame) -> tuple[Any, float]:
        t = time.perf_counter()
        prepared = self.prepare_3d(frame)
        return prepared, (time.perf_counter() - t) * 1e3


class TrackedPipeline:
    """The per-frame fast path: recognized objects carried by optical flow, then the 3D stage.

    Full recognition runs elsewhere (another process, a few frames behind) and hands its
    results to :meth:`recognized`; :meth:`process` runs on every frame in order and costs the
    tracking (a few ms) plus the 3D stage of the objects in view.

    Args:
        pipeline: the full pipeline (its 3D stage and configuration are reused).
        tracker: the optical-flow tracker (``service.vision2d.quadtrack.QuadTracker``).
    """

    def __init__(self, pipeline: Pipeline, tracker: Any = None) -> None:
        from .vision2d.quadtrack import QuadTracker
        from .vision3d.carry import Carrier, CarryConfig

        self.pipeline = pipeline
        self.tracker = tracker if tracker is not None else QuadTracker()
        self.carrier = Carrier(pipeline.config.locate_hz, CarryConfig(**pipeline.config.carry))

    def recognized(self, seq: int, detections: list[Any]) -> None:
        """A recognition result of frame ``seq`` (an earlier or the latest processed frame)."""
        self.tracker.recognized(seq, detections)

    def track(self, frame: RgbdFrame) -> list[dict[str, Any]]:
        """The live objects carried into this frame (2D results for the 3D stage)."""
        from .vision2d.quadtrack import as_dicts

        tracks = self.tracker.step(frame.seq, frame.color_array())
        return as_dicts(tracks, self.tracker.config.scale)[: self.pipeline.config.max_objects]

    def plan_3d(
        self, frame: RgbdFrame, dets2d: list[dict[str, Any]], timings: dict[str, float]
    ) -> tuple[dict[int, Detection], list[int]]:
        """The objects whose boxes are carried into this frame, and those to locate."""
        t = time.perf_counter()
        carried, todo = self.carrier.plan(
            frame.stamp_ns, frame.depth_array(), frame.intrinsics, frame.mount, dets2d
        )
        timings["3d.carry"] = (time.perf_counter() - t) * 1e3
        return carried, todo

    def located(self, frame: RgbdFrame, det2d: dict[str, Any], detection: Detection) -> None:
        """The 3D stage's result for an object :meth:`plan_3d` left to locate."""
        self.carrier.located(frame.stamp_ns, det2d, detection)

    def process(self, frame: RgbdFrame, executor: Executor | None = None) -> DetectionSet:
        """Carry the live objects into this frame and locate them in 3D (or carry their
        boxes, between the 3D stage's runs: `PipelineConfig.locate_hz`)."""
        t0 = time.perf_counter()
        dets2d = self.track(frame)
        timings: dict[str, float] = {"2d.track": (time.perf_counter() - t0) * 1e3}
        carried, _ = self.plan_3d(frame, dets2d, timings)
        return self.pipeline.finish(
            frame,
            dets2d,
            timings,
            t0,
            executor,
            carried=carried,
            on_located=lambda i, det: self.located(frame, dets2d[i], det),
        )
