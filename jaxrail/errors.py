"""The exceptions of jaxrail, below every layer that raises them.

The input errors are `ValueError`s whose message is one line naming the
file, key or value that is wrong; the command line prints it and exits with
code 2 (`jaxrail.cli.EXIT_BAD_INPUT`). `OutputError` (a result not written,
exit 3) and `Interrupted` (Ctrl-C, exit 130) carry one line too.
"""

from __future__ import annotations


class InputError(ValueError):
    """Bad input (a file, an option's value) that the user can correct."""


class ConfigError(InputError):
    """Bad scenario input; the message names the file, key or value."""


class DiagnosticsError(InputError):
    """A diagnostics file that cannot be used; the message names the file."""


class FitError(InputError):
    """A fit that cannot be set up (unknown parameter, data outside the launch)."""


class ResumeError(InputError):
    """A checkpoint that cannot be resumed (or would be overwritten)."""


class OutputError(Exception):
    """A result that could not be written (a full disk, a closed stdout, an
    unwritable folder found only when writing): the message names the user's
    path and what was kept; the command line exits with code 3
    (`jaxrail.cli.EXIT_OUTPUT`), never the bad-input code."""


class Interrupted(KeyboardInterrupt):
    """Ctrl-C, with one line saying what was saved and how to go on (the
    command line prints it and exits with code 130)."""


EXCERPT_CHARS = 60  # the most of a bad value a message quotes


def excerpt(value, limit: int = EXCERPT_CHARS) -> str:
    """`repr(value)` cut to about `limit` characters (with how long it was),
    so that a message quoting a bad value stays one short line whatever the
    value (a 50 MB line of a file, a megabyte of NULs)."""
    if isinstance(value, str) and len(repr(value[: limit + 1])) > limit:
        cut = limit
        while cut > 1 and len(repr(value[:cut])) > limit:
            cut //= 2
        return f"{value[:cut]!r}... ({len(value)} characters)"
    try:
        r = repr(value)
    except Exception:  # noqa: BLE001 - a value whose repr fails (huge ints on Python 3.11+)
        r = f"<{type(value).__name__}>"
    return r if len(r) <= limit else f"{r[:limit]}... ({len(r)} characters)"
