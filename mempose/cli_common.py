"""What every ``mempose-*`` command shares: a usage error is exit status 2 with ONE line on stderr,
``mempose-<tool>: <reason>``, given before any work is done.

The pattern (stdlib only, so a command's ``--help`` and its usage errors cost no NumPy or torch import)::

    def build_parser():
        parser = OneLineParser(prog="mempose-x", description="One plain sentence.")
        parser.add_argument("--threads", type=threads_arg, default=None, help="intra-op threads")
        add_output_flags(parser)
        add_version(parser)
        return parser

    def main(argv=None):
        return run_cli("mempose-x", lambda: _main(argv))

    def _main(argv):
        args = build_parser().parse_args(argv)  # argparse's errors raise UsageError
        if bad(args):
            raise UsageError("--flag: why")     # run_cli prints "mempose-x: --flag: why", returns 2
        ...                                     # the work, after every check
        show_bar = progress_enabled(args)       # a bar only on a terminal, never with --quiet
"""
from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from typing import Any, TextIO

from mempose import __version__
from mempose.errors import MemPoseError

USAGE_EXIT_CODE = 2


class UsageError(ValueError, MemPoseError):
    """Bad command-line input: :func:`run_cli` prints it as one line and returns exit status 2."""


def usage_error(prog: str, message: str) -> int:
    """Print ``prog: message`` on stderr as one line (a multi-line message is joined) and return 2."""
    lines = [line.strip() for line in str(message).splitlines() if line.strip()]
    print(f"{prog}: {'; '.join(lines)}", file=sys.stderr)
    return USAGE_EXIT_CODE


def run_cli(prog: str, main_body: Callable[[], int]) -> int:
    """``main_body()``'s exit status; a :class:`UsageError` it raises becomes :func:`usage_error`'s line."""
    try:
        return main_body()
    except UsageError as exc:
        return usage_error(prog, str(exc))


class DefaultsHelpFormatter(argparse.HelpFormatter):
    """Each flag's help ends with its default and, where a metavar hides them, its choices.

    Unlike ``argparse.ArgumentDefaultsHelpFormatter`` it says nothing for on/off flags (their default is
    always "off") or for flags whose default is None (absent means "not given", which the help says).
    """

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        notes = []
        if action.choices is not None and action.metavar is not None:
            notes.append("choices: " + ", ".join(str(choice) for choice in action.choices))
        takes_value = action.option_strings and action.nargs != 0
        if takes_value and action.default not in (None, argparse.SUPPRESS) and "%(default)" not in text:
            notes.append("default: %(default)s")
        if not notes:
            return text
        if text.endswith(")"):  # one parenthesis: "x (y; default: z)", not "x (y) (default: z)"
            return f"{text[:-1]}; {'; '.join(notes)})"
        return f"{text} ({'; '.join(notes)})"


class OneLineParser(argparse.ArgumentParser):
    """argparse whose errors (unknown flag, missing argument, bad choice or type) raise :class:`UsageError`
    with ``<message> (see --help)`` instead of printing usage text; parse inside :func:`run_cli`."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", DefaultsHelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> None:  # type: ignore[override]
        raise UsageError(f"{message} (see --help)")


def add_version(parser: argparse.ArgumentParser) -> None:
    """``--version``: print ``<prog> <mempose version>`` and exit 0."""
    parser.add_argument("--version", action="version", version=f"{parser.prog} {__version__}",
                        help="print the command name and mempose version, then exit")


def add_output_flags(parser: argparse.ArgumentParser, progress: bool = True) -> None:
    """``--quiet`` and, for a command that draws a bar (``progress``), ``--no-progress``; read them with
    :func:`progress_enabled`."""
    parser.add_argument("-q", "--quiet", action="store_true",
                        help="print only the result line and errors (no progress bar, no log lines)")
    if progress:
        parser.add_argument("--no-progress", action="store_true",
                            help="never draw the progress bar (it is drawn only when stderr is a terminal)")


def progress_enabled(args: argparse.Namespace, stream: TextIO | None = None) -> bool:
    """Whether to draw a progress bar: ``stream`` (default stderr) is a terminal and neither ``--quiet``
    nor ``--no-progress`` was given. A bar written to a pipe or a log file is only noise."""
    if getattr(args, "quiet", False) or getattr(args, "no_progress", False):
        return False
    stream = sys.stderr if stream is None else stream
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # no stream, or a closed one
        return False


def positive_int(text: str) -> int:
    """argparse type: a whole number of at least 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number of at least 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def threads_arg(text: str) -> int:
    """argparse type of ``--threads``: a thread count of at least 1."""
    try:
        return positive_int(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"a thread count must be a whole number of at least 1, "
                                         f"got {text!r}") from None
