"""ReloadRequest / ReloadReply: the control key's messages round-trip and refuse bad input."""

from __future__ import annotations

import pytest
from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.control import ReloadReply, ReloadRequest
from wheelchair_perception.schemas.wire import WireError, decode, encode


def test_request_and_reply_round_trip() -> None:
    req = ReloadRequest(model_dir="/var/lib/wheelchair/models/home", requested_by="dashboard")
    assert decode(encode(req), ReloadRequest) == req
    assert decode(encode(ReloadRequest()), ReloadRequest).model_dir is None
    rep = ReloadReply(ok=True, model_id="home@0123456789ab", error=None, switched_ns=123)
    assert decode(encode(rep), ReloadReply) == rep
    bad = ReloadReply(ok=False, model_id="old@ab", error="no manifest", switched_ns=None)
    assert decode(encode(bad), ReloadReply).error == "no manifest"


def test_reply_fields_are_required_and_request_is_checked() -> None:
    with pytest.raises(ValueError):
        ReloadReply(ok=True)  # type: ignore[call-arg]
    with pytest.raises(WireError, match="model_dir"):
        decode(encode(ReloadRequest(model_dir="x")).replace(b"\xa1x", b"\xa0"), ReloadRequest)
    with pytest.raises(WireError, match="schema"):
        decode(encode(ReloadRequest()), ReloadReply)


def test_control_key() -> None:
    assert keys.control_reload("bot1") == "wheelchair/bot1/perception/control/reload"
