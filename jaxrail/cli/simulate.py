"""`jaxrail simulate`: one launch, its summary, trajectory file and figure."""

from __future__ import annotations

import sys

from jaxrail.cli._common import add_force, add_scenario_args, figure_file, output_file, scenario_from_args

HELP = """Run one launch from the breech to the muzzle and print its summary.

--json prints one JSON object (SI units): muzzle_velocity [m/s], exit_time [s],
peak_current [A], x_exit [m], theta_exit [rad], wear_right [m], wear_left [m],
max_abs_x [m], max_abs_theta [rad], lean_mean [m], lean_side ("right", "left",
"none"), num_steps, result ("muzzle", "no_exit", "max_steps", "failed").

A launch that does not reach the muzzle (result other than "muzzle") prints
null (JSON) or "-" (table) for what it did not reach: muzzle_velocity,
exit_time, x_exit, theta_exit, wear_right, wear_left, lean_mean, lean_side;
peak_current, max_abs_x, max_abs_theta and num_steps are over the part it
ran. It says so on stderr and exits 1; --out and --plot still record the
trajectory it ran (NaN and the result code in the file's summary attributes,
the result in the figure's title).

--out and --plot are checked before the launch runs: a directory, a device,
an unwritable folder or an unknown figure format (the suffix: png, pdf,
svg, ...; none: PNG, ".png" added) is refused, and an existing file is
replaced only with --force.

Exit codes: 0 the launch reached the muzzle, 1 it did not, 2 bad input
(nothing run), 3 a result could not be written, 130 interrupted."""


def register(sub) -> None:
    p = sub.add_parser("simulate", help="run one launch", description=HELP, formatter_class=_raw())
    add_scenario_args(p)
    p.add_argument("--out", metavar="RUN.nc", help="write the trajectory (netCDF, units and config as attributes)")
    p.add_argument("--plot", metavar="RUN.png", help="draw current, position and speed, x and theta against time")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object on stdout")
    add_force(p)
    p.set_defaults(run=run)


def _raw():
    import argparse

    return argparse.RawDescriptionHelpFormatter


def simulate_memory(scenario, copies: int = 1) -> int:
    """The memory `simulate` needs for this scenario [bytes], InputError if
    more than is available: its dense solution keeps every step (the
    solver's stages and state, for solver.max_steps steps) and its output
    n_save states (with the evaluation's copies); `copies` launches at once
    (the examples' vmapped batches)."""
    from jaxrail.io.resources import require_memory

    solver = scenario.config["solver"]
    m = 2 * len(scenario.config["circuit"]["t_trigger"]) + 9  # state components (M1)
    stages = {"tsit5": 7, "dopri5": 7, "dopri8": 14}[solver["method"]]
    per_step, per_save = 8 * m * (stages + 3), 8 * m * 16
    dense, saved = copies * int(solver["max_steps"]) * per_step, copies * int(solver["n_save"]) * per_save
    if saved >= dense:
        what, advice = f"solver.n_save = {solver['n_save']}: the trajectory's output times", "lower solver.n_save"
    else:
        what, advice = f"solver.max_steps = {solver['max_steps']}: the dense solution of every step", "lower it"
    require_memory(dense + saved, what, f"{advice} (defaults: n_save 2001, max_steps 16384)")
    return dense + saved


def run(args) -> int:
    scenario = scenario_from_args(args)
    args.out = output_file(args.out, "--out", args)
    args.plot = figure_file(args.plot, "--plot", args)
    simulate_memory(scenario)
    from jaxrail.cli._common import EXIT_FAILED, print_json, print_table
    from jaxrail.solve.launch import simulate
    from jaxrail.solve.results import ResultCode

    solution = simulate(scenario.params, scenario.start, **scenario.solver_options)
    summary = solution.summary.to_dict()
    if args.out:
        from jaxrail.io.netcdf import trajectory_dataset, write_netcdf_atomic

        write_netcdf_atomic(trajectory_dataset(solution, scenario.config, scenario.name), args.out)
    if args.plot:
        from jaxrail.io.figures import plot_launch

        plot_launch(solution, args.plot, title=scenario.name)
    if args.json:
        print_json(summary)
    else:
        print_table(summary)
    of_failed = "" if solution.summary.reached else " (of the launch that failed)"
    for label, path in (("trajectory", args.out), ("figure", args.plot)):
        if path and not args.json:
            print(f"{label}{of_failed} written to {path}", file=sys.stderr)
    if solution.summary.reached:
        return 0
    code = ResultCode(int(solution.summary.result))
    t_end, y_end = float(solution.ts[-1]), float(solution.states.y[-1])
    print(
        f"jaxrail simulate: failed: the launch {code.meaning} ({code.label}: at t = {t_end:.6g} s the armature "
        f"was at y = {y_end:.6g} m of L_b = {float(scenario.params.launcher.L_b):.6g} m); the values at the "
        "muzzle are not reported",
        file=sys.stderr,
    )
    return EXIT_FAILED
