"""Profile-likelihood intervals of every fitted parameter (docs/fitting.md,
"Intervals").

For a parameter phi_j the profile is the loss minimised over all the others
at fixed phi_j (a refit, `least_squares.held_fit`, warm-started from the
nearest profile point already computed on each side, moved along the
Laplace regression of the others on phi_j; where the two starts differ, the
lower of the two refits: neighbours in different local minima of the start
would otherwise leave the profile rough). The level-L interval is where
the profile rises by q_L / 2 above the optimum, q_L the chi^2(1) quantile
(0.5 at 68%, 1.92 at 95%): Wilks's likelihood-ratio interval, invariant
under reparametrisation, so the same interval in log K_w as in K_w. Each
crossing is bracketed by steps out from the estimate (the first from the
Laplace standard error) and then found by Brent's method on the refitted
profile (scipy.optimize.brentq, to XTOL in phi), never interpolated across
a grid. For the start (x0, theta0) the profile is also refitted at the
mirrored start (-x0, -theta0, M10 behaviour 2); where that point lies
inside a level, the side towards it is searched from there: the interval is
the hull of both basins.

Inside a uniform prior's range (K_w, lambda: log-uniform) the loss is the
negative log posterior, so the profile is that of the posterior too. Where
the profile stays below the level up to the prior's bound, the interval is
open on that side: `identified` is false for that parameter and the side is
reported as the prior's bound (not a measured number). A parameter without
any prior whose profile has not risen within OPEN_LIMIT of the estimate
reports that side as None.

A profile point below the optimum by more than LOWER_TOL means the fit had
not found the global minimum along that parameter: `LowerMinimum` carries the
better point, from which `fit_with_intervals` refits (at most MAX_RESTARTS
times) before computing the intervals again.
"""

from __future__ import annotations

import math
import os
import sys
import time
from collections.abc import Sequence

import jax.numpy as jnp
import numpy as np
from scipy.optimize import brentq
from scipy.stats import chi2

from jaxrail.fitting.least_squares import FitResult, fit, held_fit
from jaxrail.fitting.problem import Problem

LEVELS = (0.68, 0.95)


XTOL = 1e-2  # [phi]: 1% of a log parameter, 0.01 prior sigma of the start


LOWER_TOL = 0.05  # a profile point this far below the optimum (loss units) means a better minimum


OPEN_LIMIT = 12.0  # [phi] without a prior: e^12 in a log parameter


MAX_RESTARTS = 2


def half_quantile(level: float) -> float:
    """The loss rise q/2 of a level-`level` likelihood-ratio interval (chi^2, 1 dof)."""
    return 0.5 * float(chi2.ppf(level, 1))


class LowerMinimum(Exception):
    """A profile point below the optimum: the full phi there and its loss."""

    def __init__(self, phi, loss):
        super().__init__(f"a lower minimum (loss {loss:.6g}) on the profile")
        self.phi, self.loss = np.asarray(phi), float(loss)


class _Profile:
    """The profile of one parameter on one side, with its points cached."""

    def __init__(self, problem: Problem, result: FitResult, j: int, max_steps: int, counter: list, check_lower=True):
        self.problem, self.result, self.j, self.max_steps = problem, result, j, max_steps
        self.check_lower = check_lower
        self.name = problem.names[j]
        self.points = {float(result.phi[j]): (0.0, np.asarray(result.phi))}
        cov = result.covariance
        col = cov[:, j] if np.all(np.isfinite(cov[:, j])) and cov[j, j] > 0 else np.zeros(len(result.phi))
        self.slope = col / cov[j, j] if cov[j, j] > 0 and np.isfinite(cov[j, j]) else np.zeros(len(result.phi))
        self.counter = counter

    def delta(self, x: float, start=None) -> float:
        """Profile loss minus the optimum's at phi_j = x (start: one more warm start)."""
        x = float(x)
        if x in self.points:
            return self.points[x][0]
        below, above = [a for a in self.points if a < x], [a for a in self.points if a > x]
        nearest = ([max(below)] if below else []) + ([min(above)] if above else [])
        guesses = [self.points[a][1] + (x - a) * self.slope for a in nearest]
        if len(guesses) == 2 and np.max(np.abs(guesses[1] - guesses[0])) < XTOL:
            guesses = guesses[:1]  # the same start to the profile's resolution
        guesses += [] if start is None else [np.asarray(start)]
        t0 = time.perf_counter()
        fits = []
        for guess in guesses:  # from the neighbour on each side, where they differ: keep the lower
            phi, loss, _, steps, _ = held_fit(self.problem, guess, {self.name: x}, max_steps=self.max_steps)
            self.counter[0] += 1
            fits.append((loss, steps, phi))
        loss, steps, phi = min(fits, key=lambda f: f[0] if np.isfinite(f[0]) else np.inf)
        d = loss - self.result.loss
        if os.environ.get("JAXRAIL_FIT_LOG"):  # one line per profile refit, for studies of the cost
            wall = time.perf_counter() - t0
            print(f"profile {self.name} phi {x:+.5f} delta {d:.4f} steps {steps} {wall:.1f} s", file=sys.stderr)
        self.points[x] = (d, phi)
        if d < -LOWER_TOL and self.check_lower:
            raise LowerMinimum(phi, loss)
        return d


def _crossing(prof: _Profile, side: int, level_half: float, bound: float, first_step: float, centre=None):
    """phi_j where the profile crosses level_half on `side` (+1/-1) of
    `centre` (a computed point inside the level; default the estimate) and
    whether it did inside the prior bound (False: open, the bound returned)."""
    x0 = float(prof.result.phi[prof.j]) if centre is None else float(centre)
    # a bracket from the cached points first
    inside = [a for a, (d, _) in prof.points.items() if (a - x0) * side >= 0 and d < level_half]
    outside = [a for a, (d, _) in prof.points.items() if (a - x0) * side > 0 and d >= level_half]
    a = max(inside, key=lambda v: (v - x0) * side)
    if outside:
        b = min(outside, key=lambda v: (v - x0) * side)
        if (b - x0) * side < (a - x0) * side:  # non-monotone profile: the first rise beyond the estimate
            a = max((v for v in inside if (v - x0) * side < (b - x0) * side), key=lambda v: (v - x0) * side)
    else:
        step = max(first_step, abs(a - x0), 1e-2)
        limit = bound if math.isfinite(bound) else x0 + side * OPEN_LIMIT
        while True:
            b = x0 + side * step
            if (b - limit) * side >= 0:
                b = limit
            d = prof.delta(b)
            if d >= level_half:
                break
            a = b
            if b == limit:
                return (bound if math.isfinite(bound) else None), False
            # next step: where a parabola through the centre and this point would cross, at least doubled
            grow = math.sqrt(level_half / d) if d > 1e-6 else 4.0
            step = abs(b - x0) * min(max(grow * 1.2, 2.0), 4.0)
    root = brentq(lambda x: prof.delta(x) - level_half, a, b, xtol=XTOL, rtol=1e-10, maxiter=40)
    return float(root), True


def _mirrored(problem: Problem, phi) -> np.ndarray | None:
    """phi of the mirrored start (x0, theta0 -> -x0, -theta0, the others
    kept), where both are fitted: mirrored starts give mirrored motion
    (M10 behaviour 2), and only the wear tells the two apart."""
    if not {"x0", "theta0"} <= set(problem.names):
        return None
    values = np.array(problem.values(jnp.asarray(phi)))
    for name in ("x0", "theta0"):
        values[problem.names.index(name)] *= -1.0
    return np.asarray(problem.phi(jnp.asarray(values)))


def profile_intervals(
    problem: Problem,
    result: FitResult,
    names: Sequence[str] | None = None,
    levels: Sequence[float] = LEVELS,
    *,
    max_steps: int = 60,
    progress: bool = False,
    check_lower: bool = True,
) -> dict:
    """Profile-likelihood intervals of `names` (default: every fitted
    parameter) at `levels`. Returns {"intervals": {level: {name: [lo, hi]}}
    in SI (None: open without a prior bound), "identified": {name: bool},
    "profile": {name: {"phi": [...], "delta_loss": [...]}} (the points
    computed, sorted), "evaluations": number of refits}. Raises LowerMinimum
    (unless not check_lower)."""
    import tqdm

    names = list(problem.names if names is None else names)
    levels = sorted(levels, reverse=True)  # the widest first: its bracket serves the narrower ones
    out = {"intervals": {f"{round(100 * lv)}": {} for lv in levels}, "identified": {}, "profile": {}}
    counter = [0]
    lower, upper = np.asarray(problem.lower), np.asarray(problem.upper)
    cov = result.covariance
    for name in tqdm.tqdm(names, desc="intervals", leave=False, disable=not progress):
        j = problem.names.index(name)
        prof = _Profile(problem, result, j, max_steps, counter, check_lower)
        se = math.sqrt(cov[j, j]) if np.isfinite(cov[j, j]) and cov[j, j] > 0 else 0.5
        # the start's mirrored basin: where its profile point lies inside a level, that side of the
        # interval is the far end of the mirrored basin (the hull of both; docs/fitting.md, "Intervals")
        mirror = _mirrored(problem, result.phi) if name in ("x0", "theta0") else None
        m = None if mirror is None or abs(mirror[j] - result.phi[j]) <= XTOL else float(mirror[j])
        d_m = prof.delta(m, start=mirror) if m is not None else math.inf
        identified = True
        for lv in levels:
            q = half_quantile(lv)
            ends = []
            for side, bound in ((-1, lower[j]), (1, upper[j])):
                beyond_mirror = d_m < q and (m - result.phi[j]) * side > 0
                step = min(max(math.sqrt(2 * q) * se, 0.01), 2.0)
                x, closed = _crossing(prof, side, q, float(bound), step, centre=m if beyond_mirror else None)
                identified &= closed or lv != max(levels)
                ends.append(x)
            vals = [None if x is None else float(_value(problem, j, x)) for x in ends]
            out["intervals"][f"{round(100 * lv)}"][name] = vals
        out["identified"][name] = bool(identified)
        xs = sorted(prof.points)
        out["profile"][name] = {"phi": xs, "delta_loss": [prof.points[x][0] for x in xs]}
    out["evaluations"] = counter[0]
    return out


def _value(problem: Problem, j: int, x: float) -> float:
    ref, r = float(problem.reference[j]), problem.refs[j]
    return ref * math.exp(x) if r.log else ref + r.scale * x


def fit_with_intervals(
    problem: Problem,
    *,
    names: Sequence[str] | None = None,
    levels: Sequence[float] = LEVELS,
    fit_kwargs: dict | None = None,
    progress: bool = False,
    stage=None,
) -> tuple[FitResult, dict]:
    """`fit` and then `profile_intervals`; where a profile finds a lower
    minimum, refit from it (without a scan) and start the intervals again
    (at most MAX_RESTARTS times; the intervals' "restarts" says how many).
    stage: called with a line of text as each stage starts (progress)."""
    stage = stage or (lambda text: None)
    kwargs = dict(fit_kwargs or {})
    max_steps = kwargs.get("max_steps", 60)  # the fit's own: one compiled solve for all
    stage(("scan of K_w, then " if kwargs.get("scan") else "") + "least squares")
    result = clamp_to_priors(problem, fit(problem, progress=progress, **kwargs), kwargs)
    kwargs.pop("scan", None)
    kwargs["start_quadrants"] = False  # a restart goes on from the better point found
    restarts = 0
    while True:
        if names is None or len(names):
            stage(f"intervals of {', '.join(problem.names if names is None else names)} (profile likelihood)")
        try:
            iv = profile_intervals(
                problem,
                result,
                names,
                levels,
                max_steps=max_steps,
                progress=progress,
                check_lower=restarts < MAX_RESTARTS,
            )
            break
        except LowerMinimum as lower:
            restarts += 1
            stage(f"a profile found a lower minimum (loss {lower.loss:.6g}): least squares from there")
            wall = result.wall_time
            result = clamp_to_priors(problem, fit(problem, lower.phi, progress=progress, **kwargs), kwargs)
            result.wall_time += wall
    iv["restarts"] = restarts
    return result, iv


def clamp_to_priors(problem: Problem, result: FitResult, fit_kwargs: dict) -> FitResult:
    """The fit with every parameter that Levenberg-Marquardt (unbounded)
    left outside its uniform prior's range held at that bound and the others
    refitted: the maximum of the posterior. Unchanged if all lie inside."""
    from jaxrail.fitting.least_squares import _fit_result

    lower, upper = np.asarray(problem.lower), np.asarray(problem.upper)
    out = (result.phi < lower) | (result.phi > upper)
    if not out.any():
        return result
    held = {n: float(np.clip(result.phi[j], lower[j], upper[j])) for j, n in enumerate(problem.names) if out[j]}
    phi, loss, _, steps, reason = held_fit(
        problem, np.clip(result.phi, lower, upper), held, max_steps=fit_kwargs.get("max_steps", 60)
    )
    clamped = _fit_result(
        problem, phi, loss, reason, result.iterations + steps, fit_kwargs.get("uncertainty", "secant")
    )
    clamped.wall_time, clamped.scan = result.wall_time, result.scan
    clamped.at_bound = sorted(held)
    return clamped
