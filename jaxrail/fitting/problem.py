"""The fitting problem: which parameters are fitted and how (`ParamRef`), the
data (`Measurements`), the priors, and the whitened residuals and loss.

The loss is half the sum of squared whitened residuals (a negative
log-likelihood for independent Gaussian noise of the stated sizes, plus the
negative log density of the priors):

    loss = 1/2 [ sum_j ((i(t_j) - I_j) / sigma_I)^2                 current (M2)
               + sum_m ((t*(p_m) - T_m) / sigma_t)^2                arrivals (M1, M6)
               + sum_c ((W_c - D_c) / sigma_c)^2                    front wear at the muzzle (M7)
               + sum_k ((phi_k - mu_k) w_k)^2 ]                     Gaussian priors (nuisance)

phi is the fit's parameter vector, its "fit-space coordinates" (theta is the
armature's rotation, M1; u the capacitor voltages, M2): phi = log(value /
reference) for positive parameters, phi = (value - reference) / scale for
those of any sign (the lateral start x0, theta0).

Priors (docs/fitting.md, "Priors"): the parameters of interest, K_w (M7) and
lambda (M5), have log-uniform priors over a stated range (`DEFAULT_PRIORS`,
overridable): flat in phi inside the range, so they add nothing to the loss
there, and bound the intervals (an interval that does not close inside the
range is "not identified"). The nuisance parameters have Gaussian priors in
phi: the lateral start N(scenario's start, 0.1 mm / 0.1 deg), and k_r
(M4, when `k_r="prior"`) log-normal around the scenario's value.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from jaxrail.errors import FitError
from jaxrail.fitting.measurement import FIT_ATOL, FIT_RTOL, Measurements, Prediction, predict
from jaxrail.physics.constants import DEG
from jaxrail.physics.params import Params, Start

DEFAULT_PARAMS = ("K_w", "lambda")


NUISANCE_STARTS = ("x0", "theta0")


DEFAULT_START_SIGMA = (0.1e-3, 0.1 * DEG)  # prior sigma of (x0 [m], theta0 [rad])


NUISANCE_KR = "contact.k_r"  # rear contact stiffness (M4); docs/model.md M9: 2e6 N/m


# sigma of ln k_r of its log-normal prior (k_r="prior"; median: the scenario's
# k_r unless given): ln 2 / 2, so a factor 2 is 2 sigma
DEFAULT_KR_SIGMA = 0.5 * math.log(2.0)


# log-uniform priors [SI] of the parameters of interest: each range holds the
# values the docs consider (K_w 0.01-0.1, lambda 0.006-0.02 s/m) with a factor
# of 10 (K_w) and 5-6 (lambda) to spare on either side
DEFAULT_PRIORS = {"K_w": (1e-3, 1.0), "lambda": (1e-3, 0.1)}


CURRENT_WINDOW = 0.98  # current samples up to this fraction of the last measured arrival


@dataclasses.dataclass(frozen=True)
class ParamRef:
    """One fitted parameter: its config section and key, the attribute of the
    Params (or Start) module that holds it, and how it is fitted.

    log: phi = log(value / reference); else phi = (value - reference) / scale.
    scale: SI units of one phi unit for a linear parameter (1 for log ones).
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


_NOT_FITTABLE = {("circuit", "t_trigger"): "trigger times are jump times of the solver, not fittable"}


_LINEAR_SCALE = {"m": 1e-4, "rad": 0.1 * DEG, "m/s": 1.0, "rad/s": 1.0}


def resolve_param(name: str, config: dict) -> ParamRef:
    """A ParamRef from `section.key` or a bare key that names one key of the
    schema (`K_w`, `lambda`, `x0`); `config` is a Scenario's resolved config.
    Raises FitError naming the parameter."""
    from jaxrail.scenario.config import SCHEMA, field_name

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
        return ParamRef(key, section, key, field_name(section, key), log=False, scale=scale)
    if not value > 0:
        raise FitError(f"{section}.{key} is {value:g}; a parameter fitted in log space needs a positive start value")
    return ParamRef(key, section, key, field_name(section, key), log=True)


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


class Problem(eqx.Module):
    """A least-squares problem: base parameters, data, fitted parameters and priors.

    phi (one entry per ref) maps to values by ParamRef; phi = 0 is
    `reference` [SI]. prior_mean / prior_weight: a Gaussian prior
    ((phi - prior_mean) * prior_weight)^2 / 2 in phi units (weight 0: none;
    for a log parameter a log-normal prior of its value); the parameters with
    one are the nuisance parameters (`nuisance`). lower / upper [phi]: the
    range of a uniform prior in phi (log-uniform in the value for a log
    parameter), +-inf where none; a parameter with neither has a flat,
    improper prior. ranges: each parameter's uniform-prior range [SI] as
    given, (low, high), or None (what `prior` reports: the phi bounds are
    exact for the fit, the values they map back to are not, to round-off).
    """

    params: Params
    start: Start
    data: Measurements
    reference: Float[Array, " p"]
    prior_mean: Float[Array, " p"]
    prior_weight: Float[Array, " p"]
    lower: Float[Array, " p"]
    upper: Float[Array, " p"]
    refs: tuple[ParamRef, ...] = eqx.field(static=True)
    ranges: tuple[tuple[float, float] | None, ...] = eqx.field(static=True)
    rtol: float = eqx.field(static=True, default=FIT_RTOL)
    atol: float = eqx.field(static=True, default=FIT_ATOL)
    t_max: float = eqx.field(static=True, default=10e-3)
    max_steps: int = eqx.field(static=True, default=16384)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(r.name for r in self.refs)

    @property
    def nuisance(self) -> tuple[str, ...]:
        """Names of the parameters fitted with a Gaussian prior (the start, k_r)."""
        return tuple(r.name for r, w in zip(self.refs, np.asarray(self.prior_weight)) if w > 0)

    def prior(self) -> dict:
        """Each parameter's prior in SI: {"kind": "normal", "centre", "sigma"}
        for a linear one with a Gaussian prior, {"kind": "log_normal",
        "median", "sigma_log"} for a log one (sigma of the natural log),
        {"kind": "log_uniform" | "uniform", "low", "high"} for a bounded one,
        {"kind": "flat"} where none (improper)."""
        out = {}
        for j, r in enumerate(self.refs):
            w = float(self.prior_weight[j])
            if w > 0:
                centre = float(self.values(self.prior_mean)[j])
                if r.log:
                    out[r.name] = {"kind": "log_normal", "median": centre, "sigma_log": 1.0 / w}
                else:
                    out[r.name] = {"kind": "normal", "centre": centre, "sigma": r.scale / w}
            elif self.ranges[j] is not None:
                kind = "log_uniform" if r.log else "uniform"
                out[r.name] = {"kind": kind, "low": self.ranges[j][0], "high": self.ranges[j][1]}
            else:
                out[r.name] = {"kind": "flat"}
        return out

    def values(self, phi) -> Array:
        """SI values of the parameters at phi."""
        log = jnp.array([r.log for r in self.refs], dtype=bool)
        scale = jnp.array([r.scale for r in self.refs])
        return jnp.where(log, self.reference * jnp.exp(phi), self.reference + scale * phi)

    def phi(self, values) -> Array:
        """phi of SI values (the inverse of `values`)."""
        values = jnp.asarray(values, dtype=jnp.float64)
        log = jnp.array([r.log for r in self.refs], dtype=bool)
        scale = jnp.array([r.scale for r in self.refs])
        safe = jnp.where(log, values / self.reference, 1.0)
        return jnp.where(log, jnp.log(safe), (values - self.reference) / scale)

    def model(self, phi) -> tuple[Params, Start]:
        return with_values(self.params, self.start, self.refs, self.values(phi))

    def with_data(self, data: Measurements) -> Problem:
        return eqx.tree_at(lambda p: p.data, self, data)

    def fix(self, name: str, value: float) -> Problem:
        """The problem with parameter `name` held at `value` [SI] (for profiles)."""
        j = self.names.index(name)
        keep = jnp.array([i for i in range(len(self.refs)) if i != j], dtype=int)
        params, start = with_values(self.params, self.start, [self.refs[j]], [value])
        return dataclasses.replace(
            self,
            params=params,
            start=start,
            reference=self.reference[keep],
            prior_mean=self.prior_mean[keep],
            prior_weight=self.prior_weight[keep],
            lower=self.lower[keep],
            upper=self.upper[keep],
            refs=tuple(self.refs[i] for i in range(len(self.refs)) if i != j),
            ranges=tuple(self.ranges[i] for i in range(len(self.refs)) if i != j),
        )

    def log_prior(self, phi) -> Array:
        """log density of the priors in phi, up to a constant: the Gaussian
        terms, -inf outside a uniform prior's range (the flat ones add 0)."""
        gauss = -0.5 * jnp.sum(((phi - self.prior_mean) * self.prior_weight) ** 2)
        inside = jnp.all((phi >= self.lower) & (phi <= self.upper))
        return jnp.where(inside, gauss, -jnp.inf)


def _predict(problem: Problem, phi, adjoint) -> Prediction:
    params, start = problem.model(phi)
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


def residuals(phi, problem: Problem, adjoint=diffrax.ForwardMode()) -> Array:
    """Whitened residuals: current (n), arrivals (m), wear (w), then priors (p).

    A current sample later than the model's muzzle exit (no prediction there)
    counts 0; `fit` chooses the samples so that this does not happen near the
    optimum. The uniform priors' ranges are not residuals (see `log_prior`).
    """
    d = problem.data
    pred = _predict(problem, phi, adjoint)
    finite = jnp.isfinite(pred.current)
    r_i = (jnp.where(finite, pred.current, d.current) - d.current) / d.sigma_current
    r_t = (pred.arrivals - d.arrivals) / d.sigma_arrival
    r_w = (pred.wear[jnp.array(d.wear_index, dtype=int)] - d.wear) / d.sigma_wear
    r_p = (phi - problem.prior_mean) * problem.prior_weight
    return jnp.concatenate([r_i, r_t, r_w, r_p])


def loss(phi, problem: Problem, adjoint=diffrax.RecursiveCheckpointAdjoint()) -> Array:
    """Half the sum of squared whitened residuals (see the module docstring):
    the negative log posterior inside the uniform priors' ranges, up to a constant."""
    r = residuals(phi, problem, adjoint)
    return 0.5 * jnp.sum(r**2)


loss_jit = eqx.filter_jit(loss)


value_and_grad = eqx.filter_jit(jax.value_and_grad(loss))  # reverse mode: RecursiveCheckpointAdjoint


jacobian = eqx.filter_jit(jax.jacfwd(residuals))  # forward mode: ForwardMode


predict_jit = eqx.filter_jit(lambda problem, phi: _predict(problem, phi, diffrax.RecursiveCheckpointAdjoint()))


def make_problem(
    scenario,
    data: Measurements,
    params: Sequence[str] = DEFAULT_PARAMS,
    *,
    starts: str = "prior",
    start_sigma: tuple[float, float] = DEFAULT_START_SIGMA,
    k_r: str = "known",
    k_r_prior: tuple[float | None, float] = (None, DEFAULT_KR_SIGMA),
    priors: dict | None = None,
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
    scenario's values. k_r: "known" (default) holds the rear contact stiffness
    contact.k_r (M4) at the scenario's value (docs/model.md M9: 2e6 N/m);
    "prior" adds it as a nuisance parameter with a log-normal prior,
    `k_r_prior` = (median [N/m] or None for the scenario's k_r, sigma of
    ln k_r). A nuisance parameter also named in `params` is fitted once, with
    its prior; with "known" a named one is fitted without a prior.
    priors: {name: (low, high)} [SI] of log-uniform priors (uniform for a
    parameter of any sign), over DEFAULT_PRIORS (K_w, lambda); a parameter in
    neither and without a Gaussian prior gets a flat, improper one.
    current_window: only current samples with 0 <= t <= current_window *
    (last measured arrival) enter the loss.
    """
    if starts not in ("prior", "known"):
        raise FitError(f"starts must be 'prior' or 'known', got {starts!r}")
    if k_r not in ("prior", "known"):
        raise FitError(f"k_r must be 'prior' or 'known', got {k_r!r}")
    kr_median = float(scenario.params.contact.k_r) if k_r_prior[0] is None else float(k_r_prior[0])
    kr_sigma = float(k_r_prior[1])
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
    if data.wear_index and not bool(scenario.config["wear"]["enabled"]):
        raise FitError("wear data given, but the scenario has wear.enabled = false (no wear to compare with)")
    t_last = float(np.max(np.asarray(data.arrivals)))
    t = np.asarray(data.t_current)
    keep = (t >= 0.0) & (t <= current_window * t_last)
    if keep.sum() < 10:
        raise FitError(
            f"only {int(keep.sum())} current samples lie in the launch (0 <= t <= {current_window} x last arrival)"
        )
    sub = dataclasses.replace(data, t_current=jnp.asarray(t[keep]), current=jnp.asarray(np.asarray(data.current)[keep]))
    # the start's prior: weight 1 in phi units (scale = its sigma); k_r's:
    # phi = ln(k_r / median), weight 1 / sigma_log
    weight = [1.0 if a else 1.0 / kr_sigma if b else 0.0 for a, b in zip(is_start, is_kr)]
    reference = np.where(is_kr, kr_median, current_values(p, s, refs))
    bounds = {**DEFAULT_PRIORS, **(priors or {})}
    known = {r.name for r in refs} | {r.qualified for r in refs}
    for name in bounds:
        if name not in known and name not in DEFAULT_PRIORS:
            raise FitError(f"a prior is given for {name!r}, which is not fitted")
    lower, upper = np.full(len(refs), -np.inf), np.full(len(refs), np.inf)
    ranges: list[tuple[float, float] | None] = [None] * len(refs)
    for j, r in enumerate(refs):
        b = bounds.get(r.qualified, bounds.get(r.name))
        if b is None or weight[j] > 0:
            continue
        lo, hi = (float(v) for v in b)
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi and (lo > 0 or not r.log)):
            raise FitError(f"the prior range of {r.name} must be finite with low < high (and low > 0), got {b!r}")
        ref = float(reference[j])
        lower[j], upper[j] = (
            (math.log(lo / ref), math.log(hi / ref)) if r.log else ((lo - ref) / r.scale, (hi - ref) / r.scale)
        )
        if not lower[j] <= 0.0 <= upper[j]:
            raise FitError(f"the scenario's {r.name} = {ref:g} lies outside its prior range [{lo:g}, {hi:g}]")
        ranges[j] = (lo, hi)
    solver = scenario.config["solver"]
    return Problem(
        params=p,
        start=s,
        data=sub,
        reference=jnp.asarray(reference),
        prior_mean=jnp.zeros(len(refs)),
        prior_weight=jnp.asarray(weight),
        lower=jnp.asarray(lower),
        upper=jnp.asarray(upper),
        refs=tuple(refs),
        ranges=tuple(ranges),
        rtol=rtol,
        atol=atol,
        t_max=float(solver["t_max"]),
        max_steps=int(solver["max_steps"]),
    )


residuals_jit = eqx.filter_jit(lambda phi, problem: residuals(phi, problem, diffrax.RecursiveCheckpointAdjoint()))
