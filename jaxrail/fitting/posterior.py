"""Posterior sampling through the simulation: NUTS (blackjax) on the fit's own
log density (docs/fitting.md, "Posterior").

The log density is the negative loss of `jaxrail.fitting.problem` (the
Gaussian likelihood of every diagnostic and the Gaussian priors of the
nuisance parameters) inside the uniform priors' ranges (K_w, lambda:
log-uniform, so flat in phi), with gradients by reverse mode through
diffrax (RecursiveCheckpointAdjoint). A parameter with a bounded prior is
sampled in an unconstrained coordinate z, phi = lo + (hi - lo) sigmoid(z),
with the log-Jacobian of that map added, so that no chain meets a hard wall.

blackjax rather than numpyro: it takes a log density directly (the loss is
already one; numpyro would need the model rewritten as sample sites) and is
pure JAX, so the simulation, its gradient and the sampler compile together.

Start and mass matrix from the least-squares fit: the inverse mass matrix is
the Laplace covariance mapped to z (dense where finite; a unidentified
parameter gets unit variance in z), the chains start at the estimate plus a
draw from half that covariance; the step size is tuned per chain by dual
averaging (target acceptance 0.8) during `warmup` draws, which are then
discarded. Convergence diagnostics (R-hat, bulk and tail ESS) come from
arviz; divergences from blackjax's NUTS.
"""

from __future__ import annotations

import dataclasses
import warnings

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxrail.fitting.least_squares import FitResult
from jaxrail.fitting.problem import Problem, residuals

TARGET_ACCEPTANCE = 0.8


MAX_DOUBLINGS = 8  # at most 255 leapfrog steps per draw


def _arviz():
    with warnings.catch_warnings():  # arviz 0.2x announces its refactor on import
        warnings.simplefilter("ignore", FutureWarning)
        import arviz

    return arviz


@dataclasses.dataclass
class Posterior:
    """NUTS draws: values [SI] (chains, draws, parameters), per-draw
    divergences, acceptance and tree depth, the step sizes, wall time."""

    names: tuple[str, ...]
    values: np.ndarray
    diverging: np.ndarray
    acceptance: np.ndarray
    steps: np.ndarray
    step_size: np.ndarray
    warmup: int
    wall_time: float
    log_names: tuple[str, ...] = ()  # parameters whose intervals are computed from log values

    def inference_data(self):
        az = _arviz()
        post = {n: self.values[:, :, k] for k, n in enumerate(self.names)}
        stats = {"diverging": self.diverging, "acceptance_rate": self.acceptance, "n_steps": self.steps}
        return az.from_dict(posterior=post, sample_stats=stats)

    def summary(self) -> dict:
        """The `posterior` object of `jaxrail fit --json`."""
        az = _arviz()
        idata = self.inference_data()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # ESS of very few draws
            rhat = az.rhat(idata)
            bulk = az.ess(idata, method="bulk")
            tail = az.ess(idata, method="tail")
        flat = self.values.reshape(-1, len(self.names))
        iv = {}
        for k, n in enumerate(self.names):
            lo, hi = np.quantile(flat[:, k], [0.025, 0.975])
            iv[n] = [float(lo), float(hi)]
        return {
            "draws": int(self.values.shape[1]),
            "chains": int(self.values.shape[0]),
            "warmup": int(self.warmup),
            "rhat": {n: float(rhat[n]) for n in self.names},
            "ess_bulk": {n: float(bulk[n]) for n in self.names},
            "ess_tail": {n: float(tail[n]) for n in self.names},
            "divergences": int(self.diverging.sum()),
            "intervals_95": iv,
            "median": {n: float(np.median(flat[:, k])) for k, n in enumerate(self.names)},
            "mean_leapfrog_steps": float(self.steps.mean()),
            "step_size": [float(s) for s in self.step_size],
            "wall_time": self.wall_time,
            "interval_method": "equal-tailed 2.5% and 97.5% quantiles of the draws",
        }

    def to_netcdf(self, path) -> str:
        """Write the draws as arviz InferenceData (netCDF), atomically."""
        import os
        from pathlib import Path

        path = Path(path)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        try:
            self.inference_data().to_netcdf(str(tmp))
            os.replace(tmp, path)
        finally:
            if tmp.exists():
                tmp.unlink()
        return str(path)


class _Transform(eqx.Module):
    """phi <-> z for each parameter: bounded ones through a scaled sigmoid."""

    lower: jax.Array
    upper: jax.Array
    bounded: jax.Array

    def phi(self, z):
        width = jnp.where(self.bounded, self.upper - self.lower, 1.0)
        low = jnp.where(self.bounded, self.lower, 0.0)
        return jnp.where(self.bounded, low + width * jax.nn.sigmoid(z), z)

    def z(self, phi):
        width = jnp.where(self.bounded, self.upper - self.lower, 1.0)
        low = jnp.where(self.bounded, self.lower, 0.0)
        u = jnp.clip((phi - low) / width, 1e-12, 1 - 1e-12)
        return jnp.where(self.bounded, jnp.log(u) - jnp.log1p(-u), phi)

    def log_jacobian(self, z):
        width = jnp.where(self.bounded, self.upper - self.lower, 1.0)
        term = jnp.log(width) + jax.nn.log_sigmoid(z) + jax.nn.log_sigmoid(-z)
        return jnp.sum(jnp.where(self.bounded, term, 0.0))

    def dphi_dz(self, z):
        width = jnp.where(self.bounded, self.upper - self.lower, 1.0)
        s = jax.nn.sigmoid(z)
        return jnp.where(self.bounded, width * s * (1 - s), 1.0)


def log_density(problem: Problem, transform: _Transform):
    """z -> log posterior density in z (up to a constant)."""

    def f(z):
        phi = transform.phi(z)
        r = residuals(phi, problem, diffrax.RecursiveCheckpointAdjoint())
        return -0.5 * jnp.sum(r**2) + transform.log_jacobian(z)

    return f


def _mass_matrix(result: FitResult, transform: _Transform, z_hat) -> np.ndarray:
    cov = np.asarray(result.covariance, dtype=float)
    d = np.asarray(transform.dphi_dz(z_hat))
    p = len(d)
    good = np.isfinite(np.diag(cov)) & (np.diag(cov) > 0)
    good &= np.all(np.isfinite(cov), axis=1)
    out = np.eye(p)
    if good.any():
        sub = cov[np.ix_(good, good)] / np.outer(d[good], d[good])
        out[np.ix_(good, good)] = sub
    out = 0.5 * (out + out.T)
    w, v = np.linalg.eigh(out)
    w = np.maximum(w, 1e-12 * max(w.max(), 1e-300))
    return (v * w) @ v.T


def nuts(
    logdensity,
    z_hat,
    inv_mass,
    *,
    draws: int,
    chains: int,
    warmup: int,
    seed: int = 0,
    max_doublings: int = MAX_DOUBLINGS,
    progress: bool = False,
) -> dict:
    """NUTS (blackjax) on `logdensity` (z -> float, differentiable by JAX):
    `chains` chains vmapped, started at z_hat plus a draw from half of
    `inv_mass` (the inverse mass matrix, dense), step size tuned per chain by
    dual averaging over `warmup` draws (discarded). Returns z (chains, draws,
    p), diverging, acceptance, n_steps (chains, draws) and step_size (chains,)."""
    import blackjax
    import tqdm

    kernel = blackjax.mcmc.nuts.build_kernel()
    da_init, da_update, da_final = blackjax.adaptation.step_size.dual_averaging_adaptation(TARGET_ACCEPTANCE)
    inv_mass_j = jnp.asarray(inv_mass)

    def one(key, state, step):
        return kernel(key, state, logdensity, step, inv_mass_j, max_num_doublings=max_doublings)

    step_all = jax.jit(jax.vmap(one))
    init_all = jax.jit(jax.vmap(lambda q: blackjax.mcmc.nuts.init(q, logdensity)))
    rng = np.random.default_rng(seed)
    chol = np.linalg.cholesky(np.asarray(inv_mass))
    z0 = np.asarray(z_hat) + 0.5 * rng.standard_normal((chains, len(z_hat))) @ chol.T
    states = init_all(jnp.asarray(z0))
    key = jax.random.PRNGKey(seed)
    da = jax.vmap(da_init)(jnp.ones(chains))
    step = jnp.ones(chains)
    zs, div, acc, nsteps = [], [], [], []
    for n in tqdm.tqdm(range(warmup + draws), desc="NUTS", unit="draw", leave=False, disable=not progress):
        key, sub = jax.random.split(key)
        states, info = step_all(jax.random.split(sub, chains), states, step)
        if n < warmup:
            da = jax.vmap(da_update)(da, info.acceptance_rate)
            step = jnp.exp(da.log_step_size) if n < warmup - 1 else jax.vmap(da_final)(da)
            continue
        zs.append(np.asarray(states.position))
        div.append(np.asarray(info.is_divergent))
        acc.append(np.asarray(info.acceptance_rate))
        nsteps.append(np.asarray(info.num_integration_steps))
    return {
        "z": np.stack(zs, axis=1),
        "diverging": np.stack(div, axis=1),
        "acceptance": np.stack(acc, axis=1),
        "n_steps": np.stack(nsteps, axis=1),
        "step_size": np.asarray(step),
    }


def sample(
    problem: Problem,
    result: FitResult,
    *,
    draws: int,
    chains: int = 4,
    warmup: int | None = None,
    seed: int = 0,
    max_doublings: int = MAX_DOUBLINGS,
    progress: bool = False,
) -> Posterior:
    """NUTS draws of the posterior of `problem`, started from the fit `result`
    (see the module docstring). warmup: step-size tuning draws per chain
    (default draws // 2, at least 10), discarded."""
    import time

    t0 = time.perf_counter()
    warmup = max(draws // 2, 10) if warmup is None else int(warmup)
    lower, upper = np.asarray(problem.lower), np.asarray(problem.upper)
    bounded = np.isfinite(lower) & np.isfinite(upper)
    transform = _Transform(jnp.asarray(lower), jnp.asarray(upper), jnp.asarray(bounded))
    phi_hat = np.clip(result.phi, np.where(bounded, lower, -np.inf), np.where(bounded, upper, np.inf))
    z_hat = np.asarray(transform.z(jnp.asarray(phi_hat)))
    inv_mass = _mass_matrix(result, transform, jnp.asarray(z_hat))
    out = nuts(
        log_density(problem, transform),
        z_hat,
        inv_mass,
        draws=draws,
        chains=chains,
        warmup=warmup,
        seed=seed,
        max_doublings=max_doublings,
        progress=progress,
    )
    phi = np.asarray(transform.phi(jnp.asarray(out["z"])))
    values = np.asarray(problem.values(jnp.asarray(phi)))
    return Posterior(
        names=problem.names,
        values=values,
        diverging=out["diverging"],
        acceptance=out["acceptance"],
        steps=out["n_steps"],
        step_size=out["step_size"],
        warmup=warmup,
        wall_time=time.perf_counter() - t0,
        log_names=tuple(r.name for r in problem.refs if r.log),
    )
