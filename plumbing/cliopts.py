"""The command line every ``perception`` command shares: one parser class, one set of options.

* :class:`CommandParser`: errors are one line ``perception <command>: error: …`` on stderr,
  exit 2 (no usage block, no traceback); ``--help`` shows each option's default.
* :func:`command_parser`: a ``CommandParser`` with ``--log-level`` and, for commands that talk
  Zenoh, the Zenoh options (``--zenoh-config``, ``--mode``, ``--connect``, ``--listen``).
* One log default: :data:`DAEMON_LOG_LEVEL` (INFO) for the long-running processes (serve,
  capture, controller, dashboard, ros-bridge, router), :data:`TOOL_LOG_LEVEL` (WARNING) for
  every one-shot tool.

Standard library only: ``perception certs --help`` must not import Zenoh.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import IO, Any, NoReturn

#: ``--log-level`` of the daemons: their periodic summaries and lifecycle events are INFO.
DAEMON_LOG_LEVEL = "INFO"
#: ``--log-level`` of the one-shot tools: their results go to stdout, only problems to stderr.
TOOL_LOG_LEVEL = "WARNING"
LOG_LEVELS: tuple[str, ...] = ("DEBUG", "INFO", "WARNING", "ERROR")

#: The exit status of a usage error (argparse's, and every command's bad option or input).
EXIT_USAGE = 2


def one_line(text: object) -> str:
    """``text`` with every run of whitespace (newlines included) made one space."""
    return " ".join(str(text).split())


class HelpFormatter(argparse.HelpFormatter):
    """Appends ``(default: X)`` to an option's help unless the help already says its default.

    Nothing is added for options whose default is "unset" (None, False, an empty list):
    their help says what happens without them.
    """

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        if "default" in text.lower() or action.default is argparse.SUPPRESS:
            return text
        if action.default is None or action.default is False or action.default == []:
            return text
        if not action.option_strings and action.nargs not in (argparse.OPTIONAL, "*"):
            return text  # a required positional has no default
        return f"{text} (default: %(default)s)" if text else "default: %(default)s"


class RawDescriptionHelpFormatter(HelpFormatter, argparse.RawDescriptionHelpFormatter):
    """:class:`HelpFormatter` that keeps the description's and epilog's line breaks."""


class CommandParser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors are one line: ``<prog>: error: <message>``, exit 2.

    ``prog`` is ``perception <command>`` (subparsers: ``perception <command> <sub>``), so the
    line names the command, and argparse's message names the flag
    (``argument --workers: invalid int value: 'x'``,
    ``the following arguments are required: --model``).
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> NoReturn:
        """Print ``<prog>: error: <message>`` on one line and exit 2."""
        fail(self.prog, message)


def fail(prog: str, message: object, *, file: IO[str] | None = None) -> NoReturn:
    """Print ``<prog>: error: <message>`` (one line) on stderr and exit :data:`EXIT_USAGE`."""
    print(f"{prog}: error: {one_line(message)}", file=file or sys.stderr)
    raise SystemExit(EXIT_USAGE)


def add_log_arg(ap: argparse.ArgumentParser, *, daemon: bool, nested: bool = False) -> None:
    """``--log-level``, INFO for a daemon and WARNING for a one-shot tool.

    Args:
        ap: the parser (or argument group) to add it to.
        daemon: whether the command is a long-running process.
        nested: the option is added at several levels of subparsers (``capture``): it is then
            left out of the namespace unless given, and the caller applies the default.
    """
    default = DAEMON_LOG_LEVEL if daemon else TOOL_LOG_LEVEL
    ap.add_argument(
        "--log-level",
        default=argparse.SUPPRESS if nested else default,
        choices=LOG_LEVELS,
        help=f"logging threshold on stderr (default: {default})",
    )


def add_zenoh_args(ap: argparse.ArgumentParser) -> None:
    """The Zenoh options: ``--zenoh-config``, ``--mode``, ``--connect``, ``--listen``.

    Read by ``plumbing.bus.open_session``; ``--connect`` is watched by ``plumbing.reach``.
    """
    g = ap.add_argument_group(
        "zenoh",
        "With none of them, processes on one host find each other over loopback: the first "
        "listens on tcp/127.0.0.1:7447, the others join it.",
    )
    g.add_argument(
        "--zenoh-config",
        type=Path,
        default=None,
        metavar="FILE",
        help="Zenoh JSON5 config file, e.g. deploy/zenoh/*.json5 (default: none, the loopback "
        "setup above)",
    )
    g.add_argument(
        "--mode",
        choices=("peer", "client", "router"),
        default=None,
        help="Zenoh mode, overrides the config file (default: peer, or the file's)",
    )
    g.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="endpoint to connect to, e.g. tcp/192.168.1.10:7447, repeatable; a warning is "
        "logged when none is reached within a few seconds (default: none)",
    )
    g.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="endpoint to listen on, e.g. tcp/127.0.0.1:7447, repeatable (default: none; with "
        "--connect to loopback only, an ephemeral loopback port)",
    )


def common_parser(*, daemon: bool, zenoh: bool, nested: bool = False) -> CommandParser:
    """The parent parser (``parents=[...]``) of ``--log-level`` and, with ``zenoh``, its options."""
    p = CommandParser(add_help=False)
    add_log_arg(p, daemon=daemon, nested=nested)
    if zenoh:
        add_zenoh_args(p)
    return p


def command_parser(
    prog: str,
    description: str | None = None,
    *,
    daemon: bool,
    zenoh: bool,
    epilog: str | None = None,
    parents: Sequence[CommandParser] = (),
) -> CommandParser:
    """A ``perception <command>`` parser with the shared options.

    Args:
        prog: ``perception <command>``.
        description: the command's description (its module docstring's first paragraph).
        daemon: a long-running process (``--log-level`` INFO) or a one-shot tool (WARNING).
        zenoh: whether the command talks Zenoh (adds the Zenoh options).
        epilog: text after the options (output shapes, examples).
        parents: further parent parsers.
    """
    return CommandParser(
        prog=prog,
        description=description,
        epilog=epilog,
        parents=[*parents, common_parser(daemon=daemon, zenoh=zenoh)],
    )


def first_paragraph(doc: str | None) -> str | None:
    """A module docstring's first paragraph (a parser's description)."""
    return doc.split("\n\n")[0] if doc else None


def validation_summary(exc: Any, flags: dict[str, str] | None = None) -> str:
    """A pydantic ``ValidationError`` as one line naming each bad field.

    Args:
        exc: the ValidationError (duck-typed: anything with ``errors()``).
        flags: field name → the command-line flag that set it, named instead of the field.

    Returns:
        ``field workers: Input should be a valid integer (got 'x'); field bogus: Extra inputs
        are not permitted``.
    """
    parts = []
    for err in _errors(exc):
        loc = ".".join(str(p) for p in err.get("loc", ()))
        what = (flags or {}).get(loc) or (f"field {loc}" if loc else "")
        got = "" if err.get("type") in ("missing", "extra_forbidden") or not loc else _got(err)
        msg = one_line(err.get("msg", "")).removeprefix("Value error, ")
        parts.append(f"{what}: {msg}{got}" if what else msg)
    return "; ".join(parts) or one_line(exc)


def _errors(exc: Any) -> Iterable[dict[str, Any]]:
    try:
        return list(exc.errors())
    except (AttributeError, TypeError):
        return []


def _got(err: dict[str, Any]) -> str:
    if "input" not in err or isinstance(err["input"], dict | list):
        return ""
    text = repr(err["input"])
    return f" (got {text[:40]}{'…' if len(text) > 40 else ''})"
