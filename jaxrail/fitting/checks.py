"""Checks of a fit's stated uncertainty: the loss profile along one parameter
(refitting the others) and refits of resampled noise."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import jax.numpy as jnp
import numpy as np

from jaxrail.fitting.least_squares import FitResult, fit, held_fit
from jaxrail.fitting.problem import Problem, predict_jit
from jaxrail.solve.results import ResultCode


def profile(problem: Problem, result: FitResult, name: str = "K_w", values=None, *, max_steps: int = 60) -> dict:
    """The loss profile along one parameter on a grid (for figures; the
    intervals are root-found, `jaxrail.fitting.intervals`): at each value [SI]
    the other parameters are refitted, warm-started from the neighbour.
    Returns values, the profile loss minus the optimum's, and the Laplace
    quadratic 1/2 ((phi - phi_hat)/se)^2 beside it (phi in the parameter's
    fit space)."""
    j = result.names.index(name)
    ref = problem.refs[j]
    se = float(np.sqrt(result.covariance[j, j]))
    if values is None:
        values = np.asarray(problem.values(jnp.asarray(result.phi)))[j] * np.exp(np.linspace(-2.5, 2.5, 11) * se)
    values = np.sort(np.asarray(values, dtype=float))
    ref_value = float(problem.reference[j])
    t_val = np.log(values / ref_value) if ref.log else (values - ref_value) / ref.scale
    loss, others = np.full(len(values), np.nan), np.zeros((len(values), len(result.phi)))
    order = np.argsort(np.abs(t_val - result.phi[j]))
    warm = {-1: result.phi, 1: result.phi}
    for k in order:
        side = 1 if t_val[k] >= result.phi[j] else -1
        phi, loss[k], *_ = held_fit(problem, warm[side], {name: float(t_val[k])}, max_steps=max_steps)
        warm[side], others[k] = phi, phi
    return {
        "name": name,
        "values": values.tolist(),
        "delta_loss": (loss - result.loss).tolist(),
        "laplace": (0.5 * ((t_val - result.phi[j]) / se) ** 2).tolist(),
        "others": {n: others[:, i].tolist() for i, n in enumerate(result.names) if n != name},
    }


def resampled_refits(
    problem: Problem,
    result: FitResult,
    n: int = 20,
    *,
    seed: int = 0,
    resample_starts: bool = True,
    max_steps: int = 60,
    scan: Sequence[float] | None = None,
) -> dict:
    """Check the Laplace standard errors by refits of resampled data.

    Each replicate draws new noise of the stated sizes around the prediction
    at the estimate; with resample_starts (and nuisance parameters in the
    problem) the replicate's true start and k_r are drawn from their priors
    too, which is what the posterior standard errors describe. `scan` as in `fit` (use the same
    as the fit being checked: the refits repeat its estimator). Returns per parameter the mean and
    standard deviation of (refit - truth) in fit space (phi) and their ratio to the
    Laplace standard error."""
    import tqdm

    rng = np.random.default_rng(seed)
    d = problem.data
    truth0 = np.asarray(result.phi, dtype=float)
    prior = np.asarray(problem.prior_weight) > 0
    errors = []
    for _ in tqdm.tqdm(range(n), desc="refits", leave=False):
        truth = truth0.copy()
        if resample_starts and prior.any():
            mean = np.asarray(problem.prior_mean)
            weight = np.where(prior, np.asarray(problem.prior_weight), 1.0)
            truth[prior] = mean[prior] + rng.standard_normal(prior.sum()) / weight[prior]
        pred = predict_jit(problem, jnp.asarray(truth))
        if int(pred.result) != ResultCode.MUZZLE or not np.all(np.isfinite(np.asarray(pred.current))):
            continue
        data = dataclasses.replace(
            d,
            current=pred.current + float(d.sigma_current) * rng.standard_normal(d.current.shape),
            arrivals=pred.arrivals + float(d.sigma_arrival) * rng.standard_normal(d.arrivals.shape),
        )
        r = fit(problem.with_data(data), truth0, max_steps=max_steps, progress=False, uncertainty="none", scan=scan)
        if r.converged:
            errors.append(r.phi - truth)
    errors = np.array(errors).reshape(-1, len(truth0))
    se = np.sqrt(np.diag(result.covariance))
    se_local = np.sqrt(np.diag(result.covariance_local))
    std = errors.std(axis=0, ddof=1) if len(errors) > 1 else np.full(len(se), np.nan)
    return {
        "n": int(len(errors)),
        "resample_starts": bool(resample_starts),
        "mean_error": dict(zip(result.names, errors.mean(axis=0).tolist())),
        "std_error": dict(zip(result.names, std.tolist())),
        "laplace_se": dict(zip(result.names, se.tolist())),
        "ratio": dict(zip(result.names, (std / se).tolist())),
        "laplace_se_local": dict(zip(result.names, se_local.tolist())),
        "ratio_local": dict(zip(result.names, (std / se_local).tolist())),
    }
