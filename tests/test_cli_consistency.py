"""One consistent ``perception`` command line (issue 17, points 6 and 7).

Every command's ``--help`` exits 0 and shows its defaults; ``capture`` and ``bench`` list their
subcommands; a missing required option and a bad value are one line
``perception <command>: error: …`` naming the flag, exit 2; the log default is INFO for the
daemons and WARNING for the tools; ``--json`` means one thing; the README's command table lists
every command. In process (``cli.main``) except one real ``serve --config`` process: parsing
exits before anything starts.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from wheelchair_perception.bench.cli import BENCHES
from wheelchair_perception.drivers.cli import DRIVERS
from wheelchair_perception.plumbing.cliopts import DAEMON_LOG_LEVEL, TOOL_LOG_LEVEL

from tests.helpers import REPO
from wheelchair_perception import cli

DAEMONS = {"serve", "capture", "controller", "dashboard", "ros-bridge", "router"}
#: Commands that talk Zenoh (and so take its options); the others do not.
ZENOH = DAEMONS | {"echo", "query", "record", "enroll", "reload"}
#: Commands without ``--log-level`` (they log nothing).
NO_LOG = {"schemas"}
ZENOH_FLAGS = ("--zenoh-config", "--mode", "--connect", "--listen")

#: A real process: imports its stack on a loaded 2-core machine, then exits on the bad config.
EXIT_TIMEOUT_S = 120.0


class _Seen:
    """The parsers whose help was formatted (the one asked for is the last)."""

    def __init__(self) -> None:
        self.parsers: list[argparse.ArgumentParser] = []


@pytest.fixture
def seen(monkeypatch: pytest.MonkeyPatch) -> Iterator[_Seen]:
    record = _Seen()
    original = argparse.ArgumentParser.format_help

    def format_help(self: argparse.ArgumentParser) -> str:
        record.parsers.append(self)
        return original(self)

    monkeypatch.setattr(argparse.ArgumentParser, "format_help", format_help)
    yield record


def _exit(argv: list[str]) -> int:
    """The exit status of ``perception ARGV``: argparse's SystemExit or the returned status."""
    try:
        return cli.main(argv)
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else 1


def _help(argv: list[str], seen: _Seen, capsys: pytest.CaptureFixture[str]) -> tuple[str, object]:
    """``perception ARGV --help``: its text and the parser that printed it."""
    assert _exit([*argv, "--help"]) == 0, argv
    out = capsys.readouterr().out
    assert seen.parsers, argv
    return out, seen.parsers[-1]


def _undocumented_defaults(parser: argparse.ArgumentParser) -> list[str]:
    """Options with a real default that their help line does not state."""
    fmt = parser.formatter_class(prog=parser.prog)
    missing = []
    for action in parser._actions:
        if action.help == argparse.SUPPRESS or not action.option_strings:
            continue
        if action.default in (None, False, [], argparse.SUPPRESS) or action.nargs == 0:
            continue
        text = fmt._get_help_string(action) or ""  # what --help prints, before %-expansion
        if "default" not in text.lower():
            missing.append(action.option_strings[-1])
    return missing


def _log_default(parser: argparse.ArgumentParser) -> str | None:
    for action in parser._actions:
        if "--log-level" in action.option_strings:
            if action.default is argparse.SUPPRESS:  # capture: given at any level
                return re.search(r"default: (\w+)", action.help or "").group(1)  # type: ignore[union-attr]
            return str(action.default)
    return None


@pytest.mark.parametrize("command", sorted(cli.COMMANDS))
def test_every_help_exits_0_and_shows_its_defaults(
    command: str, seen: _Seen, capsys: pytest.CaptureFixture[str]
) -> None:
    text, parser = _help([command], seen, capsys)
    assert isinstance(parser, argparse.ArgumentParser)
    assert parser.prog.startswith(f"perception {command}") or command == "capture", parser.prog
    assert _undocumented_defaults(parser) == [], f"{command}: options without their default"
    if command in NO_LOG:
        assert "--log-level" not in text
    elif command not in ("bench", "certs"):  # both route to subcommands, which take it
        want = DAEMON_LOG_LEVEL if command in DAEMONS else TOOL_LOG_LEVEL
        assert _log_default(parser) == want, command
        assert f"(default: {want})" in " ".join(text.split()), command
    if command == "capture":
        return  # the Zenoh options belong to each driver (tested below)
    for flag in ZENOH_FLAGS:
        given = re.search(rf"{flag}(?![\w-])", text) is not None  # --mode, not --model
        assert given == (command in ZENOH), f"{command} {flag}"
    if command in ZENOH:
        assert "(default: none)" in " ".join(text.split())


@pytest.mark.parametrize("driver", DRIVERS)
def test_each_capture_driver_has_the_shared_options(
    driver: str, seen: _Seen, capsys: pytest.CaptureFixture[str]
) -> None:
    text, parser = _help(["capture", driver], seen, capsys)
    assert isinstance(parser, argparse.ArgumentParser)
    assert parser.prog == f"perception capture {driver}"
    assert _undocumented_defaults(parser) == [], driver
    assert all(flag in text for flag in ZENOH_FLAGS), driver
    assert f"(default: {DAEMON_LOG_LEVEL})" in text


def test_capture_and_bench_list_their_subcommands(
    seen: _Seen, capsys: pytest.CaptureFixture[str]
) -> None:
    text, _ = _help(["capture"], seen, capsys)
    assert text.startswith("usage: perception capture")
    listed = re.findall(r"^    (\w+)", text, re.MULTILINE)
    assert set(listed) == {"openni2", "replay", "synthetic", "ros2"}, text
    text, _ = _help(["bench"], seen, capsys)
    listed = re.findall(r"^    (\w+)", text, re.MULTILINE)
    assert listed == list(BENCHES), text
    text, _ = _help(["certs"], seen, capsys)
    assert set(re.findall(r"^    (\w+)", text, re.MULTILINE)) == {"init", "show"}


@pytest.mark.parametrize("bench", list(BENCHES))
def test_each_benchmark_help(bench: str, seen: _Seen, capsys: pytest.CaptureFixture[str]) -> None:
    _, parser = _help(["bench", bench], seen, capsys)
    assert isinstance(parser, argparse.ArgumentParser)
    assert parser.prog == f"perception bench {bench}", parser.prog
    assert _undocumented_defaults(parser) == [], bench


# (argv, the flag or argument the one error line must name)
BAD = [
    (["serve"], "--model"),
    (["detect", "x.png"], "--model"),
    (["evaluate", "ds"], "--model"),
    (["train", "ds"], "--out"),
    (["locate", "--depth", "d.png", "--intrinsics", "k.json"], "--color"),
    (["enroll", "desk", "--from", "pass"], "--out"),
    (["capture", "ros2", "--depth", "d", "--info", "i"], "--color"),
    (["capture"], "DRIVER"),
    (["bench"], "BENCH"),
    (["bench", "nope"], "BENCH"),
    (["certs", "init"], "dir"),
    (["record"], "out"),
    (["serve", "--workers", "many"], "--workers"),
    (["serve", "--pipeline-mode", "fast"], "--pipeline-mode"),
    (["echo", "--count", "x"], "--count"),
    (["query", "--timeout", "soon"], "--timeout"),
    (["controller", "--rate", "fast"], "--rate"),
    (["dashboard", "--port", "http"], "--port"),
    (["router", "--mode", "peer"], "--mode"),
    (["ros-bridge", "--duration", "x"], "--duration"),
    (["capture", "replay", "rec", "--rate", "x"], "--rate"),
    (["capture", "synthetic", "--scene", "nowhere"], "--scene"),
    (["capture", "synthetic", "--montage", "m.png"], "--montage"),
    (["bench", "3d", "--out", "o", "--bogus"], "--bogus"),
    (["bench", "structures"], "--out"),
    (["sim", "door", "--trials", "x"], "--trials"),
    (["demo", "--duration", "x"], "--duration"),
    (["schemas", "--bogus"], "--bogus"),
    (["train", "ds", "--out", "m", "--log-level", "LOUD"], "--log-level"),
    (["echo", "--mode", "hub"], "--mode"),
]


@pytest.mark.parametrize(("argv", "flag"), BAD, ids=[" ".join(a) for a, _ in BAD])
def test_a_usage_error_is_one_line_naming_the_flag(
    argv: list[str], flag: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert _exit(argv) == 2, argv
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    assert re.match(rf"perception {re.escape(argv[0])}( \S+)?: error: ", lines[0]), lines[0]
    assert flag in lines[0], lines[0]
    assert "Traceback" not in captured.err and "usage:" not in captured.err
    assert captured.out == ""


def test_serve_config_with_bad_fields_names_them_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    model = tmp_path / "model"
    model.mkdir()
    bad = tmp_path / "serve.json"
    bad.write_text(json.dumps({"workers": "x", "tracker": {"ttl_s": -1, "nope": 1}}))
    assert _exit(["serve", "--config", str(bad), "--model", str(model)]) == 2
    [line] = capsys.readouterr().err.strip().splitlines()
    assert line.startswith(f"perception serve: error: --config {bad}: field workers: "), line
    assert "field tracker.nope: Extra inputs are not permitted" in line, line
    # A value from a flag is reported under the flag's name, not the field's.
    assert _exit(["serve", "--workers", "0", "--model", str(model)]) == 2
    [line] = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("perception serve: error: --workers: "), line
    # The file's model stands in for --model.
    good = tmp_path / "good.json"
    good.write_text(json.dumps({"model": str(tmp_path / "absent")}))
    assert cli.main(["serve", "--config", str(good)]) == 2
    [line] = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("perception serve: error: --model: model directory "), line


def test_serve_config_error_from_a_real_process(tmp_path: Path) -> None:
    bad = tmp_path / "serve.json"
    bad.write_text('{"workers": 0,\n "bogus": true}')
    proc = subprocess.run(
        [sys.executable, "-m", "wheelchair_perception.cli", "serve", "--config", str(bad)],
        cwd=REPO,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
        capture_output=True,
        text=True,
        timeout=EXIT_TIMEOUT_S,
    )
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.splitlines() == [
        f"perception serve: error: --config {bad}: field workers: Input should be greater than "
        "or equal to 1 (got 0); field bogus: Extra inputs are not permitted"
    ], proc.stderr


@pytest.mark.parametrize("command", ["detect", "locate", "echo", "query", "enroll", "demo"])
def test_json_means_machine_readable_stdout_and_its_shape_is_documented(
    command: str, seen: _Seen, capsys: pytest.CaptureFixture[str]
) -> None:
    _, parser = _help([command], seen, capsys)
    assert isinstance(parser, argparse.ArgumentParser)
    [action] = [a for a in parser._actions if "--json" in a.option_strings]
    assert action.nargs == 0, f"{command} --json takes no value"  # a flag, never a file name
    assert "machine-readable" in (action.help or "") and "stdout" in (action.help or "")
    epilog = " ".join((parser.epilog or "").split())
    assert "Output:" in epilog and "--json" in epilog and "stdout" in epilog, epilog


def test_the_readme_table_lists_every_command_and_its_zenoh_options() -> None:
    text = (REPO / "README.md").read_text()
    table = text.split("## Commands", 1)[1].split("\n## ", 1)[0]
    rows = [ln for ln in table.splitlines() if ln.startswith("| `")]
    by_command: dict[str, str] = {}
    for row in rows:
        cells = [c.strip() for c in re.split(r"(?<!\\)\|", row)[1:-1]]
        for name in re.findall(r"`([\w-]+)", cells[0]):
            by_command.setdefault(name, cells[1])
    assert set(cli.COMMANDS) <= set(by_command), set(cli.COMMANDS) - set(by_command)
    for name in cli.COMMANDS:
        assert (by_command[name] == "yes") == (name in ZENOH), name
