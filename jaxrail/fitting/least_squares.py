"""The least-squares fit to diagnostics: Levenberg-Marquardt (optimistix) on
the whitened residuals of `jaxrail.fitting.problem`, with a forward-mode
Jacobian (diffrax.ForwardMode), optionally after a scan along K_w (without
the wear diagnostic the loss is nearly flat and rough along a K_w-lambda
valley); standard errors and correlations from the Gauss-Newton (Laplace)
approximation at the optimum (`jaxrail.fitting.uncertainty`, SVD). The
intervals are profile-likelihood ones (`jaxrail.fitting.intervals`).

Every Levenberg-Marquardt solve here, the fit of all parameters, the scan's
and the profiles' fits with one parameter held, goes through one compiled
function (`_least_squares`): a held parameter is a mask and a value, not a
smaller problem, so the fit compiles once. See docs/fitting.md.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import time
from collections.abc import Callable, Sequence

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx

from jaxrail.fitting.measurement import Prediction
from jaxrail.fitting.problem import Problem, jacobian, predict_jit, residuals, residuals_jit
from jaxrail.fitting.uncertainty import laplace
from jaxrail.solve.results import ResultCode

DEFAULT_SCAN = tuple(np.linspace(-2.0, 2.0, 7))  # log offsets of K_w for the scan: x0.14 .. x7.4


# optimistix's Cauchy termination of Levenberg-Marquardt, on phi and on the loss: 1e-3 in phi is
# 0.1% of a log parameter or 0.001 prior sigma of the start, far inside any interval, and at a
# minimum it moves the loss by ~1e-6; with 1e-4 the profile refits of the hidden-check data set 0
# took 38-41 steps each (docs/fitting.md, "Cost")
LM_TOL = 1e-3


def progress_enabled() -> bool:
    """Progress on stderr only for a terminal, and not when TQDM_DISABLE is set."""
    if os.environ.get("TQDM_DISABLE", "").strip() not in ("", "0"):
        return False
    return bool(getattr(sys.stderr, "isatty", lambda: False)())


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


def _residuals_at(phi, problem: Problem, held, value):
    """The whitened residuals at phi with the `held` entries at `value`."""
    return residuals(jnp.where(held, value, phi), problem, diffrax.ForwardMode())


_held_residuals = eqx.filter_custom_jvp(_residuals_at)


@_held_residuals.def_jvp
def _held_residuals_jvp(primals, tangents):
    # the Jacobian materialised by forward mode (one solve carrying a tangent per parameter) when
    # linearised, so that Levenberg-Marquardt's products with J and J^T are products with a matrix
    # rather than runs of the solve's tangent program and of its transpose (docs/fitting.md, "Optimiser")
    phi, problem, held, value = primals
    r, J = _value_and_jacobian(phi, problem, held, value)
    return r, J @ tangents[0]


def _value_and_jacobian(phi, problem: Problem, held, value):
    def column(e):
        return jax.jvp(lambda p: _residuals_at(p, problem, held, value), (phi,), (e,))

    r, J = jax.vmap(column, out_axes=(None, -1))(jnp.eye(phi.shape[0], dtype=phi.dtype))
    return r, J


def _residuals_held(phi, args):
    problem, held, value = args
    return _held_residuals(phi, problem, held, value)


@eqx.filter_jit
def _least_squares(problem: Problem, phi0, held, value, solver, max_steps: int):
    """Levenberg-Marquardt over phi with the entries `held` (a boolean mask)
    kept at `value` (their columns of the Jacobian are zero)."""
    args = (problem, held, value)
    phi0 = jnp.where(held, value, phi0)
    sol = optx.least_squares(
        _residuals_held, solver, phi0, args=args, max_steps=max_steps, throw=False, options={"jac": "fwd"}
    )
    phi = jnp.where(held, value, sol.value)
    r = sol.state.f_info.residual  # at the last accepted phi, the solution (no solve again)
    return phi, sol.result, sol.stats["num_steps"], 0.5 * jnp.sum(r**2)


class LevenbergMarquardt(optx.AbstractGaussNewton):
    """optimistix's Levenberg-Marquardt (damped Newton steps in a classical
    trust region, the same fields), which also ends at the loss's round-off
    floor: once a step has been rejected and the next step it proposes
    would move phi by less than the Cauchy tolerance (max_i |dphi_i| /
    (atol + rtol |phi_i|) < 1), it stops at the last accepted phi.

    The loss of a launch is only as smooth as its adaptive solve: a change
    of phi by 1e-12 can move it by 0.01 (another step sequence). At a
    minimum optimistix's solver then rejects one shrinking step after
    another, ~25 of them, until a step of ~1e-16 leaves phi unchanged and
    passes its test; the steps below the tolerance change nothing that the
    tolerance resolves (docs/fitting.md, "Optimiser")."""

    rtol: float
    atol: float
    norm: Callable = optx.max_norm
    descent: optx.DampedNewtonDescent = optx.DampedNewtonDescent(linear_solver=lx.QR())
    search: optx.ClassicalTrustRegion = optx.ClassicalTrustRegion()
    verbose: Callable = _verbose

    def terminate(self, fn, y, args, options, state, tags):
        scaled = jax.tree.map(lambda a, b: jnp.abs(a - b) / (self.atol + self.rtol * jnp.abs(b)), state.y_eval, y)
        floor = (state.num_steps_since_acceptance > 0) & (self.norm(scaled) < 1.0)
        return state.terminate | floor, state.result


def _solver(rtol: float, atol: float):
    # the same solver with or without a bar, so that both share one compilation
    return LevenbergMarquardt(rtol=rtol, atol=atol)


def held_fit(problem: Problem, phi0, held: dict, *, max_steps: int = 60, rtol: float = LM_TOL, atol: float = LM_TOL):
    """The fit of the other parameters with those of `held` ({name: phi})
    held: (phi, loss, converged, steps, reason); reason "converged",
    "max_steps" (optimistix's nonlinear_max_steps_reached) or "failed"; a
    solve out of steps whose end passes the termination test for the
    Gauss-Newton step from it (`gauss_newton_stationary`) counts as
    converged. The compiled solve is the fit's own."""
    mask = np.zeros(len(problem.refs), dtype=bool)
    value = np.zeros(len(problem.refs))
    for name, v in held.items():
        j = problem.names.index(name)
        mask[j], value[j] = True, v
    phi, result, steps, loss = _least_squares(
        problem,
        jnp.asarray(phi0, dtype=jnp.float64),
        jnp.asarray(mask),
        jnp.asarray(value),
        _solver(rtol, atol),
        max_steps,
    )
    ok = bool(result == optx.RESULTS.successful)
    reason = "converged" if ok else "max_steps" if result == optx.RESULTS.nonlinear_max_steps_reached else "failed"
    if reason == "max_steps" and gauss_newton_stationary(problem, phi, mask, rtol, atol):
        ok, reason = True, "converged"
    return np.asarray(phi), float(loss), ok, int(steps), reason


def gauss_newton_stationary(problem: Problem, phi, held=None, rtol: float = LM_TOL, atol: float = LM_TOL) -> bool:
    """Whether phi passes optimistix's Cauchy termination test for the
    Gauss-Newton step from it, delta = -pinv(J) r (J: the forward-mode
    Jacobian of the whitened residuals r, the `held` columns zero):
    |delta_i| < atol + rtol |phi_i| and the decrease of the loss it predicts,
    |J delta|^2 / 2, < atol + rtol * loss.

    optimistix's Levenberg-Marquardt tests termination only after an accepted
    step; at a minimum whose loss sits at the round-off of the solves, every
    proposed step can be rejected until max_steps, and a fit standing at its
    minimum would be reported as not converged (docs/fitting.md)."""
    phi = jnp.asarray(phi, dtype=jnp.float64)
    r = np.asarray(residuals_jit(phi, problem))
    J = np.array(jacobian(phi, problem))
    if held is not None:
        J[:, np.asarray(held, dtype=bool)] = 0.0
    if not (np.all(np.isfinite(r)) and np.all(np.isfinite(J))):
        return False
    delta = -np.linalg.pinv(J, rcond=1e-12) @ r
    loss = 0.5 * float(r @ r)
    small_step = np.all(np.abs(delta) < atol + rtol * np.abs(np.asarray(phi)))
    small_decrease = 0.5 * float(np.sum((J @ delta) ** 2)) < atol + rtol * loss
    return bool(small_step and small_decrease)


@dataclasses.dataclass
class FitResult:
    """A fit: estimates [SI], Laplace standard errors [SI] and relative (log-space)
    ones (secant Jacobian; the local autodiff ones beside them), correlation,
    loss (half chi^2 incl. the Gaussian priors), chi2 of the data alone, the
    Jacobian of whitened residuals at the optimum and the prediction there."""

    names: tuple[str, ...]
    phi: np.ndarray
    estimates: dict
    std_errors: dict
    std_errors_log: dict
    std_errors_local: dict  # relative, from the local (autodiff) Jacobian
    covariance: np.ndarray  # in phi units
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
    scan: dict | None = None  # the profile scan along K_w (fit(scan=...))
    priors: dict = dataclasses.field(default_factory=dict)  # Problem.prior() of every parameter
    chi2_parts: dict = dataclasses.field(default_factory=dict)  # chi2 of each diagnostic
    at_bound: list = dataclasses.field(default_factory=list)  # parameters held at a prior bound (intervals)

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
            "chi2_parts": self.chi2_parts,
            "n_data": self.n_data,
            "reduced_chi2": self.chi2 / max(dof, 1),
            "priors": self.priors,
            "nuisance": {
                n: {
                    "estimate": self.estimates[n],
                    "std_error": self.std_errors[n],
                    "std_error_relative": self.std_errors_log[n],
                    "prior": prior,
                }
                for n, prior in self.priors.items()
                if prior["kind"] in ("normal", "log_normal")
            },
            "prediction": {
                "wear": {"front_right": float(self.prediction.wear[0]), "front_left": float(self.prediction.wear[1])},
                "muzzle_velocity": float(self.prediction.muzzle_velocity),
                "exit_time": float(self.prediction.exit_time),
            },
            **({"scan": self.scan["points"]} if self.scan else {}),
            "at_prior_bound": list(self.at_bound),
            "iterations": self.iterations,
            "converged": self.converged,
            "result": self.result,
            "wall_time": self.wall_time,
        }


def fit(
    problem: Problem,
    phi0=None,
    *,
    max_steps: int = 60,
    rtol: float = LM_TOL,
    atol: float = LM_TOL,
    progress: bool = False,
    uncertainty: str = "secant",
    scan: Sequence[float] | None = None,
    scan_param: str = "K_w",
    start_quadrants: bool = True,
) -> FitResult:
    """Fit `problem` by Levenberg-Marquardt from phi0 (default 0: the
    scenario's values); rtol/atol: optimistix's Cauchy termination on phi
    and the whitened residuals. progress: a tqdm bar on stderr per stage.
    uncertainty: the Laplace covariance's Jacobian, "secant" or "local" (see
    `laplace`), or "none" (no covariance: NaN standard errors, for refits).
    scan: offsets in fit space of `scan_param` (e.g. DEFAULT_SCAN: log K_w
    from x1/7.4 to x7.4; None, the default: no scan) at which the other
    parameters are fitted first (a profile); the fit of all then starts from
    the best. Without the wear diagnostic the loss is nearly flat and rough
    along the K_w-lambda valley, so a fit from one starting point can stop in
    a local minimum far from the global one (docs/fitting.md).
    start_quadrants: where the lateral start (x0, theta0) is fitted with its
    prior, fit from each of the four starts (x0, theta0) = centre +- 1 prior
    sigma (phi0 of the others) and keep the lowest: the loss has a minimum
    per lean side and sign of the tilt (M10 behaviour 2: mirrored starts give
    mirrored motion, which only the wear tells apart), and a fit from one
    start stays in its own (docs/fitting.md).
    Converged means optimistix's termination test passed (or, out of
    steps, passes for the Gauss-Newton step from the end:
    `gauss_newton_stationary`) and the model launch at the estimate reaches
    the muzzle.
    """
    import tqdm

    t0 = time.perf_counter()
    phi0 = np.zeros(len(problem.refs)) if phi0 is None else np.asarray(phi0, dtype=float)
    scanned = None
    if scan is not None and scan_param in problem.names:
        j = problem.names.index(scan_param)
        offsets = np.asarray(scan, dtype=float)
        losses, others = np.full(offsets.shape, np.nan), np.zeros((len(offsets), len(phi0)))
        order = np.argsort(np.abs(offsets - phi0[j]))
        warm = {-1: phi0, 1: phi0}
        for n, k in enumerate(tqdm.tqdm(order, desc=f"scan {scan_param}", leave=False, disable=not progress)):
            side = 1 if offsets[k] >= phi0[j] else -1
            ph, ls, *_ = held_fit(problem, warm[side], {scan_param: offsets[k]}, max_steps=max_steps)
            for s in (side, -side) if n == 0 else (side,):
                warm[s] = ph
            losses[k], others[k] = ls, ph
        best = int(np.nanargmin(losses))
        phi0 = others[best]
        values = np.asarray(problem.values(jnp.asarray(others)))[:, j] if len(others) else np.zeros(0)
        scanned = {"name": scan_param, "values": values, "loss": losses}
    starts = [phi0]
    nuis = [problem.names.index(n) for n in ("x0", "theta0") if n in problem.nuisance]
    if start_quadrants and len(nuis) == 2:
        starts = []
        for sx, st in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
            q = np.array(phi0, dtype=float)
            q[nuis] = np.asarray(problem.prior_mean)[nuis] + np.array([sx, st]) / np.asarray(problem.prior_weight)[nuis]
            starts.append(q)
    best, total = None, 0
    for k, q in enumerate(starts):
        desc = "least squares" + (f" from start {k + 1}/{len(starts)}" if len(starts) > 1 else "")
        bar = tqdm.tqdm(total=max_steps, desc=desc, unit="step", leave=False, disable=not progress)
        _Progress.bar = bar
        try:
            out = held_fit(problem, q, {}, max_steps=max_steps, rtol=rtol, atol=atol)
        finally:
            _Progress.bar = None
            bar.close()
        total += out[3]
        if best is None or (out[1] < best[1] and np.isfinite(out[1])):
            best = out
    phi, final_loss, ok, _, reason = best
    result = _fit_result(problem, phi, final_loss, reason, total, uncertainty)
    result.wall_time = time.perf_counter() - t0
    if scanned is not None:
        values = np.append(scanned["values"], result.estimates[scan_param])
        loss = np.append(scanned["loss"], result.loss)
        order = np.argsort(values)
        delta = loss[order] - result.loss
        result.scan = {"points": {"name": scan_param, "values": values[order].tolist(), "delta_loss": delta.tolist()}}
    return result


def _fit_result(problem: Problem, phi, final_loss: float, reason: str, steps: int, uncertainty: str) -> FitResult:
    p = len(phi)
    if uncertainty == "none":
        J, cov = np.zeros((1, p)), np.full((p, p), np.nan)
        local = cov
    else:
        J, cov, local = laplace(problem, phi, uncertainty)
    pred = predict_jit(problem, jnp.asarray(phi))
    r = np.asarray(residuals(jnp.asarray(phi), problem))
    d = problem.data
    n_i, n_t, n_w = d.current.shape[0], d.arrivals.shape[0], d.wear.shape[0]
    values = np.asarray(problem.values(jnp.asarray(phi)))
    se_phi = np.sqrt(np.diag(cov))
    se = [v * s if ref.log else ref.scale * s for v, s, ref in zip(values, se_phi, problem.refs)]

    def relative(se_ph):
        return [s if ref.log else s * ref.scale / max(abs(v), 1e-300) for v, s, ref in zip(values, se_ph, problem.refs)]

    rel, rel_local = relative(se_phi), relative(np.sqrt(np.diag(local)))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(se_phi, se_phi)
    np.fill_diagonal(corr, 1.0)  # exactly, not 1 - 1e-16
    names = problem.names
    converged = reason == "converged" and int(pred.result) == ResultCode.MUZZLE
    parts = {
        "current": float(np.sum(r[:n_i] ** 2)),
        "arrivals": float(np.sum(r[n_i : n_i + n_t] ** 2)),
        **({"wear": float(np.sum(r[n_i + n_t : n_i + n_t + n_w] ** 2))} if n_w else {}),
    }
    return FitResult(
        names=names,
        phi=np.asarray(phi),
        estimates={n: float(v) for n, v in zip(names, values)},
        std_errors={n: float(s) for n, s in zip(names, se)},
        std_errors_log={n: float(s) for n, s in zip(names, rel)},
        std_errors_local={n: float(s) for n, s in zip(names, rel_local)},
        covariance=cov,
        covariance_local=local,
        correlation={a: {b: float(corr[i, j]) for j, b in enumerate(names)} for i, a in enumerate(names)},
        loss=float(final_loss),
        chi2=float(np.sum(r[: n_i + n_t + n_w] ** 2)),
        n_data=int(n_i + n_t + n_w),
        iterations=int(steps),
        converged=converged,
        result="converged" if converged else _result_text(reason, pred),
        wall_time=0.0,
        jacobian=J,
        prediction=pred,
        masked_current=int(np.sum(~np.isfinite(np.asarray(pred.current)))),
        priors=problem.prior(),
        chi2_parts=parts,
    )


def _result_text(reason: str, pred) -> str:
    if int(pred.result) != ResultCode.MUZZLE:
        return f"model launch at the estimate: {ResultCode(int(pred.result)).label}"
    if reason == "max_steps":  # optimistix: nonlinear_max_steps_reached
        return "did not converge: Levenberg-Marquardt ran out of steps (--max-steps)"
    return "did not converge: Levenberg-Marquardt failed"


def standard_error_summary(result: FitResult) -> str:
    """A few human-readable lines: estimate +- standard error per parameter."""
    lines = []
    for n in result.names:
        v, s, r = result.estimates[n], result.std_errors[n], result.std_errors_log[n]
        lines.append(f"{n:<8} {v:.6g} +- {s:.3g}  ({100 * r:.1f}%)" if math.isfinite(r) else f"{n:<8} {v:.6g}")
    return "\n".join(lines)
