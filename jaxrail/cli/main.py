"""The `jaxrail` command line: a thin shell over the Python API.

Each subcommand lives in `jaxrail/cli/<name>.py` with `register(sub)`
and `run(args)`. Whatever goes wrong ends with one line on stderr and an
exit code of `jaxrail.cli._common` (docs in README, "Exit codes"):

- bad input of any kind (InputError, ConfigError, ...): one line naming the
  file, key or value, exit 2;
- a result that could not be written (OutputError: a full disk; stdout
  closed or full): one line naming the path, exit 3. A reader that stops
  reading (a broken pipe: `jaxrail ... | head -1`) ends the command quietly,
  exit 3 too;
- Ctrl-C: one line saying what was saved and how to go on, exit 130;
- anything else is a bug: one line saying so (JAXRAIL_TRACEBACK=1 shows the
  traceback), exit 70.
"""

from __future__ import annotations

import argparse
import os
import sys

from jaxrail.cli import basin, config, design, ensemble, examples, fit, sensitivity, simulate, synth, taper
from jaxrail.cli._common import (
    EXIT_BAD_INPUT,
    EXIT_INTERNAL,
    EXIT_INTERRUPTED,
    EXIT_OUTPUT,
    enable_compilation_cache,
)
from jaxrail.errors import InputError, OutputError
from jaxrail.solve.devices import use_cpu_cores

COMMANDS = {
    "simulate": simulate,
    "config": config,
    "ensemble": ensemble,
    "examples": examples,
    "basin": basin,
    "fit": fit,
    "synth": synth,
    "sensitivity": sensitivity,
    "taper": taper,
    "design": design,
}

MAX_MESSAGE = 2000  # characters of an error line, whatever the error says


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2, no usage dump
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {one_line(message)} (see --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="jaxrail",
        description="Differentiable railgun armature dynamics (docs/model.md M1-M11): single launches, "
        "the paper's examples, Monte Carlo gouging ensembles and fits to diagnostics.",
    )
    parser.add_argument("--version", action="version", version=_version())
    parser.set_defaults(many_launches=False)  # commands that run the ensemble engine set it
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser, metavar="COMMAND")
    for command in COMMANDS.values():
        command.register(sub)
    return parser


def _version() -> str:
    from jaxrail._version import __version__

    return f"jaxrail {__version__}"


def one_line(message) -> str:
    """A message as one line of at most MAX_MESSAGE characters."""
    text = " ".join(str(message).split())
    return text if len(text) <= MAX_MESSAGE else text[: MAX_MESSAGE - 30] + f"... ({len(text)} characters)"


class StdoutFailed(Exception):
    """A write to standard output failed (`broken`: the reader went away)."""

    def __init__(self, error: OSError):
        super().__init__(error.strerror or str(error))
        self.broken = isinstance(error, BrokenPipeError)


class _GuardedStdout:
    """sys.stdout whose failed writes raise StdoutFailed, so that they are
    told apart from the failures of files."""

    def __init__(self, stream):
        self._stream = stream

    def write(self, text):
        try:
            return self._stream.write(text)
        except OSError as e:
            raise StdoutFailed(e) from None

    def flush(self):
        try:
            self._stream.flush()
        except OSError as e:
            raise StdoutFailed(e) from None

    def __getattr__(self, name):
        return getattr(self._stream, name)


def _stdout_closed() -> bool:
    """Whether standard output is closed (`>&-`: Python then has no
    sys.stdout, and print() would drop the result silently)."""
    if sys.stdout is None:
        return True
    try:
        fd = sys.stdout.fileno()
    except (OSError, ValueError, AttributeError):
        return False  # an in-memory stream (a test's capture)
    try:
        os.fstat(fd)
    except OSError:
        return True
    return False


def _silence_stdout() -> None:
    """Point fd 1 at /dev/null, so that the interpreter's last flush of a
    broken or full stdout neither fails nor prints."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.__stdout__.fileno())
        os.close(devnull)
    except (OSError, ValueError, AttributeError):
        pass


def main(argv=None) -> int:
    from jaxrail.errors import ConfigError

    args = build_parser().parse_args(argv)
    name = f"jaxrail {args.command}"

    def fail(code: int, message: str) -> int:
        print(f"{name}: {one_line(message)}", file=sys.stderr)
        return code

    if sys.stderr is None:  # closed (2>&-): messages go nowhere, never into stdout's result
        sys.stderr = open(os.devnull, "w")  # noqa: SIM115 - for the life of the process
    for stream in (sys.stdout, sys.stderr):  # an encoding without a character (PYTHONIOENCODING=ascii) escapes it
        if hasattr(stream, "reconfigure"):
            try:
                stream.reconfigure(errors="backslashreplace")
            except (ValueError, OSError):
                pass
    if _stdout_closed():
        return fail(EXIT_OUTPUT, "error: standard output is closed: nothing to print the result to (redirect it)")
    enable_compilation_cache()
    if args.many_launches:
        use_cpu_cores(strict=False)  # every usable core a device, before JAX starts (jaxrail.solve.devices)
    stdout, sys.stdout = sys.stdout, _GuardedStdout(sys.stdout)
    try:
        code = args.run(args) or 0
        sys.stdout.flush()
        return code
    except StdoutFailed as e:
        _silence_stdout()
        if e.broken:
            return EXIT_OUTPUT  # the reader stopped reading: quietly
        return fail(EXIT_OUTPUT, f"error: could not write the result to standard output: {e}")
    except (ConfigError, InputError) as e:
        return fail(EXIT_BAD_INPUT, f"error: {e}")
    except OutputError as e:
        return fail(EXIT_OUTPUT, f"error: {e}")
    except KeyboardInterrupt as e:
        return fail(EXIT_INTERRUPTED, f"interrupted: {e}" if str(e) else "interrupted (nothing was saved)")
    except OSError as e:
        where = f"{e.filename}: " if e.filename else ""
        return fail(EXIT_BAD_INPUT, f"error: {where}{e.strerror or e}")
    except MemoryError:
        return fail(EXIT_INTERNAL, "error: out of memory (lower --n, --chunk or solver.n_save)")
    except Exception as e:  # noqa: BLE001 - a bug: one line, the traceback on request
        if os.environ.get("JAXRAIL_TRACEBACK"):
            raise
        return fail(
            EXIT_INTERNAL,
            f"internal error: {type(e).__name__}: {e} (a bug: rerun with JAXRAIL_TRACEBACK=1 for the traceback "
            "and please report it)",
        )
    finally:
        sys.stdout = stdout
