"""The control key of ``perception serve``: a model reload asked for over Zenoh.

``…/perception/control/reload`` is a queryable. A query carries an optional
:class:`ReloadRequest` (msgpack; no payload = reload the service's own model folder). The folder
it names is checked here — under ``ServeConfig.reload_root`` after resolving symbolic links,
a directory with a ``manifest.json`` — and then handed to :meth:`ModelSwap.request`, the same
swap as the folder watch's. The query is answered with one :class:`ReloadReply` after the switch
or the failure (a refusal at once). Who may ask is the router's ACL (deploy/zenoh/lan-secure.json5:
the dashboard's certificate only); this module does not authenticate.

Refused requests (unreadable payload, a folder outside the root, not a model) are counted in
``Metrics.errors`` (``reload_wire``, ``reload_refused``) and logged, rate-limited.
"""

from __future__ import annotations

import functools
import logging
from pathlib import Path
from typing import TYPE_CHECKING, Any

from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.control import ReloadReply, ReloadRequest
from wheelchair_perception.schemas.wire import WireError, decode, encode

from .swap import ModelSwap

if TYPE_CHECKING:
    from .loop import PerceptionService

log = logging.getLogger(__name__)


class ReloadRefusedError(ValueError):
    """A ReloadRequest naming a folder the service may not load; the message says why."""


def resolve_model_dir(requested: str | None, own: Path, root: Path | None) -> Path:
    """The model folder a request may load, resolved, or a refusal.

    Args:
        requested: ``ReloadRequest.model_dir`` (None: the service's own folder).
        own: the service's model folder.
        root: the allowed root (``ServeConfig.reload_root``); None allows only ``own``.

    Returns:
        The folder, absolute with symbolic links resolved.

    Raises:
        ReloadRefusedError: outside the root, not a folder, or no ``manifest.json`` in it.
    """
    if requested is None:
        path = own.resolve()
    elif root is None:
        path = Path(requested).resolve()
        if path != own.resolve():
            raise ReloadRefusedError(
                f"model_dir {requested!r}: no reload_root is configured, so only the service's "
                f"own model folder ({own}) may be reloaded"
            )
    else:
        base = root.resolve()
        # A relative name is taken inside the root; resolving first defeats '..' and links.
        path = (base / requested).resolve()
        if path != base and not path.is_relative_to(base):
            raise ReloadRefusedError(
                f"model_dir {requested!r}: {path} is outside the allowed root {base}"
            )
    if not path.is_dir():
        raise ReloadRefusedError(f"model_dir {requested or str(own)!r}: {path} is not a folder")
    if not (path / "manifest.json").is_file():
        raise ReloadRefusedError(
            f"model_dir {requested or str(own)!r}: {path} has no manifest.json (not a model "
            "folder written by `perception train` or `perception enroll`)"
        )
    return path


def swap_and_control(service: PerceptionService) -> tuple[ModelSwap | None, ReloadControl]:
    """The service's model swap (None when neither the watch nor the key needs one) and its
    reload control (disabled by ``reload_control: false`` and in a cluster, where every member
    would answer: there the folder watch is the trigger)."""
    config = service.config
    assert config.model is not None  # checked by the service
    enabled = config.reload_control and not config.cluster.enabled
    swap = (
        ModelSwap(service, config.model, watch=config.watch_model)
        if config.watch_model or enabled
        else None
    )
    return swap, ReloadControl(service, enabled=enabled)


class ReloadControl:
    """The reload queryable of one service (see the module)."""

    def __init__(self, service: PerceptionService, *, enabled: bool = True) -> None:
        self.service = service
        self.enabled = enabled
        self.key = keys.control_reload(service.robot)
        self._queryable: Any = None

    def declare(self) -> None:
        """Declare the queryable (from :meth:`PerceptionService.run`, on the event loop)."""
        if not self.enabled:
            return
        self._queryable = self.service.session.declare_queryable(self.key, self._on_query)
        log.info("event=reload_control key=%s root=%s", self.key, self.service.config.reload_root)

    def undeclare(self) -> None:
        """Undeclare the queryable (at shutdown, after the swap answered its requesters)."""
        if self._queryable is not None:
            self._queryable.undeclare()
            self._queryable = None

    def _on_query(self, query: Any) -> None:
        """A query (Zenoh thread): decoded here, handed to the event loop."""
        if str(query.key_expr) != self.key:
            # A wildcard query (``wheelchair/<robot>/**``) that merely intersects the key must
            # never swap the model: only a query on the key itself is a request.
            query.drop()
            return
        payload = query.payload
        data = b"" if payload is None else bytes(payload.to_bytes())
        loop = self.service._loop
        try:
            request = decode(data, ReloadRequest) if data else ReloadRequest()
        except WireError as exc:
            loop.call_soon_threadsafe(self._refuse, query, "reload_wire", str(exc))
            return
        loop.call_soon_threadsafe(self._on_request, query, request)

    def _on_request(self, query: Any, request: ReloadRequest) -> None:
        s = self.service
        assert s.swap is not None  # declared only with a swap (loop.py)
        try:
            path = resolve_model_dir(request.model_dir, s.swap.model_dir, s.config.reload_root)
        except ReloadRefusedError as exc:
            self._refuse(query, "reload_refused", str(exc), request.requested_by)
            return
        s.swap.request(path, functools.partial(self._answer, query), request.requested_by)

    def _refuse(self, query: Any, kind: str, error: str, by: str = "") -> None:
        s = self.service
        s.bad_input(kind, error, ("by", by))
        model = None if s.swap is None else s.swap.model_id
        self._answer(query, ReloadReply(ok=False, model_id=model, error=error, switched_ns=None))

    def _answer(self, query: Any, reply: ReloadReply) -> None:
        log.info(
            "event=reload_reply ok=%s model_id=%s error=%r", reply.ok, reply.model_id, reply.error
        )
        try:
            query.reply(self.key, encode(reply))
        finally:
            query.drop()  # the asker's get ends now, not at its timeout
