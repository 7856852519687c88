"""`jaxrail fit`: fit parameters (K_w, lambda by default) to a current record,
B-dot arrival times and the recovered armature's front wear, with
profile-likelihood intervals and optionally NUTS posterior draws."""

from __future__ import annotations

import argparse
import math
import sys

from jaxrail.cli._common import (
    add_force,
    add_scenario_args,
    figure_file,
    nonneg_int,
    output_file,
    positive_float,
    positive_int,
    scenario_from_args,
)

HELP = """Fit model parameters to diagnostics by Levenberg-Marquardt through the
simulation, with profile-likelihood intervals (see docs/fitting.md).

--current: time_s,current_A (or a raw time_s,dIdt_A_per_s Rogowski trace,
integrated with a pre-trigger baseline); --bdot: position_m,arrival_time_s
(or raw B-dot traces time_s,<position in m>,..., picked at each pulse's peak;
a probe at the muzzle, position L_b, is allowed); --wear (optional):
corner,wear_depth_m,sigma_m with rows front_right and/or front_left, the
recovered armature's front wear (the model's W_1, W_2 at the muzzle,
docs/model.md M7), each with its own sigma. Times count from the first
trigger. The loss weighs current residuals by --current-noise,
arrival-time residuals by --arrival-noise and wear residuals by the file's
sigmas. Without the wear file these diagnostics cannot pin K_w
(docs/fitting.md); with it they do.

Priors: K_w and lambda log-uniform over [1e-3, 1] and [1e-3, 0.1] s/m
(--prior NAME=LOW:HIGH overrides). The lateral start (x0, theta0), which no
diagnostic measures directly, is fitted as a nuisance with a Gaussian prior
centred on the scenario's start (sigma --start-sigma); --starts known holds it.
The rear contact stiffness contact.k_r (M4) is held at the scenario's value
(docs/model.md M9: 2e6 N/m) by default; --kr prior fits it as a nuisance with
a log-normal prior around the scenario's value (or --kr-prior MEDIAN,SIGMA_LN);
K_w moves with k_r (d ln K_w / d ln k_r ~ 2 along the valley without wear).

Intervals (--intervals, default all fitted parameters): where the profile
likelihood (the others refitted) rises by 0.5 and 1.92 above the optimum,
root-found by Brent's method; "identified": false where the 95% interval
reaches a prior bound (that side reported as the bound).

--posterior N: NUTS (blackjax) on the same log density, N draws per chain
(--chains), started and mass-matrix-initialised from the fit; R-hat, ESS and
divergences from arviz; --posterior-out FILE.nc saves the draws (arviz
InferenceData, netCDF).

Exit 0 only when the fit converged; 1 when it ran but did not converge
(Levenberg-Marquardt out of --max-steps, a model launch that misses the
muzzle), with --json still printing its object; 2 for bad input.

--json prints one object (SI): estimates, intervals_95 and intervals_68
({name: [lo, hi]}), identified ({name: bool}), std_errors (Laplace, SVD of
the secant Jacobian; null where infinite), std_errors_relative,
correlation, priors, nuisance, kr, wear (whether a wear file was used),
prediction (wear, muzzle_velocity, exit_time at the estimate), loss (half
chi^2 with the Gaussian priors), chi2, chi2_parts, n_data, reduced_chi2,
iterations, converged, result, wall_time [s] and wall_times per stage,
profile (the points computed), and what the options add (posterior,
refits)."""


def _names(text: str) -> list[str]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise argparse.ArgumentTypeError("expected parameter names separated by commas, e.g. K_w,lambda")
    return names


def _positive_pair(form: str, example: str, what: str):
    """An argparse type for two positive finite numbers "A,B" (form names
    them, example shows one, what names them in the error)."""

    def parse(text: str) -> tuple[float, float]:
        try:
            a, b = (float(v) for v in text.split(","))
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {form}, e.g. {example}, got {text!r}") from None
        if not (a > 0 and b > 0 and math.isfinite(a) and math.isfinite(b)):
            raise argparse.ArgumentTypeError(f"{what} must be positive, got {text!r}")
        return a, b

    return parse


_sigma_pair = _positive_pair("X0_MM,THETA0_DEG", "0.1,0.1", "both sigmas")
_kr_prior = _positive_pair("MEDIAN,SIGMA_LN", "2e6,0.347", "median and sigma")


def _prior(text: str) -> tuple[str, tuple[float, float]]:
    try:
        name, rng = text.split("=", 1)
        lo, hi = (float(v) for v in rng.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected NAME=LOW:HIGH, e.g. K_w=1e-3:1, got {text!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise argparse.ArgumentTypeError(f"expected finite LOW < HIGH, got {text!r}")
    return name.strip(), (lo, hi)


def _intervals(text: str) -> list[str] | None:
    if text.strip() == "all":
        return None
    if text.strip() == "none":
        return []
    return _names(text)


# `jaxrail fit --json`'s top-level keys (docs/fitting.md, Quick start): always these,
# and the optional ones only with their option or condition
JSON_KEYS = frozenset(
    {
        "estimates", "std_errors", "std_errors_relative", "std_errors_relative_local", "correlation",
        "loss", "chi2", "chi2_parts", "n_data", "reduced_chi2", "priors", "nuisance", "prediction",
        "at_prior_bound", "iterations", "converged", "result", "wall_time", "wall_times",
        "intervals_95", "intervals_68", "identified", "interval_method", "profile", "profile_evaluations",
        "restarts", "starts", "kr", "wear", "fitted", "n_current", "n_probes", "n_wear",
    }
)  # fmt: skip
JSON_OPTIONAL_KEYS = frozenset({"scan", "k_r_held", "posterior", "refits"})  # K_w scan, k_r held, --posterior, --refits


def register(sub) -> None:
    p = sub.add_parser(
        "fit",
        help="fit K_w, lambda (or any parameters) to current, B-dot and wear data",
        description=HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_scenario_args(p, tolerances=False)
    p.add_argument("--current", required=True, metavar="FILE", help="current CSV (time_s,current_A) or raw Rogowski")
    p.add_argument("--bdot", required=True, metavar="FILE", help="arrivals CSV or raw B-dot traces")
    p.add_argument("--wear", metavar="FILE", help="front wear CSV (corner,wear_depth_m,sigma_m)")
    p.add_argument("--params", type=_names, default=["K_w", "lambda"], metavar="A,B", help="fitted (K_w,lambda)")
    p.add_argument(
        "--prior",
        type=_prior,
        action="append",
        default=[],
        metavar="NAME=LOW:HIGH",
        help="log-uniform prior range [SI] (K_w=1e-3:1, lambda=1e-3:0.1; repeatable)",
    )
    p.add_argument("--starts", choices=("prior", "known"), default="prior", help="lateral start: prior (default)/known")
    p.add_argument(
        "--start-sigma", type=_sigma_pair, default=(0.1, 0.1), metavar="X0_MM,THETA0_DEG", help="prior (0.1,0.1)"
    )
    p.add_argument(
        "--kr",
        choices=("known", "prior"),
        default="known",
        help="rear contact stiffness k_r: known (the scenario's, default) or prior (a nuisance)",
    )
    p.add_argument(
        "--kr-prior",
        type=_kr_prior,
        default=None,
        metavar="MEDIAN,SIGMA_LN",
        help="log-normal prior of k_r with --kr prior: median [N/m], sigma of ln k_r (the scenario's k_r, 0.347)",
    )
    p.add_argument("--current-noise", type=positive_float, default=2e3, metavar="A", help="current sigma [A] (2000)")
    p.add_argument("--arrival-noise", type=positive_float, default=0.5e-6, metavar="S", help="arrival sigma [s] (5e-7)")
    p.add_argument("--drift", choices=("offset", "linear", "none"), default="offset", help="raw Rogowski baseline")
    p.add_argument("--max-steps", type=nonneg_int, default=60, metavar="N", help="Levenberg-Marquardt steps (60)")
    p.add_argument(
        "--scan",
        type=nonneg_int,
        default=None,
        metavar="N",
        help="first fit the others at N values of K_w, x1/7.4 to x7.4 (default: 7 without --wear, 0 with it)",
    )
    p.add_argument(
        "--intervals",
        type=_intervals,
        default=None,
        metavar="A,B|all|none",
        help="profile-likelihood intervals of these parameters (all)",
    )
    p.add_argument("--rtol", type=positive_float, default=1e-7, metavar="R", help="solver rtol of the fit (1e-7)")
    p.add_argument("--atol", type=positive_float, default=1e-9, metavar="A", help="solver atol of the fit (1e-9)")
    p.add_argument("--posterior", type=nonneg_int, default=0, metavar="N", help="NUTS: N draws per chain (0: none)")
    p.add_argument("--chains", type=positive_int, default=4, metavar="C", help="NUTS chains (4)")
    p.add_argument(
        "--warmup", type=nonneg_int, default=None, metavar="W", help="NUTS step-size warm-up draws (N/2, at least 10)"
    )
    p.add_argument(
        "--max-tree-depth",
        type=positive_int,
        default=None,
        metavar="D",
        help="NUTS: at most 2^D - 1 leapfrog steps (gradients) per draw (8: 255)",
    )
    p.add_argument("--seed", type=int, default=0, metavar="S", help="NUTS random seed (0)")
    p.add_argument("--posterior-out", metavar="FILE.nc", help="write the NUTS draws (arviz InferenceData, netCDF)")
    p.add_argument("--refits", type=nonneg_int, default=0, metavar="N", help="check the errors by N resampled refits")
    p.add_argument("--plot", metavar="FIT.png", help="draw data, fit and residuals (and FIT_corner.png: posterior)")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object on stdout")
    add_force(p)
    p.set_defaults(run=run)


def _stage(progress: bool, text: str) -> None:
    if progress:
        print(f"jaxrail fit: {text}", file=sys.stderr, flush=True)


def run(args) -> int:
    import time

    from jaxrail.cli._common import EXIT_FAILED, EXIT_OK, print_json
    from jaxrail.errors import InputError
    from jaxrail.fitting.diagnostics import load_arrivals, load_current
    from jaxrail.fitting.wear_file import load_wear
    from jaxrail.physics.constants import DEG

    scenario = scenario_from_args(args)
    args.plot = figure_file(args.plot, "--plot", args)  # format and destination, before the fit
    args.posterior_out = output_file(args.posterior_out, "--posterior-out", args)
    current = load_current(args.current, drift=args.drift)
    arrivals = load_arrivals(args.bdot)
    wear = load_wear(args.wear) if args.wear else None
    if args.posterior_out and not args.posterior:
        raise InputError("--posterior-out needs --posterior N (N > 0)")

    from jaxrail import fitting as fit
    from jaxrail.fitting.least_squares import progress_enabled

    data = fit.Measurements.from_records(current, arrivals, args.current_noise, args.arrival_noise, wear)
    problem = fit.make_problem(
        scenario,
        data,
        args.params,
        starts=args.starts,
        start_sigma=(args.start_sigma[0] * 1e-3, args.start_sigma[1] * DEG),
        k_r=args.kr,
        k_r_prior=(None, fit.DEFAULT_KR_SIGMA) if args.kr_prior is None else args.kr_prior,
        priors=dict(args.prior),
        rtol=args.rtol,
        atol=args.atol,
    )
    import numpy as np

    n_scan = (0 if wear is not None else 7) if args.scan is None else args.scan
    scan = tuple(np.linspace(-2.0, 2.0, n_scan)) if n_scan >= 2 else None
    progress = progress_enabled()
    names = problem.names if args.intervals is None else args.intervals
    for n in names:
        if n not in problem.names:
            raise InputError(f"--intervals: {n!r} is not fitted (fitted: {', '.join(problem.names)})")
    walls = {}
    t0 = time.perf_counter()
    kwargs = {"max_steps": args.max_steps, "scan": scan}
    result, iv = fit.fit_with_intervals(
        problem, names=names, fit_kwargs=kwargs, progress=progress, stage=lambda text: _stage(progress, text)
    )
    walls["least_squares"] = result.wall_time  # scan, starts and restarts
    walls["intervals"] = time.perf_counter() - t0 - result.wall_time
    out = result.to_dict()
    out.update(
        intervals_95=iv["intervals"]["95"],
        intervals_68=iv["intervals"]["68"],
        identified=iv["identified"],
        interval_method="profile likelihood (Wilks), crossings by Brent's method",
        profile={n: iv["profile"][n] for n in names},
        profile_evaluations=iv["evaluations"],
        restarts=iv["restarts"],
    )
    out.update(
        starts=args.starts,
        kr=args.kr,
        **({"k_r_held": float(problem.params.contact.k_r)} if "k_r" not in result.names else {}),
        wear=wear is not None,
        fitted=list(result.names),
        n_current=int(problem.data.current.shape[0]),
        n_probes=int(problem.data.arrivals.shape[0]),
        n_wear=int(problem.data.wear.shape[0]),
    )
    if args.posterior:
        from jaxrail.fitting.posterior import MAX_DOUBLINGS, sample

        _stage(progress, f"sampling: NUTS, {args.chains} chains x {args.posterior} draws")
        t1 = time.perf_counter()
        post = sample(
            problem,
            result,
            draws=args.posterior,
            chains=args.chains,
            warmup=args.warmup,
            seed=args.seed,
            max_doublings=args.max_tree_depth or MAX_DOUBLINGS,
            progress=progress,
        )
        walls["posterior"] = time.perf_counter() - t1
        out["posterior"] = post.summary()
        if args.posterior_out:
            post.to_netcdf(args.posterior_out)
    if args.refits:
        out["refits"] = fit.resampled_refits(problem, result, args.refits, scan=scan)
    if args.plot:
        fit.plot_fit(problem, result, args.plot, title=scenario.name, intervals=out["intervals_95"])
        if args.posterior:
            from jaxrail.fitting.plots import plot_corner

            plot_corner(post, _corner_path(args.plot), truths=None)
    walls["total"] = time.perf_counter() - t0
    out["wall_times"] = walls
    if not result.converged:
        print(f"jaxrail fit: not converged: {result.result}", file=sys.stderr)
    if args.json:
        print_json(out)
    else:
        print(fit.standard_error_summary(result))
        for n, (lo, hi) in out["intervals_95"].items():
            flag = "" if out["identified"][n] else "  (not identified: open to the prior bound)"
            print(f"{n:<8} 95% interval [{_g(lo)}, {_g(hi)}]{flag}")
        print(
            f"loss {result.loss:.6g}  reduced chi2 {out['reduced_chi2']:.4g}  iterations {result.iterations}  "
            f"converged {result.converged}  wall {walls['total']:.1f} s"
        )
        if args.plot:
            print(f"figure written to {args.plot}", file=sys.stderr)
    return EXIT_OK if result.converged else EXIT_FAILED


def _g(x) -> str:
    return "-" if x is None else f"{x:.4g}"


def _corner_path(plot: str) -> str:
    from pathlib import Path

    p = Path(plot)
    return str(p.with_name(p.stem + "_corner" + (p.suffix or ".png")))
