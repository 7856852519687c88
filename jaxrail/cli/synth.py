"""`jaxrail synth`: synthetic diagnostics of a scenario with chosen noise and seed."""

from __future__ import annotations

import argparse
import sys

from jaxrail.cli._common import add_force, add_scenario_args, positive_float, positive_int, scenario_from_args

HELP = """Write synthetic diagnostics of one launch, for fits against known truth.

Files in --out: current.csv (time_s,current_A), bdot.csv
(position_m,arrival_time_s), for a scenario with wear on wear.csv
(corner,wear_depth_m,sigma_m: the front wear W_1, W_2 at the muzzle, M7,
with noise --wear-sigma), truth.json (the scenario, noise, seed and the
true K_w, lambda, x0, theta0, k_r, wear); with --raw also rogowski_raw.csv
(time_s,dIdt_A_per_s, with a pre-trigger baseline and an integrator offset)
and bdot_raw.csv (time_s,<position in m>,... probe voltages). Arrival = the
time the mass centre reaches the probe (y = position, docs/model.md M1). The noise
is white and Gaussian, drawn from numpy's PCG64 with --seed."""


def nonneg_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}") from None
    if not v >= 0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}")
    return v


def positions(text: str) -> list[float]:
    """Probe positions [m]: START:STOP:STEP (STOP included) or a list A,B,..."""
    try:
        if ":" in text:
            a, b, h = (float(v) for v in text.split(":"))
            if not (h > 0 and b >= a):
                raise ValueError
            n = int(round((b - a) / h))
            values = [a + k * h for k in range(n + 1) if a + k * h <= b * (1 + 1e-12)]
        else:
            values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected START:STOP:STEP or A,B,... in m, got {text!r}") from None
    if not values or any(not v > 0 for v in values):
        raise argparse.ArgumentTypeError(f"probe positions must be positive, got {text!r}")
    return values


def register(sub) -> None:
    p = sub.add_parser(
        "synth",
        help="write synthetic current and B-dot files",
        description=HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_scenario_args(p, tolerances=False)
    p.add_argument("--out", required=True, metavar="DIR", help="directory for the files (created)")
    p.add_argument("--current-noise", type=nonneg_float, default=2e3, metavar="A", help="current sigma [A] (2000)")
    p.add_argument(
        "--arrival-noise", type=nonneg_float, default=0.5e-6, metavar="S", help="arrival noise sigma [s] (0.5e-6)"
    )
    p.add_argument("--probes", type=positive_int, default=12, metavar="N", help="probes at L_b (k - 1/2)/N (12)")
    p.add_argument(
        "--positions",
        type=positions,
        default=None,
        metavar="A:B:H",
        help="probe positions [m], START:STOP:STEP or A,B,... (instead of --probes; L_b itself allowed)",
    )
    p.add_argument(
        "--wear-sigma", type=positive_float, default=10e-6, metavar="M", help="wear measurement sigma [m] (10e-6)"
    )
    p.add_argument("--seed", type=int, default=0, metavar="S", help="random seed (0)")
    p.add_argument("--dt", type=positive_float, default=1e-6, metavar="S", help="current sampling interval [s] (1e-6)")
    p.add_argument("--raw", action="store_true", help="also write the raw Rogowski and B-dot traces")
    p.add_argument("--json", action="store_true", help='print {"files": {...}, "truth": {...}} as one JSON object')
    add_force(p)
    p.set_defaults(run=run)


MAX_PROBES = 1000  # B-dot probes along the barrel
SAMPLE_BYTES = 8 * 24  # per current sample: the time, the clean and noisy current, their CSV text and copies


def check_sizes(args, scenario) -> None:
    """The output folder and the memory of the current record (t_max / --dt
    samples at most), before anything is computed."""
    from jaxrail.errors import InputError
    from jaxrail.io.files import check_output_dir
    from jaxrail.io.resources import require_memory

    if args.probes > MAX_PROBES:
        raise InputError(f"--probes {args.probes}: at most {MAX_PROBES}")
    if args.current_noise > 1e8 or args.arrival_noise > 1.0:
        raise InputError("--current-noise must be at most 1e8 A and --arrival-noise at most 1 s (a launch's scale)")
    names = ["current.csv", "bdot.csv", "truth.json"] + (["rogowski_raw.csv", "bdot_raw.csv"] if args.raw else [])
    check_output_dir(args.out, "--out", names, force=args.force)
    samples = float(scenario.config["solver"]["t_max"]) / args.dt
    require_memory(
        samples * SAMPLE_BYTES * (2 if args.raw else 1),
        f"--dt {args.dt:g}: up to {samples:.3g} current samples (solver.t_max / --dt)",
        "raise --dt (default 1e-6 s)",
    )


def run(args) -> int:
    from jaxrail.cli._common import print_json
    from jaxrail.errors import InputError
    from jaxrail.fitting.synth import synthesize, write

    scenario = scenario_from_args(args)
    check_sizes(args, scenario)
    try:
        synthetic = synthesize(
            scenario,
            current_noise=args.current_noise,
            arrival_noise=args.arrival_noise,
            n_probes=args.probes,
            positions=args.positions,
            seed=args.seed,
            wear_sigma=args.wear_sigma,
            dt=args.dt,
            raw=args.raw,
        )
    except ValueError as e:
        raise InputError(str(e)) from None
    files = write(synthetic, args.out)
    if args.json:
        print_json({"files": files, "truth": synthetic.truth})
    else:
        for kind, path in files.items():
            print(f"{kind:<13} {path}")
        print(
            f"truth: K_w {synthetic.truth['K_w']:.6g}, lambda {synthetic.truth['lambda']:.6g} s/m, "
            f"exit {synthetic.truth['exit_time_s'] * 1e3:.4f} ms",
            file=sys.stderr,
        )
    return 0
