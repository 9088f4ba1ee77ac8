"""Command-line plumbing shared by every ``python -m ...`` command of the project.

- argparse ``type=`` validators that turn a bad value into a usage error (exit 2, one line naming the
  flag): :func:`positive_int`, :func:`non_negative_int`, :func:`positive_float`, :func:`non_negative_float`,
  :func:`open_unit_float`, :func:`json_object`;
- :func:`command_parser`: an ``ArgumentParser`` whose help shows every default and the module
  docstring's first paragraph in full;
- :func:`provenance`: the full command line that produced a result (for reports);
- :func:`run_command`: runs a ``main``; Ctrl-C ends it with a one-line message and exit status 130.
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import sys
import textwrap
from collections.abc import Callable, Sequence


def _number(text: str, kind: type):
    try:
        value = kind(text)
    except ValueError:
        expected = "an integer" if kind is int else "a number"
        raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}") from None
    if kind is float and not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def positive_int(text: str) -> int:
    """An integer >= 1."""
    value = _number(text, int)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def non_negative_int(text: str) -> int:
    """An integer >= 0."""
    value = _number(text, int)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def positive_float(text: str) -> float:
    """A finite number > 0."""
    value = _number(text, float)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {value}")
    return value


def non_negative_float(text: str) -> float:
    """A finite number >= 0."""
    value = _number(text, float)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def open_unit_float(text: str) -> float:
    """A number in the open interval (0, 1)."""
    value = _number(text, float)
    if not 0 < value < 1:
        raise argparse.ArgumentTypeError(f"must lie in (0, 1), got {value}")
    return value


def json_object(text: str) -> dict:
    """A JSON object (``'{"threshold": 0.5}'``)."""
    try:
        value = json.loads(text)
    except json.JSONDecodeError as err:
        raise argparse.ArgumentTypeError(f"not valid JSON ({err.msg} at character {err.pos}): {text!r}") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"must be a JSON object like '{{\"threshold\": 0.5}}', got {text!r}")
    return value


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Shows each option's default (except None and off switches) and keeps the epilog's layout."""

    def _get_help_string(self, action):
        if action.default is None or action.default is False:
            return action.help
        return super()._get_help_string(action)


def command_parser(doc: str | None, prog: str | None = None) -> argparse.ArgumentParser:
    """A parser described by the first paragraph of ``doc`` (whole sentences), the rest of ``doc`` as the
    epilog, defaults shown in help."""
    paragraphs = textwrap.dedent((doc or "").strip("\n")).strip().split("\n\n")
    description = textwrap.fill(" ".join(paragraphs[0].split()), width=100, break_on_hyphens=False)
    epilog = "\n\n".join(paragraphs[1:]) or None
    return argparse.ArgumentParser(prog=prog, description=description, epilog=epilog, formatter_class=HelpFormatter)


def progress_disabled(progress: bool) -> bool | None:
    """tqdm's ``disable`` for a command's progress flag: True when it is off; else None, which shows the bar
    on a terminal only (a piped log or CI gets no carriage-return lines)."""
    return None if progress else True


def progress_on_terminal(progress: bool) -> bool:
    """Whether a progress bar that does not check for a terminal itself (stable-baselines3's) should run."""
    return bool(progress) and sys.stderr.isatty()


def provenance(module: str, argv: Sequence[str] | None) -> str:
    """``python -m module ARGS`` with the arguments actually given (``sys.argv`` when ``argv`` is None)."""
    args = list(sys.argv[1:] if argv is None else argv)
    return " ".join(["python", "-m", module, *(shlex.quote(str(a)) for a in args)])


#: What :func:`run_command` says after Ctrl-C by default (commands that cache finished work).
RESUME_NOTE = "finished results are kept, rerun the same command to resume"


def run_command(main: Callable[[list[str] | None], object], argv: list[str] | None = None, *,
                note: str = RESUME_NOTE) -> None:
    """Run ``main(argv)``; on Ctrl-C print one line and exit with status 130 (no traceback).

    ``note`` completes the line ``interrupted (Ctrl-C); <note>``: what was kept, and how to go on.
    """
    try:
        main(argv)
    except KeyboardInterrupt:
        start = "\n" if sys.stderr.isatty() else ""  # a progress bar may hold the terminal's line
        print(f"{start}interrupted (Ctrl-C); {note}", file=sys.stderr)
        raise SystemExit(130) from None
