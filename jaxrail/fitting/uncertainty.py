"""Uncertainty of a fit: the Gauss-Newton (Laplace) covariance from the SVD of
a local or secant Jacobian of the whitened residuals, and the Fisher
information.

The covariance is V diag(1/s^2) V^T from the singular value decomposition
J = U diag(s) V^T of the whitened Jacobian (priors' rows included), never
inv(J^T J) (which squares J's condition number): a direction whose singular
value is zero to working precision (s <= RANK_RTOL s_max) has infinite
variance, and every parameter with a component along it gets an infinite
standard error, not the zero variance a pseudo-inverse would report.
The intervals of `jaxrail fit` are profile-likelihood ones
(`jaxrail.fitting.intervals`); the covariance gives their first bracket, the
Laplace standard errors and correlations, and the mass matrix of the
posterior sampler.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from jaxrail.fitting.problem import Problem, jacobian, residuals_jit

SECANT_MIN_STEP, SECANT_MAX_STEP = 1e-3, 1.0  # bounds of the secant steps [phi units]


SECANT_ITERATIONS = 2


RANK_RTOL = 1e-10  # a singular value below this fraction of the largest counts as zero (float64: s^2 ~ 1e-20)


def svd_covariance(J: np.ndarray, rtol: float = RANK_RTOL) -> np.ndarray:
    """Covariance of phi, V diag(1/s^2) V^T, from the SVD of the whitened
    Jacobian J (rows: residuals, columns: parameters). Where J is rank
    deficient, the variances and covariances of the parameters that the null
    directions touch are inf (nan off the diagonal between two of them)."""
    J = np.asarray(J, dtype=float)
    _, s, vt = np.linalg.svd(J, full_matrices=False)
    p = J.shape[1]
    if s.size < p:  # fewer residuals than parameters
        s = np.concatenate([s, np.zeros(p - s.size)])
        vt = np.linalg.svd(np.vstack([J, np.zeros((p - J.shape[0], p))]))[2]
    good = s > rtol * (s[0] if s.size and s[0] > 0 else 1.0)
    v = vt.T
    cov = (v[:, good] / s[good] ** 2) @ v[:, good].T
    touched = np.any(np.abs(v[:, ~good]) > 1e-8, axis=1)
    if touched.any():
        cov[touched, :] = np.nan
        cov[:, touched] = np.nan
        cov[touched, touched] = np.inf
    return cov


def secant_jacobian(problem: Problem, phi, steps) -> np.ndarray:
    """Central differences of the whitened residuals with one step per
    parameter (phi units): the response over that range, not at a point."""
    phi = jnp.asarray(phi, dtype=jnp.float64)
    cols = []
    for k, h in enumerate(np.asarray(steps, dtype=float)):
        e = jnp.zeros_like(phi).at[k].set(h)
        up, down = residuals_jit(phi + e, problem), residuals_jit(phi - e, problem)
        cols.append((np.asarray(up) - np.asarray(down)) / (2 * h))
    return np.stack(cols, axis=1)


def _steps(cov: np.ndarray) -> np.ndarray:
    sd = np.sqrt(np.diag(cov))
    return np.clip(np.where(np.isfinite(sd), sd, SECANT_MAX_STEP), SECANT_MIN_STEP, SECANT_MAX_STEP)


def laplace(problem: Problem, phi, method: str = "secant") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Jacobian J of the whitened residuals at phi, the Gauss-Newton
    (Laplace) covariance of phi from its SVD (`svd_covariance`), and the
    local one (autodiff J) beside it.

    method "local": J by forward-mode autodiff at phi. "secant" (default):
    J by central differences over +-1 standard error of each parameter
    (starting from the local one, iterated SECANT_ITERATIONS times; steps
    clipped to [1e-3, 1] in phi). The arrival times are piecewise smooth in
    K_w and the start, with kinks where a contact's opening and closing
    sequence changes; their local slopes swing around the trend by factors
    of 2-3 over a few per cent of K_w, so the local curvature can overstate
    what noise-sized data resolve (docs/fitting.md). The secant Jacobian
    measures the trend on the scale of the uncertainty itself.
    """
    J = np.asarray(jacobian(jnp.asarray(phi), problem))
    cov = local = svd_covariance(J)
    if method == "local":
        return J, cov, local
    if method != "secant":
        raise ValueError(f"method must be 'secant' or 'local', got {method!r}")
    for _ in range(SECANT_ITERATIONS):
        J = secant_jacobian(problem, phi, _steps(cov))
        cov = svd_covariance(J)
    return J, cov, local


def fisher_information(problem: Problem, phi=None) -> np.ndarray:
    """J^T J of the whitened residuals at phi (default 0), Gaussian priors
    included: the Fisher information about phi."""
    phi = jnp.zeros(len(problem.refs)) if phi is None else jnp.asarray(phi)
    J = np.asarray(jacobian(phi, problem))
    return J.T @ J
