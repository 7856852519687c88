"""`jaxrail design`: which diagnostics pin K_w and lambda, before the shot."""

from __future__ import annotations

import argparse

from jaxrail.cli._common import add_scenario_args, positive_float, positive_int, scenario_from_args
from jaxrail.cli.synth import positions

HELP = """Expected uncertainty of K_w and lambda (and the nuisance start) for each set
of diagnostics, from the expected Fisher information averaged over draws of
the lateral start from its prior (docs/fitting.md, "Experiment design").

--diagnostics SET (repeatable): a comma-separated set of current, arrivals,
wear, muzzle_velocity; by default five sets from current,arrivals to all
four. --probes START:STOP:STEP (or A,B,...) [m]: the B-dot probes (default
12, every L_b/12, the last at the muzzle). Noise: --current-noise (2 kA),
--arrival-noise (0.5 us), --wear-sigma (10 um per corner), --velocity-sigma
(5 m/s). --jacobian secant (default: central differences over 0.1 in ln K_w
and ln lambda and 0.5 prior sigma of the start, the trend across the contact
kinks) or local (autodiff at the point).

Prints per set the expected sd of each parameter (of ln K_w, ln lambda: a
fraction) and the expected 95% interval width (a factor hi/lo), then per
probe how much sd(ln K_w) and sd(ln lambda) grow without it.
--json prints one object: sets [{diagnostics, sd, width_95}], probes
{diagnostics, rows [{position, sd_without, sd_increase_without, fisher}]},
parameters, jacobian, secant_steps, n_draws, noise, positions, n_current."""


def register(sub) -> None:
    p = sub.add_parser(
        "design",
        help="expected uncertainty of K_w, lambda per set of diagnostics (experiment design)",
        description=HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_scenario_args(p, tolerances=False)
    p.add_argument(
        "--diagnostics",
        action="append",
        default=None,
        metavar="A,B",
        help="a set of current,arrivals,wear,muzzle_velocity (repeatable)",
    )
    p.add_argument("--probes", type=positions, default=None, metavar="A:B:H", help="probe positions [m]")
    p.add_argument("--wear-sigma", type=positive_float, default=10e-6, metavar="M", help="wear sigma [m] (10e-6)")
    p.add_argument("--current-noise", type=positive_float, default=2e3, metavar="A", help="current sigma [A] (2000)")
    p.add_argument("--arrival-noise", type=positive_float, default=0.5e-6, metavar="S", help="arrival sigma [s]")
    p.add_argument("--velocity-sigma", type=positive_float, default=5.0, metavar="V", help="muzzle velocity sigma (5)")
    p.add_argument("--draws", type=positive_int, default=8, metavar="N", help="draws of the start (8)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="seed of the start draws (0)")
    p.add_argument("--jacobian", choices=("secant", "local"), default="secant", help="how J is taken (secant)")
    p.add_argument(
        "--kr",
        choices=("known", "prior"),
        default="known",
        help="k_r held (known) or a nuisance with its prior (prior: also the shift of each estimate per ln k_r)",
    )
    p.add_argument("--json", action="store_true", help="print the result as one JSON object on stdout")
    p.set_defaults(run=run)


def run(args) -> int:
    from jaxrail.cli._common import print_json
    from jaxrail.errors import InputError
    from jaxrail.fitting.design import DEFAULT_SETS, DIAGNOSTICS, design
    from jaxrail.fitting.least_squares import progress_enabled

    scenario = scenario_from_args(args)
    if not bool(scenario.config["wear"]["enabled"]):
        raise InputError("the scenario has wear.enabled = false: K_w has no effect (use --example 4 or enable wear)")
    sets = DEFAULT_SETS
    if args.diagnostics:
        sets = []
        for text in args.diagnostics:
            ds = tuple(d.strip() for d in text.split(",") if d.strip())
            bad = [d for d in ds if d not in DIAGNOSTICS]
            if not ds or bad:
                raise InputError(f"--diagnostics {text!r}: expected a set of {', '.join(DIAGNOSTICS)}")
            sets.append(ds)
    L_b = float(scenario.params.launcher.L_b)
    if args.probes is not None and max(args.probes) > L_b * (1 + 1e-12):
        raise InputError(f"--probes: a probe at {max(args.probes):g} m lies beyond the muzzle (L_b = {L_b:g} m)")
    out = design(
        scenario,
        sets=sets,
        positions=args.probes,
        wear_sigma=args.wear_sigma,
        current_noise=args.current_noise,
        arrival_noise=args.arrival_noise,
        velocity_sigma=args.velocity_sigma,
        n_draws=args.draws,
        seed=args.seed,
        jacobian=args.jacobian,
        k_r=args.kr,
        progress=progress_enabled(),
    )
    if args.json:
        print_json(out)
        return 0
    print(f"{'diagnostics':<42} {'sd(ln K_w)':>10} {'x95% K_w':>9} {'sd(ln lam)':>10} {'x95% lam':>9}")
    for row in out["sets"]:
        sd, w = row["sd"], row["width_95"]
        print(
            f"{','.join(row['diagnostics']):<42} {sd['K_w']:>10.3g} {w['K_w']:>9.3g} "
            f"{sd['lambda']:>10.3g} {w['lambda']:>9.3g}"
        )
    print(f"\nprobe [m]  sd growth without it ({','.join(out['probes']['diagnostics'])}): K_w, lambda")
    for r in out["probes"]["rows"]:
        g = r["sd_increase_without"]
        print(f"{r['position']:>8.3f}  {100 * g['K_w']:+7.2f}%  {100 * g['lambda']:+7.2f}%")
    return 0
