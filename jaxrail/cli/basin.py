"""`jaxrail basin`: the leaning side over a grid of starts (x0, theta0)."""

from __future__ import annotations

import argparse
import math
import sys
import time

from jaxrail.cli._common import (
    add_force,
    add_max_failed,
    add_scenario_args,
    figure_file,
    output_file,
    scenario_from_args,
)
from jaxrail.errors import excerpt

HELP = """Run a grid of starts (x0, theta0) to the muzzle and map the leaning side
(docs/model.md M11) of each: the picture of the launch's sensitivity to its start.

Grids are LO,HI,N with '=' when LO is negative: --x0-mm=-0.2,0.2,21
--theta0-deg=-0.2,0.2,21 (the defaults). --out writes netCDF (dimensions theta0, x0: lean_side, lean_mean [m],
wear_difference [m], muzzle_velocity [m/s], result, gouge_onset, gouge_side);
--plot a PNG. --json prints one object: n, shape [n_theta0, n_x0], completed,
failed, result_counts, lean_right_fraction, lean_left_fraction,
lean_none_fraction (of the completed starts), wall_time [s], out, plot.

A start whose launch did not reach the muzzle has its result code, NaN
lean_mean, wear_difference and muzzle_velocity and a missing lean_side
(left blank in the figure). The command exits 1, saying so on stderr,
when none reached it or more than --max-failed of them did not (default 0)."""


def grid_spec(text: str) -> tuple[float, float, int]:
    parts = text.split(",")
    try:
        lo, hi, n = float(parts[0]), float(parts[1]), int(parts[2])
        if len(parts) != 3:
            raise ValueError
    except (ValueError, IndexError):
        raise argparse.ArgumentTypeError(f"expected LO,HI,N (e.g. -0.2,0.2,21), got {excerpt(text)}") from None
    if n < 1 or not hi >= lo or not (math.isfinite(lo) and math.isfinite(hi)):
        raise argparse.ArgumentTypeError(f"expected finite LO <= HI and N >= 1, got {excerpt(text)}")
    return lo, hi, n


def register(sub) -> None:
    from jaxrail.cli._common import positive_int

    p = sub.add_parser(
        "basin",
        help="map the leaning side over a grid of starts",
        description=HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_scenario_args(p)
    p.add_argument("--x0-mm", type=grid_spec, default=(-0.2, 0.2, 21), metavar="LO,HI,N", help="x0 grid [mm]")
    p.add_argument("--theta0-deg", type=grid_spec, default=(-0.2, 0.2, 21), metavar="LO,HI,N", help="theta0 grid [deg]")
    p.add_argument("--lanes", type=positive_int, help="engine lanes (default: the engine's)")
    p.add_argument("--devices", type=positive_int, help="use the first N local devices (default: all)")
    p.add_argument("--out", metavar="BASIN.nc", help="write the map (netCDF)")
    p.add_argument("--plot", metavar="BASIN.png", help="draw the map")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.add_argument("--json", action="store_true", help="print a summary as one JSON object on stdout")
    add_max_failed(p)
    add_force(p)
    p.set_defaults(run=run, many_launches=True)


def run(args) -> int:
    import numpy as np

    scenario = scenario_from_args(args)
    args.out = output_file(args.out, "--out", args)
    args.plot = figure_file(args.plot, "--plot", args)
    from jaxrail.cli._common import EXIT_FAILED, check_failed, print_json, print_table
    from jaxrail.errors import ConfigError, InputError
    from jaxrail.studies.basin import basin_map, plot_basin

    def grid(lo, hi, n):
        g = np.linspace(lo, hi, n)
        return 0.5 * (g - g[::-1]) if lo == -hi else g  # a centred grid: exact mirror pairs

    from jaxrail.studies.ensemble import DEFAULT_CHUNK, ensemble_memory

    cells = args.x0_mm[2] * args.theta0_deg[2]
    ensemble_memory(cells, min(cells, DEFAULT_CHUNK), 4, grid=True)  # before the grid is made
    x0 = grid(*args.x0_mm) * 1e-3
    theta0 = np.radians(grid(*args.theta0_deg))
    t0 = time.perf_counter()
    try:
        ds = basin_map(scenario, x0, theta0, lanes=args.lanes, devices=args.devices, progress=not args.no_progress)
    except ConfigError:
        raise
    except ValueError as e:
        raise InputError(str(e)) from None
    wall = time.perf_counter() - t0
    if args.out:
        from jaxrail.io.netcdf import write_netcdf_atomic

        write_netcdf_atomic(ds, args.out)
    if args.plot:
        plot_basin(ds, args.plot, title=f"leaning side, {scenario.name}")
    from jaxrail.solve.results import ResultCode

    result = ds["result"].values
    ok = result == ResultCode.MUZZLE
    side = ds["lean_side"].values[ok]
    n_ok = int(ok.sum())

    def frac(mask):
        return float(mask.sum()) / n_ok if n_ok else None

    counts = {code.label: int((result == code).sum()) for code in ResultCode}
    summary = {
        "n": int(result.size),
        "shape": [int(s) for s in result.shape],
        "completed": n_ok,
        "failed": int(result.size) - n_ok,
        "result_counts": counts,
        "lean_right_fraction": frac(side == 1),
        "lean_left_fraction": frac(side == -1),
        "lean_none_fraction": frac(side == 0),
        "wall_time": wall,
        "out": args.out,
        "plot": args.plot,
    }
    if args.json:
        print_json(summary)
    else:
        print_table(summary)
        for label, path in (("map", args.out), ("figure", args.plot)):
            if path:
                print(f"{label} written to {path}", file=sys.stderr)
    return EXIT_FAILED if check_failed("basin", counts, args.max_failed) else 0
