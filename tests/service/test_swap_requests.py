"""ModelSwap.request without processes: who is answered, when, and with what.

A stand-in service (the few attributes ModelSwap uses) and stand-in worker handles: the paths of
a requested swap that a real serve reaches only by chance — a second request while one is in
flight, a candidate that never becomes ready — are driven here directly. The real processes and
the control key are tested in test_reload_control.py.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from types import SimpleNamespace
from typing import Any
from unittest import mock

import pytest
from wheelchair_perception.schemas.control import ReloadReply
from wheelchair_perception.service.daemon.config import ServeConfig
from wheelchair_perception.service.daemon.handles import WorkerHandle
from wheelchair_perception.service.daemon.swap import ModelSwap, model_id


def _model(path: Path, text: str) -> Path:
    path.mkdir()
    (path / "manifest.json").write_text(text)
    return path


def _handle(index: int, role: str) -> WorkerHandle:
    proc = mock.Mock(pid=None)
    return WorkerHandle(index=index, proc=proc, conn=mock.Mock(), role=role)  # type: ignore[arg-type]


class FakeService:
    """What ModelSwap touches of PerceptionService."""

    def __init__(self, model: Path) -> None:
        self.config = ServeConfig(model=model, reload_timeout_s=30.0)
        self.workers = [_handle(0, "track"), _handle(1, "recognize")]
        self.stats = SimpleNamespace(errors=Counter())
        self._loop = mock.Mock()
        self._idle = mock.Mock()
        self.spawned: list[tuple[int, str | None]] = []

    def _spawn(self, index: int, model: str | None = None) -> WorkerHandle:
        self.spawned.append((index, model))
        return _handle(index, "recognize")

    def _declare_worker(self, w: WorkerHandle) -> None:
        w.token = mock.Mock()

    def _complete(self, ticket: int | None, result: Any) -> None:
        pass


@pytest.fixture
def setup(tmp_path: Path) -> tuple[FakeService, ModelSwap, Path, Path]:
    own = _model(tmp_path / "own", '{"a": 1}')
    new = _model(tmp_path / "new", '{"b": 2}')
    service = FakeService(own)
    return service, ModelSwap(service, own, watch=False), own, new  # type: ignore[arg-type]


def _candidate(swap: ModelSwap) -> WorkerHandle:
    (cand, _old), *_ = swap.candidates.values()
    return cand


def test_a_switch_answers_every_requester_of_that_folder(
    setup: tuple[FakeService, ModelSwap, Path, Path],
) -> None:
    service, swap, own, new = setup
    got: list[ReloadReply] = []
    swap.request(new, got.append, "a")
    assert service.spawned == [(1, str(new))]  # the recognizer only: the tracker holds no model
    swap.request(new, got.append, "b")  # the same folder: waits for the swap in flight
    swap.request(own, got.append, "c")  # another folder: refused at once
    assert len(got) == 1 and not got[0].ok and "in progress" in (got[0].error or "")
    assert got[0].model_id == model_id(own)
    swap.on_candidate(_candidate(swap), True, "")
    assert [r.ok for r in got[1:]] == [True, True]
    assert {r.model_id for r in got[1:]} == {model_id(new)}
    assert all(r.switched_ns for r in got[1:])
    # The new folder is the model now: watched, and what a replacement worker loads.
    assert swap.model_dir == new and service.config.model == new
    assert service.workers[1] is not None and service.workers[1].ready


def test_a_failed_load_answers_with_the_loaders_error(
    setup: tuple[FakeService, ModelSwap, Path, Path],
) -> None:
    service, swap, own, new = setup
    got: list[ReloadReply] = []
    swap.request(new, got.append)
    cand = _candidate(swap)
    swap.on_candidate(cand, False, json.dumps({"kind": "model", "error": "bof.npz is corrupt"}))
    assert len(got) == 1 and not got[0].ok and got[0].switched_ns is None
    assert "bof.npz is corrupt" in (got[0].error or "")
    assert got[0].model_id == model_id(own) and swap.model_dir == own
    assert service.stats.errors["model_reload"] == 1
    cand.proc.kill.assert_called()


def test_a_candidate_not_ready_in_time_fails_the_swap(
    setup: tuple[FakeService, ModelSwap, Path, Path],
) -> None:
    service, swap, _own, new = setup
    got: list[ReloadReply] = []
    swap.request(new, got.append)
    cand = _candidate(swap)
    swap.poll()
    assert got == []  # within the limit: still waiting
    swap.started -= service.config.reload_timeout_s + 1
    swap.poll()
    assert len(got) == 1 and not got[0].ok and "not ready within 30 s" in (got[0].error or "")
    assert swap.candidates == {} and service.stats.errors["model_reload"] == 1
    cand.proc.kill.assert_called()
    # The next request starts afresh.
    swap.request(new, got.append)
    assert len(service.spawned) == 2


def test_shutdown_answers_the_waiting_requesters(
    setup: tuple[FakeService, ModelSwap, Path, Path],
) -> None:
    _service, swap, _own, new = setup
    got: list[ReloadReply] = []
    swap.request(new, got.append)
    swap.close()
    assert len(got) == 1 and not got[0].ok and "stopping" in (got[0].error or "")
