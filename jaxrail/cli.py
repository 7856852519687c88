"""The `jaxrail` command line: a thin shell over the Python API.

Each subcommand lives in `jaxrail/commands/<name>.py` with `register(sub)`
and `run(args)`. Bad input of any kind ends with one line on stderr naming
the file, key or value, and exit code 2.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import os
import sys
from pathlib import Path

COMMANDS = ["simulate", "config", "ensemble", "examples", "basin", "fit", "synth"]

EXIT_BAD_INPUT = 2


class InputError(ValueError):
    """Bad command-line input (file, value) that is not a scenario key."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2, no usage dump
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message} (see --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="jaxrail",
        description="Differentiable railgun armature dynamics (MODEL.md M1-M11): single launches, "
        "the paper's examples, Monte Carlo gouging ensembles and fits to diagnostics.",
    )
    parser.add_argument("--version", action="version", version=_version())
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser, metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(f"jaxrail.commands.{name}").register(sub)
    return parser


def _version() -> str:
    from jaxrail import __version__

    return f"jaxrail {__version__}"


def enable_compilation_cache() -> None:
    """JAX's persistent compilation cache, so a second CLI start skips compiling."""
    import jax

    cache = os.environ.get("JAXRAIL_CACHE_DIR", str(Path.home() / ".cache" / "jaxrail" / "jax"))
    if cache:
        jax.config.update("jax_compilation_cache_dir", cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def print_json(obj) -> None:
    """Exactly one JSON object on stdout; non-finite numbers become null."""
    print(json.dumps(_finite(obj), allow_nan=False))


def _finite(obj):
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


def main(argv=None) -> int:
    from jaxrail.config import ConfigError

    args = build_parser().parse_args(argv)
    enable_compilation_cache()
    try:
        return args.run(args) or 0
    except (ConfigError, InputError) as e:
        print(f"jaxrail {args.command}: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as e:
        print(f"jaxrail {args.command}: error: {e.filename or ''}: {e.strerror or e}", file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == "__main__":  # `python -m jaxrail.cli`: use the package's module, not a second copy
    from jaxrail.cli import main as _main

    sys.exit(_main())
