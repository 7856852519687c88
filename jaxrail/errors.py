"""The exceptions of jaxrail, below every layer that raises them.

Each is a `ValueError` whose message is one line naming the file, key or
value that is wrong; the command line prints it and exits with code 2
(`jaxrail.cli.EXIT_BAD_INPUT`).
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
