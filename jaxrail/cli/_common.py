"""Arguments shared by the subcommands that run a scenario."""

from __future__ import annotations

import argparse
import json
import math
import os
from pathlib import Path

from jaxrail.errors import excerpt
from jaxrail.scenario.config import Scenario, load_scenario

# Exit codes of every command (docs in README "What each command prints")
EXIT_OK = 0  # the job did what it says
EXIT_FAILED = 1  # it ran, but did not do what it says (a launch short of the muzzle, a fit not converged, ...)
EXIT_BAD_INPUT = 2  # bad input: one line on stderr naming the file, key or value, nothing computed
EXIT_OUTPUT = 3  # the result could not be written (a full disk, a closed stdout)
EXIT_INTERRUPTED = 130  # stopped by Ctrl-C (SIGINT), what was saved said on stderr
EXIT_INTERNAL = 70  # a bug (BSD's EX_SOFTWARE): one line, JAXRAIL_TRACEBACK=1 shows the traceback


def example_number(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an example number 1..11, got {excerpt(text)}") from None


def positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {excerpt(text)}") from None
    if not v > 0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {excerpt(text)}")
    return v


def _integer(text: str) -> int | None:
    """An integer written as one (`4096`, `1_000`) or as a float with an
    integral value (`1e12`, `4096.0`); None otherwise."""
    text = text.strip()
    try:
        return int(text)
    except ValueError:
        pass
    try:
        v = float(text)
    except ValueError:
        return None
    return int(v) if v.is_integer() and abs(v) < 2**63 else None


def _int_in(text: str, low: int, high: int | None, what: str) -> int:
    v = _integer(text)
    if v is None or v < low or (high is not None and v > high):
        raise argparse.ArgumentTypeError(f"expected {what}, got {excerpt(text)}")
    return v


def _int_at_least(text: str, low: int, what: str) -> int:
    return _int_in(text, low, None, what)


def int_in(low: int, high: int, what: str = ""):
    """An argparse type for an integer in [low, high] (`1e3` accepted),
    saying the range when refused: the bound every count option should have
    (how many values, refits, probes ...), so that no option asks for
    unbounded work."""
    what = what or f"an integer in [{low}, {high}]"

    def parse(text: str) -> int:
        return _int_in(text, low, high, what)

    return parse


def positive_int(text: str) -> int:
    return _int_at_least(text, 1, "a positive integer")


def nonneg_int(text: str) -> int:
    return _int_at_least(text, 0, "a non-negative integer")


def fraction(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a fraction in [0, 1], got {excerpt(text)}") from None
    if not 0 <= v <= 1:
        raise argparse.ArgumentTypeError(f"expected a fraction in [0, 1], got {excerpt(text)}")
    return v


# The failed fraction of an ensemble's launches above which the job failed
# (exit 1): any failure by default, since the statistics are over the
# launches that reached the muzzle and a failure may be anything but random
DEFAULT_MAX_FAILED = 0.0


def add_max_failed(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--max-failed",
        type=fraction,
        default=DEFAULT_MAX_FAILED,
        metavar="FRACTION",
        help="exit 1 when more than this fraction of the launches did not reach the muzzle, or none did "
        "(default 0: any; the file and the statistics over those that did are still written)",
    )


def check_failed(command: str, counts: dict, max_failed: float, where: str = "") -> bool:
    """Whether the launches whose `counts` ({result label: count}) are given
    failed the job: none reached the muzzle, or more than `max_failed` of
    them did not. If so, one line on stderr says how many and why."""
    import sys

    n = sum(counts.values())
    completed = counts.get("muzzle", 0)
    failed = n - completed
    if n and completed and failed <= max_failed * n:
        return False
    how = ", ".join(f"{label} {k}" for label, k in counts.items() if label != "muzzle" and k)
    if not completed:
        tail = "no statistics"
    else:
        tail = f"more than --max-failed {max_failed:g} allows; the statistics are over the {completed} that did"
    print(
        f"jaxrail {command}: failed: {failed} of {n} launches{where} did not reach the muzzle ({how}); {tail}",
        file=sys.stderr,
    )
    return True


def add_force(p: argparse.ArgumentParser) -> None:
    """--force: replace existing output files (refused by default)."""
    p.add_argument(
        "--force", action="store_true", help="replace output files that exist (by default an existing file is refused)"
    )


def output_file(path, option: str, args) -> str | None:
    """`path` checked as a result's destination before any computing
    (`jaxrail.io.files.check_output`: not a directory or device, its folder
    writable, an existing file only with --force); None passes through."""
    if path is None:
        return None
    from jaxrail.io.files import check_output

    return str(check_output(path, option, force=getattr(args, "force", False)))


def figure_file(path, option: str, args) -> str | None:
    """As `output_file` for a figure: its format (the suffix) checked too, and
    the name actually written returned (".png" added to a name without one)."""
    if path is None:
        return None
    from jaxrail.io.figures import figure_path

    return str(figure_path(path, option, force=getattr(args, "force", False)))


def add_scenario_args(p: argparse.ArgumentParser, tolerances: bool = True) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--example", type=example_number, metavar="NN", help="the paper's example No.NN (1..11, docs/model.md M10)"
    )
    g.add_argument(
        "--config", metavar="FILE", help="scenario TOML file ('-': standard input; see `jaxrail config show`)"
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="override one value, e.g. --set start.theta0_deg=0.2 (repeatable; SI unless the key says _mm, _deg, ...)",
    )
    if tolerances:
        p.add_argument(
            "--rtol", type=positive_float, help="relative tolerance of the step-size controller (default 1e-6)"
        )
        p.add_argument("--atol", type=positive_float, help="absolute tolerance, SI units of each state (default 1e-9)")


def scenario_from_args(args) -> Scenario:
    overrides = list(args.set)
    for key in ("rtol", "atol"):
        if getattr(args, key, None) is not None:
            overrides.append({"solver": {key: getattr(args, key)}})
    return load_scenario(example=args.example, config=args.config, overrides=overrides)


def enable_compilation_cache() -> None:
    """JAX's persistent compilation cache, so a second CLI start skips compiling."""
    import jax

    cache = os.environ.get("JAXRAIL_CACHE_DIR", str(Path.home() / ".cache" / "jaxrail" / "jax"))
    if not cache:
        return
    try:  # a cache folder that cannot be written: one line, and run without it
        Path(cache).mkdir(parents=True, exist_ok=True)
        probe = Path(cache) / f".probe-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        import sys

        print(
            f"jaxrail: warning: no compilation cache ({cache}: {e.strerror or e}); set JAXRAIL_CACHE_DIR",
            file=sys.stderr,
        )
        return
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def table_value(value) -> str:
    """A value in the command line's tables: "-" for what was not reached
    (None or a non-finite number), floats to 6 digits."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(map(table_value, value)) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k}: {table_value(v)}" for k, v in value.items()) + "}"
    return str(value)


def print_table(d: dict) -> None:
    """`key  value` lines, the keys aligned (`table_value` for the values)."""
    width = max(map(len, d), default=0)
    for key, value in d.items():
        print(f"{key:<{width}}  {table_value(value)}")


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
