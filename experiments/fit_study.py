"""Identifiability and recovery study of the K_w, lambda fit (docs/fitting.md).

    python experiments/fit_study.py [--sections sens,valley,asimov,recover,refits,profile,cost,raw,optax]
                                    [--seeds 3] [--truths A,B] [--ways known,start_prior,default] [--out DIR]

Sections (each appends its results to DIR/fit_study.json, written atomically):
- valley:  noise-free: how close the best lambda at K_w x0.3 .. x2.2 comes
           to the truth's diagnostics (the K_w-lambda valley), two probe designs;
- sens:    sensitivities of current and arrival times to K_w, lambda, x0,
           theta0 at No.04 (Jacobian of whitened residuals), the Fisher
           information and the standard errors with the start known, as
           nuisance with prior, without prior, and the ensemble (model-error)
           alternative, linearised and by sampling starts from the prior;
- recover: default fits (starts as nuisance) and known-start fits of
           synthetic No.04 data, truth as in M9 and perturbed (K_w x1.5,
           lambda x0.8), 2 kA / 0.5 us noise, 12 probes, several seeds;
- refits:  Laplace standard errors against the scatter of refits of
           resampled noise (with and without resampling the start);
- profile: the loss profile along K_w against the Laplace quadratic;
- asimov:  noise-free data at M9's k_r = 1e6 (the truths of
           fit_independent.py): the loss profile along K_w x0.3 .. x3 and
           its 68% / 95% intervals, with the start and k_r known, the start
           as nuisance, and both as nuisance (the default fit): how well
           any estimator can do with these diagnostics;
- cost:    wall time of a gradient (reverse, forward) against a forward solve;
- raw:     the same fit from raw Rogowski and B-dot traces;
- optax:   Levenberg-Marquardt (optimistix) against Adam (optax) on the
           same loss from the same start.

All of it but asimov is of jaxrail's own synthetic data (k_r = 2e6 N/m),
fitted with k_r known (`k_r="known"`, the fit's default before k_r became a
nuisance parameter), as the numbers in docs/fitting.md were made.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxrail import fitting as fit
from jaxrail.cli._common import enable_compilation_cache
from jaxrail.fitting import synth
from jaxrail.fitting.diagnostics import integrate_rogowski, pick_arrivals
from jaxrail.io.files import write_text
from jaxrail.scenario.config import load_scenario

CURRENT_NOISE, ARRIVAL_NOISE, N_PROBES = 2e3, 0.5e-6, 12
TRUTHS = {"M9": {}, "perturbed": {"wear": {"K_w": 0.075}, "friction": {"lambda": 0.008}}}


PROFILE_LEVELS = {"68": 0.5, "95": 1.92}  # loss rise of a 1-parameter likelihood interval


def profile_interval(values, delta, level: float):
    """Where a profile on a grid (values sorted, delta = loss - minimum) first
    rises by `level` on each side of its minimum, by linear interpolation;
    None where it does not (this study's grid summary; `jaxrail fit` itself
    root-finds the crossings, jaxrail.fitting.intervals)."""
    values, delta = np.asarray(values, float), np.asarray(delta, float)
    k = int(np.nanargmin(delta))
    lo = hi = None
    for i in range(k, 0, -1):
        if delta[i - 1] >= level:
            f = (level - delta[i]) / (delta[i - 1] - delta[i])
            lo = float(values[i] + f * (values[i - 1] - values[i]))
            break
    for i in range(k, len(values) - 1):
        if delta[i + 1] >= level:
            f = (level - delta[i]) / (delta[i + 1] - delta[i])
            hi = float(values[i] + f * (values[i + 1] - values[i]))
            break
    return lo, hi


def measurements(s, sigma_i=CURRENT_NOISE, sigma_t=ARRIVAL_NOISE, current=None, arrivals=None):
    current = s.current if current is None else current
    arrivals = s.arrivals if arrivals is None else arrivals
    return fit.Measurements.from_records(current, arrivals, sigma_i, sigma_t)


def log(msg):
    print(msg, file=sys.stderr, flush=True)


def section_sens(base) -> dict:
    s = synth.synthesize(base, current_noise=0.0, arrival_noise=0.0, n_probes=N_PROBES)
    data = measurements(s)
    problem = fit.make_problem(base, data, ("K_w", "lambda"), starts="prior", k_r="known")
    J = np.asarray(fit.jacobian(jnp.zeros(4), problem))
    n_i = int(problem.data.current.shape[0])
    Jd = J[: n_i + N_PROBES]  # data rows only (no prior rows)
    names = problem.names
    per = {}
    for k, n in enumerate(names):
        per[n] = {
            "unit": "log" if problem.refs[k].log else f"{problem.refs[k].scale:g} (prior sigma)",
            "max_abs_dI_A": float(np.max(np.abs(Jd[:n_i, k])) * CURRENT_NOISE),
            "max_abs_dt_us": float(np.max(np.abs(Jd[n_i:, k])) * ARRIVAL_NOISE * 1e6),
            "dt_us_per_probe": (Jd[n_i:, k] * ARRIVAL_NOISE * 1e6).tolist(),
            "fisher_current": float(np.sum(Jd[:n_i, k] ** 2)),
            "fisher_arrivals": float(np.sum(Jd[n_i:, k] ** 2)),
        }
    F = Jd.T @ Jd
    prior = np.diag([0.0, 0.0, 1.0, 1.0])

    def se(M, idx):
        C = np.linalg.inv(M[np.ix_(idx, idx)])
        s_ = np.sqrt(np.diag(C))
        return {names[i]: float(v) for i, v in zip(idx, s_)}, float(C[0, 1] / (s_[0] * s_[1]))

    known, corr_known = se(F, [0, 1])
    nuis_prior, corr_prior = se(F + prior, [0, 1, 2, 3])
    nuis_free, _ = se(F + 1e-12 * np.eye(4), [0, 1, 2, 3])
    # ensemble alternative, linearised: prediction spread over the start prior as
    # model error, Sigma = I + J_s J_s^T (whitened), for (K_w, lambda)
    Js, Jp = Jd[:, 2:], Jd[:, :2]
    Sigma = np.eye(Jd.shape[0]) + Js @ Js.T
    Fe = Jp.T @ np.linalg.solve(Sigma, Jp)
    Ce = np.linalg.inv(Fe)
    ens_lin = {n: float(v) for n, v in zip(names[:2], np.sqrt(np.diag(Ce)))}
    # the same spread by sampling starts x0 ~ N(0, 0.1 mm), theta0 ~ N(0, 0.1 deg)
    rng = np.random.default_rng(0)
    draws = rng.standard_normal((32, 2))
    preds = []
    zero = jnp.zeros(4)
    for d in draws:
        theta = zero.at[2].set(d[0] - float(base.start.x0) / problem.refs[2].scale)
        theta = theta.at[3].set(d[1] - float(base.start.theta0) / problem.refs[3].scale)
        p = fit.predict_jit(problem, theta)
        preds.append(np.asarray(p.arrivals))
    preds = np.array(preds)
    spread = preds.std(axis=0, ddof=1) * 1e6
    mean_shift = (preds.mean(axis=0) - np.asarray(s.clean_arrivals)) * 1e6
    return {
        "scenario": "No.04",
        "positions_m": s.arrivals.positions.tolist(),
        "n_current": n_i,
        "per_parameter": per,
        "fisher": F.tolist(),
        "se_log_known_starts": known,
        "corr_known_starts": corr_known,
        "se_nuisance_with_prior": nuis_prior,
        "corr_K_w_lambda_nuisance_with_prior": corr_prior,
        "se_nuisance_without_prior": nuis_free,
        "se_ensemble_model_error_linearised": ens_lin,
        "arrival_spread_us_over_start_prior_N(0,sigma)": spread.tolist(),
        "ensemble_mean_minus_No04_arrival_us": mean_shift.tolist(),
    }


def one_fit(base, truth_name, seed, starts):
    truth = base.with_overrides(TRUTHS[truth_name]) if TRUTHS[truth_name] else base
    s = synth.synthesize(truth, current_noise=CURRENT_NOISE, arrival_noise=ARRIVAL_NOISE, n_probes=N_PROBES, seed=seed)
    problem = fit.make_problem(base, measurements(s), ("K_w", "lambda"), starts=starts, k_r="known")
    r = fit.fit(problem, progress=False, scan=fit.DEFAULT_SCAN)
    row = {"truth": truth_name, "seed": seed, "starts": starts, **r.to_dict()}
    for n in ("K_w", "lambda"):
        t = s.truth[n]
        row[f"{n}_true"] = t
        row[f"{n}_error_pct"] = 100 * (r.estimates[n] / t - 1)
        row[f"{n}_z_log"] = float(np.log(r.estimates[n] / t) / r.std_errors_log[n])
        row[f"{n}_z_log_local"] = float(np.log(r.estimates[n] / t) / r.std_errors_local[n])
    iv = r.scan["intervals"]["K_w"]
    for level in ("68", "95"):
        lo, hi = iv[level]["low"], iv[level]["high"]
        row[f"K_w_in_{level}"] = bool((lo is None or lo <= s.truth["K_w"]) and (hi is None or s.truth["K_w"] <= hi))
    return row, problem, r


# most informative first: an interrupted study keeps the default fits of the perturbed truth
RECOVER_RUNS = [("perturbed", "prior", s) for s in range(3)] + [("perturbed", "known", 0), ("M9", "prior", 0)]
RECOVER_RUNS += [("perturbed", "known", s) for s in range(1, 3)] + [("M9", "prior", s) for s in range(1, 3)]


def section_recover(base, seeds, out) -> list:
    """The fits of RECOVER_RUNS with seed < seeds; rows already in `out` (same
    truth, starts, seed) are kept, not recomputed."""
    rows = list(out.get("recover", []))
    done = {(r["truth"], r["starts"], r["seed"]) for r in rows}
    for truth_name, starts, seed in RECOVER_RUNS:
        if seed < seeds and (truth_name, starts, seed) not in done:
            t0 = time.perf_counter()
            row, _, _ = one_fit(base, truth_name, seed, starts)
            rows.append(row)
            se = row["std_errors_relative"]
            log(
                f"recover {truth_name} {starts} seed {seed}: "
                f"K_w {row['K_w_error_pct']:+.1f}% (z {row['K_w_z_log']:+.2f}), "
                f"lambda {row['lambda_error_pct']:+.2f}% (z {row['lambda_z_log']:+.2f}), "
                f"se {100 * se['K_w']:.0f}% / {100 * se['lambda']:.1f}%, "
                f"K_w 68% {row['profile_intervals']['K_w']['68']}, "
                f"{row['iterations']} steps, {time.perf_counter() - t0:.0f} s"
            )
            out["recover"] = rows
            save(out)
    return rows


def section_valley(base) -> dict:
    """Noise-free data of the perturbed truth, start known: for K_w moved by a
    factor, the best lambda on a fine grid and how far that model's diagnostics
    are from the truth's (the K_w-lambda valley), for the default probes and
    for probes spaced geometrically from 1 cm."""
    truth = base.with_overrides(TRUTHS["perturbed"])
    out = {}
    designs = {"default": None, "geometric_from_1cm": np.geomspace(0.01, 2.875, N_PROBES)}
    for label, positions in designs.items():
        s = synth.synthesize(truth, current_noise=0.0, arrival_noise=0.0, n_probes=N_PROBES, positions=positions)
        problem = fit.make_problem(base, measurements(s), ("K_w", "lambda"), starts="known", k_r="known")
        n_i = int(problem.data.current.shape[0])
        t_true = np.asarray(problem.phi(jnp.array([s.truth["K_w"], s.truth["lambda"]])))
        rows = []
        for factor in (0.3, 0.45, 0.67, 1.5, 2.2):
            grid = t_true[1] + np.linspace(-0.3, 0.3, 121)
            losses = [float(fit.loss_jit(jnp.array([t_true[0] + np.log(factor), g]), problem)) for g in grid]
            k = int(np.argmin(losses))
            r = np.asarray(fit.residuals_jit(jnp.array([t_true[0] + np.log(factor), grid[k]]), problem))
            rows.append(
                {
                    "K_w_factor": factor,
                    "best_lambda_factor": float(np.exp(grid[k] - t_true[1])),
                    "loss": losses[k],
                    "max_abs_dI_A": float(np.max(np.abs(r[:n_i])) * CURRENT_NOISE),
                    "dt_us": (r[n_i : n_i + N_PROBES] * ARRIVAL_NOISE * 1e6).tolist(),
                }
            )
            log(f"valley {label} K_w x{factor}: lambda x{rows[-1]['best_lambda_factor']:.3f}, loss {losses[k]:.3f}")
        out[label] = {"positions_m": s.arrivals.positions.tolist(), "rows": rows}
    return out


ASIMOV_TRUTHS = {"Kw0.075_lam0.008": (0.075, 0.008), "Kw0.03_lam0.012": (0.03, 0.012)}  # fit_independent's
ASIMOV_WAYS = {  # (starts, k_r) of fit.make_problem
    "known": ("known", "known"),  # start and k_r as in the data
    "start_prior": ("prior", "known"),  # start as nuisance, k_r as in the data
    "default": ("prior", "prior"),  # the default fit: start and k_r as nuisance with their priors
}


def section_asimov(base, truths, ways) -> dict:
    """What the diagnostics can say about K_w at best: noise-free data of a
    truth at docs/model.md M9's k_r = 1e6 N/m (the data of fit_independent.py
    without their noise), the profile of the loss along K_w (x0.3 .. x3,
    the others refitted) and its 68% / 95% intervals. The noise-free
    profile is the expected one of noisy data (the Asimov data set): its
    intervals are the K_w ranges that the stated noise cannot tell from the
    truth, whatever the estimator."""
    out = {}
    factors = np.exp(np.linspace(np.log(0.3), np.log(3.0), 15))
    for name in truths:
        K_w, lam = ASIMOV_TRUTHS[name]
        truth = base.with_overrides({"contact": {"k_r": 1e6}, "wear": {"K_w": K_w}, "friction": {"lambda": lam}})
        s = synth.synthesize(truth, current_noise=0.0, arrival_noise=0.0, n_probes=N_PROBES)
        for way in ways:
            starts, k_r = ASIMOV_WAYS[way]
            problem = fit.make_problem(truth, measurements(s), starts=starts, k_r=k_r)
            loss, lams = [], []
            for f in factors:
                r = fit.fit(
                    problem.fix("K_w", K_w * f), None, progress=False, uncertainty="none", start_quadrants=False
                )
                loss.append(r.loss)
                lams.append(r.estimates["lambda"] / lam)
                log(f"asimov {name} {way} K_w x{f:.3f}: loss {r.loss:.3f}, lambda x{lams[-1]:.4f}")
            delta = np.asarray(loss) - min(0.0, min(loss))
            intervals = {
                key: dict(zip(("low", "high"), profile_interval(factors, delta, level)))
                for key, level in PROFILE_LEVELS.items()
            }
            log(f"asimov {name} {way}: K_w 68% [x{intervals['68']['low']}, x{intervals['68']['high']}]")
            out[f"{name}/{way}"] = {
                "K_w_factor": factors.tolist(),
                "loss": loss,
                "lambda_factor": lams,
                "intervals_K_w_factor": intervals,
            }
    return out


def plot_asimov(asimov: dict, path) -> None:
    """The noise-free profiles of section_asimov, one panel a truth: profile
    loss against K_w / truth, the 68% and 95% levels and the issue's +-35%."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jaxrail.io.figures import save_figure

    truths = list(dict.fromkeys(k.split("/")[0] for k in asimov))
    fig, axes = plt.subplots(1, len(truths), figsize=(5.5 * len(truths), 4.2), squeeze=False, sharey=True)
    labels = {"known": "start, k_r known", "start_prior": "start nuisance", "default": "start, k_r nuisance (default)"}
    for ax, name in zip(axes[0], truths):
        for way, label in labels.items():
            if f"{name}/{way}" in asimov:
                row = asimov[f"{name}/{way}"]
                ax.plot(row["K_w_factor"], row["loss"], "o-", ms=3, label=label)
        ax.axvspan(0.65, 1.35, color="0.88", zorder=0, label="K_w within 35%")
        for level, text in ((0.5, "68%"), (1.92, "95%")):
            ax.axhline(level, color="0.4", lw=0.8, ls="--")
            ax.text(2.9, level, text, ha="right", va="bottom", fontsize=8)
        ax.set_xscale("log")
        ticks = [0.3, 0.5, 0.65, 1.0, 1.35, 2.0, 3.0]
        ax.set_xticks(ticks, [f"{t:g}" for t in ticks])
        ax.minorticks_off()
        ax.set_ylim(0, 8)
        ax.set_xlabel("K_w / truth")
        K_w, lam = ASIMOV_TRUTHS[name]
        ax.set_title(f"noise-free data: truth K_w {K_w:g}, lambda {lam:g}, k_r 1e6", fontsize=10)
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("profile loss above the truth's (half chi^2)")
    axes[0, 0].legend(fontsize=8, loc="upper center")
    fig.tight_layout()
    save_figure(fig, path)


def section_refits(base, n) -> dict:
    _, problem, r = one_fit(base, "perturbed", 0, "prior")
    res = {
        "with_start_resampled": fit.resampled_refits(problem, r, n, seed=1, resample_starts=True),
        "noise_only": fit.resampled_refits(problem, r, max(n // 2, 2), seed=2, resample_starts=False),
    }
    return res


def section_profile(base) -> dict:
    _, problem, r = one_fit(base, "perturbed", 0, "prior")
    return fit.profile(problem, r, "K_w")


def timeit(f, *args, repeat=5):
    jax.block_until_ready(f(*args))  # compile and warm up
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def section_cost(base) -> dict:
    s = synth.synthesize(base, current_noise=CURRENT_NOISE, arrival_noise=ARRIVAL_NOISE, n_probes=N_PROBES)
    out = {}
    for starts, p in (("known", 2), ("prior", 4)):
        problem = fit.make_problem(base, measurements(s), ("K_w", "lambda"), starts=starts, k_r="known")
        theta = jnp.zeros(p)
        t_fwd = timeit(fit.loss_jit, theta, problem)
        t_rev = timeit(fit.value_and_grad, theta, problem)
        t_jac = timeit(fit.jacobian, theta, problem)
        out[f"{p}_params"] = {
            "forward_solve_s": t_fwd,
            "value_and_grad_reverse_s": t_rev,
            "jacobian_forward_s": t_jac,
            "ratio_reverse_gradient": t_rev / t_fwd,
            "ratio_forward_jacobian": t_jac / t_fwd,
        }
        log(
            f"cost {p} params: forward {t_fwd:.3f} s, grad/forward {t_rev / t_fwd:.2f}, jac/forward {t_jac / t_fwd:.2f}"
        )
    return out


def section_optax(base, steps=300, learning_rate=0.05) -> dict:
    """Levenberg-Marquardt (optimistix, forward-mode Jacobians) against a
    first-order optimiser of optax (Adam on reverse-mode gradients of the
    same loss) from the same start: jaxrail's synthetic data of the
    perturbed truth, seed 0, start as nuisance, k_r known, no scan. Why the
    fit uses optimistix: the loss is a least-squares one."""
    import optax

    s = synth.synthesize(base.with_overrides(TRUTHS["perturbed"]), n_probes=N_PROBES, seed=0)
    problem = fit.make_problem(base, measurements(s), ("K_w", "lambda"), starts="prior", k_r="known")
    theta0 = jnp.zeros(len(problem.refs))
    fit.fit(problem, theta0, max_steps=2, progress=False, uncertainty="none", start_quadrants=False)  # compile
    t0 = time.perf_counter()
    lm = fit.fit(problem, theta0, progress=False, uncertainty="none", start_quadrants=False)
    t_lm = time.perf_counter() - t0
    fit.value_and_grad(theta0, problem)[0].block_until_ready()  # compile
    opt = optax.adam(learning_rate)
    theta, state, losses = theta0, opt.init(theta0), []
    t0 = time.perf_counter()
    for _ in range(steps):
        value, grad = fit.value_and_grad(theta, problem)
        losses.append(float(value))
        updates, state = opt.update(grad, state)
        theta = optax.apply_updates(theta, updates)
    t_adam = time.perf_counter() - t0
    within = [k for k, v in enumerate(losses) if v <= lm.loss + 0.5]
    out = {
        "lm": {"loss": lm.loss, "steps": lm.iterations, "wall_s": t_lm, "estimates": lm.estimates},
        "adam": {
            "learning_rate": learning_rate,
            "steps": steps,
            "wall_s": t_adam,
            "best_loss": min(losses),
            "final_loss": losses[-1],
            "first_step_within_0.5_of_lm": within[0] if within else None,
            "losses": losses,
            "estimates": dict(zip(problem.names, np.asarray(problem.values(theta)).tolist())),
        },
    }
    log(
        f"optax: LM loss {lm.loss:.2f} in {lm.iterations} steps, {t_lm:.0f} s; Adam best {min(losses):.2f}, "
        f"final {losses[-1]:.2f} after {steps} steps, {t_adam:.0f} s, within 0.5 of LM at step "
        f"{out['adam']['first_step_within_0.5_of_lm']}"
    )
    return out


def section_raw(base) -> dict:
    truth = base.with_overrides(TRUTHS["perturbed"])
    s = synth.synthesize(truth, n_probes=N_PROBES, seed=5, raw=True)
    current = integrate_rogowski(s.rogowski)
    arrivals = pick_arrivals(s.bdot)
    m = current.t >= 0
    err = current.current[m] - np.interp(current.t[m], s.current.t, s.clean_current)
    pick = (arrivals.times - s.clean_arrivals) * 1e6
    rows = {}
    for label, data in (
        ("processed", measurements(s)),
        ("raw", measurements(s, current=current, arrivals=arrivals)),
    ):
        problem = fit.make_problem(base, data, ("K_w", "lambda"), starts="prior", k_r="known")
        r = fit.fit(problem, progress=False, scan=fit.DEFAULT_SCAN)
        rows[label] = r.to_dict()
    return {
        "integrated_current_error_rms_A": float(np.sqrt(np.mean(err**2))),
        "integrated_current_error_max_A": float(np.max(np.abs(err))),
        "picked_minus_true_arrival_us (incl. 0.5 us channel jitter)": pick.tolist(),
        "fits": rows,
        "truth": {"K_w": 0.075, "lambda": 0.008},
    }


def save(out):
    path = Path(out["_path"])
    write_text(path, json.dumps({k: v for k, v in out.items() if k != "_path"}, indent=1) + "\n")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sections", default="sens,recover,refits,profile,cost,raw")
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--refits", type=int, default=16)
    ap.add_argument("--out", default="out/fit_study")
    ap.add_argument("--truths", default=",".join(ASIMOV_TRUTHS), help="asimov: truths")
    ap.add_argument("--ways", default=",".join(ASIMOV_WAYS), help="asimov: " + ", ".join(ASIMOV_WAYS))
    args = ap.parse_args(argv)
    enable_compilation_cache()
    path = Path(args.out) / "fit_study.json"
    out = json.loads(path.read_text()) if path.exists() else {}
    out["_path"] = str(path)
    base = load_scenario(example=4)
    for name in args.sections.split(","):
        t0 = time.perf_counter()
        log(f"section {name} ...")
        if name == "sens":
            out["sens"] = section_sens(base)
        elif name == "recover":
            section_recover(base, args.seeds, out)
        elif name == "valley":
            out["valley"] = section_valley(base)
        elif name == "asimov":
            out.setdefault("asimov", {}).update(section_asimov(base, args.truths.split(","), args.ways.split(",")))
            plot_asimov(out["asimov"], Path(args.out) / "fit_asimov.png")
        elif name == "refits":
            out["refits"] = section_refits(base, args.refits)
        elif name == "profile":
            out["profile"] = section_profile(base)
        elif name == "cost":
            out["cost"] = section_cost(base)
        elif name == "optax":
            out["optax"] = section_optax(base)
        elif name == "raw":
            out["raw"] = section_raw(base)
        else:
            raise SystemExit(f"unknown section {name!r}")
        out.setdefault("wall_s", {})[name] = time.perf_counter() - t0
        save(out)
        log(f"section {name} done in {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
