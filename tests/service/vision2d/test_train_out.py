"""`perception train --out DIR` never deletes the user's files; a model is replaced only whole.

Before: --out pointing at a folder of the user's files moved it aside and deleted it.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import wheelchair_perception.service.vision2d.store as store
from wheelchair_perception.service import cli2d as cli
from wheelchair_perception.service.vision2d.manifest import MANIFEST, MODEL_FILES
from wheelchair_perception.service.vision2d.model import Recognizer
from wheelchair_perception.service.vision2d.store import load_model, save_model

from tests.helpers import one_line_error


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory, photos: dict[str, np.ndarray]) -> Path:
    root = tmp_path_factory.mktemp("train")
    for label in ("astronaut", "coins"):
        (root / label).mkdir()
        cv2.imwrite(str(root / label / "photo.png"), photos[label])
    return root


def _user_folder(path: Path) -> dict[str, bytes]:
    """A folder of someone's files (one named like a model file, to be sure)."""
    (path / "thesis").mkdir(parents=True)
    files = {
        "notes.txt": b"my notes\n",
        "thesis/chapter1.tex": b"\\chapter{One}\n",
        MANIFEST: b'{"name": "my web app", "start_url": "/"}\n',
    }
    for name, data in files.items():
        (path / name).write_bytes(data)
    return files


def _assert_intact(path: Path, files: dict[str, bytes]) -> None:
    for name, data in files.items():
        assert (path / name).read_bytes() == data, name
    left = sorted(p.name for p in path.parent.iterdir() if p.name.startswith(f".{path.name}."))
    assert not left, f"temporary folders left behind: {left}"


def _train(dataset: Path, out: Path, *extra: str) -> list[str]:
    return [str(dataset), "--out", str(out), "--vocab-size", "20", "--max-features", "200", *extra]


def test_train_refuses_a_folder_of_user_files(
    dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "documents"
    files = _user_folder(out)
    assert cli.train_main(_train(dataset, out)) == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"perception train: error: {out} exists and is not a vision2d model")
    assert "--force" in lines[0]
    _assert_intact(out, files)


def test_train_refuses_a_model_folder_holding_other_files(
    model: Recognizer, dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = save_model(model, tmp_path / "model")
    (out / "evaluation.json").write_text("{}")
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert cli.train_main(_train(dataset, out)) == 2
    line = capsys.readouterr().err.strip()
    assert "also holds evaluation.json" in line and "\n" not in line
    _assert_intact(out, before)


def test_train_force_replaces_the_folder(
    dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "documents"
    _user_folder(out)
    assert cli.train_main(_train(dataset, out, "--force")) == 0, capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == sorted(MODEL_FILES)
    assert load_model(out).classes == ["astronaut", "coins"]


def test_train_accepts_a_new_path_an_empty_folder_and_a_model(
    dataset: Path, tmp_path: Path
) -> None:
    out = tmp_path / "new" / "model"
    assert cli.train_main(_train(dataset, out)) == 0
    first = (out / MANIFEST).read_bytes()
    assert cli.train_main(_train(dataset, out, "--seed", "1")) == 0  # a model: replaced
    assert (out / MANIFEST).read_bytes() != first
    empty = tmp_path / "empty"
    empty.mkdir()
    assert cli.train_main(_train(dataset, empty)) == 0
    assert load_model(empty).classes == ["astronaut", "coins"]


def test_the_cli_process_refuses_in_one_line(dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "documents"
    files = _user_folder(out)
    line = one_line_error("train", *_train(dataset, out))
    assert line.startswith("perception train: error: "), line
    _assert_intact(out, files)


def test_save_model_refuses_a_file(model: Recognizer, tmp_path: Path) -> None:
    target = tmp_path / "report.pdf"
    target.write_bytes(b"%PDF")
    with pytest.raises(FileExistsError, match="is not a folder"):
        save_model(model, target)
    assert target.read_bytes() == b"%PDF"


def test_a_failed_save_keeps_the_old_model(
    model: Recognizer, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = save_model(model, tmp_path / "model")
    before = {p.name: p.read_bytes() for p in out.iterdir()}

    def disk_full(path: Path, arrays: dict[str, np.ndarray]) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(store, "_savez", disk_full)
    with pytest.raises(OSError, match="No space"):
        save_model(model, out)
    _assert_intact(out, before)


def test_a_failed_swap_puts_the_old_model_back(
    model: Recognizer, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = save_model(model, tmp_path / "model")
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    real_replace = os.replace

    def failing_replace(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> None:
        if ".tmp-" in Path(src).name:  # the new model moving in
            raise OSError(5, "Input/output error")
        real_replace(src, dst)

    monkeypatch.setattr(store.os, "replace", failing_replace)
    with pytest.raises(OSError, match="Input/output"):
        save_model(model, out)
    monkeypatch.undo()
    _assert_intact(out, before)
    assert load_model(out).classes == model.classes


def test_the_old_model_is_removed_only_once_the_new_one_is_in_place(
    model: Recognizer, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = save_model(model, tmp_path / "model")
    seen: list[bool] = []
    real_remove = store._remove

    def remove(path: Path) -> None:
        # When the old model is deleted, a complete new one must already be at `out`.
        seen.append(all((out / name).is_file() for name in MODEL_FILES))
        real_remove(path)

    monkeypatch.setattr(store, "_remove", remove)
    save_model(model, out)
    assert seen == [True]
    assert not any(p.name.startswith(".model.") for p in tmp_path.iterdir())
    shutil.rmtree(out)
