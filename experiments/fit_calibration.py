"""Calibration of `jaxrail fit`'s intervals on data of an independent implementation
(docs/fitting.md, "Calibration").

    python experiments/fit_calibration.py data  [--config hidden|short] [--n 60] [--out DIR]
    python experiments/fit_calibration.py fit   [--config ..] [--n ..] [--wear yes,no] [--out DIR]
    python experiments/fit_calibration.py table [--config ..] [--out DIR]
    python experiments/fit_calibration.py batch [--n 64] [--wear yes,no] [--out DIR]   # vmapped, config batch

Data sets come from benchmarks/baselines/model_numpy.py (NumPy/SciPy, written
apart from jaxrail) at docs/model.md M9 values (k_r 2e6 N/m) and No.04's
set-up (wear on, M10), with the truths and starts drawn from the
distributions the issue names: K_w log-uniform in [0.01, 0.1], lambda uniform
in [0.006, 0.02] s/m, x0 ~ N(0, 0.1 mm), theta0 ~ N(0, 0.1 deg). Noise: 2 kA
on the current (sampled every 1 us from t = 0 to the muzzle), 0.5 us on the
arrival times, 10 um on each front corner's wear (W_1, W_2 at the muzzle,
M7). Configurations:

- hidden: the full 3 m barrel, 12 probes every 0.25 m (the last at the
  muzzle): the configuration of the issue's acceptance data;
- short: a 1 m barrel, 4 probes every 0.25 m (the last at the muzzle);
- start04: as hidden, but No.04's own start (x0 0.1 mm, theta0 0.1 deg),
  fitted with `--example 04` alone: the issue's done-when check;
- batch: a 0.5 m barrel, 2 probes (0.25 m and the muzzle), for the 50+ data
  sets that 2 shared cores allow, fitted in vmapped batches (`batch`).

`batch` measures coverage without the CLI's root finding: the level-L
profile interval of parameter j holds the truth exactly when the
likelihood-ratio statistic at the truth, W_j = 2 (profile(truth_j) -
optimum), is at most chi^2_1(L) (jaxrail.fitting.intervals). Per data set:
the optimum from the four start quadrants (as `fit`), the profile at the
truth of K_w and of lambda (each refitted from two warm starts, the optimum
and the whole truth, the lower kept); all as vmapped
Levenberg-Marquardt solves of the fit's own compiled function, the current
cut to the samples every set has (t <= 0.98 x the shortest last arrival).
Widths and "identified" (the 95% interval inside K_w's prior range) there
are Laplace ones (SVD of the local Jacobian at the optimum), to save the
profile fits at the bounds that 2 shared cores could not afford; the CLI's
profile widths are those of the `fit` stage.

Each data set is fitted as the issue's hidden check does:
`jaxrail fit --example 04 --set start.x0=0 --set start.theta0=0 --current ..
--bdot .. [--wear ..] --json` (plus `--set launcher.L_b=1` for short), in
process through jaxrail.cli.main. Results go to DIR/<config>/results.json,
rewritten atomically after every fit (resumable: done fits are skipped).
`table` prints coverage of the 68% and 95% intervals per parameter with a
95% Clopper-Pearson interval of each coverage (scipy.stats.binomtest), the
median interval width (as a factor hi/lo), the unidentified fraction and
the errors, with and without the wear file.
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

_spec = importlib.util.spec_from_file_location("model_numpy", ROOT / "benchmarks" / "baselines" / "model_numpy.py")
model_numpy = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(model_numpy)

CURRENT_NOISE, ARRIVAL_NOISE, WEAR_SIGMA, DT = 2e3, 0.5e-6, 10e-6, 1e-6
DEG, MM = math.pi / 180.0, 1e-3
CONFIGS = {
    "hidden": {"L_b": 3.0, "positions": np.arange(1, 13) * 0.25, "extra": []},
    "short": {"L_b": 1.0, "positions": np.arange(1, 5) * 0.25, "extra": ["--set", "launcher.L_b=1"]},
    "batch": {"L_b": 0.5, "positions": np.array([0.25, 0.5]), "extra": ["--set", "launcher.L_b=0.5"]},
    # the issue's done-when check: No.04's own start (0.1 mm, 0.1 deg), fitted with --example 04 as it is
    "start04": {"L_b": 3.0, "positions": np.arange(1, 13) * 0.25, "extra": [], "start04": True},
}
RESTART_DROP = 0.05  # jaxrail.fitting.intervals: a profile point this far below the optimum restarts the fit
SEED0 = 1700  # data set k uses numpy seed SEED0 + k (truth, start and noise)


def log(msg):
    print(msg, file=sys.stderr, flush=True)


def draw(k: int) -> tuple[dict, np.random.Generator]:
    """Truth and start of data set k from the issue's distributions, and the
    generator that then draws its noise."""
    rng = np.random.default_rng(SEED0 + k)
    truth = {
        "K_w": float(np.exp(rng.uniform(np.log(0.01), np.log(0.1)))),
        "lambda": float(rng.uniform(0.006, 0.02)),
        "x0": float(rng.normal(0.0, 0.1 * MM)),
        "theta0": float(rng.normal(0.0, 0.1 * DEG)),
    }
    return truth, rng


def make_data(config: str, k: int, out: Path) -> dict:
    """Files current.csv, bdot.csv, wear.csv and truth.json of data set k."""
    from jaxrail.fitting.diagnostics import ArrivalData, CurrentData, write_arrivals, write_current
    from jaxrail.fitting.wear_file import WearData, write_wear
    from jaxrail.io.files import write_text

    d = out / config / f"set{k:03d}"
    if (d / "truth.json").exists():
        return json.loads((d / "truth.json").read_text())
    cfg = CONFIGS[config]
    truth, rng = draw(k)
    p = model_numpy.example_params(4)  # No.04: wear on (M10); k_r 2e6 (M9)
    if cfg.get("start04"):
        truth.update(x0=float(p["x0"]), theta0=float(p["theta0"]))  # the drawn start not used
    p.update(L_b=cfg["L_b"], **truth)
    t0 = time.perf_counter()
    t, i_clean, arr_clean, t_exit, wear, v_exit = model_numpy.solve_diagnostics(p, cfg["positions"], DT)
    wall = time.perf_counter() - t0
    d.mkdir(parents=True, exist_ok=True)
    note = f"model_numpy (independent), No.04 set-up, {config}, data set {k}: {truth}"
    cur = CurrentData(t=t, current=i_clean + CURRENT_NOISE * rng.standard_normal(t.shape), source="model_numpy")
    arr = ArrivalData(cfg["positions"], arr_clean + ARRIVAL_NOISE * rng.standard_normal(len(arr_clean)))
    measured = np.maximum(wear + WEAR_SIGMA * rng.standard_normal(2), 0.0)  # a depth is never negative
    write_current(cur, d / "current.csv", note)
    write_arrivals(arr, d / "bdot.csv", note)
    write_wear(WearData(("front_right", "front_left"), measured, np.full(2, WEAR_SIGMA)), d / "wear.csv", note)
    info = {
        "config": config,
        "set": k,
        "truth": truth,
        "wear_true_m": wear.tolist(),
        "exit_time_s": t_exit,
        "muzzle_velocity_m_s": v_exit,
        "arrivals_clean_s": arr_clean.tolist(),
        "data_wall_s": wall,
    }
    write_text(d / "truth.json", json.dumps(info, indent=1) + "\n")
    log(f"{config} set {k}: {truth}, wear {wear * 1e6} um, exit {t_exit * 1e3:.4f} ms ({wall:.0f} s)")
    return info


def run_fit(config: str, k: int, out: Path, wear: bool, extra=()) -> dict:
    """`jaxrail fit` of data set k as the issue's hidden check runs it (plus `extra` flags)."""
    from jaxrail import cli

    d = out / config / f"set{k:03d}"
    argv = ["fit", "--example", "04"]
    argv += [] if CONFIGS[config].get("start04") else ["--set", "start.x0=0", "--set", "start.theta0=0"]
    argv += [*CONFIGS[config]["extra"], "--current", str(d / "current.csv"), "--bdot", str(d / "bdot.csv")]
    argv += (["--wear", str(d / "wear.csv")] if wear else []) + list(extra) + ["--json"]
    buf = io.StringIO()
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(buf):
        rc = cli.main(argv)
    r = json.loads(buf.getvalue())
    r["exit_code"], r["command_wall_s"] = rc, time.perf_counter() - t0
    return r


def _coverage(hits: int, n: int) -> str:
    from scipy.stats import binomtest

    if n == 0:
        return "-"
    ci = binomtest(hits, n).proportion_ci(0.95)
    return f"{hits}/{n} = {hits / n:.2f} [{ci.low:.2f}, {ci.high:.2f}]"


def table(results: list[dict], names=("K_w", "lambda", "x0", "theta0")) -> str:
    lines = [
        "| wear | parameter | fits | 68% coverage [95% CI] | 95% coverage [95% CI] | median 95% width | "
        "unidentified | median abs error (log) | not converged |",
        "|" + "---|" * 9,
    ]
    for wear in (True, False):
        rows = [r for r in results if r["wear"] == wear]
        if not rows:
            continue
        for n in names:
            cov68 = cov95 = used = unid = 0
            widths, errors = [], []
            for r in rows:
                iv95, iv68 = r["fit"].get("intervals_95", {}).get(n), r["fit"].get("intervals_68", {}).get(n)
                if iv95 is None:
                    continue
                used += 1
                t = r["truth"][n]
                lo, hi = iv95
                cov95 += (lo is None or lo <= t) and (hi is None or t <= hi)
                if iv68 is not None:
                    cov68 += (iv68[0] is None or iv68[0] <= t) and (iv68[1] is None or t <= iv68[1])
                unid += not r["fit"].get("identified", {}).get(n, True)
                if n in ("K_w", "lambda"):
                    widths.append(hi / lo if lo and hi else math.inf)
                    errors.append(abs(math.log(r["fit"]["estimates"][n] / t)))
                else:
                    widths.append((hi - lo) if lo is not None and hi is not None else math.inf)
                    errors.append(abs(r["fit"]["estimates"][n] - t))
            conv = sum(1 for r in rows if not r["fit"].get("converged"))
            unit = "x" if n in ("K_w", "lambda") else ""
            lines.append(
                f"| {'yes' if wear else 'no'} | {n} | {used} | {_coverage(cov68, used)} | {_coverage(cov95, used)} "
                f"| {unit}{np.median(widths) if widths else math.nan:.3g} | {unid}/{used} "
                f"| {np.median(errors) if errors else math.nan:.3g} | {conv} |"
            )
    return "\n".join(lines)


BATCH_STEPS = 4096  # the 0.5 m launch takes well under this; vmapped, the dense buffer is max_steps long per replicate


def current_cut(out: Path, sets) -> float:
    """The current's last sample time of config batch: 0.98 x the shortest
    last arrival over `sets`, one value for every chunk, so that all chunks
    share one compilation."""
    return 0.98 * min(make_data("batch", k, out)["exit_time_s"] for k in sets)


def batch(sets, wear: bool, out: Path, t_cut: float, chunk: int) -> list[dict]:
    """Vmapped fits of data sets `sets` (at most `chunk`; padded to `chunk`
    by repeating the first, so that every chunk has one shape and one
    compilation) of config batch (see the module docstring): per set the
    truth, the optimum, W at the truth, and the Laplace sd of each parameter.
    Memory: about chunk x BATCH_STEPS x state x (1 + parameters) floats per
    dense solve."""
    import dataclasses

    import jax
    import jax.numpy as jnp

    from jaxrail import fitting as fit
    from jaxrail.fitting.diagnostics import load_arrivals, load_current
    from jaxrail.fitting.least_squares import LM_TOL, _least_squares, _solver
    from jaxrail.fitting.wear_file import load_wear
    from jaxrail.scenario.config import load_scenario

    config = "batch"
    real = len(sets)
    sets = list(sets) + [sets[0]] * (chunk - real)
    infos = [make_data(config, k, out) for k in sets]
    dirs = [out / config / f"set{k:03d}" for k in sets]
    cur = [load_current(d / "current.csv") for d in dirs]
    arr = [load_arrivals(d / "bdot.csv") for d in dirs]
    wr = [load_wear(d / "wear.csv") for d in dirs]
    n = int(np.sum(cur[0].t <= t_cut))
    sc = load_scenario(
        example=4,
        overrides=["start.x0=0", "start.theta0=0", "launcher.L_b=0.5", f"solver.max_steps={BATCH_STEPS}"],
    )
    first = dataclasses.replace(cur[0], t=cur[0].t[:n], current=cur[0].current[:n])
    data = fit.Measurements.from_records(first, arr[0], CURRENT_NOISE, ARRIVAL_NOISE, wr[0] if wear else None)
    problem = fit.make_problem(sc, data, current_window=10.0)
    N, p = len(sets), len(problem.names)
    currents = jnp.asarray(np.stack([c.current[:n] for c in cur]))
    arrivals = jnp.asarray(np.stack([a.times for a in arr]))
    wears = jnp.asarray(np.stack([w.depth for w in wr])) if wear else jnp.zeros((N, 0))
    truth = np.array([[info["truth"][nm] for nm in problem.names] for info in infos])
    phi_true = np.asarray(problem.phi(jnp.asarray(truth)))
    solver = _solver(LM_TOL, LM_TOL)

    @jax.jit
    @jax.vmap
    def fitted(c, a, w, held, value, phi0):
        pr = problem.with_data(dataclasses.replace(problem.data, current=c, arrivals=a, wear=w))
        phi, result, steps, loss = _least_squares(pr, phi0, held, value, solver, 60)
        return phi, loss, result._value, steps

    @jax.jit
    @jax.vmap
    def jac(c, a, w, phi):
        pr = problem.with_data(dataclasses.replace(problem.data, current=c, arrivals=a, wear=w))
        return fit.jacobian(phi, pr)

    def run(held, value, phi0):
        held = jnp.broadcast_to(jnp.asarray(held), (N, p))
        t0 = time.perf_counter()
        out_ = [np.asarray(v) for v in fitted(currents, arrivals, wears, held, jnp.asarray(value), jnp.asarray(phi0))]
        log(f"  chunk of {N}: {time.perf_counter() - t0:.0f} s, steps max {out_[3].max()}")
        return out_

    nuis = [problem.names.index(nm) for nm in ("x0", "theta0")]
    best = None
    for q in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
        phi0 = np.zeros((N, p))
        phi0[:, nuis] = q
        ph, ls, res, _ = run([False] * p, np.zeros((N, p)), phi0)
        if best is None:
            best = [ph, ls, res]
        else:
            better = ls < best[1]
            best = [
                np.where(better[:, None], ph, best[0]),
                np.where(better, ls, best[1]),
                np.where(better, res, best[2]),
            ]
    phi_hat, loss_hat, res_hat = best
    W = {}
    for nm in ("K_w", "lambda"):
        j = problem.names.index(nm)
        held = [k == j for k in range(p)]
        value = phi_true * np.asarray(held)
        # two warm starts, the lower kept (as the CI test): the optimum with the
        # held parameter at its truth, and the whole truth (start included)
        _, ls, res, _ = run(held, value, np.where(np.asarray(held), phi_true, phi_hat))
        _, ls2, res2, _ = run(held, value, phi_true)
        lower = ls2 < ls
        W[nm] = (2 * (np.where(lower, ls2, ls) - loss_hat), np.where(lower, res2, res))
    J = np.asarray(jac(currents, arrivals, wears, jnp.asarray(phi_hat)))
    rows = []
    for k in range(real):
        cov = fit.svd_covariance(J[k])
        sd = np.sqrt(np.diag(cov))
        inside = {
            nm: bool(
                float(problem.lower[j]) < phi_hat[k, j] - 1.96 * sd[j]
                and phi_hat[k, j] + 1.96 * sd[j] < float(problem.upper[j])
            )
            for j, nm in enumerate(problem.names)
            if nm in ("K_w", "lambda")
        }
        rows.append(
            {
                "set": int(sets[k]),
                "wear": wear,
                "truth": infos[k]["truth"],
                "estimates": dict(zip(problem.names, np.asarray(problem.values(jnp.asarray(phi_hat[k]))).tolist())),
                "optimum_ok": bool(res_hat[k] == 0),
                "W": {nm: float(W[nm][0][k]) for nm in W},
                "W_ok": {nm: bool(W[nm][1][k] == 0) for nm in W},
                # Laplace: the 95% interval exp(+-1.96 sd) around the estimate inside the prior range
                "identified": inside,
                "identified_K_w": inside["K_w"],
                "laplace_sd": dict(zip(problem.names, sd.tolist())),
                "n_current": n,
                "t_cut_s": t_cut,
            }
        )
    return rows


def _w_at_truth(r: dict, name: str) -> float:
    """W = 2 (profile at the truth - optimum) with the optimum the lowest loss
    any of the data set's fits found: a held refit below the four starts'
    minimum is what makes the CLI restart from it (restarts), and W < 0
    would count as a hit that the restarted fit need not give. As in the CLI
    (a profile point more than 0.05 in loss below the optimum restarts the
    fit), a lower loss within 0.05 is the optimiser's tolerance, not a lower
    minimum."""
    low = min(r["W"].values())
    return r["W"][name] - (low if low < -2 * RESTART_DROP else 0.0)


def batch_table(rows: list[dict]) -> str:
    from scipy.stats import chi2

    lines = [
        "| wear | parameter | sets | 68% coverage [95% CI] | 95% coverage [95% CI] | median Laplace 95% width "
        "| unidentified (Laplace) | median abs error of ln | optimum lowered by a held refit |",
        "|" + "---|" * 9,
    ]
    for wear in (True, False):
        rs = [r for r in rows if r["wear"] == wear and r["optimum_ok"]]
        if not rs:
            continue
        for nm in ("K_w", "lambda"):
            ok = [r for r in rs if r["W_ok"][nm]]
            c68 = sum(_w_at_truth(r, nm) <= chi2.ppf(0.68, 1) for r in ok)
            c95 = sum(_w_at_truth(r, nm) <= chi2.ppf(0.95, 1) for r in ok)
            width = np.median(np.exp(np.minimum([3.92 * r["laplace_sd"][nm] for r in ok], 700.0))) if ok else math.nan
            unid = sum(not r.get("identified", {}).get(nm, r["identified_K_w"] if nm == "K_w" else True) for r in ok)
            err = np.median([abs(math.log(r["estimates"][nm] / r["truth"][nm])) for r in ok]) if ok else math.nan
            lowered = sum(min(r["W"].values()) < -2 * RESTART_DROP for r in ok)
            lines.append(
                f"| {'yes' if wear else 'no'} | {nm} | {len(ok)} | {_coverage(c68, len(ok))} "
                f"| {_coverage(c95, len(ok))} "
                f"| x{width:.3g} | {unid}/{len(ok)} | {err:.3g} | {lowered}/{len(ok)} |"
            )
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("stage", choices=("data", "fit", "table", "batch"))
    ap.add_argument("--config", choices=tuple(CONFIGS), default="short")
    ap.add_argument("--n", type=int, default=60, help="data sets 0..n-1")
    ap.add_argument("--first", type=int, default=0)
    ap.add_argument("--chunk", type=int, default=4, help="batch: data sets per vmapped chunk (memory ~ chunk)")
    ap.add_argument("--wear", default="yes,no", help="fit with the wear file (yes), without (no), or both")
    ap.add_argument("--out", default="out/fit_calibration")
    ap.add_argument("--intervals", default=None, help="pass --intervals to jaxrail fit (default: all parameters)")
    args = ap.parse_args(argv)
    from jaxrail.io.files import write_text

    out = Path(args.out)
    sets = list(range(args.first, args.n))
    path = out / args.config / "results.json"
    results = json.loads(path.read_text()) if path.exists() else []
    if args.stage == "data":
        for k in sets:
            make_data(args.config, k, out)
        return
    if args.stage == "table":
        print(table(results) if args.config != "batch" else batch_table(results))
        return
    if args.stage == "batch":
        path = out / "batch" / "results.json"
        results = json.loads(path.read_text()) if path.exists() else []
        t_cut = current_cut(out, range(max(args.n, 64)))  # one cut for every run of this config (one compilation)
        wears = [w == "yes" for w in args.wear.split(",")]
        for i in range(0, len(sets), args.chunk):  # both variants chunk by chunk: a partial run has both
            for wear in wears:
                done = {(r["set"], r["wear"]) for r in results}
                todo = [k for k in sets[i : i + args.chunk] if (k, wear) not in done]
                if not todo:
                    continue
                t0 = time.perf_counter()
                rows = batch(todo, wear, out, t_cut, args.chunk)
                results += rows
                write_text(path, json.dumps(results, indent=1) + "\n")  # a killed run loses one chunk at most
                log(f"batch wear {wear}: sets {todo} in {time.perf_counter() - t0:.0f} s")
        print(batch_table(results))
        return
    done = {(r["set"], r["wear"]) for r in results}
    for k in sets:
        info = make_data(args.config, k, out)
        for w in args.wear.split(","):
            wear = w == "yes"
            if (k, wear) in done:
                continue
            r = run_fit(args.config, k, out, wear, ["--intervals", args.intervals] if args.intervals else [])
            results.append({"set": k, "wear": wear, "truth": info["truth"], "fit": r})
            write_text(path, json.dumps(results, indent=1) + "\n")
            est, iv = r.get("estimates", {}), r.get("intervals_95", {})
            log(
                f"{args.config} set {k} wear {w}: K_w {est.get('K_w', math.nan):.4g} (truth {info['truth']['K_w']:.4g})"
                f" {iv.get('K_w')}, lambda {est.get('lambda', math.nan):.4g} (truth {info['truth']['lambda']:.4g})"
                f" {iv.get('lambda')}, rc {r['exit_code']}, {r['command_wall_s']:.0f} s"
            )


if __name__ == "__main__":
    main()
