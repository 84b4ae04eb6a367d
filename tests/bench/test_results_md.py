"""bench.results_md.write_block: each benchmark rewrites only its own block of RESULTS.md."""

from __future__ import annotations

from pathlib import Path

from wheelchair_perception.bench.results_md import write_block

B, E = "<!-- BEGIN X -->", "<!-- END X -->"


def test_creates_the_file_and_its_folder(tmp_path: Path) -> None:
    p = tmp_path / "docs" / "RESULTS.md"
    write_block(p, B, E, "one")
    assert p.read_text() == f"{B}\none\n{E}\n"


def test_replaces_only_its_block(tmp_path: Path) -> None:
    p = tmp_path / "R.md"
    p.write_text("# head\n")
    write_block(p, B, E, "one")
    write_block(p, B, E, "two")
    assert p.read_text() == f"# head\n\n{B}\ntwo\n{E}\n"


def test_a_new_block_goes_after_its_anchor(tmp_path: Path) -> None:
    p = tmp_path / "R.md"
    p.write_text("a\n<!-- END 3D -->\n\nb\n")
    write_block(p, B, E, "x", after="<!-- END 3D -->")
    assert p.read_text() == f"a\n<!-- END 3D -->\n\n{B}\nx\n{E}\nb\n"
