"""`jaxrail ensemble`: a seeded Monte Carlo ensemble, its file and statistics."""

from __future__ import annotations

import argparse
import sys
import time

from jaxrail.cli._common import add_force, add_max_failed, add_scenario_args, positive_int, scenario_from_args
from jaxrail.errors import excerpt

HELP = """Run N launches with random inputs and report gouging statistics (docs/model.md M11).

By default the start is drawn as x0 ~ N(0, 0.1 mm), theta0 ~ N(0, 0.1 deg);
--vary section.key=dist(...) draws any key (units as the key says), e.g.
  --vary start.theta0_deg=normal(0,0.2) --vary friction.mu_d=uniform(0.04,0.06)
  --vary armature.m=lognormal(0.06,0.05)   (median, sigma of ln)
  --vary start.x0_mm=fixed(0)
Launch j's inputs depend only on (seed, j): the per-launch numbers are
bit-identical whatever --chunk, --devices or --resume.

--out writes one netCDF file (dimension `launch`: inputs in_*, outputs, result
codes; config, seed, distributions and versions as attributes); a killed run
continues with the same command and --resume (each checkpoint chunk is
verified: a damaged one is set aside and run again, one of another run
refused). An existing --out is refused unless --resume (a finished file of
the same run is returned as it is) or --force (replaced, any checkpoint
discarded); a second run on the same --out while one runs is refused (the
lock FILE.nc.lock). --sweep key=v1,v2,... runs one ensemble per value
(dimension `point`). The run keeps every launch's inputs and outputs in
memory (about 0.8 kB a launch): a --n or --chunk that would need more than
the memory available is refused at once, saying how much.

--json prints one object: n, completed, failed, result_counts,
gouging_probability, gouging_probability_ci [lo, hi], gouging_count,
gouging_side_fractions, onset_position_quantiles [m], onset_time_quantiles [s],
lean_right_fraction, lean_left_fraction, lean_none_fraction, mean_steps, rtol,
atol, seed, computed (launches run by this call), wall_time [s],
trajectories_per_second (computed / wall_time), devices, out. With --sweep the
statistics are lists over the points, beside sweep_key and sweep_values.

A launch that did not reach the muzzle keeps its result code (no_exit,
max_steps, failed) and NaN for what it did not reach; the statistics are over
the launches that did. The command exits 1, saying so on stderr, when none
did or more than --max-failed of them did not (default 0: any failure).

Exit codes: 0 done, 1 launches failed (above), 2 bad input (nothing run), 3
the results file could not be written (the checkpoint is kept), 130
interrupted (the checkpoint is kept: rerun with --resume)."""


def seed_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer seed in [0, 2^32), got {excerpt(text)}") from None
    if not 0 <= v < 2**32:
        raise argparse.ArgumentTypeError(f"expected an integer seed in [0, 2^32), got {excerpt(text)}")
    return v


def add_ensemble_args(p: argparse.ArgumentParser) -> None:
    """Options shared by `ensemble` and the commands built on it."""
    p.add_argument("--n", type=positive_int, required=True, help="number of launches")
    p.add_argument("--seed", type=seed_int, default=0, help="root of the launch keys (default 0)")
    p.add_argument(
        "--vary",
        action="append",
        default=[],
        metavar="KEY=DIST",
        help="draw section.key from normal(mean,std), uniform(lo,hi), lognormal(median,sigma) or fixed(v) (repeatable)",
    )
    p.add_argument(
        "--fixed-start",
        action="store_true",
        help="keep the scenario's start instead of the default random x0, theta0 (unless --vary draws them)",
    )
    p.add_argument("--chunk", type=positive_int, help="launches per checkpoint and engine call (default 4096)")
    p.add_argument(
        "--lanes", type=positive_int, help="engine lanes (default: the engine's; changes the speed, no result)"
    )
    p.add_argument(
        "--threshold",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="gouging threshold of docs/model.md M11 in SI: v_g [m/s], p_impact [Pa], p_contact [Pa], Z [Pa s/m]",
    )
    p.add_argument(
        "--devices",
        type=positive_int,
        help="use the first N local devices (default: all; on CPU one device per usable core)",
    )
    p.add_argument("--scheduler", metavar="ADDRESS", help="run the chunks on a dask.distributed scheduler")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")


def register(sub) -> None:
    p = sub.add_parser(
        "ensemble",
        help="Monte Carlo ensemble with gouging statistics",
        description=HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_scenario_args(p)
    add_ensemble_args(p)
    p.add_argument("--sweep", metavar="KEY=V1,V2,...", help="one ensemble per value of a key (or distribution)")
    p.add_argument("--out", metavar="FILE.nc", help="results file (netCDF); checkpoints in FILE.nc.partial/")
    p.add_argument("--resume", action="store_true", help="continue a killed run of the same configuration")
    add_force(p)
    p.add_argument("--json", action="store_true", help="print the statistics as one JSON object on stdout")
    add_max_failed(p)
    p.set_defaults(run=run, many_launches=True)


def parse_thresholds(items) -> dict:
    from jaxrail.errors import InputError

    known = ("v_g", "p_impact", "p_contact", "Z")
    out = {}
    for item in items:
        name, _, value = item.partition("=")
        name = name.strip()
        if name not in known:
            raise InputError(f"--threshold {excerpt(item)}: name must be one of {', '.join(known)}")
        try:
            v = float(value)
        except ValueError:
            raise InputError(f"--threshold {name}: expected a number, got {excerpt(value)}") from None
        if not v > 0 or v == float("inf"):
            raise InputError(f"--threshold {name}: expected a positive number, got {excerpt(value)}")
        hi = THRESHOLD_MAX[name]
        if v > hi:
            raise InputError(f"--threshold {name}: at most {hi:g} (SI), got {v:g}")
        out[name] = v
    return out


# the largest threshold that means anything (SI): a speed below light's, an
# impedance and pressures far beyond any material's, so that Z v_n stays finite
THRESHOLD_MAX = {"v_g": 3e8, "Z": 1e12, "p_impact": 1e15, "p_contact": 1e15}


def ensemble_options(args) -> dict:
    """Keywords of `run_ensemble` from the shared options."""
    from jaxrail.studies.ensemble import DEFAULT_CHUNK

    return dict(
        default_starts=not args.fixed_start,
        chunk=args.chunk or DEFAULT_CHUNK,
        lanes=args.lanes,
        thresholds=parse_thresholds(args.threshold),
        progress=not args.no_progress,
    )


def connect(address):
    if address is None:
        return None
    from jaxrail.errors import InputError

    try:
        from distributed import Client
    except ImportError:
        raise InputError("--scheduler needs dask.distributed (pip install 'jaxrail[distributed]')") from None
    try:
        return Client(address, timeout="30s")
    except OSError as e:
        raise InputError(f"--scheduler {address}: cannot connect ({e})") from None


def run(args) -> int:
    scenario = scenario_from_args(args)
    from jaxrail.cli._common import EXIT_FAILED, check_failed, print_json, print_table
    from jaxrail.errors import ConfigError, InputError
    from jaxrail.studies.ensemble import run_ensemble
    from jaxrail.studies.parameter_sweep import parse_sweep, sweep
    from jaxrail.studies.stats import summarize, summarize_sweep

    if args.resume and not args.out:
        raise InputError("--resume needs --out (the file whose checkpoint to continue)")
    if args.resume and args.force:
        raise InputError("--resume continues a run, --force discards it: give one of them")
    if args.out is not None:
        from jaxrail.io.files import check_output

        check_output(args.out, "--out", force=args.force, exist_ok=args.resume)  # before anything is computed
    options = ensemble_options(args)
    client = connect(args.scheduler)
    t0 = time.perf_counter()
    try:
        if args.sweep:
            key, values = parse_sweep(args.sweep)
            ens = sweep(scenario, key, values, args.n, args.seed, args.vary, out=args.out, resume=args.resume,
                        overwrite=args.force, devices=args.devices, client=client, **options)  # fmt: skip
            points = summarize_sweep(ens.dataset)
            stats = {k: [p[k] for p in points] for k in points[0]}
            stats.update(sweep_key=key, sweep_values=stats.pop("sweep_value"))
        else:
            ens = run_ensemble(scenario, args.n, args.seed, args.vary, out=args.out, resume=args.resume,
                               overwrite=args.force, devices=args.devices, client=client, **options)  # fmt: skip
            stats = summarize(ens.dataset)
    except ConfigError:
        raise
    except ValueError as e:  # ResumeError and bad option values
        raise InputError(str(e)) from None
    finally:
        if client is not None:
            client.close()
    wall = time.perf_counter() - t0
    import jax

    stats.update(
        computed=ens.computed,
        wall_time=wall,
        trajectories_per_second=ens.computed / wall if wall > 0 else None,
        devices=args.devices or len(jax.local_devices()),
        out=args.out,
    )
    if args.json:
        print_json(stats)
    else:
        print_table(stats)
        if args.out:
            print(f"results written to {args.out}", file=sys.stderr)
    if args.sweep:
        failed = [
            check_failed("ensemble", counts, args.max_failed, f" at {stats['sweep_key']}={value}")
            for counts, value in zip(stats["result_counts"], stats["sweep_values"], strict=True)
        ]
        return EXIT_FAILED if any(failed) else 0
    return EXIT_FAILED if check_failed("ensemble", stats["result_counts"], args.max_failed) else 0
