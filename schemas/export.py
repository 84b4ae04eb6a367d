"""Export the JSON Schema of every wire message to ``schemas/json/`` (or check it is current)."""

from __future__ import annotations

import argparse
import json
import sys
from importlib.resources import files
from pathlib import Path
from typing import Any, NoReturn

from .wire import MESSAGES, SCHEMA_KEY, VERSION_KEY, WIRE_VERSION, max_payload_bytes

JSON_DIR = Path(str(files("wheelchair_perception.schemas") / "json"))


def wire_schema(name: str) -> dict[str, Any]:
    """The JSON Schema of one message, with its msgpack envelope documented."""
    cls = MESSAGES[name]
    schema = cls.model_json_schema(mode="serialization")
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    schema.setdefault("properties", {})
    schema["properties"][SCHEMA_KEY] = {"const": name, "description": "Message type name."}
    schema["properties"][VERSION_KEY] = {
        "const": WIRE_VERSION,
        "description": "Wire format version.",
    }
    schema.setdefault("required", [])
    schema["required"] = sorted({*schema["required"], SCHEMA_KEY, VERSION_KEY})
    schema["x-wire"] = {
        "encoding": "msgpack map with string keys; bytes fields are msgpack bin; tuples are arrays",
        "max_payload_bytes": max_payload_bytes(name),
        "nan_inf": "refused in every float field",
    }
    return schema


def render_all() -> dict[str, str]:
    """File name → JSON text for every message."""
    return {
        f"{name}.json": json.dumps(wire_schema(name), indent=2, sort_keys=True) + "\n"
        for name in sorted(MESSAGES)
    }


def stale_files(directory: Path = JSON_DIR) -> list[str]:
    """Names of schema files that are missing, different or extra in ``directory``."""
    want = render_all()
    have = {p.name for p in directory.glob("*.json")} if directory.exists() else set()
    bad = [
        n
        for n, text in want.items()
        if not (directory / n).exists() or (directory / n).read_text() != text
    ]
    return sorted(bad + sorted(have - set(want)))


class _Parser(argparse.ArgumentParser):
    """plumbing.cliopts.CommandParser's one-line errors (schemas may import nothing of ours)."""

    def error(self, message: str) -> NoReturn:
        print(f"{self.prog}: error: {' '.join(message.split())}", file=sys.stderr)
        raise SystemExit(2)


def main(argv: list[str] | None = None) -> int:
    """``perception schemas [--check] [--out DIR]``."""
    ap = _Parser(prog="perception schemas", description=__doc__)
    ap.add_argument("--check", action="store_true", help="exit 1 when the files are stale")
    ap.add_argument("--out", type=Path, default=JSON_DIR, help="directory (default: schemas/json)")
    args = ap.parse_args(argv)
    if args.check:
        stale = stale_files(args.out)
        if stale:
            print(
                f"stale JSON schemas in {args.out}: {', '.join(stale)}; "
                "run `perception schemas` to regenerate",
                file=sys.stderr,
            )
            return 1
        print(f"{len(MESSAGES)} JSON schemas in {args.out} are current")
        return 0
    args.out.mkdir(parents=True, exist_ok=True)
    for old in args.out.glob("*.json"):
        old.unlink()
    for name, text in render_all().items():
        (args.out / name).write_text(text)
    print(f"wrote {len(MESSAGES)} JSON schemas to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
