"""The reload query after an enrolment: ``…/perception/control/reload``, its reply as text."""

from __future__ import annotations

import datetime as dt
import logging
import time
from typing import Any

from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.control import ReloadReply, ReloadRequest
from wheelchair_perception.schemas.wire import WireError, decode, encode

log = logging.getLogger(__name__)

REQUESTED_BY = "dashboard"


def request_reload(session: Any, robot: str, timeout_s: float) -> dict[str, Any]:
    """Ask the service to reload its own model folder; what it answered, for the page.

    The request names no folder (``model_dir`` None: the service's own, which the dashboard
    has just written), so no path of this machine travels on the bus.

    Args:
        session: an open Zenoh session.
        robot: robot id.
        timeout_s: how long to wait for the reply (a swap loads the model first), seconds.

    Returns:
        ``answered`` (a service replied), ``ok``, ``model_id``, ``error``, ``switched_ns``
        (the reply's fields, None without one) and ``text``, one line for the page.
    """
    key = keys.control_reload(robot)
    out: dict[str, Any] = {
        "answered": False,
        "ok": None,
        "model_id": None,
        "error": None,
        "switched_ns": None,
    }
    t0 = time.monotonic()
    try:
        payload = encode(ReloadRequest(requested_by=REQUESTED_BY))
        replies = list(session.get(key, payload=payload, timeout=timeout_s))
    except Exception as exc:  # the session closing under us, a Zenoh error
        log.warning("event=reload_query_failed key=%s error=%r", key, exc)
        replies = []
        out["error"] = f"the query failed: {exc}"
    for reply in replies:
        if reply.ok is None:
            err = reply.err.payload.to_string() if reply.err is not None else "?"
            out.update(answered=True, ok=False, error=f"error reply: {err}")
            continue
        try:
            msg = decode(bytes(reply.ok.payload.to_bytes()), ReloadReply)
        except WireError as exc:
            out.update(answered=True, ok=False, error=f"malformed reply: {exc}")
            continue
        out.update(answered=True, **msg.model_dump(include={"ok", "model_id", "error"}))
        out["switched_ns"] = msg.switched_ns
        break
    out["text"] = _text(out, key, time.monotonic() - t0)
    log.info(
        "event=reload_reply answered=%s ok=%s model=%s error=%r",
        out["answered"],
        out["ok"],
        out["model_id"],
        out["error"],
    )
    return out


def _text(r: dict[str, Any], key: str, waited_s: float) -> str:
    if not r["answered"]:
        why = f" ({r['error']})" if r["error"] else ""
        return (
            f"no service answered on {key} (waited {waited_s:.1f} s){why}: a serve watching "
            "the model folder switches by itself"
        )
    if r["ok"]:
        at = ""
        if r["switched_ns"]:
            at = " at " + dt.datetime.fromtimestamp(r["switched_ns"] / 1e9).strftime("%H:%M:%S")
        return f"the service switched to {r['model_id']}{at}"
    return f"the service did not switch: {r['error']} (still serving {r['model_id']})"
