"""Calibration of the fit's profile-likelihood intervals, measured: many
replicates with truths drawn at random, fitted in one vmapped batch, and a
binomial bound on how often the intervals hold the truth (docs/fitting.md,
"Calibration").

The interval of parameter j at level L is {phi_j : 2 (profile(phi_j) -
optimum) <= chi^2_1(L)} (`jaxrail.fitting.intervals`), so it holds the
truth exactly when the likelihood-ratio statistic at the truth,
W_j = 2 (profile(truth_j) - optimum), is below that quantile. Each
replicate needs a fit of both parameters, per parameter the profile at
its truth (a fit of the other with it held there, from the estimate and from
the truth, the lower kept: a profile is a minimum, and one warm start can
stop in another local minimum, which overstates W), and a refit of both from
the lowest of these points (the optimum, as `fit_with_intervals` restarts
from a lower profile point), batched with jax.vmap. No verdict rests on
one optimiser path, only on the count over all replicates.

Set-up: No.04 on a 0.3 m barrel, current every 2 us (2 kA), 3 probes, the
last at the muzzle (0.5 us), both corners' wear (2 um), the start known;
truths K_w log-uniform in [0.01, 0.1], lambda uniform in [0.006, 0.02]
(the issue's distributions, inside the priors). The data are the model's own
prediction plus noise: this tests the statistics of the intervals, not the
model (docs/fitting.md's benchmark uses an independent implementation).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from scipy.stats import binom, chi2

from jaxrail import fitting as fit
from jaxrail.fitting.intervals import LOWER_TOL
from jaxrail.fitting.least_squares import LM_TOL, _least_squares, _solver
from jaxrail.scenario.config import load_scenario

N_REPLICATES = 40


def test_profile_intervals_hold_the_truth_at_their_level():
    # a step budget for this short launch (a few hundred steps): vmapped, the dense solution's buffer
    # is max_steps long per replicate and tangent, 10 GB at the default 16384
    sc = load_scenario(example=4, overrides=["launcher.L_b=0.3", "solver.max_steps=2048"])
    rng = np.random.default_rng(20260)
    truths = np.column_stack(
        [np.exp(rng.uniform(np.log(0.01), np.log(0.1), N_REPLICATES)), rng.uniform(0.006, 0.02, N_REPLICATES)]
    )
    t = jnp.arange(0.0, 0.9e-3, 2e-6)
    pos = jnp.array([0.1, 0.2, 0.3])
    template = fit.Measurements(
        t_current=t,
        current=jnp.zeros(t.shape),
        positions=pos,
        arrivals=jnp.array([4e-4, 6e-4, 7e-4]),
        sigma_current=jnp.asarray(2e3),
        sigma_arrival=jnp.asarray(0.5e-6),
        wear=jnp.zeros(2),
        sigma_wear=jnp.full(2, 2e-6),
        wear_index=(0, 1),
    )
    problem = fit.make_problem(sc, template, starts="known", current_window=10.0)
    phi_true = np.asarray(problem.phi(jnp.asarray(truths)))

    @jax.jit
    @jax.vmap
    def clean(phi):
        pred = fit.predict_jit(problem, phi)
        return pred.current, pred.arrivals, pred.wear, pred.exit_time

    i0, a0, w0, exit_time = (np.asarray(v) for v in clean(jnp.asarray(phi_true)))
    assert np.all(exit_time > t[-1]) and np.all(np.isfinite(i0))  # every sample inside every launch
    current = i0 + 2e3 * rng.standard_normal(i0.shape)
    arrivals = a0 + 0.5e-6 * rng.standard_normal(a0.shape)
    wear = w0 + 2e-6 * rng.standard_normal(w0.shape)
    solver = _solver(LM_TOL, LM_TOL)  # the fit's own termination

    @jax.jit
    @jax.vmap
    def fitted(cur, arr, wr, held, value, phi0):
        pr = problem.with_data(dataclasses.replace(problem.data, current=cur, arrivals=arr, wear=wr))
        phi, result, _, loss = _least_squares(pr, phi0, held, value, solver, 60)
        return phi, loss, result._value

    def batch(held, value, phi0):
        n = N_REPLICATES
        held = jnp.broadcast_to(jnp.asarray(held), (n, 2))
        return fitted(jnp.asarray(current), jnp.asarray(arrivals), jnp.asarray(wear), held, value, phi0)

    ok = 0  # optimistix's "successful"
    phi_hat, loss_hat, res = batch([False, False], jnp.zeros((N_REPLICATES, 2)), jnp.asarray(phi_true) * 0.0)
    assert np.mean(np.asarray(res) == ok) > 0.9
    points, profiles = [(phi_hat, loss_hat)], {}
    for j, name in enumerate(("K_w", "lambda")):
        held = [k == j for k in range(2)]
        # the profile at the truth is a minimum over the other parameter: refit from the fit's estimate
        # and from the truth, keep the lower (one warm start can stop in another local minimum)
        runs = [batch(held, jnp.asarray(phi_true) * jnp.asarray(held), jnp.asarray(p0)) for p0 in (phi_hat, phi_true)]
        phi_r, loss_r, res_r = (np.stack([np.asarray(r[k]) for r in runs]) for k in range(3))
        pick = np.argmin(np.where(res_r == ok, loss_r, np.inf), axis=0)
        phi_t, loss_t, res_t = (a[pick, np.arange(N_REPLICATES)] for a in (phi_r, loss_r, res_r))
        profiles[name] = loss_t, res_t == ok
        points.append((phi_t, loss_t))
    # the optimum: a profile point below the fit's loss is in a better minimum, from which the intervals
    # refit (`fit_with_intervals`); so here too, all parameters from the lowest point found
    losses = np.stack([np.asarray(loss) for _, loss in points])
    lowest = np.argmin(losses, axis=0)
    start = np.stack([np.asarray(phi) for phi, _ in points])[lowest, np.arange(N_REPLICATES)]
    _, loss_refit, _ = batch([False, False], jnp.zeros((N_REPLICATES, 2)), jnp.asarray(start))
    optimum = np.minimum(np.asarray(loss_refit), losses.min(axis=0))
    lower = int(np.sum(losses[1:].min(axis=0) < np.asarray(loss_hat) - LOWER_TOL))
    counts = {"fits below a profile point": lower}
    for name, (loss_t, converged) in profiles.items():
        W = 2 * (loss_t - optimum)
        good = (np.asarray(res) == ok) & converged
        n = int(good.sum())
        counts[name] = {lv: int(np.sum(W[good] <= chi2.ppf(lv, 1))) for lv in (0.68, 0.95)} | {"n": n}
        # a binomial bound that fails with probability < 0.2% per check for calibrated intervals
        assert counts[name][0.95] >= binom.ppf(0.001, n, 0.95), (name, n, counts)
        assert binom.ppf(0.001, n, 0.68) <= counts[name][0.68] <= binom.ppf(0.999, n, 0.68), (name, n, counts)
    print(f"calibration counts (pytest -s), per parameter of its converged replicates: {counts}")
