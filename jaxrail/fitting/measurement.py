"""The measurement model of the fit (docs/model.md M1-M9 as the forward model):
what a Rogowski coil and B-dot probes would record of a launch.

- the launcher current i(t) = sum of the module currents (M2), saved at the
  current file's sample times (`diffrax.SaveAt(ts=...)`);
- the arrival time t*(p) at each probe position p: the time at which the mass
  centre's axial position y reaches p (y(t*) = p, M1), found on the dense
  solution by Newton's method and differentiated by the implicit-function
  theorem, dt*/dphi = -(dy/dphi)/v_y at fixed t (not positions interpolated
  from times); a probe at the muzzle (p = L_b) is the muzzle event's time (M6);
- the front wear of the recovered armature, W_1 (front right) and W_2 (front
  left) of the final state at the muzzle (M7), and the muzzle velocity v_y
  there (M6).

phi (the fit's parameter vector, `jaxrail.fitting.problem`) only appears in
the derivatives named here; theta is the armature's rotation (M1).
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from jaxrail.physics.params import Params, Start
from jaxrail.physics.state import index
from jaxrail.solve.launch import solve_launch
from jaxrail.solve.results import result_code
from jaxrail.solve.step_control import step_controller

N_BRACKET = 1024  # grid intervals over the launch that bracket each arrival


N_NEWTON = 8  # Newton steps on the dense solution for each arrival


FIT_RTOL, FIT_ATOL = 1e-7, 1e-9  # solver tolerances of the fit (arrivals to ~1 ns, current to ~0.05 A)


WEAR_CORNERS = ("front_right", "front_left")  # the wear file's corners: W_1, W_2 of M1/M7


class Prediction(eqx.Module):
    """The model's diagnostics: current [A] at the sample times (inf past the
    muzzle), arrival time [s] at each probe, exit time [s], front wear
    [W_1, W_2] at the muzzle [m] (M7), muzzle velocity [m/s], a ResultCode."""

    current: Float[Array, " n"]
    arrivals: Float[Array, " m"]
    exit_time: Float[Array, ""]
    result: Array
    wear: Float[Array, "2"]
    muzzle_velocity: Float[Array, ""]


def arrival_times(sol: diffrax.Solution, positions: Float[Array, " m"], n_modules: int, exit_time) -> Array:
    """Times [s] at which the mass centre reaches each position [m] (y(t*) = p).

    Found on the dense solution: a grid over [0, exit_time] brackets each
    crossing (y never decreases, M5), then Newton steps refine it; its
    gradient is the implicit-function one, dt*/dphi = -(dy/dphi)(t*)/v_y(t*).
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
        # value t (y(t) = pos to round-off); derivative -(dy/dphi)/v_y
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
        # derivatives of the fit: no steps ending at contact switches (they bias them, step_control)
        controller=step_controller(rtol, atol, params, contact_steps=False),
        split_at_breakaway=True,
    )
    exit_time, z1 = sol.ts[-1], sol.ys[-1]
    current = jnp.sum(sol.ys[:-1, k : 2 * k], axis=-1)
    arrivals = arrival_times(sol, positions, k, exit_time)
    wear = jnp.stack([z1[index(k, "W_1")], z1[index(k, "W_2")]])
    return Prediction(current, arrivals, exit_time, result_code(sol.result, z1), wear, z1[index(k, "v_y")])


class Measurements(eqx.Module):
    """Diagnostics as the fit uses them (SI): current samples (t_current [s],
    current [A]) and probe arrivals (positions [m], arrivals [s]), with the
    stated noise (standard deviations) sigma_current [A], sigma_arrival [s];
    optionally the recovered armature's front wear: `wear` [m] of the corners
    `wear_index` (0: W_1 front right, 1: W_2 front left, M7) with their own
    sigmas `sigma_wear` [m] (empty: no wear data)."""

    t_current: Float[Array, " n"]
    current: Float[Array, " n"]
    positions: Float[Array, " m"]
    arrivals: Float[Array, " m"]
    sigma_current: Float[Array, ""]
    sigma_arrival: Float[Array, ""]
    wear: Float[Array, " w"] = eqx.field(default_factory=lambda: jnp.zeros(0))
    sigma_wear: Float[Array, " w"] = eqx.field(default_factory=lambda: jnp.ones(0))
    wear_index: tuple[int, ...] = eqx.field(static=True, default=())

    @classmethod
    def from_records(cls, current, arrivals, sigma_current, sigma_arrival, wear=None) -> Measurements:
        """From a current record (`.t` [s], `.current` [A]) and an arrivals
        record (`.positions` [m], `.times` [s]), as `jaxrail.fitting.diagnostics`
        loads them and `jaxrail.fitting.synth` makes them, with the stated noise;
        wear: a `jaxrail.fitting.wear_file.WearData` (or None)."""
        extra = {}
        if wear is not None:
            extra = dict(
                wear=jnp.asarray(wear.depth, dtype=jnp.float64),
                sigma_wear=jnp.asarray(wear.sigma, dtype=jnp.float64),
                wear_index=tuple(WEAR_CORNERS.index(c) for c in wear.corners),
            )
        return cls(
            t_current=jnp.asarray(current.t),
            current=jnp.asarray(current.current),
            positions=jnp.asarray(arrivals.positions),
            arrivals=jnp.asarray(arrivals.times),
            sigma_current=jnp.asarray(sigma_current),
            sigma_arrival=jnp.asarray(sigma_arrival),
            **extra,
        )
