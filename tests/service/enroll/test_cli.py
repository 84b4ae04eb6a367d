"""``perception enroll`` through the dispatcher: a recording in, a model out, bad input refused."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import pytest
from wheelchair_perception.clients.tools.record import RecordingWriter
from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.wire import encode
from wheelchair_perception.service.vision2d.store import load_model

from tests.helpers import Listener
from wheelchair_perception.cli import main

from .conftest import Pass


@pytest.fixture(scope="module")
def recording(cabinet_pass: Pass, tmp_path_factory: pytest.TempPathFactory) -> Path:
    writer = RecordingWriter(tmp_path_factory.mktemp("rec") / "cabinet")
    for frame in cabinet_pass.frames:
        writer.add_frame(frame)
    return writer.close()


def _error_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if not ln.startswith("[")]
    assert len(lines) == 1, err
    assert lines[0].startswith("perception enroll: error: ")
    return lines[0]


def test_enroll_a_recording_then_add_a_second_class(
    recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "model"
    assert main(["enroll", "cabinet", "--from", str(recording), "--out", str(out)]) == 0
    captured = capsys.readouterr()
    for stage in ("[read]", "[find]", "[follow]", "[train]", "[save]"):
        assert stage in captured.err
    assert "views" in captured.out and "viewpoints yaw" in captured.out
    assert load_model(out).classes == ["cabinet"]
    # The same pass as another class, by --box, added to the first model in place.
    box = "225,100,420,380"
    argv = ["enroll", "locker", "--from", str(recording), "--box", box, "--model", str(out)]
    assert main([*argv, "--out", str(out), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["found_by"] == "box" and doc["classes"] == ["cabinet", "locker"]
    model = load_model(out)
    assert model.classes == ["cabinet", "locker"]
    assert set(model.metadata["enrolled"]) == {"cabinet", "locker"}
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp left


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--box", "600,10,700,200"], "outside the 640x480 image"),
        (["--box", "1,2,3"], "four numbers"),
    ],
)
def test_bad_box(
    recording: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    extra: list[str],
    message: str,
) -> None:
    argv = ["enroll", "x", "--from", str(recording), "--out", str(tmp_path / "m"), *extra]
    assert main(argv) == 2
    assert message in _error_line(capsys.readouterr().err)
    assert not (tmp_path / "m").exists()


def test_empty_or_missing_recording(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "rgb.txt").write_text("# nothing\n")
    (empty / "depth.txt").write_text("# nothing\n")
    assert main(["enroll", "x", "--from", str(empty), "--out", str(tmp_path / "m")]) == 2
    assert "empty" in _error_line(capsys.readouterr().err)
    assert (
        main(["enroll", "x", "--from", str(tmp_path / "nope"), "--out", str(tmp_path / "m")]) == 2
    )
    assert "does not exist" in _error_line(capsys.readouterr().err)


def test_an_out_that_is_not_a_model_is_refused(
    recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "photos").mkdir()
    (tmp_path / "photos" / "holiday.png").write_bytes(b"x")
    argv = ["enroll", "x", "--from", str(recording), "--out", str(tmp_path / "photos")]
    assert main(argv) == 2
    assert "refusing to replace it" in _error_line(capsys.readouterr().err)
    assert (tmp_path / "photos" / "holiday.png").read_bytes() == b"x"


def test_live_enrolment_from_the_camera_key(
    cabinet_pass: Pass, tmp_path: Path, hub: Listener, capsys: pytest.CaptureFixture[str]
) -> None:
    """Frames published on the camera key (fresh stamps, 10 Hz, looped) are enrolled."""
    stop = threading.Event()

    def publish() -> None:
        i = 0
        while not stop.is_set():
            frame = cabinet_pass.frames[i % len(cabinet_pass.frames)]
            frame = frame.model_copy(update={"seq": i, "stamp_ns": time.time_ns()})
            hub.session.put(keys.camera_rgbd(), encode(frame))
            i += 1
            time.sleep(0.1)

    thread = threading.Thread(target=publish, daemon=True)
    thread.start()
    try:
        out = tmp_path / "m"
        argv = ["enroll", "cabinet", "--live", "--seconds", "60", "--max-frames", "12"]
        assert main([*argv, "--connect", hub.endpoint, "--out", str(out)]) == 0
    finally:
        stop.set()
        thread.join()
    err = capsys.readouterr().err
    assert "[record] 12 frames" in err
    assert load_model(out).classes == ["cabinet"]


def test_live_without_a_camera_fails_cleanly(
    tmp_path: Path, hub: Listener, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["enroll", "x", "--live", "--seconds", "1", "--connect", hub.endpoint]
    assert main([*argv, "--out", str(tmp_path / "m")]) == 2
    assert "is the capture running" in _error_line(capsys.readouterr().err)
