"""perception train → detect → evaluate on a tiny dataset, and clean exits on bad input."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from wheelchair_perception.service import cli2d as cli
from wheelchair_perception.service.vision2d.datasets import (
    benchmark_scenes,
    negative_scenes,
    write_scenes,
)
from wheelchair_perception.service.vision2d.manifest import MANIFEST

LABELS = ["astronaut", "coins"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory, photos: dict[str, np.ndarray]) -> Path:
    root = tmp_path_factory.mktemp("ds")
    for lb in LABELS:
        (root / "train" / lb).mkdir(parents=True)
        cv2.imwrite(str(root / "train" / lb / "photo.png"), photos[lb])
    write_scenes(benchmark_scenes(2, 1, objects=photos, labels=LABELS), root / "test")
    (root / "test" / "none").mkdir()
    for i, sc in enumerate(negative_scenes(3, 1)):
        cv2.imwrite(str(root / "test" / "none" / f"n{i}.png"), sc.image)
    return root


@pytest.fixture(scope="module")
def trained(dataset: Path) -> Path:
    out = dataset / "model"
    rc = cli.train_main(
        [
            str(dataset / "train"),
            "--out",
            str(out),
            "--vocab-size",
            "60",
            "--max-features",
            "400",
            "--augment",
        ]
    )
    assert rc == 0
    return out


def test_train_detect_evaluate(
    trained: Path, dataset: Path, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    manifest = json.loads((trained / MANIFEST).read_text())
    assert manifest["classes"] == LABELS and len(manifest["training"]["dataset_sha256"]) == 64
    image = sorted((dataset / "test" / "coins").glob("*.png"))[0]
    capsys.readouterr()
    ann = tmp_path / "ann.png"
    assert (
        cli.detect_main(["--model", str(trained), str(image), "--json", "--annotate", str(ann)])
        == 0
    )
    doc = json.loads(capsys.readouterr().out)
    assert [d["label"] for d in doc["detections"]] == ["coins"]
    det = doc["detections"][0]
    assert set(det) == {"label", "score", "corners_px", "inliers"}
    assert np.asarray(det["corners_px"]).shape == (4, 2)
    assert {"features", "quantization", "svm", "matching", "homography"} <= set(doc["timings_ms"])
    assert cv2.imread(str(ann)) is not None
    assert cli.detect_main(["--model", str(trained), str(image)]) == 0
    assert "coins" in capsys.readouterr().out
    out = tmp_path / "eval"
    assert (
        cli.evaluate_main([str(dataset / "test"), "--model", str(trained), "--out", str(out)]) == 0
    )
    text = capsys.readouterr().out
    assert "error rate R" in text
    res = json.loads((out / "evaluation.json").read_text())
    assert res["rows"] == [*LABELS, "none"] and res["columns"] == [*LABELS, "none"]
    assert res["error_rate"] <= 0.25
    assert set(res["precision"]) == set(LABELS)
    assert (out / "confusion.png").stat().st_size > 0


def _fails(main, argv: list[str], capsys: pytest.CaptureFixture[str], *needles: str) -> None:  # type: ignore[no-untyped-def]
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err
    for n in needles:
        assert n in err


def test_bad_inputs_exit_2_with_a_clear_message(
    trained: Path, dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _fails(cli.train_main, [str(tmp_path), "--out", str(tmp_path / "m")], capsys, "empty dataset")
    (tmp_path / "ds" / "empty").mkdir(parents=True)
    _fails(
        cli.train_main,
        [str(tmp_path / "ds"), "--out", str(tmp_path / "m")],
        capsys,
        "empty class 'empty'",
    )
    cv2.imwrite(str(tmp_path / "ds" / "empty" / "flat.png"), np.full((80, 80, 3), 99, np.uint8))
    (tmp_path / "ds" / "ok").mkdir()
    cv2.imwrite(
        str(tmp_path / "ds" / "ok" / "a.png"),
        cv2.imread(str(dataset / "train" / "coins" / "photo.png")),
    )
    _fails(
        cli.train_main,
        [str(tmp_path / "ds"), "--out", str(tmp_path / "m"), "--vocab-size", "20"],
        capsys,
        "'empty'",
    )
    bad = tmp_path / "broken.png"
    bad.write_bytes(b"\x89PNG garbage")
    _fails(cli.detect_main, ["--model", str(trained), str(bad)], capsys, "broken.png")
    _fails(cli.detect_main, ["--model", str(tmp_path / "nomodel"), str(bad)], capsys, "nomodel")
    old = tmp_path / "old_model"
    old.mkdir()
    for f in trained.iterdir():
        (old / f.name).write_bytes(f.read_bytes())
    doc = json.loads((old / MANIFEST).read_text())
    doc["format_version"] = 0
    (old / MANIFEST).write_text(json.dumps(doc))
    image = sorted((dataset / "test" / "coins").glob("*.png"))[0]
    _fails(cli.detect_main, ["--model", str(old), str(image)], capsys, "version 0", "manifest.json")
    _fails(cli.evaluate_main, [str(tmp_path / "nodata"), "--model", str(trained)], capsys, "nodata")


def test_train_names_each_long_stage_on_stderr(
    dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """k-means, the SVMs and the view indexes each say when they start (issue 17.6)."""
    out = tmp_path / "m"
    args = [str(dataset / "train"), "--out", str(out), "--vocab-size", "20"]
    assert cli.train_main([*args, "--max-features", "200"]) == 0
    err = capsys.readouterr().err
    stages = [ln.split()[1] for ln in err.splitlines() if ln.startswith("[train] ")]
    assert stages == ["vocabulary:", "svm:", "views:"], err
    assert "k-means" in err and "20 words" in err
