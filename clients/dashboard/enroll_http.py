"""The enrolment API of the dashboard (``/api/enroll…``), behind the Host and token checks.

- ``GET /api/enroll``: whether enrolment is on, the model folder, the current job.
- ``GET /api/enroll/thumb?job=ID&i=N``: a kept view's thumbnail (JPEG).
- ``POST /api/enroll/start`` ``{"label", "box": [u1, v1, u2, v2] | null, "seconds"}``,
  ``POST /api/enroll/confirm`` / ``/discard`` ``{"job": ID}``: JSON bodies only (a plain HTML
  form cannot send one: no cross-site form posts), at most `MAX_BODY_BYTES`.

Every refusal is a JSON ``{"error": "…"}`` with its status: 403 when enrolment is off or the
dashboard has no token (enrolment is a write action), 400 for a bad field, 409 when a job is
running or not ready, 404 for an unknown job.
"""

from __future__ import annotations

import json
import logging
from http import HTTPStatus
from typing import TYPE_CHECKING, Any
from urllib.parse import parse_qs

from .enroll import EnrollRequestError

if TYPE_CHECKING:
    from .handler import Handler

log = logging.getLogger(__name__)

MAX_BODY_BYTES = 4096
GET_PATHS = frozenset({"/api/enroll", "/api/enroll/thumb"})
POST_PATHS = frozenset({"/api/enroll/start", "/api/enroll/confirm", "/api/enroll/discard"})


def _json(h: Handler, code: int, doc: dict[str, Any]) -> None:
    h._send(HTTPStatus(code), json.dumps(doc).encode(), "application/json")


def _refuse(h: Handler, code: int, message: str) -> None:
    h.server.state.count_error("http.enroll", f"{h.client_address[0]}: {message}")
    _json(h, code, {"error": message})


def handle_get(h: Handler, path: str, query: str) -> None:
    """Answer a GET of `GET_PATHS` (Host and token already checked)."""
    enroller = h.server.enroller
    if enroller is None:
        _json(h, 200, {"available": False, "why_not": "enrolment is not built in", "job": None})
        return
    if path == "/api/enroll":
        _json(h, 200, enroller.status())
        return
    q = parse_qs(query)
    try:
        job, index = int(q["job"][0]), int(q["i"][0])
    except (KeyError, ValueError, IndexError):
        _json(h, 400, {"error": "expected ?job=ID&i=N"})
        return
    data = enroller.thumb(job, index)
    if data is None:
        _json(h, 404, {"error": f"no thumbnail {index} of enrolment {job}"})
    else:
        h._send(HTTPStatus.OK, data, "image/jpeg")


def _body(h: Handler) -> dict[str, Any] | None:
    """The request's JSON object, or None once a refusal was sent."""
    ctype = h.headers.get("Content-Type", "").split(";")[0].strip().lower()
    if ctype != "application/json":
        h.close_connection = True  # its body is not read
        _refuse(h, 415, f"send the request as application/json (not {ctype or 'nothing'})")
        return None
    try:
        length = int(h.headers.get("Content-Length", ""))
    except ValueError:
        h.close_connection = True
        _refuse(h, 411, "the request needs a Content-Length")
        return None
    if not 0 <= length <= MAX_BODY_BYTES:
        h.close_connection = True  # its body is not read
        _refuse(h, 413, f"the request body exceeds {MAX_BODY_BYTES} bytes")
        return None
    raw = h.rfile.read(length) if length else b""
    try:
        doc = json.loads(raw or b"{}")
    except ValueError as exc:
        _refuse(h, 400, f"the request body is not JSON ({exc})")
        return None
    if not isinstance(doc, dict):
        _refuse(h, 400, "the request body must be a JSON object")
        return None
    return doc


def handle_post(h: Handler, path: str) -> None:
    """Answer a POST of `POST_PATHS` (Host and token already checked)."""
    enroller = h.server.enroller
    body = _body(h)
    if body is None:
        return
    if enroller is None:
        _refuse(h, 403, "enrolment is not built in")
        return
    try:
        if path == "/api/enroll/start":
            _json(h, 202, {"job": enroller.start(body)})
            return
        job = body.get("job")
        if isinstance(job, bool) or not isinstance(job, int):
            raise EnrollRequestError(400, f"job {job!r}: expected the enrolment's id")
        if path == "/api/enroll/confirm":
            _json(h, 202, {"job": enroller.confirm(job)})
        else:
            _json(h, 200, enroller.discard(job))
    except EnrollRequestError as exc:
        _refuse(h, exc.status, str(exc))
