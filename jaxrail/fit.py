"""Fitting model parameters to diagnostics: Rogowski current and B-dot arrival
times (MODEL.md M1-M9 as the measurement model).

The measurement model, in the measurements' own terms:

- the launcher current i(t) = sum of the module currents (M2), saved at the
  current file's sample times (`diffrax.SaveAt(ts=...)`);
- the arrival time t*(p) at each probe position p: the time at which the mass
  centre's axial position y reaches p (y(t*) = p, M1), found on the dense
  solution by Newton's method and differentiated by the implicit-function
  theorem, dt*/dtheta = -(dy/dtheta)/v_y at fixed t (not positions
  interpolated from times).

The loss is half the sum of squared whitened residuals (a negative
log-likelihood for independent Gaussian noise of the stated sizes, plus a
Gaussian prior on any nuisance parameter):

    loss = 1/2 [ sum_j ((i(t_j) - I_j) / sigma_I)^2
               + sum_m ((t*(p_m) - T_m) / sigma_t)^2
               + sum_k ((theta_k - mu_k) / s_k)^2 ]   (prior terms only)

Parameters are fitted in log space (theta = log(value / reference)) when they
are positive, in scaled linear space (theta = (value - reference) / scale)
when they can be any sign (the lateral start x0, theta0). Levenberg-Marquardt
(optimistix) with a forward-mode Jacobian (diffrax.ForwardMode) minimises it,
after a scan along K_w (the loss is nearly flat and rough along a K_w-lambda
valley); standard errors and correlations come from the Gauss-Newton (Laplace)
approximation at the optimum with a secant Jacobian over +-1 standard error,
and K_w's profile-likelihood intervals from the scan. See docs/fitting.md for
the identifiability study behind these defaults (the lateral start and the
rear contact stiffness k_r as nuisance parameters with priors, the scan, the
secant Jacobian).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Float

from jaxrail.cli import InputError
from jaxrail.params import DEG, Params, Start
from jaxrail.simulate import ResultCode, result_code, solve_launch
from jaxrail.state import index

N_BRACKET = 1024  # grid intervals over the launch that bracket each arrival
N_NEWTON = 8  # Newton steps on the dense solution for each arrival

DEFAULT_PARAMS = ("K_w", "lambda")
NUISANCE_STARTS = ("x0", "theta0")
DEFAULT_START_SIGMA = (0.1e-3, 0.1 * DEG)  # prior sigma of (x0 [m], theta0 [rad])
NUISANCE_KR = "contact.k_r"  # rear contact stiffness (M4): M9 says 1e6 N/m, jaxrail's default is 2e6
# log-normal prior of k_r: median [N/m] and sigma of ln k_r. The median is
# MODEL.md M9's 1e6 (the specification, and the k_r of data made from it); the
# sigma (ln 2 / 2 = 0.347) puts jaxrail's simulator default 2e6, the reference
# arm's geometric value (docs/model_notes.md), 2 sigma away
DEFAULT_KR_PRIOR = (1e6, 0.5 * math.log(2.0))
FIT_RTOL, FIT_ATOL = 1e-7, 1e-9  # solver tolerances of the fit (arrivals to ~1 ns, current to ~0.05 A)
CURRENT_WINDOW = 0.98  # current samples up to this fraction of the last measured arrival
DEFAULT_SCAN = tuple(np.linspace(-2.0, 2.0, 7))  # log offsets of K_w for the scan: x0.14 .. x7.4
PROFILE_LEVELS = {"68": 0.5, "95": 1.92}  # loss rise of a 1-parameter likelihood interval


class FitError(InputError):
    """A fit that cannot be set up (unknown parameter, data outside the launch)."""


# --------------------------------------------------------------------------
# Parameters by name
# --------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ParamRef:
    """One fitted parameter: its config section and key, the attribute of the
    Params (or Start) module that holds it, and how it is fitted.

    log: theta = log(value / reference); else theta = (value - reference) / scale.
    scale: SI units of one theta unit for a linear parameter (1 for log ones).
    """

    name: str
    section: str
    key: str
    field: str
    log: bool
    scale: float = 1.0

    @property
    def qualified(self) -> str:
        return f"{self.section}.{self.key}"


_FIELD = {("friction", "lambda"): "lam"}  # TOML key -> Params attribute (as config.py)
_NOT_FITTABLE = {("circuit", "t_trigger"): "trigger times are jump times of the solver, not fittable"}
_LINEAR_SCALE = {"m": 1e-4, "rad": 0.1 * DEG, "m/s": 1.0, "rad/s": 1.0}


def resolve_param(name: str, config: dict) -> ParamRef:
    """A ParamRef from `section.key` or a bare key that names one key of the
    schema (`K_w`, `lambda`, `x0`); `config` is a Scenario's resolved config.
    Raises FitError naming the parameter."""
    from jaxrail.config import SCHEMA

    name = name.strip()
    if "." in name:
        section, key = name.split(".", 1)
        if section not in SCHEMA or section == "solver" or key not in SCHEMA[section]:
            raise FitError(f"unknown parameter {name!r} (give section.key or a bare key such as K_w, lambda)")
    else:
        hits = [s for s, keys in SCHEMA.items() if s != "solver" and name in keys]
        if not hits:
            raise FitError(f"unknown parameter {name!r} (give section.key or a bare key such as K_w, lambda)")
        if len(hits) > 1:
            raise FitError(f"parameter {name!r} is ambiguous: say {' or '.join(f'{s}.{name}' for s in hits)}")
        section, key = hits[0], name
    unit, rule = SCHEMA[section][key]
    if (section, key) in _NOT_FITTABLE:
        raise FitError(f"{section}.{key}: {_NOT_FITTABLE[section, key]}")
    if rule in ("bool", "int_pos") or isinstance(rule, tuple):
        raise FitError(f"{section}.{key} is a switch, not a number; it cannot be fitted")
    if section == "wear" and key in ("K_w", "H") and not config["wear"]["enabled"]:
        raise FitError(f"{section}.{key} has no effect with wear.enabled = false; enable wear to fit it")
    value = config[section][key]
    if isinstance(value, list):
        if len(set(value)) != 1:
            raise FitError(f"{section}.{key} differs between modules; only a value shared by all can be fitted")
        value = value[0]
    if rule == "real":
        scale = _LINEAR_SCALE.get(unit, max(abs(value), 1.0))
        return ParamRef(key, section, key, _FIELD.get((section, key), key), log=False, scale=scale)
    if not value > 0:
        raise FitError(f"{section}.{key} is {value:g}; a parameter fitted in log space needs a positive start value")
    return ParamRef(key, section, key, _FIELD.get((section, key), key), log=True)


def _get(params: Params, start: Start, ref: ParamRef):
    module = start if ref.section == "start" else getattr(params, ref.section)
    return getattr(module, ref.field)


def with_values(params: Params, start: Start, refs: Sequence[ParamRef], values) -> tuple[Params, Start]:
    """(params, start) with the parameters `refs` set to `values` [SI]; a
    per-module circuit value is set on every module."""
    if not refs:
        return params, start
    olds = [_get(params, start, r) for r in refs]
    news = [jnp.broadcast_to(jnp.asarray(v, dtype=jnp.float64), jnp.shape(o)) for v, o in zip(values, olds)]
    return eqx.tree_at(lambda ps: [_get(ps[0], ps[1], r) for r in refs], (params, start), news)


def current_values(params: Params, start: Start, refs: Sequence[ParamRef]) -> np.ndarray:
    """The present values [SI] of the parameters `refs` (first module's for circuit keys)."""
    return np.array([float(jnp.ravel(_get(params, start, r))[0]) for r in refs])


# --------------------------------------------------------------------------
# The measurement model
# --------------------------------------------------------------------------


class Prediction(eqx.Module):
    """The model's diagnostics: current [A] at the sample times (inf past the
    muzzle), arrival time [s] at each probe, exit time [s], a ResultCode."""

    current: Float[Array, " n"]
    arrivals: Float[Array, " m"]
    exit_time: Float[Array, ""]
    result: Array


def arrival_times(sol: diffrax.Solution, positions: Float[Array, " m"], n_modules: int, exit_time) -> Array:
    """Times [s] at which the mass centre reaches each position [m] (y(t*) = p).

    Found on the dense solution: a grid over [0, exit_time] brackets each
    crossing (y never decreases, M5), then Newton steps refine it; its
    gradient is the implicit-function one, dt*/dtheta = -(dy/dtheta)(t*)/v_y(t*).
    """
    iy, ivy = index(n_modules, "y"), index(n_modules, "v_y")
    t_end = jax.lax.stop_gradient(exit_time)
    tgrid = jnp.linspace(0.0, t_end, N_BRACKET + 1)
    ygrid = jax.lax.stop_gradient(jax.vmap(lambda t: sol.evaluate(t)[iy])(tgrid))

    def one(pos):
        j = jnp.clip(jnp.searchsorted(ygrid, pos), 1, N_BRACKET)
        ta, tb, ya, yb = tgrid[j - 1], tgrid[j], ygrid[j - 1], ygrid[j]
        t = ta + (pos - ya) * (tb - ta) / jnp.where(yb > ya, yb - ya, 1.0)

        def newton(_, t):
            z = sol.evaluate(t)
            return jnp.clip(t - (z[iy] - pos) / jnp.maximum(z[ivy], 1e-9), ta, tb)

        t = jax.lax.stop_gradient(jax.lax.fori_loop(0, N_NEWTON, newton, jnp.clip(t, ta, tb)))
        z = sol.evaluate(t)
        # value t (y(t) = pos to round-off); derivative -(dy/dtheta)/v_y
        return t - (z[iy] - pos) / jax.lax.stop_gradient(jnp.maximum(z[ivy], 1e-9))

    return jax.vmap(one)(positions)


def predict(
    params: Params,
    start: Start,
    t_current: Float[Array, " n"],
    positions: Float[Array, " m"],
    *,
    solver: diffrax.AbstractSolver = diffrax.Tsit5(),
    rtol: float = FIT_RTOL,
    atol: float = FIT_ATOL,
    t_max: float = 10e-3,
    max_steps: int = 16384,
    adjoint: diffrax.AbstractAdjoint = diffrax.RecursiveCheckpointAdjoint(),
) -> Prediction:
    """The diagnostics of one launch: current at `t_current` [s] (sorted, in
    [0, t_max]) and arrival times at `positions` [m] (in (0, L_b]).

    adjoint: diffrax.RecursiveCheckpointAdjoint for reverse mode (grad),
    diffrax.ForwardMode for forward mode (Jacobians, Levenberg-Marquardt).
    """
    k = params.circuit.n_modules
    sol = solve_launch(
        params,
        start,
        saveat=diffrax.SaveAt(ts=t_current, t1=True, dense=True),
        solver=solver,
        rtol=rtol,
        atol=atol,
        t_max=t_max,
        max_steps=max_steps,
        adjoint=adjoint,
    )
    exit_time, z1 = sol.ts[-1], sol.ys[-1]
    current = jnp.sum(sol.ys[:-1, k : 2 * k], axis=-1)
    arrivals = arrival_times(sol, positions, k, exit_time)
    return Prediction(current, arrivals, exit_time, result_code(sol.result, z1))


# --------------------------------------------------------------------------
# The fitting problem
# --------------------------------------------------------------------------


class Measurements(eqx.Module):
    """Diagnostics as the fit uses them (SI): current samples (t_current [s],
    current [A]) and probe arrivals (positions [m], arrivals [s]), with the
    stated noise (standard deviations) sigma_current [A], sigma_arrival [s]."""

    t_current: Float[Array, " n"]
    current: Float[Array, " n"]
    positions: Float[Array, " m"]
    arrivals: Float[Array, " m"]
    sigma_current: Float[Array, ""]
    sigma_arrival: Float[Array, ""]

    @classmethod
    def from_records(cls, current, arrivals, sigma_current, sigma_arrival) -> Measurements:
        """From a current record (`.t` [s], `.current` [A]) and an arrivals
        record (`.positions` [m], `.times` [s]), as `jaxrail.diagnostics`
        loads them and `jaxrail.synth` makes them, with the stated noise."""
        return cls(
            t_current=jnp.asarray(current.t),
            current=jnp.asarray(current.current),
            positions=jnp.asarray(arrivals.positions),
            arrivals=jnp.asarray(arrivals.times),
            sigma_current=jnp.asarray(sigma_current),
            sigma_arrival=jnp.asarray(sigma_arrival),
        )


class Problem(eqx.Module):
    """A least-squares problem: base parameters, data, fitted parameters and priors.

    theta (one entry per ref) maps to values by ParamRef; theta = 0 is
    `reference` [SI]. prior_mean / prior_weight: a Gaussian prior
    ((theta - prior_mean) * prior_weight)^2 / 2 in theta units (weight 0: none;
    for a log parameter a log-normal prior of its value). The parameters with
    a prior are the nuisance parameters (`nuisance`).
    """

    params: Params
    start: Start
    data: Measurements
    reference: Float[Array, " p"]
    prior_mean: Float[Array, " p"]
    prior_weight: Float[Array, " p"]
    refs: tuple[ParamRef, ...] = eqx.field(static=True)
    rtol: float = eqx.field(static=True, default=FIT_RTOL)
    atol: float = eqx.field(static=True, default=FIT_ATOL)
    t_max: float = eqx.field(static=True, default=10e-3)
    max_steps: int = eqx.field(static=True, default=16384)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(r.name for r in self.refs)

    @property
    def nuisance(self) -> tuple[str, ...]:
        """Names of the parameters fitted with a prior (the start, k_r)."""
        return tuple(r.name for r, w in zip(self.refs, np.asarray(self.prior_weight)) if w > 0)

    def prior(self) -> dict:
        """Each nuisance parameter's prior in SI: {name: {"centre", "sigma"}} for
        a linear one (Gaussian), {name: {"median", "sigma_log"}} for a log one
        (log-normal: sigma of the natural log of the value)."""
        out = {}
        for j, r in enumerate(self.refs):
            w = float(self.prior_weight[j])
            if w > 0:
                centre = float(self.values(self.prior_mean)[j])
                if r.log:
                    out[r.name] = {"median": centre, "sigma_log": 1.0 / w}
                else:
                    out[r.name] = {"centre": centre, "sigma": r.scale / w}
        return out

    def values(self, theta) -> Array:
        """SI values of the parameters at theta."""
        log = jnp.array([r.log for r in self.refs], dtype=bool)
        scale = jnp.array([r.scale for r in self.refs])
        return jnp.where(log, self.reference * jnp.exp(theta), self.reference + scale * theta)

    def theta(self, values) -> Array:
        """theta of SI values (the inverse of `values`)."""
        values = jnp.asarray(values, dtype=jnp.float64)
        log = jnp.array([r.log for r in self.refs], dtype=bool)
        scale = jnp.array([r.scale for r in self.refs])
        safe = jnp.where(log, values / self.reference, 1.0)
        return jnp.where(log, jnp.log(safe), (values - self.reference) / scale)

    def model(self, theta) -> tuple[Params, Start]:
        return with_values(self.params, self.start, self.refs, self.values(theta))

    def with_data(self, data: Measurements) -> Problem:
        return eqx.tree_at(lambda p: p.data, self, data)

    def fix(self, name: str, value: float) -> Problem:
        """The problem with parameter `name` held at `value` [SI] (for profiles)."""
        j = self.names.index(name)
        keep = [i for i in range(len(self.refs)) if i != j]
        params, start = with_values(self.params, self.start, [self.refs[j]], [value])
        return dataclasses.replace(
            self,
            params=params,
            start=start,
            reference=self.reference[jnp.array(keep, dtype=int)],
            prior_mean=self.prior_mean[jnp.array(keep, dtype=int)],
            prior_weight=self.prior_weight[jnp.array(keep, dtype=int)],
            refs=tuple(self.refs[i] for i in keep),
        )


def _predict(problem: Problem, theta, adjoint) -> Prediction:
    params, start = problem.model(theta)
    return predict(
        params,
        start,
        problem.data.t_current,
        problem.data.positions,
        rtol=problem.rtol,
        atol=problem.atol,
        t_max=problem.t_max,
        max_steps=problem.max_steps,
        adjoint=adjoint,
    )


def residuals(theta, problem: Problem, adjoint=diffrax.ForwardMode()) -> Array:
    """Whitened residuals: current (n), arrivals (m), then priors (p).

    A current sample later than the model's muzzle exit (no prediction there)
    counts 0; `fit` chooses the samples so that this does not happen near the
    optimum.
    """
    d = problem.data
    pred = _predict(problem, theta, adjoint)
    finite = jnp.isfinite(pred.current)
    r_i = (jnp.where(finite, pred.current, d.current) - d.current) / d.sigma_current
    r_t = (pred.arrivals - d.arrivals) / d.sigma_arrival
    r_p = (theta - problem.prior_mean) * problem.prior_weight
    return jnp.concatenate([r_i, r_t, r_p])


def loss(theta, problem: Problem, adjoint=diffrax.RecursiveCheckpointAdjoint()) -> Array:
    """Half the sum of squared whitened residuals (see the module docstring)."""
    r = residuals(theta, problem, adjoint)
    return 0.5 * jnp.sum(r**2)


loss_jit = eqx.filter_jit(loss)
value_and_grad = eqx.filter_jit(jax.value_and_grad(loss))  # reverse mode: RecursiveCheckpointAdjoint
jacobian = eqx.filter_jit(jax.jacfwd(residuals))  # forward mode: ForwardMode
predict_jit = eqx.filter_jit(lambda problem, theta: _predict(problem, theta, diffrax.RecursiveCheckpointAdjoint()))


def make_problem(
    scenario,
    data: Measurements,
    params: Sequence[str] = DEFAULT_PARAMS,
    *,
    starts: str = "prior",
    start_sigma: tuple[float, float] = DEFAULT_START_SIGMA,
    k_r: str = "prior",
    k_r_prior: tuple[float, float] = DEFAULT_KR_PRIOR,
    current_window: float = CURRENT_WINDOW,
    rtol: float = FIT_RTOL,
    atol: float = FIT_ATOL,
) -> Problem:
    """A Problem from a Scenario (its parameters are the reference and the
    starting guess) and Measurements.

    params: names of the fitted parameters (`section.key` or unique bare keys).
    starts: "prior" (default) adds the lateral start x0, theta0 as nuisance
    parameters with a Gaussian prior centred on the scenario's start, sigma
    `start_sigma` = (x0 [m], theta0 [rad]); "known" holds them at the
    scenario's values. k_r: "prior" (default) adds the rear contact stiffness
    contact.k_r (M4) as a nuisance parameter with a log-normal prior,
    `k_r_prior` = (median [N/m], sigma of ln k_r), the fit starting at the
    median (the scenario's k_r is not used); "known" holds it at the
    scenario's value. A nuisance parameter also named in `params` is fitted
    once, with its prior; with "known" a named one is fitted without a prior.
    current_window: only current samples with 0 <= t <= current_window *
    (last measured arrival) enter the loss.
    """
    if starts not in ("prior", "known"):
        raise FitError(f"starts must be 'prior' or 'known', got {starts!r}")
    if k_r not in ("prior", "known"):
        raise FitError(f"k_r must be 'prior' or 'known', got {k_r!r}")
    kr_median, kr_sigma = (float(v) for v in k_r_prior)
    if not (kr_median > 0 and kr_sigma > 0 and math.isfinite(kr_median) and math.isfinite(kr_sigma)):
        raise FitError(f"the k_r prior needs a positive median and sigma, got {k_r_prior!r}")
    names = [n for n in params if n.strip()]
    if not names:
        raise FitError("no parameter to fit")
    refs = [resolve_param(n, scenario.config) for n in names]
    have = {r.qualified for r in refs}
    if starts == "prior":
        refs += [resolve_param(n, scenario.config) for n in NUISANCE_STARTS if f"start.{n}" not in have]
    if k_r == "prior" and NUISANCE_KR not in have:
        refs.append(resolve_param(NUISANCE_KR, scenario.config))
    if len({r.qualified for r in refs}) != len(refs):
        raise FitError(f"a parameter is named twice in {', '.join(names)}")
    sigma = dict(zip(NUISANCE_STARTS, start_sigma))
    is_start = [starts == "prior" and r.section == "start" and r.key in sigma for r in refs]
    is_kr = [k_r == "prior" and r.qualified == NUISANCE_KR for r in refs]
    refs = [dataclasses.replace(r, scale=sigma[r.key]) if n else r for r, n in zip(refs, is_start)]
    p, s = scenario.params, scenario.start
    L_b = float(p.launcher.L_b)
    pos = np.asarray(data.positions)
    if np.any(pos > L_b * (1 + 1e-9)):
        raise FitError(f"a probe at {pos.max():g} m lies beyond the muzzle (launcher.L_b = {L_b:g} m)")
    t_last = float(np.max(np.asarray(data.arrivals)))
    t = np.asarray(data.t_current)
    keep = (t >= 0.0) & (t <= current_window * t_last)
    if keep.sum() < 10:
        raise FitError(
            f"only {int(keep.sum())} current samples lie in the launch (0 <= t <= {current_window} x last arrival)"
        )
    sub = Measurements(
        t_current=jnp.asarray(t[keep]),
        current=jnp.asarray(np.asarray(data.current)[keep]),
        positions=jnp.asarray(pos),
        arrivals=jnp.asarray(data.arrivals),
        sigma_current=jnp.asarray(data.sigma_current, dtype=jnp.float64),
        sigma_arrival=jnp.asarray(data.sigma_arrival, dtype=jnp.float64),
    )
    # the start's prior: weight 1 in theta units (scale = its sigma); k_r's:
    # theta = ln(k_r / median), weight 1 / sigma_log
    weight = [1.0 if a else 1.0 / kr_sigma if b else 0.0 for a, b in zip(is_start, is_kr)]
    reference = np.where(is_kr, kr_median, current_values(p, s, refs))
    solver = scenario.config["solver"]
    return Problem(
        params=p,
        start=s,
        data=sub,
        reference=jnp.asarray(reference),
        prior_mean=jnp.zeros(len(refs)),
        prior_weight=jnp.asarray(weight),
        refs=tuple(refs),
        rtol=rtol,
        atol=atol,
        t_max=float(solver["t_max"]),
        max_steps=int(solver["max_steps"]),
    )


# --------------------------------------------------------------------------
# Levenberg-Marquardt with a progress bar
# --------------------------------------------------------------------------


class _Progress:
    bar = None


def _progress_update(step, loss_value):
    bar = _Progress.bar
    if bar is not None:
        bar.update(1)
        bar.set_postfix(loss=f"{float(loss_value):.6g}", refresh=False)


def _verbose(**kwargs):
    """optimistix's per-step hook: forwards (step, loss) to the tqdm bar on stderr."""
    jax.debug.callback(_progress_update, kwargs["num_steps"][1], kwargs["loss_last_accepted_step"][1])


def _residuals_aux(theta, problem):
    return residuals(theta, problem, diffrax.ForwardMode())


@eqx.filter_jit
def _least_squares(problem: Problem, theta0, solver, max_steps: int):
    return optx.least_squares(
        _residuals_aux, solver, theta0, args=problem, max_steps=max_steps, throw=False, options={"jac": "fwd"}
    )


@dataclasses.dataclass
class FitResult:
    """A fit: estimates [SI], Laplace standard errors [SI] and relative (log-space)
    ones (secant Jacobian; the local autodiff ones beside them), correlation,
    loss (half chi^2 incl. priors), chi2 of the data alone, the Jacobian of
    whitened residuals at the optimum and the prediction there."""

    names: tuple[str, ...]
    theta: np.ndarray
    estimates: dict
    std_errors: dict
    std_errors_log: dict
    std_errors_local: dict  # relative, from the local (autodiff) Jacobian
    covariance: np.ndarray  # in theta units
    covariance_local: np.ndarray
    correlation: dict
    loss: float
    chi2: float
    n_data: int
    iterations: int
    converged: bool
    result: str
    wall_time: float
    jacobian: np.ndarray
    prediction: Prediction
    masked_current: int
    scan: dict | None = None  # the profile scan and its intervals (fit(scan=...))
    priors: dict = dataclasses.field(default_factory=dict)  # Problem.prior() of the nuisance parameters

    def to_dict(self) -> dict:
        """JSON-ready summary (the `jaxrail fit --json` keys)."""
        dof = self.n_data - int(np.sum(np.any(self.jacobian != 0.0, axis=0)))
        return {
            "estimates": self.estimates,
            "std_errors": self.std_errors,
            "std_errors_relative": self.std_errors_log,
            "std_errors_relative_local": self.std_errors_local,
            "correlation": self.correlation,
            "loss": self.loss,
            "chi2": self.chi2,
            "n_data": self.n_data,
            "reduced_chi2": self.chi2 / max(dof, 1),
            "nuisance": {
                n: {
                    "estimate": self.estimates[n],
                    "std_error": self.std_errors[n],
                    "std_error_relative": self.std_errors_log[n],
                    "prior": prior,
                }
                for n, prior in self.priors.items()
            },
            **({"profile_intervals": self.scan["intervals"], "scan": self.scan["points"]} if self.scan else {}),
            "iterations": self.iterations,
            "converged": self.converged,
            "result": self.result,
            "wall_time": self.wall_time,
        }


residuals_jit = eqx.filter_jit(lambda theta, problem: residuals(theta, problem, diffrax.RecursiveCheckpointAdjoint()))

SECANT_MIN_STEP, SECANT_MAX_STEP = 1e-3, 1.0  # bounds of the secant steps [theta units]
SECANT_ITERATIONS = 2


def _gauss_newton_covariance(J: np.ndarray) -> np.ndarray:
    H = J.T @ J
    try:
        cov = np.linalg.inv(H)
        if not np.all(np.isfinite(cov)) or np.any(np.diag(cov) <= 0):
            raise np.linalg.LinAlgError
    except np.linalg.LinAlgError:
        cov = np.linalg.pinv(H)
    return cov


def secant_jacobian(problem: Problem, theta, steps) -> np.ndarray:
    """Central differences of the whitened residuals with one step per
    parameter (theta units): the response over that range, not at a point."""
    theta = jnp.asarray(theta, dtype=jnp.float64)
    cols = []
    for k, h in enumerate(np.asarray(steps, dtype=float)):
        e = jnp.zeros_like(theta).at[k].set(h)
        up, down = residuals_jit(theta + e, problem), residuals_jit(theta - e, problem)
        cols.append((np.asarray(up) - np.asarray(down)) / (2 * h))
    return np.stack(cols, axis=1)


def laplace(problem: Problem, theta, method: str = "secant") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Jacobian J of the whitened residuals at theta, the Gauss-Newton
    (Laplace) covariance (J^T J)^-1 of theta (pseudo-inverse if singular) and
    the local one (autodiff J) beside it.

    method "local": J by forward-mode autodiff at theta. "secant" (default):
    J by central differences over +-1 standard error of each parameter
    (starting from the local one, iterated SECANT_ITERATIONS times). The
    arrival times are piecewise smooth in K_w and the start, with kinks where
    a contact's opening and closing sequence changes; their local slopes
    swing around the trend by factors of 2-3 over a few per cent of K_w, so
    the local curvature overstates what noise-sized data can resolve
    (docs/fitting.md). The secant Jacobian measures the trend on the scale of
    the uncertainty itself.
    """
    J = np.asarray(jacobian(jnp.asarray(theta), problem))
    cov = local = _gauss_newton_covariance(J)
    if method == "local":
        return J, cov, local
    if method != "secant":
        raise ValueError(f"method must be 'secant' or 'local', got {method!r}")
    for _ in range(SECANT_ITERATIONS):
        steps = np.clip(np.sqrt(np.diag(cov)), SECANT_MIN_STEP, SECANT_MAX_STEP)
        J = secant_jacobian(problem, theta, steps)
        cov = _gauss_newton_covariance(J)
    return J, cov, local


def fit(
    problem: Problem,
    theta0=None,
    *,
    max_steps: int = 60,
    rtol: float = 1e-4,
    atol: float = 1e-4,
    progress: bool = True,
    uncertainty: str = "secant",
    scan: Sequence[float] | None = DEFAULT_SCAN,
    scan_param: str = "K_w",
) -> FitResult:
    """Fit `problem` by Levenberg-Marquardt from theta0 (default 0: the
    scenario's values); rtol/atol: optimistix's Cauchy termination on theta
    and the whitened residuals. A tqdm bar on stderr counts the steps.
    uncertainty: the Laplace covariance's Jacobian, "secant" or "local" (see
    `laplace`), or "none" (no covariance: NaN standard errors, for refits).
    scan: offsets in fit space of `scan_param` (default DEFAULT_SCAN: log K_w
    from x1/7.4 to x7.4; None: no scan) at which the other parameters are
    fitted first (a profile); the fit of all then starts from the best. The loss is
    nearly flat and rough along the K_w-lambda valley, so a fit from one
    starting point can stop in a local minimum far from the global one
    (docs/fitting.md). The scan also gives profile intervals (FitResult.scan).
    """
    import tqdm

    t0 = time.perf_counter()
    theta0 = jnp.zeros(len(problem.refs)) if theta0 is None else jnp.asarray(theta0, dtype=jnp.float64)
    scanned = None
    if scan is not None and scan_param in problem.names:
        j = problem.names.index(scan_param)
        values = _value_at(problem, j, np.asarray(scan, dtype=float))
        centre = float(_value_at(problem, j, np.asarray(theta0)[j]))
        scanned = _profile_points(
            problem, scan_param, values, np.delete(np.asarray(theta0), j), centre, max_steps, progress
        )
        best = int(np.nanargmin(scanned["loss"]))
        theta0 = jnp.asarray(np.insert(scanned["others"][best], j, np.asarray(scan, dtype=float)[best]))
    # the same solver with or without a bar, so that both share one compilation
    solver = optx.LevenbergMarquardt(rtol=rtol, atol=atol, verbose=_verbose)
    bar = tqdm.tqdm(total=max_steps, desc="fit", unit="step", leave=False, disable=not progress)
    _Progress.bar = bar
    try:
        sol = _least_squares(problem, theta0, solver, max_steps)
        theta = np.asarray(sol.value)
    finally:
        _Progress.bar = None
        bar.close()
    converged = bool(sol.result == optx.RESULTS.successful)
    if uncertainty == "none":
        J, cov = np.zeros((1, len(theta))), np.full((len(theta),) * 2, np.nan)
        local = cov
    else:
        J, cov, local = laplace(problem, theta, uncertainty)
    pred = predict_jit(problem, jnp.asarray(theta))
    r = np.asarray(residuals(jnp.asarray(theta), problem))
    n_i, n_t = problem.data.current.shape[0], problem.data.arrivals.shape[0]
    values = np.asarray(problem.values(jnp.asarray(theta)))
    se_theta = np.sqrt(np.diag(cov))
    se = [v * s if ref.log else ref.scale * s for v, s, ref in zip(values, se_theta, problem.refs)]

    def relative(se_th):
        return [s if ref.log else s * ref.scale / max(abs(v), 1e-300) for v, s, ref in zip(values, se_th, problem.refs)]

    rel, rel_local = relative(se_theta), relative(np.sqrt(np.diag(local)))
    final_loss = float(0.5 * np.sum(r**2))
    if scanned is not None:
        scanned = _scan_summary(problem, scan_param, scanned, theta, final_loss)
    corr = cov / np.outer(se_theta, se_theta)
    np.fill_diagonal(corr, 1.0)  # exactly, not 1 - 1e-16
    names = problem.names
    if int(pred.result) != ResultCode.MUZZLE:
        converged = False
    return FitResult(
        names=names,
        theta=theta,
        estimates={n: float(v) for n, v in zip(names, values)},
        std_errors={n: float(s) for n, s in zip(names, se)},
        std_errors_log={n: float(s) for n, s in zip(names, rel)},
        std_errors_local={n: float(s) for n, s in zip(names, rel_local)},
        covariance=cov,
        covariance_local=local,
        correlation={a: {b: float(corr[i, j]) for j, b in enumerate(names)} for i, a in enumerate(names)},
        loss=final_loss,
        chi2=float(np.sum(r[: n_i + n_t] ** 2)),
        n_data=int(n_i + n_t),
        iterations=int(sol.stats["num_steps"]),
        converged=converged,
        result="converged" if converged else _result_text(sol.result, pred),
        wall_time=time.perf_counter() - t0,
        jacobian=J,
        prediction=pred,
        masked_current=int(np.sum(~np.isfinite(np.asarray(pred.current)))),
        scan=scanned,
        priors=problem.prior(),
    )


def _result_text(result, pred) -> str:
    if int(pred.result) != ResultCode.MUZZLE:
        return f"model launch at the estimate: {ResultCode.NAMES[int(pred.result)]}"
    if result == optx.RESULTS.max_steps_reached:
        return "max_steps reached"
    return "failed"


# --------------------------------------------------------------------------
# Uncertainty checks: profile and refits of resampled noise
# --------------------------------------------------------------------------


def _value_at(problem: Problem, j: int, theta_j: np.ndarray) -> np.ndarray:
    ref, value = problem.refs[j], float(problem.reference[j])
    return value * np.exp(theta_j) if ref.log else value + ref.scale * theta_j


def _profile_points(problem: Problem, name: str, values, rest0, centre: float, max_steps: int, progress=False) -> dict:
    """Fits of the other parameters (from rest0, theta units) at each value
    [SI] of `name`, in order of distance from `centre`, each side
    warm-started from its previous point."""
    import tqdm

    values = np.asarray(values, dtype=float)
    log = problem.refs[problem.names.index(name)].log
    distance = np.abs(np.log(values / centre)) if log else np.abs(values - centre)
    loss = np.full(values.shape, np.nan)
    others = np.full((len(values), len(rest0)), np.nan)
    warm = {-1: np.asarray(rest0), 1: np.asarray(rest0)}
    for n, k in enumerate(tqdm.tqdm(np.argsort(distance), desc=f"profile {name}", leave=False, disable=not progress)):
        side = 1 if values[k] >= centre else -1
        sub = problem.fix(name, float(values[k]))
        r = fit(sub, warm[side], max_steps=max_steps, progress=False, uncertainty="none", scan=None)
        for s in (side, -side) if n == 0 else (side,):
            warm[s] = r.theta
        loss[k] = r.loss
        others[k] = r.theta
    return {"values": values, "loss": loss, "others": others}


def profile_interval(values, delta, level: float) -> tuple[float | None, float | None]:
    """Where a profile (values sorted, delta = loss - minimum) first rises by
    `level` on each side of its minimum, by linear interpolation; None where
    it does not within the values."""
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


def _scan_summary(problem: Problem, name: str, scanned: dict, theta, final_loss: float) -> dict:
    j = problem.names.index(name)
    values = np.append(scanned["values"], float(np.asarray(problem.values(jnp.asarray(theta)))[j]))
    loss = np.append(scanned["loss"], final_loss)
    order = np.argsort(values)
    values, delta = values[order], loss[order] - np.nanmin(loss)
    intervals = {}
    for key, level in PROFILE_LEVELS.items():
        lo, hi = profile_interval(values, delta, level)
        intervals[key] = {"low": lo, "high": hi}
    return {
        "name": name,
        "intervals": {name: intervals},
        "points": {"name": name, "values": values.tolist(), "delta_loss": delta.tolist()},
    }


def profile(problem: Problem, result: FitResult, name: str = "K_w", values=None, *, max_steps: int = 40) -> dict:
    """The loss profile along one parameter: at each value [SI] the other
    parameters are refitted (warm-started from the neighbour). Returns values,
    the profile loss minus the optimum's, the Laplace quadratic
    1/2 ((theta - theta_hat)/se)^2 beside it (theta in the parameter's fit
    space) and the profile's 68% and 95% intervals."""
    j = result.names.index(name)
    ref = problem.refs[j]
    se = float(np.sqrt(result.covariance[j, j]))
    if values is None:
        values = np.asarray(problem.values(jnp.asarray(result.theta)))[j] * np.exp(np.linspace(-2.5, 2.5, 11) * se)
    values = np.sort(np.asarray(values, dtype=float))
    rest = np.delete(result.theta, j)
    pts = _profile_points(problem, name, values, rest, result.estimates[name], max_steps, progress=True)
    ref_value = float(problem.reference[j])
    t_val = np.log(values / ref_value) if ref.log else (values - ref_value) / ref.scale
    delta = pts["loss"] - result.loss
    return {
        "name": name,
        "values": values.tolist(),
        "delta_loss": delta.tolist(),
        "laplace": (0.5 * ((t_val - result.theta[j]) / se) ** 2).tolist(),
        "others": {n: pts["others"][:, i].tolist() for i, n in enumerate(n for n in result.names if n != name)},
        "intervals": {
            key: dict(zip(("low", "high"), profile_interval(values, delta - min(0.0, np.nanmin(delta)), level)))
            for key, level in PROFILE_LEVELS.items()
        },
    }


def resampled_refits(
    problem: Problem,
    result: FitResult,
    n: int = 20,
    *,
    seed: int = 0,
    resample_starts: bool = True,
    max_steps: int = 40,
    scan: Sequence[float] | None = None,
) -> dict:
    """Check the Laplace standard errors by refits of resampled data.

    Each replicate draws new noise of the stated sizes around the prediction
    at the estimate; with resample_starts (and nuisance parameters in the
    problem) the replicate's true start and k_r are drawn from their priors
    too, which is what the posterior standard errors describe. `scan` as in `fit` (use the same
    as the fit being checked: the refits repeat its estimator). Returns per parameter the mean and
    standard deviation of (refit - truth) in fit space and their ratio to the
    Laplace standard error."""
    import tqdm

    rng = np.random.default_rng(seed)
    d = problem.data
    truth0 = np.asarray(result.theta, dtype=float)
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
            errors.append(r.theta - truth)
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


def fisher_information(problem: Problem, theta=None) -> np.ndarray:
    """J^T J of the whitened residuals at theta (default 0), priors included:
    the Fisher information about theta."""
    theta = jnp.zeros(len(problem.refs)) if theta is None else jnp.asarray(theta)
    J = np.asarray(jacobian(theta, problem))
    return J.T @ J


def standard_error_summary(result: FitResult) -> str:
    """A few human-readable lines: estimate +- standard error per parameter."""
    lines = []
    for n in result.names:
        v, s, r = result.estimates[n], result.std_errors[n], result.std_errors_log[n]
        lines.append(f"{n:<8} {v:.6g} +- {s:.3g}  ({100 * r:.1f}%)" if math.isfinite(r) else f"{n:<8} {v:.6g}")
    return "\n".join(lines)


def plot_fit(problem: Problem, result: FitResult, path, title: str = ""):
    """Data, fit and residuals: current and its residuals against time, arrival
    times and their residuals against probe position."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jaxrail.plotting import save_figure

    d, pred = problem.data, result.prediction
    t = np.asarray(d.t_current) * 1e3
    i_data, i_fit = np.asarray(d.current) / 1e3, np.asarray(pred.current) / 1e3
    pos, a_data, a_fit = np.asarray(d.positions), np.asarray(d.arrivals) * 1e3, np.asarray(pred.arrivals) * 1e3
    s_i, s_t = float(d.sigma_current) / 1e3, float(d.sigma_arrival) * 1e6
    fig, axes = plt.subplots(2, 2, figsize=(11, 7), sharex="col", gridspec_kw={"height_ratios": [2, 1]})
    ax = axes[0, 0]
    ax.plot(t, i_data, ".", ms=2, color="0.6", label="data")
    ax.plot(t, i_fit, color="C3", lw=1.2, label="fit")
    ax.set_ylabel("current [kA]")
    ax.legend(loc="best")
    ax = axes[1, 0]
    ax.plot(t, i_data - i_fit, ".", ms=2, color="C3")
    ax.axhspan(-s_i, s_i, color="C3", alpha=0.15, label="+-1 sigma")
    ax.set_xlabel("time [ms]")
    ax.set_ylabel("data - fit [kA]")
    ax.legend(loc="best")
    ax = axes[0, 1]
    ax.plot(pos, a_data, "o", color="0.4", label="data")
    ax.plot(pos, a_fit, "-", color="C0", label="fit")
    ax.set_ylabel("arrival time [ms]")
    ax.legend(loc="best")
    ax = axes[1, 1]
    ax.errorbar(pos, (a_data - a_fit) * 1e3, yerr=s_t, fmt="o", color="C0", capsize=3)
    ax.axhline(0.0, color="0.5", lw=0.8)
    ax.set_xlabel("probe position [m]")
    ax.set_ylabel("data - fit [us]")
    for ax in axes.flat:
        ax.grid(alpha=0.3)
    est = ", ".join(
        f"{n} = {result.estimates[n]:.4g} +- {result.std_errors[n]:.2g}" for n in result.names if n in ("K_w", "lambda")
    )
    fig.suptitle(f"{title}  {est}  (reduced chi2 {result.to_dict()['reduced_chi2']:.3f})".strip())
    fig.tight_layout()
    return save_figure(fig, path)
