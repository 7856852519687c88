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

from jaxrail.physics.dynamics import forces, vector_field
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


def breakaway_event(params: Params, y0) -> diffrax.Event:
    """Terminal event at the armature's first motion (M4, M5): the
    propulsion force T overtakes the largest static friction mu_s sum N of
    the armature at rest, interferences included. Located by Newton's
    method on the dense solution, so its time is differentiable. The
    condition is scaled by the static hold at the start (a constant, so its
    derivatives stay those of T - hold)."""

    iy, ivy = index(params.circuit.n_modules, "y"), index(params.circuit.n_modules, "v_y")

    def hold_and_thrust(t, y, args):
        # at rest, v_y = 0 and y <= 0: the dense solution of the step that
        # holds the root moves a little (v_y ~ 1e-8 m/s, y ~ 1e-19 m) on both
        # sides of it, which must not switch the interferences off (M4)
        # inside the root find: the condition would jump there (by ~10%), and
        # Newton's method, finding no root, ran out of steps (a launch of the
        # fit reported failed)
        f = forces(t, y.at[ivy].set(0.0).at[iy].min(0.0), args)
        return args.friction.mu_s * ((f.N[0] + f.N[1]) + (f.N[2] + f.N[3])), f.T

    hold0, _ = hold_and_thrust(0.0, y0, params)
    scale = jax.lax.stop_gradient(hold0) + 1.0  # [N]; +1 N where nothing holds it

    def cond_fn(t, y, args, **kwargs):
        hold, thrust = hold_and_thrust(t, y, args)
        return (thrust - hold) / scale

    return diffrax.Event(cond_fn, root_finder=optx.Newton(rtol=1e-12, atol=1e-12))


class SplitSolution(eqx.Module):
    """A launch solved in two parts, at rest until the first motion and
    moving after it (`solve_launch(..., split_at_breakaway=True)`), read as
    one diffrax solution: `ts`, `ys` as the `saveat` asked, `evaluate(t)` on
    the dense solutions, `result` and `stats` of the whole.

    t_breakaway: time of the first motion [s] (t_max if it never moves)."""

    rest: diffrax.Solution
    moving: diffrax.Solution
    t_breakaway: jax.Array
    save_ts: jax.Array | None

    @property
    def ts(self):
        if self.save_ts is None:
            return self.moving.ts[-1]
        return jnp.concatenate([self.save_ts, self.moving.ts[-1]])

    @property
    def ys(self):
        if self.save_ts is None:
            return self.moving.ys[-1]
        # before the first motion from the rest part's dense output (its saved
        # values beyond its end are inf, which would poison reverse mode)
        resting = jax.vmap(self.rest.evaluate)(jnp.minimum(self.save_ts, self.t_breakaway))
        before = (self.save_ts < self.t_breakaway)[:, None]
        return jnp.concatenate([jnp.where(before, resting, self.moving.ys[0]), self.moving.ys[-1]])

    def evaluate(self, t):
        tb = self.t_breakaway
        return jnp.where(t < tb, self.rest.evaluate(jnp.minimum(t, tb)), self.moving.evaluate(jnp.maximum(t, tb)))

    @property
    def result(self):
        moved = self.rest.result == diffrax.RESULTS.event_occurred
        return diffrax.RESULTS.where(moved, self.moving.result, self.rest.result)

    @property
    def stats(self):
        return {"num_steps": self.rest.stats["num_steps"] + self.moving.stats["num_steps"]}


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
    split_at_breakaway: bool = False,
) -> diffrax.Solution | SplitSolution:
    """The diffrax solve of one launch (M1-M9) with any `saveat`: the common
    core of `simulate`, the fits and the chaos measures. The trigger times are
    jump times; the muzzle is a terminal event; failures come back in
    `sol.result` (use `result_code`). controller: the step-size control
    (None: `step_controller(rtol, atol, params)`, which then sets rtol, atol).

    split_at_breakaway: solve up to the first motion (`breakaway_event`) and
    from there on with the interferences gone (M4), as two solves (a
    `SplitSolution`; `saveat` may ask for ts, t1 and dense output). The
    vector field jumps at the first motion (the interferences drop out, the
    axial acceleration jumps by about mu_s 2 k_r Delta_r / m), at a time that
    moves with the start and k_r; across it in one solve the derivatives of
    the solution miss the jump's term (11-47% of the fit's gradient in x0,
    theta0, k_r), with the event they carry it (through the event time,
    differentiated by the implicit function theorem). The solution is the
    same within solver error; each part has the step budget `max_steps`.
    """
    controller = step_controller(rtol, atol, params) if controller is None else controller
    term = diffrax.ODETerm(vector_field)
    z0 = initial_state(params, start, track_energy)

    def solve(t0, y0, args, event, saveat, dt0=None):
        return diffrax.diffeqsolve(
            term,
            solver,
            t0=t0,
            t1=t_max,
            dt0=dt0,
            y0=y0,
            args=args,
            stepsize_controller=controller,
            event=event,
            saveat=saveat,
            max_steps=max_steps,
            adjoint=adjoint,
            throw=False,
        )

    if not split_at_breakaway:
        return solve(0.0, z0, params, muzzle_event(params), saveat)
    sub = saveat.subs
    if sub is not None and (sub.t0 or sub.steps or sub.fn is not diffrax.SubSaveAt(t1=True).fn):
        raise ValueError("split_at_breakaway: saveat may ask for ts, t1 and dense output only")
    ts = None if sub is None else sub.ts

    def save(ts):  # ys[0] at ts, ys[-1] at the end (a sub each: diffrax masks a shared t1 after an event)
        subs = [diffrax.SubSaveAt(t1=True)] if ts is None else [diffrax.SubSaveAt(ts=ts), diffrax.SubSaveAt(t1=True)]
        return diffrax.SaveAt(subs=subs, dense=saveat.dense)

    rest = solve(0.0, z0, params, breakaway_event(params, z0), diffrax.SaveAt(t1=True, dense=True))
    t_break = jnp.minimum(rest.ts[-1], t_max)
    moving_params = eqx.tree_at(lambda p: (p.contact.Delta_f, p.contact.Delta_r), params, (0.0, 0.0))
    # The moving part starts at the breakaway time held constant, from the
    # state there with the jump's term in its derivatives: at a fixed time
    # t* = t_b, dy/dp = d(y_rest(t_b))/dp - f_moving(t_b) dt_b/dp (a start
    # time that carries derivatives would have them run through the step-size
    # control, which wrecks them). The added term is 0 in value.
    t_start = jax.lax.stop_gradient(t_break)
    z_break = rest.ys[-1]
    z_start = z_break - vector_field(t_start, z_break, moving_params) * (t_break - t_start)
    later = None if ts is None else jnp.maximum(ts, t_start)
    # a first step of 1e-4 t_b, not diffrax's initial-step heuristic, whose
    # derivatives are NaN from some break-away states
    dt0 = jnp.maximum(1e-4 * t_start, 1e-12)
    moving = solve(t_start, z_start, moving_params, muzzle_event(params), save(later), dt0=dt0)
    return SplitSolution(rest=rest, moving=moving, t_breakaway=t_break, save_ts=ts)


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
