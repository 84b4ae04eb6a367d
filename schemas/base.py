"""WireModel: the base of every message on the wire."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict


class WireModel(BaseModel):
    """Base of every message: unknown fields are refused, NaN and infinity are refused.

    Each concrete message names itself on the wire with ``SCHEMA`` and ``VERSION``; a decoder
    refuses a payload whose name or major version differs.
    """

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
