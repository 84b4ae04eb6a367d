"""docs/RESULTS.md is shared by every benchmark: each writes only between its own markers."""

from __future__ import annotations

from pathlib import Path


def write_block(
    path: Path, begin: str, end: str, section: str, *, after: str | None = None
) -> None:
    """Replace the text between `begin` and `end` in `path` with `section`.

    When the markers are missing they are added: right after the `after` marker when the file
    has it (a block that belongs beside another), else at the end; the file and its folder
    are created when needed. Nothing outside the markers changes.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    text = path.read_text(encoding="utf-8") if path.exists() else ""
    if begin not in text or end not in text:
        block = f"{begin}\n{end}\n"
        if after is not None and after in text:
            head, tail = text.split(after, 1)
            text = f"{head}{after}\n\n{block}{tail.lstrip(chr(10))}"
        else:
            text = text.rstrip("\n") + ("\n\n" if text.strip() else "") + block
    head, rest = text.split(begin, 1)
    _, tail = rest.split(end, 1)
    path.write_text(f"{head}{begin}\n{section}\n{end}{tail}", encoding="utf-8")
