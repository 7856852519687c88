"""`jaxrail simulate`: one launch, its summary, trajectory file and figure."""

from __future__ import annotations

import sys

from jaxrail.cli._common import add_scenario_args, scenario_from_args

HELP = """Run one launch from the breech to the muzzle and print its summary.

--json prints one JSON object (SI units): muzzle_velocity [m/s], exit_time [s],
peak_current [A], x_exit [m], theta_exit [rad], wear_right [m], wear_left [m],
max_abs_x [m], max_abs_theta [rad], lean_mean [m], lean_side ("right", "left",
"none"), num_steps, result ("muzzle", "no_exit", "max_steps", "failed")."""


def register(sub) -> None:
    p = sub.add_parser("simulate", help="run one launch", description=HELP, formatter_class=_raw())
    add_scenario_args(p)
    p.add_argument("--out", metavar="RUN.nc", help="write the trajectory (netCDF, units and config as attributes)")
    p.add_argument(
        "--plot",
        metavar="RUN.png",
        help="draw current, position and speed, x and theta against time (and the rails' profiles, M8)",
    )
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object on stdout")
    p.set_defaults(run=run)


def _raw():
    import argparse

    return argparse.RawDescriptionHelpFormatter


def run(args) -> int:
    scenario = scenario_from_args(args)
    from jaxrail.cli._common import print_json
    from jaxrail.solve.launch import simulate

    solution = simulate(scenario.params, scenario.start, **scenario.solver_options)
    summary = solution.summary.to_dict()
    if args.out:
        from jaxrail.io.netcdf import trajectory_dataset, write_netcdf_atomic

        write_netcdf_atomic(trajectory_dataset(solution, scenario.config, scenario.name), args.out)
    if args.plot:
        from jaxrail.io.figures import plot_launch

        plot_launch(solution, args.plot, title=scenario.name, params=scenario.params)
    if args.json:
        print_json(summary)
    else:
        width = max(map(len, summary))
        for key, value in summary.items():
            print(f"{key:<{width}}  {value:.6g}" if isinstance(value, float) else f"{key:<{width}}  {value}")
        for label, path in (("trajectory", args.out), ("figure", args.plot)):
            if path:
                print(f"{label} written to {path}", file=sys.stderr)
    return 0
