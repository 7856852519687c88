"""`jaxrail sensitivity`: Sobol' indices of the gouging outcome with respect to
the declared inputs of an ensemble (docs/monte_carlo.md, "What drives gouging")."""

from __future__ import annotations

import argparse
import sys

from jaxrail.cli._common import (
    add_force,
    add_max_failed,
    add_scenario_args,
    output_file,
    positive_int,
    scenario_from_args,
)

HELP = """Sobol' first-order and total indices, with bootstrap confidence intervals,
of the gouging indicator and its continuous proxies, the leaning side, the
onset position and the muzzle velocity, with respect to the declared inputs.

Inputs: --vary section.key=dist(...) as for `jaxrail ensemble` (normal,
uniform, lognormal; a fixed value is set but not analysed), the default random
starts x0 ~ N(0, 0.1 mm), theta0 ~ N(0, 0.1 deg) unless --fixed-start, and on
rails with a per-launch roughness profile the profile itself
(roughness.profile). Design: SALib's Saltelli sample of scrambled Sobol' points
(seed --seed), N base rows (--n, a power of 2 balances the points best) and
N (D + 2) launches; estimator SALib's sobol.analyze (Saltelli 2010 first
order, Jansen total), --resamples bootstrap resamples for the intervals.
Outputs as in the ensemble file: gouge_onset (0/1), gouge_max_impact_pressure
[Pa], gouge_max_contact_pressure [Pa], lean_side (+1/0/-1), lean_mean [m],
gouge_position [m] (L_b where no onset) and muzzle_velocity [m/s].

--out writes the launches (inputs, outputs, the design's uniforms sobol_u) as
a netCDF file. --json prints one object: indices {output: {input: {S1, S1_ci,
ST, ST_ci}}} (inputs by their --vary keys), inputs, outputs, n, evaluations,
complete (base rows whose launches all reached the muzzle), result_counts,
wall_time [s], seed, confidence, num_resamples, out. Exit 1 when more
launches than --max-failed allows did not reach the muzzle (their base rows
are left out of the indices)."""


def register(sub) -> None:
    from jaxrail.cli.ensemble import seed_int

    p = sub.add_parser(
        "sensitivity",
        help="Sobol' indices of the gouging outcome",
        description=HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_scenario_args(p)
    p.add_argument("--n", type=positive_int, required=True, help="base sample size N (N (D + 2) launches)")
    p.add_argument("--seed", type=seed_int, default=0, help="seed of the Sobol' points and the bootstrap (default 0)")
    p.add_argument(
        "--vary",
        action="append",
        default=[],
        metavar="KEY=DIST",
        help="an input: section.key from normal(mean,std), uniform(lo,hi), lognormal(median,sigma) (repeatable)",
    )
    p.add_argument("--fixed-start", action="store_true", help="keep the scenario's start instead of random x0, theta0")
    p.add_argument("--chunk", type=positive_int, help="launches per engine call (default: all)")
    p.add_argument("--lanes", type=positive_int, help="engine lanes (changes the speed, no result)")
    p.add_argument(
        "--threshold",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="gouging threshold of docs/model.md M11 in SI: v_g [m/s], p_impact [Pa], p_contact [Pa], Z [Pa s/m]",
    )
    p.add_argument("--devices", type=positive_int, help="use the first N local devices (default: all)")
    p.add_argument("--resamples", type=positive_int, default=1000, help="bootstrap resamples (default 1000)")
    p.add_argument("--out", metavar="FILE.nc", help="write the launches of the design (netCDF)")
    add_force(p)
    add_max_failed(p)
    p.add_argument("--json", action="store_true", help="print the indices as one JSON object on stdout")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.set_defaults(run=run, many_launches=True)


def run(args) -> int:
    scenario = scenario_from_args(args)
    from jaxrail.cli._common import EXIT_FAILED, check_failed, print_json
    from jaxrail.cli.ensemble import parse_thresholds
    from jaxrail.errors import ConfigError, InputError
    from jaxrail.studies.sensitivity import OUTPUTS, run_sensitivity

    thresholds = parse_thresholds(args.threshold)
    if args.n < 2:
        raise InputError(f"--n must be at least 2 (the base sample size), got {args.n}")
    out_path = output_file(args.out, "--out", args)  # before anything is computed
    try:
        result = run_sensitivity(
            scenario,
            args.n,
            args.seed,
            args.vary,
            default_starts=not args.fixed_start,
            chunk=args.chunk,
            lanes=args.lanes,
            thresholds=thresholds,
            devices=args.devices,
            num_resamples=args.resamples,
            out=out_path,
            overwrite=args.force,
            progress=not args.no_progress,
        )
    except ConfigError:
        raise
    except ValueError as e:
        raise InputError(str(e)) from None
    out = result.to_json()
    out.update(seed=args.seed, confidence=0.95, num_resamples=args.resamples, out=args.out)
    failed = check_failed("sensitivity", result.result_counts(), args.max_failed)
    if args.json:
        print_json(out)
        return EXIT_FAILED if failed else 0
    width = max(map(len, result.inputs))
    for name in OUTPUTS:
        print(f"{name}:")
        for key in result.inputs:
            e = result.indices[name][key]
            if e["S1"] is None:
                print(f"  {key:<{width}}  (constant output)")
                break
            print(
                f"  {key:<{width}}  S1 {e['S1']:+.3f} [{e['S1_ci'][0]:+.3f}, {e['S1_ci'][1]:+.3f}]"
                f"  ST {e['ST']:+.3f} [{e['ST_ci'][0]:+.3f}, {e['ST_ci'][1]:+.3f}]"
            )
    print(f"n {result.n}, {result.evaluations} launches ({result.complete} complete rows), {result.wall_time:.1f} s")
    if args.out:
        print(f"launches written to {args.out}", file=sys.stderr)
    return EXIT_FAILED if failed else 0
