"""The `jaxrail` command line: a thin shell over the Python API.

Each subcommand lives in `jaxrail/cli/<name>.py` with `register(sub)`
and `run(args)`. Bad input of any kind ends with one line on stderr naming
the file, key or value, and exit code 2.
"""

from __future__ import annotations

import argparse
import sys

from jaxrail.cli import basin, config, design, ensemble, examples, fit, simulate, synth
from jaxrail.cli._common import EXIT_BAD_INPUT, enable_compilation_cache
from jaxrail.errors import InputError

COMMANDS = {
    "simulate": simulate,
    "config": config,
    "ensemble": ensemble,
    "examples": examples,
    "basin": basin,
    "fit": fit,
    "synth": synth,
    "design": design,
}


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2, no usage dump
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message} (see --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="jaxrail",
        description="Differentiable railgun armature dynamics (docs/model.md M1-M11): single launches, "
        "the paper's examples, Monte Carlo gouging ensembles and fits to diagnostics.",
    )
    parser.add_argument("--version", action="version", version=_version())
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser, metavar="COMMAND")
    for command in COMMANDS.values():
        command.register(sub)
    return parser


def _version() -> str:
    from jaxrail._version import __version__

    return f"jaxrail {__version__}"


def main(argv=None) -> int:
    from jaxrail.errors import ConfigError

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
