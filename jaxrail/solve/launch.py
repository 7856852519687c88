"""One launch, breech to muzzle: `simulate(params, start, ...)`.

A pure function built on `diffrax.diffeqsolve` (M1-M9): the power-module
trigger times are jump times of the step-size controller, the muzzle y = L_b
is a terminal event located by root finding, and failures inside jit come back
as a `ResultCode`, never as an exception.
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx

from jaxrail.physics.dynamics import vector_field
from jaxrail.physics.params import Params, Start
from jaxrail.physics.state import State, index, initial_state
from jaxrail.solve.results import Solution, Summary, result_code
from jaxrail.solve.step_control import step_controller

# The muzzle root find (M6), the one place `simulate` and the ensemble engine
# read it from. Newton stops when its last step in t is below
# MUZZLE_ATOL + MUZZLE_RTOL |t| [s] and the event function below is below
# MUZZLE_ATOL. That function is (y - L_b) / L_b, the distance to the muzzle
# as a fraction of the barrel, so the tolerance on it is relative to the
# scale of what it compares: float64 resolves y near L_b only to its spacing,
# 2.2e-16 L_b at best, 1.8e-15 m near 12 m (an absolute 1e-15 m could not be
# met there, so launches that reached the muzzle were reported failed). 1e-14
# of L_b is 45 to 90 times that spacing, and the exit time it leaves, 1e-14
# L_b / v, is far inside the solver's error.
MUZZLE_RTOL = 1e-12
MUZZLE_ATOL = 1e-14


def muzzle_event(params: Params) -> diffrax.Event:
    """Terminal event at y = L_b, located by Newton's method on (y - L_b) / L_b
    (M6; tolerances `MUZZLE_RTOL`, `MUZZLE_ATOL`)."""
    iy = index(params.circuit.n_modules, "y")
    return diffrax.Event(
        lambda t, y, args, **kwargs: (y[iy] - args.launcher.L_b) / args.launcher.L_b,
        root_finder=optx.Newton(rtol=MUZZLE_RTOL, atol=MUZZLE_ATOL),
    )


def solve_launch(
    params: Params,
    start: Start,
    *,
    saveat: diffrax.SaveAt,
    solver: diffrax.AbstractSolver = diffrax.Tsit5(),
    rtol: float = 1e-6,
    atol: float = 1e-9,
    t_max: float = 10e-3,
    max_steps: int = 16384,
    track_energy: bool = False,
    adjoint: diffrax.AbstractAdjoint = diffrax.RecursiveCheckpointAdjoint(),
    controller: diffrax.AbstractStepSizeController | None = None,
) -> diffrax.Solution:
    """The diffrax solve of one launch (M1-M9) with any `saveat`: the common
    core of `simulate`, the fits and the chaos measures. The trigger times are
    jump times; the muzzle is a terminal event; failures come back in
    `sol.result` (use `result_code`). controller: the step-size control
    (None: `step_controller(rtol, atol, params)`, which then sets rtol, atol)."""
    controller = step_controller(rtol, atol, params) if controller is None else controller
    return diffrax.diffeqsolve(
        diffrax.ODETerm(vector_field),
        solver,
        t0=0.0,
        t1=t_max,
        dt0=None,
        y0=initial_state(params, start, track_energy),
        args=params,
        stepsize_controller=controller,
        event=muzzle_event(params),
        saveat=saveat,
        max_steps=max_steps,
        adjoint=adjoint,
        throw=False,
    )


@eqx.filter_jit
def simulate(
    params: Params,
    start: Start | None = None,
    *,
    solver: diffrax.AbstractSolver = diffrax.Tsit5(),
    rtol: float = 1e-6,
    atol: float = 1e-9,
    t_max: float = 10e-3,
    max_steps: int = 16384,
    n_save: int = 2001,
    track_energy: bool = False,
    adjoint: diffrax.AbstractAdjoint = diffrax.RecursiveCheckpointAdjoint(),
) -> Solution:
    """Simulate one launch from the breech to the muzzle.

    params: model parameters (M9); start: initial lateral state (M1; None:
    centred, at rest);
    solver: any explicit diffrax solver; rtol, atol: step-size tolerances of
    the PID controller (atol in SI units of each state); t_max: give up at
    this time [s]; max_steps: solver step budget; n_save: number of output
    times, uniform from 0 to the exit time (the summary's maxima are taken
    over them); track_energy: also integrate the energy terms (State.energy).
    Returns a Solution; vmap it over params and/or start for small ensembles
    (`jaxrail.solve.engine` runs large ones).
    """
    start = Start() if start is None else start
    sol = solve_launch(
        params,
        start,
        saveat=diffrax.SaveAt(t1=True, dense=True),
        solver=solver,
        rtol=rtol,
        atol=atol,
        t_max=t_max,
        max_steps=max_steps,
        track_energy=track_energy,
        adjoint=adjoint,
    )
    t1, z1 = sol.ts[-1], sol.ys[-1]
    ts = jnp.linspace(0.0, t1, n_save)
    zs = jax.vmap(sol.evaluate)(ts).at[-1].set(z1)
    states = State.from_flat(zs, params.circuit.n_modules)
    summary = Summary.from_final(
        params,
        t1,
        z1,
        peak_current=jnp.max(states.current),
        max_abs_x=jnp.max(jnp.abs(states.x)),
        max_abs_theta=jnp.max(jnp.abs(states.theta)),
        num_steps=sol.stats["num_steps"],
        result=result_code(sol.result, z1, params),
    )
    return Solution(ts=ts, states=states, summary=summary)
