"""Sensitivity of the lateral motion to the start: finite-time Lyapunov
exponents from forward-mode tangents through the solver, twin trajectories to
check them, and the basin map of the leaning side (docs/model.md M1, M6, M11).

FTLE. The lateral state is l = (x, v_x, theta, omega) (M1). Forward-mode
tangents (`jax.jvp` through `jaxrail.solve_launch` with
`diffrax.ForwardMode`, one per basis direction of the start's l0) give the
lateral block of the state-transition matrix Phi(t) = dl(t)/dl0 on a time
grid. Lengths and speeds are made comparable by the norm
|l|^2 = x^2 + (a theta)^2 + (v_x^2 + (a omega)^2) / omega_ref^2, with a the
half contact length (a theta is the lateral displacement of the contact ends)
and omega_ref = sqrt(2 k_r / m), the frequency of small lateral motion on the
two always-closed rear contacts (M4). The FTLE is

    lambda(t) = ln sigma_max(S Phi(t) S^-1) / t      [1/s]

with S the diagonal of that norm: the growth rate of the most amplified start
perturbation. A chaotic launch has lambda > 0 that settles as t grows.

What the tangent is. jvp differentiates the computed trajectory: on a fixed
step grid, central differences of twin trajectories converge to it as h -> 0
(tests/studies/test_chaos.py). The flow itself is only piecewise smooth: the contact
forces max(k delta, 0) have kinks (k_f = 2e8 N/m), which a Runge-Kutta step
crosses only to the solver's accuracy, so the tangent carries a
discretisation error there that shrinks with the tolerance. Against twin
trajectories 1e-7 m apart (`twin_growth`, which follow the true flow) it is
5-10% of the largest growth at rtol 1e-7, 1-2% at 1e-9 and under 1% at
3e-10 for No.04; use tight tolerances (the default 1e-8 or below).

Basin map. `basin_map` runs a grid of (x0, theta0) through the ensemble
engine and keeps the leaning side (M11) of each: the picture of how the final
lean depends on the start.
"""

from __future__ import annotations

import dataclasses
import math

import diffrax
import jax
import jax.numpy as jnp
import numpy as np

from jaxrail.physics.params import Params, Start
from jaxrail.physics.state import index
from jaxrail.solve.launch import solve_launch
from jaxrail.solve.step_control import step_controller

LATERAL = ("x", "v_x", "theta", "omega")


_START_OF = {"x": "x0", "v_x": "v_x0", "theta": "theta0", "omega": "omega0"}


def lateral_scales(params: Params, omega_ref: float | None = None) -> np.ndarray:
    """Weights S of the lateral norm, (x, v_x, theta, omega) -> m-equivalents:
    (1, 1/omega_ref, a, a/omega_ref); omega_ref [rad/s] defaults to
    sqrt(2 k_r / m)."""
    a = float(params.armature.a)
    if omega_ref is None:
        omega_ref = math.sqrt(2.0 * float(params.contact.k_r) / float(params.armature.m))
    return np.array([1.0, 1.0 / omega_ref, a, a / omega_ref])


def ftle_from_transition(phi, ts, scales=None) -> np.ndarray:
    """lambda(t) = ln sigma_max(S Phi(t) S^-1) / t [1/s] of transition matrices
    phi (n_t, d, d) at times ts (n_t,) [s], S = diag(scales) (default 1)."""
    phi = np.asarray(phi, dtype=float)
    ts = np.asarray(ts, dtype=float)
    s = np.ones(phi.shape[-1]) if scales is None else np.asarray(scales, dtype=float)
    scaled = s[:, None] * phi / s[None, :]
    sigma = np.linalg.svd(scaled, compute_uv=False)[..., 0]
    return np.log(sigma) / ts


def tangent_ftle(vector_field, z0, args, ts, *, scales=None, solver=diffrax.Tsit5(), rtol=1e-10, atol=1e-12):
    """FTLE of any ODE dz/dt = vector_field(t, z, args) from z0 at ts (from
    t = 0): the full transition matrix from one jvp per basis direction
    through diffrax (the machinery of `lateral_ftle`, on any system).
    Returns (lambda (n_t,), Phi (n_t, d, d))."""
    ts = jnp.asarray(ts, dtype=jnp.float64)
    z0 = jnp.asarray(z0, dtype=jnp.float64)

    def flow(z):
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(vector_field),
            solver,
            0.0,
            ts[-1],
            None,
            z,
            args,
            stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol),
            saveat=diffrax.SaveAt(ts=ts),
            adjoint=diffrax.ForwardMode(),
            max_steps=1_000_000,
        )
        return sol.ys

    basis = jnp.eye(z0.shape[0])
    tangents = jax.jit(jax.vmap(lambda v: jax.jvp(flow, (z0,), (v,))[1]))(basis)  # (d_in, n_t, d_out)
    phi = np.moveaxis(np.asarray(tangents), 0, -1)  # (n_t, d_out, d_in)
    return ftle_from_transition(phi, ts, scales), phi


@dataclasses.dataclass
class LateralFTLE:
    """Result of `lateral_ftle` (numpy arrays, SI).

    ts: times [s] (n_t,); lateral: (x, v_x, theta, omega) of the launch at
    ts (n_t, 4); phi: lateral transition matrices dl(t)/dl0 (n_t, 4, 4);
    scales: the norm's weights (4,); ftle: lambda(t) [1/s] (n_t,);
    direction: the most amplified start direction at the last time, a unit
    vector in the scaled norm (4,)."""

    ts: np.ndarray
    lateral: np.ndarray
    phi: np.ndarray
    scales: np.ndarray
    ftle: np.ndarray
    direction: np.ndarray

    def growth(self, direction) -> np.ndarray:
        """|S Phi(t) v| / |S v| for a start direction v (unscaled, (4,))."""
        v = np.asarray(direction, dtype=float)
        return np.linalg.norm(self.scales * (self.phi @ v), axis=-1) / np.linalg.norm(self.scales * v)


def _lateral_indices(params: Params) -> jnp.ndarray:
    k = params.circuit.n_modules
    return jnp.array([index(k, name) for name in LATERAL])


def _with_lateral(start: Start, l0) -> Start:
    return Start(x0=l0[0], v_x0=l0[1], theta0=l0[2], omega0=l0[3])


def _start_vector(start: Start) -> jnp.ndarray:
    return jnp.stack([jnp.asarray(getattr(start, _START_OF[n]), jnp.float64) for n in LATERAL])


def exit_time(params: Params, start: Start, *, rtol=1e-8, atol=1e-11, max_steps=200_000) -> float:
    """Muzzle time [s] of a launch (for choosing a time grid inside it)."""
    sol = jax.jit(
        lambda p, s: solve_launch(p, s, saveat=diffrax.SaveAt(t1=True), rtol=rtol, atol=atol, max_steps=max_steps)
    )(params, start)
    return float(sol.ts[-1])


def time_grid(params: Params, start: Start, n: int = 100, *, fraction: float = 0.98, **solver) -> np.ndarray:
    """n times from T/n to `fraction` T, T the launch's muzzle time [s]."""
    t_exit = exit_time(params, start, **solver)
    return np.linspace(fraction * t_exit / n, fraction * t_exit, n)


def _lateral_solution(params, start, ts, rtol, atol, max_steps):
    idx = _lateral_indices(params)

    # contact_steps off: a differentiated solve (step_control.step_controller)
    controller = step_controller(rtol, atol, params, contact_steps=False)

    def flow(l0):
        sol = solve_launch(
            params,
            _with_lateral(start, l0),
            saveat=diffrax.SaveAt(ts=ts),
            max_steps=max_steps,
            adjoint=diffrax.ForwardMode(),
            controller=controller,
        )
        return sol.ys[:, idx]

    return flow


def lateral_ftle(
    params: Params,
    start: Start,
    ts,
    *,
    omega_ref: float | None = None,
    rtol: float = 1e-8,
    atol: float = 1e-11,
    max_steps: int = 200_000,
) -> LateralFTLE:
    """FTLE of the lateral motion of one launch on the time grid ts [s]
    (inside the launch: see `time_grid`), from four forward-mode tangents
    through `solve_launch`. rtol, atol: the solver's tolerances (tighter than
    an ensemble's: the tangent is only as good as the trajectory)."""
    ts = jnp.asarray(ts, dtype=jnp.float64)
    fn = jax.jit(_tangents_impl, static_argnames=("max_steps",))
    lateral, tangents = fn(params, start, ts, rtol, atol, max_steps=max_steps)
    lateral = np.asarray(lateral)
    if not np.all(np.isfinite(lateral)):
        raise ValueError("the launch ended (or failed) before the last time of the grid; use time_grid()")
    phi = np.moveaxis(np.asarray(tangents), 0, -1)  # (n_t, 4 out, 4 in)
    scales = lateral_scales(params, omega_ref)
    ts_np = np.asarray(ts)
    scaled = scales[:, None] * phi[-1] / scales[None, :]
    _, _, vt = np.linalg.svd(scaled)
    return LateralFTLE(
        ts=ts_np,
        lateral=lateral,
        phi=phi,
        scales=scales,
        ftle=ftle_from_transition(phi, ts_np, scales),
        direction=vt[0] * np.sign(vt[0][np.argmax(np.abs(vt[0]))]),
    )


def _tangents_impl(params, start, ts, rtol, atol, *, max_steps):
    flow = _lateral_solution(params, start, ts, rtol, atol, max_steps)
    l0 = _start_vector(start)
    return jax.vmap(lambda v: jax.jvp(flow, (l0,), (v,)), out_axes=(None, 0))(jnp.eye(4))


def twin_growth(
    params: Params,
    start: Start,
    ts,
    direction,
    h: float = 1e-7,
    *,
    omega_ref: float | None = None,
    rtol: float = 1e-8,
    atol: float = 1e-11,
    max_steps: int = 200_000,
) -> np.ndarray:
    """Growth |S (l_+(t) - l_-(t))| / |S (l_+(0) - l_-(0))| of twin
    trajectories started h apart (in the scaled norm, [m]) along `direction`
    (x, v_x, theta, omega), centred on `start`: the finite-difference check of
    `LateralFTLE.growth`."""
    scales = lateral_scales(params, omega_ref)
    v = np.asarray(direction, dtype=float)
    dl = 0.5 * h * v / np.linalg.norm(scales * v)
    ts = jnp.asarray(ts, dtype=jnp.float64)
    flow = jax.jit(
        lambda p, s, l0: _lateral_solution(p, s, ts, rtol, atol, max_steps)(l0),
    )
    l0 = np.asarray(_start_vector(start))
    plus = np.asarray(flow(params, start, jnp.asarray(l0 + dl)))
    minus = np.asarray(flow(params, start, jnp.asarray(l0 - dl)))
    return np.linalg.norm(scales * (plus - minus), axis=-1) / np.linalg.norm(scales * 2 * dl)
