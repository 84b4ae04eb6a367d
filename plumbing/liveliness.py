"""Liveliness tokens: the set of live names that a liveliness subscriber keeps."""

from __future__ import annotations

from typing import Any


def apply_liveliness(names: set[str], sample: Any) -> str:
    """Add (token declared) or discard (token gone) the sample's last key segment in ``names``.

    For a liveliness subscriber's callback; the caller holds the lock guarding ``names``.
    Returns the name.
    """
    import zenoh  # (not at import: worker processes import the daemon but need no Zenoh)

    name = str(sample.key_expr).rsplit("/", 1)[-1]
    if sample.kind == zenoh.SampleKind.PUT:
        names.add(name)
    else:
        names.discard(name)
    return name
