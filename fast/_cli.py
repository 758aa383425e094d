"""What every `python -m fast...` command does with a user's mistake: one line, exit status 2.

`ArgumentParser` is argparse's with that rule for its own errors too (a bad option value, a missing
argument): ``<prog>: error: <message>`` on stderr, nothing else (no usage block, no traceback), exit
status 2. `DefaultsHelpFormatter` shows an option's default only where there is one to show.
`USER_ERRORS` are the exceptions a command turns into that line: `ValueError` (a bad
value, a bad file: `fast._files.FileError` is one, naming the file) and `fast._files.WriteError`
(an output that cannot be written: a full disk, a read-only folder, naming the file).
"""
from __future__ import annotations

import argparse
import sys

from ._files import WriteError

USER_ERRORS = (ValueError, WriteError)


def one_line(message) -> str:
    """`message` on one line (further lines joined with "; ")."""
    return "; ".join(part.strip() for part in str(message).strip().splitlines() if part.strip())


class ArgumentParser(argparse.ArgumentParser):
    """`argparse.ArgumentParser` whose errors are one line on stderr and exit status 2."""

    def error(self, message):  # noqa: D401 - argparse's hook
        self.exit(2, f"{self.prog}: error: {one_line(message)}\n")


class DefaultsHelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """``(default: X)`` after an option's help, but not for a required option or a flag, not for a
    default of None (nothing is used: the help says what happens instead), and not where the help
    already states its default."""

    def _get_help_string(self, action):
        text = action.help or ""
        if (action.required or action.nargs == 0 or action.default in (None, argparse.SUPPRESS)
                or "default" in text or not action.option_strings):
            return text
        return text + " (default: %(default)s)"


def fail(prog: str, exc: BaseException) -> int:
    """Print `exc` as ``<prog>: error: <message>`` on stderr; returns 2, the exit status."""
    print(f"{prog}: error: {one_line(exc)}", file=sys.stderr, flush=True)
    return 2
