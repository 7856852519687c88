"""`jaxrail fit`: fit parameters (K_w, lambda by default) to a current record
and B-dot arrival times, with Laplace standard errors."""

from __future__ import annotations

import argparse
import math
import sys

from jaxrail.cli._common import (
    add_force,
    add_scenario_args,
    figure_file,
    nonneg_int,
    positive_float,
    scenario_from_args,
)

HELP = """Fit model parameters to diagnostics by Levenberg-Marquardt through the
simulation (see docs/fitting.md).

--current: time_s,current_A (or a raw time_s,dIdt_A_per_s Rogowski trace,
integrated with a pre-trigger baseline); --bdot: position_m,arrival_time_s
(or raw B-dot traces time_s,<position in m>,..., picked at each pulse's peak).
Times count from the first trigger. The loss weighs current residuals by
--current-noise and arrival-time residuals by --arrival-noise.

By default the lateral start (x0, theta0), which no diagnostic measures, is
fitted too as a nuisance with a Gaussian prior centred on the scenario's start
(sigma --start-sigma); --starts known holds it at the scenario's values, which
understates the uncertainty of K_w when the start is not known.

The rear contact stiffness contact.k_r (docs/model.md M4) is in doubt: M9 gives
1e6 N/m, jaxrail's simulator default is 2e6 (docs/model_notes.md), and a fit
at the wrong one puts K_w off by a factor ~5. So by default (--kr prior) k_r
is a nuisance parameter too, with a log-normal prior of median and sigma of
ln k_r --kr-prior (1e6 N/m, M9's value, and 0.347: 2e6 is 2 sigma away); the
fit starts at the median and ignores the scenario's k_r. --kr known holds k_r
at the scenario's value; a k_r given by --set contact.k_r=... or in the
--config file means --kr known unless --kr prior is said. Data that jaxrail
synth made from an example carry its k_r = 2e6: fit them with --kr known.
The k_r estimate and its standard error are in the JSON's "nuisance" (with
x0, theta0 and each prior).
K_w,lambda,contact.k_r in --params with --kr known fits k_r without a prior.

The loss is nearly flat along a K_w-lambda valley: the fit first scans K_w (--scan) and
reports the profile-likelihood intervals of K_w beside the Laplace errors. The
diagnostics do not pin K_w to better than a factor ~1.4-3 (docs/fitting.md).

--json prints one object: estimates, std_errors (SI, Laplace), std_errors_relative,
correlation (all of every fitted parameter, nuisance ones included), nuisance
({name: estimate, std_error, std_error_relative, prior}), kr ("prior" or
"known"; with k_r not fitted, k_r_held [N/m]: the value used), loss (half
chi^2 with the priors), chi2, n_data, reduced_chi2, profile_intervals (K_w's
68% and 95% profile-likelihood intervals; null where the profile stays below
the level within the scan), scan, iterations, converged, result, wall_time
[s], and what the options add (profile, refits)."""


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
_kr_prior = _positive_pair("MEDIAN,SIGMA_LN", "1e6,0.347", "median and sigma")


def kr_mode(args) -> str:
    """--kr, or where not given: "known" if --set or the --config file gives
    contact.k_r, else "prior"."""
    if args.kr is not None:
        return args.kr
    from jaxrail.scenario.config import parse_override, read_toml

    tables = [parse_override(s) for s in args.set]
    if args.config is not None:
        tables.append(read_toml(args.config))
    return "known" if any("k_r" in t.get("contact", {}) for t in tables) else "prior"


def register(sub) -> None:
    p = sub.add_parser(
        "fit",
        help="fit K_w, lambda (or any parameters) to current and B-dot data",
        description=HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_scenario_args(p, tolerances=False)
    p.add_argument("--current", required=True, metavar="FILE", help="current CSV (time_s,current_A) or raw Rogowski")
    p.add_argument("--bdot", required=True, metavar="FILE", help="arrivals CSV or raw B-dot traces")
    p.add_argument("--params", type=_names, default=["K_w", "lambda"], metavar="A,B", help="fitted (K_w,lambda)")
    p.add_argument("--starts", choices=("prior", "known"), default="prior", help="lateral start: prior (default)/known")
    p.add_argument(
        "--start-sigma", type=_sigma_pair, default=(0.1, 0.1), metavar="X0_MM,THETA0_DEG", help="prior (0.1,0.1)"
    )
    p.add_argument(
        "--kr",
        choices=("prior", "known"),
        default=None,
        help="rear contact stiffness k_r: prior (nuisance; default) or known (default where --set/--config give k_r)",
    )
    p.add_argument(
        "--kr-prior",
        type=_kr_prior,
        default=None,
        metavar="MEDIAN,SIGMA_LN",
        help="log-normal prior of k_r: median [N/m], sigma of ln k_r (1e6,0.347)",
    )
    p.add_argument("--current-noise", type=positive_float, default=2e3, metavar="A", help="current sigma [A] (2000)")
    p.add_argument("--arrival-noise", type=positive_float, default=0.5e-6, metavar="S", help="arrival sigma [s] (5e-7)")
    p.add_argument("--drift", choices=("offset", "linear", "none"), default="offset", help="raw Rogowski baseline")
    p.add_argument("--max-steps", type=nonneg_int, default=60, metavar="N", help="Levenberg-Marquardt steps (60)")
    p.add_argument(
        "--scan",
        type=nonneg_int,
        default=7,
        metavar="N",
        help="first fit the others at N values of K_w, x1/7.4 to x7.4 (7; 0: one fit from the scenario's values)",
    )
    p.add_argument("--rtol", type=positive_float, default=1e-7, metavar="R", help="solver rtol of the fit (1e-7)")
    p.add_argument("--atol", type=positive_float, default=1e-9, metavar="A", help="solver atol of the fit (1e-9)")
    p.add_argument("--profile", type=nonneg_int, default=0, metavar="N", help="loss profile along K_w at N values")
    p.add_argument("--refits", type=nonneg_int, default=0, metavar="N", help="check the errors by N resampled refits")
    p.add_argument("--plot", metavar="FIT.png", help="draw data, fit and residuals")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object on stdout")
    add_force(p)
    p.set_defaults(run=run)


def run(args) -> int:
    from jaxrail.cli._common import print_json
    from jaxrail.fitting.diagnostics import load_arrivals, load_current
    from jaxrail.physics.constants import DEG

    scenario = scenario_from_args(args)
    args.plot = figure_file(args.plot, "--plot", args)  # format and destination, before the fit
    current = load_current(args.current, drift=args.drift)
    arrivals = load_arrivals(args.bdot)

    from jaxrail import fitting as fit

    data = fit.Measurements.from_records(current, arrivals, args.current_noise, args.arrival_noise)
    problem = fit.make_problem(
        scenario,
        data,
        args.params,
        starts=args.starts,
        start_sigma=(args.start_sigma[0] * 1e-3, args.start_sigma[1] * DEG),
        k_r=kr_mode(args),
        k_r_prior=fit.DEFAULT_KR_PRIOR if args.kr_prior is None else args.kr_prior,
        rtol=args.rtol,
        atol=args.atol,
    )
    import numpy as np

    scan = tuple(np.linspace(-2.0, 2.0, args.scan)) if args.scan >= 2 else None
    result = fit.fit(problem, max_steps=args.max_steps, scan=scan)
    out = result.to_dict()
    out.update(
        starts=args.starts,
        kr=kr_mode(args),
        **({"k_r_held": float(problem.params.contact.k_r)} if "k_r" not in result.names else {}),
        fitted=list(result.names),
        n_current=int(problem.data.current.shape[0]),
        n_probes=int(problem.data.arrivals.shape[0]),
    )
    if args.profile:
        if "K_w" not in result.names:
            from jaxrail.errors import InputError

            raise InputError("--profile runs along K_w, which is not among --params")
        out["profile"] = fit.profile(problem, result, "K_w", _profile_values(result, args.profile))
    if args.refits:
        out["refits"] = fit.resampled_refits(problem, result, args.refits, scan=scan)
    if args.plot:
        fit.plot_fit(problem, result, args.plot, title=scenario.name)
    if not result.converged:
        print(f"jaxrail fit: warning: not converged ({result.result})", file=sys.stderr)
    if args.json:
        print_json(out)
    else:
        print(fit.standard_error_summary(result))
        print(
            f"loss {result.loss:.6g}  reduced chi2 {out['reduced_chi2']:.4g}  iterations {result.iterations}  "
            f"converged {result.converged}  wall {result.wall_time:.1f} s"
        )
        if args.plot:
            print(f"figure written to {args.plot}", file=sys.stderr)
    return 0


def _profile_values(result, n: int):
    import numpy as np

    j = result.names.index("K_w")
    se = float(np.sqrt(result.covariance[j, j]))
    return result.estimates["K_w"] * np.exp(np.linspace(-2.5, 2.5, max(n, 2)) * se)
