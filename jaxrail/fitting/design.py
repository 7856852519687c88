"""Experiment design: which diagnostics pin K_w and lambda (docs/fitting.md,
"Experiment design").

For a scenario, the expected Fisher information of each set of diagnostics
about phi = (ln K_w, ln lambda, and the nuisance start x0, theta0 in prior
sigmas; k_r too with `k_r="prior"`), averaged over `n_draws` draws of the
start from its prior (N(scenario's start, 0.1 mm / 0.1 deg)):

    F_d = J_d^T J_d + the nuisance priors' precision   (draw d of the start)
    expected sd = median over the draws of sqrt(diag(F_d^-1))
                  (each F_d inverted by its eigendecomposition)

and beside it (`sd_of_mean_fisher`) the sd of the averaged information,
sqrt(diag((mean_d F_d)^-1)). The two differ by far here: the K_w-lambda-start
degeneracy points another way for each start, so the average of the F_d is
well conditioned where no single F_d is; but a shot has one start, and its
data carry only that start's F_d, so the median of the per-draw sd is the
expected uncertainty of one shot and the averaged-Fisher one a lower bound
(Jensen).

J is the Jacobian of the whitened predictions (current samples every `dt`
over the launch, arrival times at `positions`, both corners' front wear at
the muzzle, M7, and the muzzle velocity, M6) at the scenario's parameters
with each drawn start. How it is taken matters: the predictions are
piecewise smooth, with kinks where the contacts' opening and closing
sequence changes (M4), so a local derivative can swing far from the trend
over a standard error. jacobian="secant" (default) takes central
differences over +-`steps` (0.1 in ln K_w and ln lambda, 0.5 prior sigma of
the start): the response over the scale the data can resolve;
jacobian="local" takes forward-mode autodiff at the point.

The expected 95% interval of a log parameter is exp(+-1.96 sd), a width
factor exp(3.92 sd) between its ends. Which probes matter: for each probe,
the median over the draws of how much sd(ln K_w) and sd(ln lambda) grow
with that probe left out (current, arrivals and wear), and the per-probe
Fisher information about each alone, averaged over the draws. With
k_r="prior", each set also gives how far a k_r held wrong by one unit of
ln k_r moves the other estimates (linearised: -F_oo^-1 F_o,kr).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxrail.fitting.measurement import WEAR_CORNERS, Measurements
from jaxrail.fitting.problem import DEFAULT_START_SIGMA, _predict, make_problem, predict_jit

DIAGNOSTICS = ("current", "arrivals", "wear", "muzzle_velocity")


DEFAULT_SETS = (
    ("current", "arrivals"),
    ("current", "arrivals", "muzzle_velocity"),
    ("wear",),
    ("current", "arrivals", "wear"),
    ("current", "arrivals", "wear", "muzzle_velocity"),
)


SECANT_STEPS = {"K_w": 0.1, "lambda": 0.1, "x0": 0.5, "theta0": 0.5, "k_r": 0.1}  # [phi]


def _whitened(problem, phi, sigmas, forward: bool = False):
    # forward: inside jax.jacfwd, through diffrax.ForwardMode (its default adjoint has a custom_vjp)
    pred = _predict(problem, phi, diffrax.ForwardMode()) if forward else predict_jit(problem, phi)
    s_i, s_t, s_w, s_v = sigmas
    return {
        "current": pred.current / s_i,
        "arrivals": pred.arrivals / s_t,
        "wear": pred.wear / s_w,
        "muzzle_velocity": jnp.atleast_1d(pred.muzzle_velocity) / s_v,
    }


def _jacobians(problem, phi, sigmas, method: str) -> dict:
    if method == "local":
        jac = eqx.filter_jit(jax.jacfwd(lambda q, pr: _whitened(pr, q, sigmas, True)))(jnp.asarray(phi), problem)
        return {k: np.asarray(v) for k, v in jac.items()}
    cols = {k: [] for k in DIAGNOSTICS}
    for k, name in enumerate(problem.names):
        h = SECANT_STEPS.get(name, 0.1)
        e = np.zeros(len(phi))
        e[k] = h
        up = _whitened(problem, jnp.asarray(phi + e), sigmas)
        down = _whitened(problem, jnp.asarray(phi - e), sigmas)
        for d in DIAGNOSTICS:
            cols[d].append((np.asarray(up[d]) - np.asarray(down[d])) / (2 * h))
    return {d: np.stack(c, axis=1) for d, c in cols.items()}


def _sd(F: np.ndarray) -> np.ndarray:
    w, v = np.linalg.eigh(0.5 * (F + F.T))
    inv = np.where(w > 1e-12 * max(w.max(), 1e-300), 1.0 / np.where(w > 0, w, 1.0), np.inf)
    var = np.where(v**2 > 0, v**2 * np.where(np.isinf(inv), 1.0, inv), 0.0)
    var = np.where((v**2 > 1e-16) & np.isinf(inv)[None, :], np.inf, var).sum(axis=1)
    return np.sqrt(var)


def design(
    scenario,
    *,
    sets: Sequence[Sequence[str]] = DEFAULT_SETS,
    positions: Sequence[float] | None = None,
    wear_sigma: float = 10e-6,
    current_noise: float = 2e3,
    arrival_noise: float = 0.5e-6,
    velocity_sigma: float = 5.0,
    dt: float = 1e-6,
    n_draws: int = 8,
    seed: int = 0,
    jacobian: str = "secant",
    start_sigma: tuple[float, float] = DEFAULT_START_SIGMA,
    k_r: str = "known",
    progress: bool = False,
) -> dict:
    """Expected sd and 95% width of each fitted parameter per diagnostics set,
    and each probe's share of the information (see the module docstring)."""
    import tqdm

    for s in sets:
        for d in s:
            if d not in DIAGNOSTICS:
                raise ValueError(f"unknown diagnostic {d!r} (expected {', '.join(DIAGNOSTICS)})")
    if jacobian not in ("secant", "local"):
        raise ValueError(f"jacobian must be 'secant' or 'local', got {jacobian!r}")
    L_b = float(scenario.params.launcher.L_b)
    pos = np.arange(1, 13) * L_b / 12 if positions is None else np.sort(np.asarray(positions, dtype=float))
    if pos[0] <= 0 or pos[-1] > L_b * (1 + 1e-12):
        raise ValueError(f"probe positions must lie in (0, L_b = {L_b:g} m]")
    # the nominal launch fixes the current's sample times
    nominal = Measurements(
        t_current=jnp.linspace(0.0, 1e-3, 16),
        current=jnp.zeros(16),
        positions=jnp.asarray(pos),
        arrivals=jnp.linspace(1e-4, 1e-3, len(pos)),
        sigma_current=jnp.asarray(current_noise),
        sigma_arrival=jnp.asarray(arrival_noise),
    )
    probe = make_problem(scenario, nominal, starts="prior", start_sigma=start_sigma, k_r=k_r)
    t_exit = float(predict_jit(probe, jnp.zeros(len(probe.refs))).exit_time)
    t = np.arange(0.0, 0.98 * t_exit, dt)
    data = Measurements(
        t_current=jnp.asarray(t),
        current=jnp.zeros(len(t)),
        positions=jnp.asarray(pos),
        arrivals=jnp.full(len(pos), t_exit),
        sigma_current=jnp.asarray(current_noise),
        sigma_arrival=jnp.asarray(arrival_noise),
        wear=jnp.zeros(2),
        sigma_wear=jnp.full(2, wear_sigma),
        wear_index=(0, 1),
    )
    problem = make_problem(scenario, data, starts="prior", start_sigma=start_sigma, k_r=k_r)
    names = problem.names
    p = len(names)
    prior_precision = np.diag(np.asarray(problem.prior_weight) ** 2)
    rng = np.random.default_rng(seed)
    sigmas = (current_noise, arrival_noise, wear_sigma, velocity_sigma)
    jacs = []
    nuis = [names.index(n) for n in ("x0", "theta0")]
    for _ in tqdm.tqdm(range(n_draws), desc="design", leave=False, disable=not progress):
        phi = np.zeros(p)
        phi[nuis] = rng.standard_normal(2)  # the start from its prior, in prior sigmas
        jacs.append(_jacobians(problem, phi, sigmas, jacobian))

    def info(J, ds, drop_probe=None):
        F = np.array(prior_precision)
        for d in ds:
            Jd = J[d]
            if d == "arrivals" and drop_probe is not None:
                Jd = np.delete(Jd, drop_probe, axis=0)
            F += Jd.T @ Jd
        return F

    def sd_per_draw(ds, drop_probe=None):
        """Median over the draws of each draw's own expected sd, and the sd of the averaged Fisher."""
        sds = np.array([_sd(info(J, ds, drop_probe)) for J in jacs])
        mean_f = np.mean([info(J, ds, drop_probe) for J in jacs], axis=0)
        return np.median(sds, axis=0), _sd(mean_f), sds

    rows = []
    for ds in sets:
        sd, sd_mean, sds = sd_per_draw(ds)
        row = {
            "diagnostics": list(ds),
            "sd": dict(zip(names, sd.tolist())),
            "width_95": {n: _width(problem.refs[k].log, sd[k]) for k, n in enumerate(names)},
            "sd_range": {n: [float(sds[:, k].min()), float(sds[:, k].max())] for k, n in enumerate(names)},
            "sd_of_mean_fisher": dict(zip(names, sd_mean.tolist())),
        }
        if "k_r" in names:
            # a k_r held wrong by d(ln k_r) moves the others' estimates by -F_oo^-1 F_o,kr d(ln k_r)
            # (linearised, the median over the draws; the priors are diagonal: F_o,kr is data only)
            j = names.index("k_r")
            o = [k for k in range(p) if k != j]
            shifts = [-np.linalg.solve(F[np.ix_(o, o)], F[o, j]) for F in (info(J, ds) for J in jacs)]
            row["shift_per_ln_k_r"] = {names[k]: float(v) for k, v in zip(o, np.median(shifts, axis=0))}
        rows.append(row)
    probes = []
    base = ["current", "arrivals", "wear"]
    full = sd_per_draw(base)[2]
    for m, q in enumerate(pos):
        sds = sd_per_draw(base, drop_probe=m)[2]
        grow = np.median(sds / full, axis=0) - 1
        fi = np.mean([J["arrivals"][m] ** 2 for J in jacs], axis=0)
        probes.append(
            {
                "position": float(q),
                "sd_without": {n: float(np.median(sds[:, names.index(n)])) for n in ("K_w", "lambda")},
                "sd_increase_without": {n: float(grow[names.index(n)]) for n in ("K_w", "lambda")},
                "fisher": {n: float(fi[names.index(n)]) for n in ("K_w", "lambda")},
            }
        )
    return {
        "scenario": scenario.name,
        "parameters": list(names),
        "jacobian": jacobian,
        "secant_steps": {n: SECANT_STEPS.get(n, 0.1) for n in names} if jacobian == "secant" else None,
        "n_draws": n_draws,
        "noise": {
            "current_A": current_noise,
            "arrival_s": arrival_noise,
            "wear_m": wear_sigma,
            "muzzle_velocity_m_s": velocity_sigma,
        },
        "positions": pos.tolist(),
        "n_current": int(len(t)),
        "wear_corners": list(WEAR_CORNERS),
        "sets": rows,
        "probes": {"diagnostics": base, "rows": probes},
    }


def _width(log: bool, sd: float) -> float:
    """The expected 95% interval's width: a factor hi/lo for a log parameter, hi - lo (phi units) else."""
    if not math.isfinite(sd):
        return math.inf
    if log:
        return math.exp(2 * 1.96 * sd) if 2 * 1.96 * sd < 700 else math.inf  # beyond float64: inf (JSON null)
    return 2 * 1.96 * sd
