"""`jaxrail taper`: a bore taper (Delta_d, shape; docs/model.md M8) designed by
gradients of an ensemble risk under a muzzle-velocity budget
(docs/monte_carlo.md, "A taper designed by gradients")."""

from __future__ import annotations

import argparse
import sys
import time

from jaxrail.cli._common import (
    add_force,
    add_max_failed,
    add_scenario_args,
    figure_file,
    int_in,
    output_file,
    positive_float,
    positive_int,
    scenario_from_args,
)

HELP = """Design the taper of the bore, Delta_d (the inward shift of each rail at the
muzzle) and its shape s (0: straight, docs/model.md M8), by forward-mode
gradients through one ensemble of N launches (common random numbers: every
design sees the same starts and inputs, drawn from --seed as `jaxrail
ensemble` draws them), minimising a smooth ensemble risk while the mean
muzzle velocity stays within --budget of the untapered one.

--objective lean (default): risk = mean of lean_mean^2 [m^2] (lean_mean: the
mean lateral position of the armature front over the last 20% of the barrel,
M11); --objective pressure: risk = mean of w softplus((p - p_g)/w) [Pa], p the
launch's largest one-sided front pressure above v_g (max of the impact and the
contact pressure, M11), p_g the impact threshold, w = --width.

Adam (optax) on (Delta_d / 1 mm, s) of risk/risk_0 + 100 relu((v_min - v) /
(v_0 - v_min))^2, projected onto 0 <= Delta_d <= --max-delta-d, |s| <= 1;
the chosen design is the iterate of least risk that keeps the budget. The
gradient is checked against central differences of the same ensemble at the
start (--fd-step). A brute-force sweep of Delta_d from 0 to --max-delta-d
gives the Pareto curve beside the gradient path (--plot).

--json prints one object (SI): design {Delta_d, shape}, risk, muzzle_velocity,
gouging_probability, gouging_probability_ci (95% Wilson), iterations,
gradient_check, objective, budget, feasible, path, sweep, timing, n, seed,
rtol, atol, wall_time, out, result_counts. Exit 1 when more of the chosen
design's launches than --max-failed allows did not reach the muzzle. risk, muzzle_velocity and the gouging probability
are those of the chosen design's ensemble (the numbers `jaxrail ensemble
--set taper.Delta_d=... --set taper.shape=...` gives with the same --n,
--seed and options)."""


def _pair(text: str) -> tuple[float, float]:
    parts = text.split(",")
    try:
        a, b = (float(v) for v in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected two numbers A,B, got {text!r}") from None
    return a, b


def register(sub) -> None:
    from jaxrail.cli.ensemble import seed_int

    p = sub.add_parser(
        "taper", help="design the bore taper by gradients", description=HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    add_scenario_args(p)
    p.add_argument("--n", type=positive_int, required=True, help="launches of the ensemble")
    p.add_argument("--seed", type=seed_int, default=0, help="root of the launch keys (default 0)")
    p.add_argument("--vary", action="append", default=[], metavar="KEY=DIST", help="as for `jaxrail ensemble`")
    p.add_argument("--fixed-start", action="store_true", help="keep the scenario's start instead of random x0, theta0")
    p.add_argument("--threshold", action="append", default=[], metavar="NAME=VALUE",
                   help="gouging threshold of docs/model.md M11 in SI (v_g, p_impact, p_contact, Z)")  # fmt: skip
    p.add_argument("--lanes", type=positive_int, help="engine lanes (changes the speed, no result)")
    p.add_argument("--objective", choices=("lean", "pressure"), default="lean", help="the risk (default lean)")
    p.add_argument("--width", type=positive_float, default=10e6, help="softplus width w of the pressure risk [Pa]")
    p.add_argument("--budget", type=positive_float, default=0.005,
                   help="largest fall of the mean muzzle velocity, a fraction of the untapered (0.005)")  # fmt: skip
    p.add_argument("--iterations", type=int_in(0, 10_000), default=20, help="Adam steps (default 20, at most 1e4)")
    p.add_argument("--learning-rate", type=positive_float, default=0.1, help="Adam step size, in mm and s (0.1)")
    p.add_argument("--start", type=_pair, default=(0.5e-3, 0.0), metavar="DELTA_D,SHAPE",
                   help="the first design, Delta_d [m] and shape [-] (default 0.0005,0)")  # fmt: skip
    p.add_argument("--max-delta-d", type=positive_float, default=2e-3, help="largest Delta_d [m] (default 0.002)")
    p.add_argument("--sweep-points", type=int_in(0, 1000), default=9,
                   help="Delta_d values of the brute-force sweep (9, at most 1000)")  # fmt: skip
    p.add_argument("--fd-step", type=_pair, default=(1e-4, 0.1), metavar="H_DELTA_D,H_SHAPE",
                   help="central-difference steps of the gradient check (default 0.0001,0.1)")  # fmt: skip
    p.add_argument("--out", metavar="FILE.nc", help="write the chosen design's ensemble (netCDF)")
    p.add_argument("--plot", metavar="FILE.png", help="the Pareto figure: gradient path beside the sweep")
    p.add_argument("--json", action="store_true", help="print the design as one JSON object on stdout")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    add_force(p)
    add_max_failed(p)
    p.set_defaults(run=run, many_launches=True)


def run(args) -> int:
    scenario = scenario_from_args(args)
    from jaxrail.cli._common import EXIT_FAILED, check_failed, print_json
    from jaxrail.cli.ensemble import parse_thresholds
    from jaxrail.errors import ConfigError, InputError
    from jaxrail.studies.taper import TaperProblem, design_taper

    t0 = time.perf_counter()
    thresholds = parse_thresholds(args.threshold)
    if not (0.0 < args.budget < 1.0):
        raise InputError(f"--budget must lie in (0, 1), got {args.budget:g}")
    if args.fd_step[0] <= 0 or args.fd_step[1] <= 0:
        raise InputError(f"--fd-step must be two positive steps, got {args.fd_step}")
    if not (0.0 <= args.start[0] <= args.max_delta_d and -1.0 <= args.start[1] <= 1.0):
        raise InputError(
            f"--start {args.start[0]:g},{args.start[1]:g}: Delta_d must lie in [0, --max-delta-d] and shape in [-1, 1]"
        )
    from jaxrail.studies.ensemble import ensemble_memory

    ensemble_memory(args.n, args.n, len(args.vary) + 4)  # the ensemble and its forward-mode tangents, at once
    out_path = output_file(args.out, "--out", args)  # before anything is computed
    plot_path = figure_file(args.plot, "--plot", args)
    try:
        problem = TaperProblem(scenario, args.n, args.seed, tuple(args.vary), default_starts=not args.fixed_start,
                               objective=args.objective, thresholds=thresholds or None, width=args.width,
                               lanes=args.lanes)  # fmt: skip
        result = design_taper(problem, budget=args.budget, iterations=args.iterations,
                              learning_rate=args.learning_rate, start=args.start, max_delta_d=args.max_delta_d,
                              sweep_points=args.sweep_points, fd_steps=args.fd_step,
                              progress=not args.no_progress)  # fmt: skip
    except ConfigError:
        raise
    except ValueError as e:
        raise InputError(str(e)) from None
    if out_path:
        from jaxrail.io.netcdf import write_netcdf_atomic

        write_netcdf_atomic(result.dataset, out_path)
    if plot_path:
        from jaxrail.studies.taper_plots import pareto_figure

        pareto_figure(result, plot_path, title=f"{scenario.name}: taper design ({args.objective} risk)")
    out = result.to_json()
    solver = scenario.config["solver"]
    out.update(objective=args.objective, risk_unit="m^2" if args.objective == "lean" else "Pa", n=args.n,
               seed=args.seed, rtol=solver["rtol"], atol=solver["atol"], wall_time=time.perf_counter() - t0,
               out=out_path, plot=plot_path)  # fmt: skip
    counts = out["result_counts"] = result.result_counts()
    failed = check_failed("taper", counts, args.max_failed, " of the chosen design")
    if args.json:
        print_json(out)
    else:
        d = result.design
        print(f"design          Delta_d {d['Delta_d']:.6g} m, shape {d['shape']:+.4f}")
        print(f"risk            {result.risk:.6g} {out['risk_unit']} (untapered {result.budget['untapered_risk']:.6g})")
        v_min = result.budget["min_muzzle_velocity"]
        print(f"muzzle velocity {result.muzzle_velocity:.6g} m/s (budget >= {v_min:.6g})")
        lo, hi = result.gouging_probability_ci
        print(f"P(gouge)        {result.gouging_probability:.4g} [{lo:.4g}, {hi:.4g}]")
        for q in ("risk", "muzzle_velocity"):
            e = result.gradient_check[q]
            print(f"d {q:<15} forward mode {e['forward_mode']}, finite differences {e['finite_difference']}")
        for label, path in (("ensemble", out_path), ("figure", plot_path)):
            if path:
                print(f"{label} written to {path}", file=sys.stderr)
    return EXIT_FAILED if failed else 0
