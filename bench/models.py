"""Models with 1, 5 and 10 trained classes for ``perception bench pipeline`` (cached).

The demo's five furniture classes come from the synthetic driver's training views; the other
five are photos bundled with scikit-image, each expanded into its 15° multi-view set. None of
them is a texture of the synthetic room the benchmark renders (``drivers.synthetic.materials.
TEXTURES`` puts astronaut on the door, coffee on the desk, chelsea on the cabinet …; page and brick
cover clutter, which the room has none of), so with 10 classes the extra five only
cost what they cost (vocabulary, SVM, verification of wrong candidates) and any detection of
them is false.
"""

from __future__ import annotations

import logging
import os
import sys
import tempfile
from pathlib import Path

from .demo import DEMO_LABELS, MODEL_RECIPE, cache_dir, demo_model, recipe_digest

log = logging.getLogger(__name__)

#: The classes of each benchmark model, in the order they are added.
ONE_CLASS = ("door",)
PHOTO_CLASSES = ("page", "logo", "brick", "retina", "horse")


def labels_for(n_classes: int) -> tuple[str, ...]:
    """The classes of the n-class benchmark model (1, 5 or 10)."""
    if n_classes == 1:
        return ONE_CLASS
    if n_classes == len(DEMO_LABELS):
        return tuple(DEMO_LABELS)
    if n_classes == len(DEMO_LABELS) + len(PHOTO_CLASSES):
        return (*DEMO_LABELS, *PHOTO_CLASSES)
    raise ValueError(f"n_classes={n_classes}: expected 1, 5 or 10")


def bench_model(n_classes: int, progress: bool = True) -> Path:
    """The n-class model (trained and cached on first use; 5 = the demo's own model)."""
    labels = labels_for(n_classes)
    if labels == tuple(DEMO_LABELS):
        return demo_model(progress)
    recipe = {**MODEL_RECIPE, "labels": list(labels), "photos": "synthesize_views-15deg"}
    digest = recipe_digest(recipe)
    out = cache_dir() / "models" / f"bench-{n_classes}-{digest}"
    if (out / "manifest.json").exists():
        return out
    print(f"training the {n_classes}-class benchmark model (first use only) into {out} …")
    _train(labels, out)
    return out


def _train(labels: tuple[str, ...], out: Path) -> None:
    import cv2
    import numpy as np
    from tqdm import tqdm
    from wheelchair_perception.drivers.synthetic.scene import build_scene
    from wheelchair_perception.service.vision2d.augment import synthesize_views
    from wheelchair_perception.service.vision2d.bof import BagOfFeatures
    from wheelchair_perception.service.vision2d.datasets import load_caltech, skimage_photo
    from wheelchair_perception.service.vision2d.features import FeatureConfig
    from wheelchair_perception.service.vision2d.model import TrainingImage, train_recognizer
    from wheelchair_perception.service.vision2d.store import save_model

    assert MODEL_RECIPE["descriptor"] == "sift"
    demo_model(progress=True)  # renders the furniture views into the cache if needed
    views_root = next((cache_dir() / "views").glob("synthetic-*"))
    items: list[TrainingImage] = []
    furniture = [lab for lab in labels if lab in DEMO_LABELS]
    with tempfile.TemporaryDirectory() as tmp:
        for lab in furniture:
            os.symlink(views_root / lab, Path(tmp) / lab)
        if furniture:
            items += [
                TrainingImage(s.load(), s.label, s.corners_px, name=s.path.name)
                for s in load_caltech(tmp)
            ]
    # The scene the pipeline bench renders (its clutter textures are never in it).
    in_room = {m.photo for m in build_scene("room").materials.materials if m.photo}
    for lab in labels:
        if lab in DEMO_LABELS:
            continue
        assert lab not in in_room, f"{lab} is a texture of the room"
        photo = skimage_photo(lab)
        s = 400 / max(photo.shape[:2])
        photo = cv2.resize(photo, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
        for i, v in enumerate(synthesize_views(photo)):
            items.append(TrainingImage(v.image, lab, np.asarray(v.corners_px), name=f"{lab}_{i}"))
    config = FeatureConfig(descriptor="sift", max_features=1000)  # as MODEL_RECIPE
    with tqdm(total=len(items), desc="features", unit="img", file=sys.stderr) as bar:
        model, summary = train_recognizer(
            items,
            feature_config=config,
            bof=BagOfFeatures(2000, random_state=0),
            progress=bar.update,
            metadata={"bench_labels": list(labels)},
        )
    save_model(model, out)  # atomic: a temporary sibling renamed into place
    log.info("event=bench_model classes=%d images=%d", len(summary.classes), len(items))
