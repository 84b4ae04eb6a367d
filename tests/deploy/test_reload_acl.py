"""The reload control key through the secure router: only the dashboard's role may ask, only the
service's certificate may answer.

The router, the certificates and the node sessions are the secure-LAN test's own
(tests/deploy/test_secure_lan.py); the service's side is a stand-in queryable declared with the
perception certificate (a real ``perception serve`` behind TLS is not started here: its reload
key is tested on loopback in tests/service/test_reload_control.py). The asking side is both a
raw session and the real ``perception reload`` command with the generated client configs.
"""

from __future__ import annotations

import subprocess
import time
from pathlib import Path
from typing import Any

import pytest
import zenoh
from wheelchair_perception.plumbing.children import perception_argv, unbuffered_env
from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.control import ReloadReply, ReloadRequest
from wheelchair_perception.schemas.wire import decode, encode

from tests.deploy.test_secure_lan import (  # noqa: F401 - the module's fixtures, reused
    CLIENT_NODES,
    SETTLE_S,
    nodes,
    pki,
    router,
)
from tests.helpers import REPO

pytestmark = pytest.mark.skipif(
    __import__("shutil").which("openssl") is None, reason="the openssl command is not installed"
)

REPLY = ReloadReply(ok=True, model_id="room@0123456789ab", error=None, switched_ns=1)


def _answer(tag: str, asked: list[str]) -> Any:
    def on_query(q: Any) -> None:
        req = decode(bytes(q.payload.to_bytes()), ReloadRequest) if q.payload else None
        asked.append(f"{tag}:{req.requested_by if req else ''}")
        body = REPLY.model_copy(update={"model_id": f"{tag}@0"})
        q.reply(keys.control_reload(), encode(body))

    return on_query


def test_only_the_dashboard_may_ask_and_only_the_service_answer(
    nodes: dict[str, zenoh.Session],  # noqa: F811
) -> None:
    asked: list[str] = []
    real = nodes["perception"].declare_queryable(keys.control_reload(), _answer("real", asked))
    # A node that may not answer the key declares a queryable on it anyway.
    forged = nodes["controller"].declare_queryable(keys.control_reload(), _answer("forged", asked))
    try:
        time.sleep(SETTLE_S)
        payload = encode(ReloadRequest(requested_by="dashboard"))
        replies = [
            decode(bytes(r.ok.payload.to_bytes()), ReloadReply)
            for r in nodes["dashboard"].get(keys.control_reload(), payload=payload, timeout=2)
            if r.ok
        ]
        assert [r.model_id for r in replies] == ["real@0"]
        assert asked == ["real:dashboard"]
        # Every other node's query is dropped at the router: nothing asked, nothing answered
        # (the controller's own queryable answers it locally, never over the router).
        for asker in (n for n in CLIENT_NODES if n not in ("dashboard", "perception")):
            got = [
                decode(bytes(r.ok.payload.to_bytes()), ReloadReply).model_id
                for r in nodes[asker].get(keys.control_reload(), timeout=1)
                if r.ok
            ]
            assert got == (["forged@0"] if asker == "controller" else []), asker
        assert [a for a in asked if a.startswith("real")] == ["real:dashboard"]
    finally:
        real.undeclare()
        forged.undeclare()


def _reload_as(
    infra: dict[str, Any], node: str, timeout_s: float
) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        perception_argv(
            "reload",
            "--zenoh-config",
            str(Path(infra["good"]) / f"zenoh-{node}.json5"),
            "--timeout",
            str(timeout_s),
            "--by",
            node,
        ),
        cwd=REPO,
        env=unbuffered_env(),
        capture_output=True,
        text=True,
        timeout=timeout_s + 60,
    )


def test_the_reload_command_with_each_certificate(
    nodes: dict[str, zenoh.Session],  # noqa: F811
    pki: dict[str, Any],  # noqa: F811
) -> None:
    asked: list[str] = []
    real = nodes["perception"].declare_queryable(keys.control_reload(), _answer("real", asked))
    try:
        time.sleep(SETTLE_S)
        r = _reload_as(pki, "dashboard", 10)
        assert r.returncode == 0, r.stderr
        assert "reloaded: model real@0" in r.stdout
        assert asked == ["real:dashboard"]
        r = _reload_as(pki, "controller", 3)
        assert r.returncode == 2, r.stderr
        assert r.stderr.strip().startswith("perception reload: error: no reply"), r.stderr
        assert asked == ["real:dashboard"]
    finally:
        real.undeclare()
