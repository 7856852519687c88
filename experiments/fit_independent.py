"""Fits of data made by an independent implementation of docs/model.md (docs/fitting.md,
"Data from an independent implementation").

    python experiments/fit_independent.py [--truths A,B] [--seeds 0,1] [--ways default,kr_mid,kr1e6,known] [--out DIR]
    python experiments/fit_independent.py --table [--ways default,kr1e6]   # the stored fits as a markdown table
    python experiments/fit_independent.py --truth-local [--seeds ..]      # the kr1e6 problem started at the truth

The data come from benchmarks/baselines/model_numpy.py (NumPy/SciPy, written
separately from jaxrail) at docs/model.md M9 values, including contact.k_r = 1e6 N/m
(jaxrail's default is 2e6, docs/model_notes.md), No.04's start, with K_w and
lambda perturbed: the launch is integrated by SciPy (DOP853, rtol 1e-10, atol
1e-12 or, where its step underflows at a contact kink, 1e-11) piece
by piece between the trigger times, the current sampled every 1 us from
t = 0 to the muzzle exit, and the arrival times at 12 probes (jaxrail's default
positions L_b (k - 1/2)/12) found as events y = p of the mass centre. Noise:
2 kA on the current, 0.5 us on the arrival times (NumPy generator, seed given).
Files are written in jaxrail's formats (current.csv, bdot.csv) under
DIR/<truth>/seed<k>/, and each is fitted by `jaxrail fit --example 4 --json`
(run in-process through jaxrail.cli.main, so the compiled code is reused):

- default: the default fit of the session that made these rows (start and
  k_r as nuisance parameters with priors, k_r's log-normal with median
  1e6 N/m, M9's first value): `--kr prior --kr-prior 1e6,0.347` today;
- kr_mid:  `--kr prior --kr-prior 1.414e6,0.347` (k_r's prior with median 1.41e6 N/m, the
  geometric mean of 1e6 and 2e6: the default before; its rows were written
  as "default" and are relabelled "kr_mid" on loading);
- kr2e6:   `--kr known` (k_r held at jaxrail's 2e6, start as nuisance: the
  default fit before k_r became a nuisance parameter; rows made before that
  change were written as "default" and are relabelled "kr2e6" on loading);
- kr1e6:   `--set contact.k_r=1e6` (k_r held at the data's value);
- known:   `--set contact.k_r=1e6 --starts known` (k_r and the start as in the data).

Data files that exist are reused (their generation is deterministic in the
seed); missing seeds are made. Results are appended to DIR/fit_independent.json
(atomically) and printed as a table on stderr.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import io
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from jaxrail import cli  # noqa: E402
from jaxrail.fitting.diagnostics import ArrivalData, CurrentData, write_arrivals, write_current  # noqa: E402
from jaxrail.fitting.synth import default_positions  # noqa: E402
from jaxrail.io.files import write_text  # noqa: E402

_spec = importlib.util.spec_from_file_location("model_numpy", ROOT / "benchmarks" / "baselines" / "model_numpy.py")
model_numpy = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(model_numpy)

CURRENT_NOISE, ARRIVAL_NOISE, N_PROBES, DT = 2e3, 0.5e-6, 12, 1e-6
TRUTHS = {
    "Kw0.075_lam0.008": {"K_w": 0.075, "lambda": 0.008},
    "Kw0.03_lam0.012": {"K_w": 0.03, "lambda": 0.012},
}
# the flags that give each way's fit with today's `jaxrail fit` (whose default holds k_r at the
# scenario's 2e6 and has no K_w scan with a wear file; these data have no wear file, so the scan runs)
WAYS = {
    "default": ["--kr", "prior", "--kr-prior", "1e6,0.347"],
    "kr2e6": ["--kr", "known"],
    "kr1e6": ["--set", "contact.k_r=1e6"],
    "known": ["--set", "contact.k_r=1e6", "--starts", "known"],
    "kr_mid": ["--kr", "prior", "--kr-prior", "1.414e6,0.347"],
}


def log(msg):
    print(msg, file=sys.stderr, flush=True)


def make_data(truth_name: str, seeds, out: Path) -> dict:
    p = model_numpy.example_params(4)
    p.update(k_r=1e6, **TRUTHS[truth_name])  # docs/model.md M9: k_r = 1e6 N/m
    positions = default_positions(p["L_b"], N_PROBES)
    t0 = time.perf_counter()
    try:
        atol = 1e-12
        t, i_clean, arr_clean, t_exit = model_numpy.solve_diagnostics(p, positions, DT, rtol=1e-10, atol=atol)[:4]
    except RuntimeError:  # DOP853's step underflows at a contact kink for some truths
        atol = 1e-11
        t, i_clean, arr_clean, t_exit = model_numpy.solve_diagnostics(p, positions, DT, rtol=1e-10, atol=atol)[:4]
    wall = time.perf_counter() - t0
    # solver check: a 100x looser solve must agree far below the noise
    _, i_loose, arr_loose, _ = model_numpy.solve_diagnostics(p, positions, DT, rtol=1e-8, atol=1e-10)[:4]
    n = min(len(i_loose), len(i_clean))
    check = {
        "arrival_max_diff_s_vs_rtol1e-8": float(np.max(np.abs(arr_loose - arr_clean))),
        "current_max_diff_A_vs_rtol1e-8": float(np.max(np.abs(i_loose[:n] - i_clean[:n]))),
    }
    log(f"{truth_name}: exit {t_exit * 1e3:.4f} ms, peak {i_clean.max() / 1e3:.1f} kA, {wall:.0f} s; check {check}")
    files = {}
    for seed in seeds:
        rng = np.random.default_rng(seed)
        d = out / truth_name / f"seed{seed}"
        d.mkdir(parents=True, exist_ok=True)
        cur = CurrentData(t=t, current=i_clean + CURRENT_NOISE * rng.standard_normal(t.shape), source="model_numpy")
        arr = ArrivalData(
            positions=positions,
            times=arr_clean + ARRIVAL_NOISE * rng.standard_normal(positions.shape),
            source="model_numpy",
        )
        note = f"model_numpy (independent), No.04 start, k_r 1e6, {TRUTHS[truth_name]}, seed {seed}"
        files[seed] = (str(write_current(cur, d / "current.csv", note)), str(write_arrivals(arr, d / "bdot.csv", note)))
    info = {
        "truth": TRUTHS[truth_name],
        "rtol": 1e-10,
        "atol": atol,
        "exit_time_s": t_exit,
        "arrivals_clean_s": arr_clean.tolist(),
        "positions_m": positions.tolist(),
        "solver_check": check,
    }
    return info, files


def run_fit(current: str, bdot: str, way: str) -> dict:
    argv = ["fit", "--example", "4", "--current", current, "--bdot", bdot, *WAYS[way], "--json"]
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = cli.main(argv)
    if rc:
        raise RuntimeError(f"jaxrail {' '.join(argv)} exited {rc}")
    return json.loads(buf.getvalue())


def truth_local(current: str, bdot: str, truth: dict) -> dict:
    """The `kr1e6` fit's problem (k_r held at the data's 1e6, the start as
    nuisance) started at the truth, without the scan: the loss at the truth
    and the local minimum nearest it, to tell a global minimum away from the
    truth (noise) from a search that missed the truth's."""
    import jax.numpy as jnp

    from jaxrail import fitting as fit
    from jaxrail.fitting.diagnostics import load_arrivals, load_current
    from jaxrail.scenario.config import load_scenario

    sc = load_scenario(example=4, overrides=[{"contact": {"k_r": 1e6}}])
    data = fit.Measurements.from_records(load_current(current), load_arrivals(bdot), CURRENT_NOISE, ARRIVAL_NOISE)
    problem = fit.make_problem(sc, data, k_r="known")
    phi = problem.phi(jnp.array([truth["K_w"], truth["lambda"], float(sc.start.x0), float(sc.start.theta0)]))
    r = fit.fit(problem, phi, progress=False, uncertainty="none", start_quadrants=False)
    return {"loss_at_truth": float(fit.loss_jit(phi, problem)), "loss": r.loss, "estimates": r.estimates}


def _g(x, digits=4):
    return "-" if x is None else f"{x:.{digits}g}"


def table(results: dict, ways) -> str:
    """The fits of `ways` as a markdown table (docs/fitting.md): estimates +-
    standard errors and errors, z = log(estimate / truth) / se(log), whether
    both truths lie within 2 se, K_w's 68% profile interval, the loss (half
    chi^2 with the priors), the bounds."""
    head = (
        "| truth (K_w, lambda) | seed | way | K_w est +- se (error) | lambda est +- se (error) "
        "| k_r est +- se [N/m] | z K_w, lambda | truth within 2 se | K_w 68% profile | loss | red. chi2 "
        "| bounds met | steps | wall [s] |"
    )
    lines = [head, "|" + "---|" * 14]
    order = {w: k for k, w in enumerate(ways)}
    rows = sorted(
        (f for f in results["fits"] if f["way"] in order), key=lambda f: (f["seed"], -f["K_w_true"], order[f["way"]])
    )
    for f in rows:
        est, se = f["estimates"], f["std_errors"]
        z = [math.log(est[n] / f[f"{n}_true"]) / f["std_errors_relative"][n] for n in ("K_w", "lambda")]
        iv = (f.get("profile_intervals") or {}).get("K_w", {}).get("68", {})
        kr = f"{est['k_r']:.3g} +- {se['k_r']:.2g}" if "k_r" in est else "held"
        lines.append(
            f"| {f['K_w_true']:g}, {f['lambda_true']:g} | {f['seed']} | {f['way']} "
            f"| {est['K_w']:.4g} +- {se['K_w']:.2g} ({f['K_w_error_pct']:+.0f}%) "
            f"| {est['lambda']:.4g} +- {se['lambda']:.2g} ({f['lambda_error_pct']:+.1f}%) | {kr} "
            f"| {z[0]:+.2f}, {z[1]:+.2f} | {'yes' if max(map(abs, z)) < 2 else 'no'} "
            f"| [{_g(iv.get('low'), 3)}, {_g(iv.get('high'), 3)}] | {f['loss']:.2f} | {f['reduced_chi2']:.3f} "
            f"| {'yes' if abs(f['lambda_error_pct']) <= 10 and abs(f['K_w_error_pct']) <= 35 else 'no'} "
            f"| {f['iterations']} | {f['wall_time']:.0f} |"
        )
    lines += [
        "",
        "| way | fits | bounds met | lambda within 10% | K_w within 35% | truth within 2 se (both) "
        "| K_w 68% profile holds truth |",
        "|" + "---|" * 7,
    ]
    for way in ways:
        fs = [f for f in rows if f["way"] == way]
        if not fs:
            continue

        def count(pred, fs=fs):
            return f"{sum(1 for f in fs if pred(f))} of {len(fs)}"

        def within(f):
            return all(
                abs(math.log(f["estimates"][n] / f[f"{n}_true"])) < 2 * f["std_errors_relative"][n]
                for n in ("K_w", "lambda")
            )

        def in_profile(f):
            iv = (f.get("profile_intervals") or {}).get("K_w", {}).get("68", {})
            lo, hi = iv.get("low"), iv.get("high")
            return (lo is None or lo <= f["K_w_true"]) and (hi is None or f["K_w_true"] <= hi)

        def lam_ok(f):
            return abs(f["lambda_error_pct"]) <= 10

        def kw_ok(f):
            return abs(f["K_w_error_pct"]) <= 35

        lines.append(
            f"| {way} | {len(fs)} | {count(lambda f: lam_ok(f) and kw_ok(f))} | {count(lam_ok)} | {count(kw_ok)} "
            f"| {count(within)} | {count(in_profile)} |"
        )
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--truths", default=",".join(TRUTHS))
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--ways", default=",".join(WAYS))
    ap.add_argument("--out", default="out/fit_independent")
    ap.add_argument("--table", action="store_true", help="print stored fits of --ways, --seeds as tables; no fit")
    ap.add_argument("--truth-local", action="store_true", help="the kr1e6 problem started at the truth; no CLI fit")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "fit_independent.json"
    results = json.loads(path.read_text()) if path.exists() else {"data": {}, "fits": []}
    for f in results["fits"]:  # rows of former defaults, by what they fitted
        if f["way"] == "default" and "kr" not in f:  # made before k_r became a nuisance parameter
            f.update(way="kr2e6", kr="known (2e6, the default then)")
        elif f["way"] == "default" and f["nuisance"]["k_r"]["prior"]["median"] > 1.4e6:  # median 1.41e6 then
            f["way"] = "kr_mid"
    if args.table:
        seeds = {int(k) for k in args.seeds.split(",")}
        print(table({"fits": [f for f in results["fits"] if f["seed"] in seeds]}, args.ways.split(",")))
        return
    seeds = [int(s) for s in args.seeds.split(",")]
    for truth_name in args.truths.split(","):
        files = {k: tuple(str(out / truth_name / f"seed{k}" / f) for f in ("current.csv", "bdot.csv")) for k in seeds}
        missing = [k for k in seeds if not all(Path(f).exists() for f in files[k])]
        if missing or truth_name not in results["data"]:
            info, made = make_data(truth_name, missing or seeds, out)
            results["data"][truth_name] = info
            files.update(made)
        for seed in seeds:
            if args.truth_local:
                r = truth_local(*files[seed], TRUTHS[truth_name])
                results.setdefault("truth_local", {})[f"{truth_name}/seed{seed}"] = r
                write_text(path, json.dumps(results, indent=1) + "\n")
                log(
                    f"{truth_name} seed {seed} from the truth: loss there {r['loss_at_truth']:.2f}, local minimum "
                    f"{r['loss']:.2f} at K_w {r['estimates']['K_w']:.4g}, lambda {r['estimates']['lambda']:.4g}"
                )
                continue
            for way in args.ways.split(","):
                r = run_fit(*files[seed], way)
                row = {"truth_name": truth_name, "seed": seed, "way": way, "command_extra": WAYS[way]}
                for k in (
                    "estimates",
                    "std_errors",
                    "std_errors_relative",
                    "correlation",
                    "loss",
                    "reduced_chi2",
                    "iterations",
                    "converged",
                    "wall_time",
                    "profile_intervals",
                    "nuisance",
                    "kr",
                ):
                    row[k] = r.get(k)
                for n in ("K_w", "lambda"):
                    truth = TRUTHS[truth_name][n]
                    row[f"{n}_true"] = truth
                    row[f"{n}_error_pct"] = 100 * (r["estimates"][n] / truth - 1)
                    row[f"{n}_z_log"] = math.log(r["estimates"][n] / truth) / r["std_errors_relative"][n]
                row["bounds_met"] = abs(row["lambda_error_pct"]) <= 10 and abs(row["K_w_error_pct"]) <= 35
                results["fits"] = [
                    f for f in results["fits"] if (f["truth_name"], f["seed"], f["way"]) != (truth_name, seed, way)
                ] + [row]
                write_text(path, json.dumps(results, indent=1) + "\n")
                log(
                    f"{truth_name} seed {seed} {way:8s}: K_w {r['estimates']['K_w']:.4g} "
                    f"+- {r['std_errors']['K_w']:.2g} ({row['K_w_error_pct']:+.0f}%), "
                    f"lambda {r['estimates']['lambda']:.4g} +- {r['std_errors']['lambda']:.2g} "
                    f"({row['lambda_error_pct']:+.1f}%), k_r {r['estimates'].get('k_r', float('nan')):.3g}, "
                    f"red. chi2 {r['reduced_chi2']:.3f}, "
                    f"{r['iterations']} it, conv {r['converged']}, {r['wall_time']:.0f} s"
                )


if __name__ == "__main__":
    main()
