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
from jaxtyping import Array, Float, Int

from jaxrail.dynamics import LEAN_START_FRACTION, vector_field
from jaxrail.params import Params, Start
from jaxrail.state import State, index, initial_state

LEAN_THRESHOLD = 1e-6  # |mean front position| below this is "none" [m] (M11)


class ResultCode:
    """Outcome of a launch (an int inside jit)."""

    MUZZLE = 0  #: reached the muzzle: a complete launch
    NO_EXIT = 1  #: did not reach the muzzle by t_max
    MAX_STEPS = 2  #: the solver ran out of steps
    FAILED = 3  #: non-finite state or another solver failure

    NAMES = {0: "muzzle", 1: "no_exit", 2: "max_steps", 3: "failed"}


LEAN_NAMES = {1: "right", -1: "left", 0: "none"}


class Summary(eqx.Module):
    """What a launch comes to (SI units). Batched when simulate is vmapped.

    muzzle_velocity [m/s], exit_time [s], peak_current [A], x_exit [m],
    theta_exit [rad], wear_right / wear_left: W_1, W_2 at exit [m],
    max_abs_x [m], max_abs_theta [rad], lean_mean: mean front position over the
    last 20% of the barrel [m], lean_side: +1 right, -1 left, 0 none,
    num_steps: solver steps (accepted and rejected), result: a ResultCode.
    """

    muzzle_velocity: Float[Array, "*batch"]
    exit_time: Float[Array, "*batch"]
    peak_current: Float[Array, "*batch"]
    x_exit: Float[Array, "*batch"]
    theta_exit: Float[Array, "*batch"]
    wear_right: Float[Array, "*batch"]
    wear_left: Float[Array, "*batch"]
    max_abs_x: Float[Array, "*batch"]
    max_abs_theta: Float[Array, "*batch"]
    lean_mean: Float[Array, "*batch"]
    lean_side: Int[Array, "*batch"]
    num_steps: Int[Array, "*batch"]
    result: Int[Array, "*batch"]

    def to_dict(self) -> dict:
        """A JSON-ready dict of one launch's summary (the `--json` keys)."""
        d = {name: getattr(self, name).item() for name in self.__dataclass_fields__}
        d["lean_side"] = LEAN_NAMES[int(d["lean_side"])]
        d["result"] = ResultCode.NAMES[int(d["result"])]
        d["num_steps"] = int(d["num_steps"])
        return d


class Solution(eqx.Module):
    """A launch: times ts [s] (n_save,), the State at each, and the Summary."""

    ts: Float[Array, "*batch n"]
    states: State
    summary: Summary


def lean_side(lean_mean) -> Array:
    """+1 right, -1 left, 0 below 1 um (M11)."""
    return jnp.where(jnp.abs(lean_mean) < LEAN_THRESHOLD, 0, jnp.sign(lean_mean)).astype(jnp.int32)


def result_code(result: diffrax.RESULTS, z1: Array, params: Params | None = None) -> Array:
    """The ResultCode of a solve; with `params`, a vector field that is not
    finite at the final state (NaN parameters, say) is FAILED too."""
    finite = jnp.all(jnp.isfinite(z1))
    if params is not None:
        finite = finite & jnp.all(jnp.isfinite(vector_field(0.0, z1, params)))
    code = jnp.where(
        result == diffrax.RESULTS.event_occurred,
        ResultCode.MUZZLE,
        jnp.where(
            result == diffrax.RESULTS.successful,
            ResultCode.NO_EXIT,
            jnp.where(result == diffrax.RESULTS.max_steps_reached, ResultCode.MAX_STEPS, ResultCode.FAILED),
        ),
    )
    return jnp.where(finite, code, ResultCode.FAILED).astype(jnp.int32)


def muzzle_event(params: Params) -> diffrax.Event:
    """Terminal event at y = L_b, located by Newton's method (M6)."""
    iy = index(params.circuit.n_modules, "y")
    return diffrax.Event(
        lambda t, y, args, **kwargs: y[iy] - args.launcher.L_b,
        root_finder=optx.Newton(rtol=1e-12, atol=1e-15),
    )


HUMP_STEPS = 4  # at least this many steps across a rail hump (M8)


def max_step(params: Params):
    """Largest solver step [s]: None without a hump; with one, tau / (HUMP_STEPS
    v_max), v_max = sqrt(2 E / m) the speed bound of the stored energy
    E = sum C U0^2 / 2, so that no step can jump over a hump (M8) whose few
    centimetres the armature crosses in tens of microseconds."""
    if params.hump.rails == "none":
        return None
    energy = jnp.sum(0.5 * params.circuit.C * params.circuit.U0**2)
    v_max = jnp.sqrt(2.0 * energy / params.armature.m)
    return params.hump.tau / (HUMP_STEPS * v_max)


class _Wrapper(diffrax.AbstractAdaptiveStepSizeController):
    """A step-size controller that wraps diffrax's (`inner`) and changes only
    its step-size decision: tolerances, norm and start are the inner one's."""

    inner: diffrax.AbstractAdaptiveStepSizeController

    @property
    def rtol(self):
        return self.inner.rtol

    @property
    def atol(self):
        return self.inner.atol

    @property
    def norm(self):
        return self.inner.norm

    def wrap(self, direction):
        return eqx.tree_at(lambda s: s.inner, self, self.inner.wrap(direction))

    def init(self, terms, t0, t1, y0, dt0, args, func, error_order):
        return self.inner.init(terms, t0, t1, y0, dt0, args, func, error_order)


class CrowbarSteps(_Wrapper):
    """Step-size control that ends a step at each module's crowbar (M2).

    Wraps diffrax's controller (`inner`) and shortens its next step to end
    just past the predicted crowbar u_k = 0 of any discharging module, from
    the state at the step's start: t_k is the first root of
    u_k C_k - i_k t - a_k t^2 / 2 (du_k/dt = -i_k / C_k with i_k rising at
    a_k, its slope over the step just tried), the step ends at
    (1 + margin) t_k (the next steps refine the crossing). The capacitor
    voltage seen by the circuit, max(u_k, 0), has a kink there
    (`jaxrail.circuit.circuit_rates`); inside a step the kink costs the
    error estimate its order, and without this the solver either rejects
    step after step around it or, at rtol 1e-6, leaves errors ~20x its
    tolerance in the muzzle velocity (docs/performance.md). The predicted
    step is held out of the derivatives (as diffrax holds its step sizes).
    """

    margin: float = eqx.field(static=True, default=1e-3)

    def adapt_step_size(self, t0, t1, y0, y1_candidate, args, y_error, error_order, controller_state):
        keep, next_t0, next_t1, made_jump, controller_state, result = self.inner.adapt_step_size(
            t0, t1, y0, y1_candidate, args, y_error, error_order, controller_state
        )
        k = args.circuit.n_modules
        y0, y1_candidate = jax.lax.stop_gradient((y0, y1_candidate))
        z = jnp.where(keep, y1_candidate, y0)
        u, i = z[:k], z[k : 2 * k]
        # du_k/dt = -i_k / C_k with i_k(t) ~ i_k + a_k t, a_k the slope over the step just tried
        a = (y1_candidate[k : 2 * k] - y0[k : 2 * k]) / jax.lax.stop_gradient(t1 - t0)
        uC = u * args.circuit.C
        disc = i * i + 2.0 * a * uC
        falling = (u > 0.0) & (i > 0.0) & (disc >= 0.0)
        # the first root of u_k C_k - i_k t - a_k t^2 / 2 = 0, in its stable form
        t_k = jnp.where(
            falling, 2.0 * uC / jnp.where(falling, i + jnp.sqrt(jnp.where(falling, disc, 0.0)), 1.0), jnp.inf
        )
        next_t1 = jnp.minimum(next_t1, next_t0 + (1.0 + self.margin) * jnp.min(t_k))
        return keep, next_t0, next_t1, made_jump, controller_state, result


class HoldAfterRejection(_Wrapper):
    """Step-size control that does not lengthen the step right after a
    rejection: the first step accepted after a rejected one is followed by a
    step no longer than itself (Hairer, Norsett and Wanner, Solving ODEs I,
    section II.4, as in their DOPRI5). Wraps diffrax's controller (`inner`).

    Without it diffrax's controller lengthens the step after every accepted
    one, and across the kinks of the contact forces (M4: a contact opens or
    closes every lateral oscillation, tens of times per launch) it rejects
    about as many steps as it accepts (docs/performance.md).
    """

    def init(self, terms, t0, t1, y0, dt0, args, func, error_order):
        t, state = self.inner.init(terms, t0, t1, y0, dt0, args, func, error_order)
        return t, (state, jnp.asarray(False))

    def adapt_step_size(self, t0, t1, y0, y1_candidate, args, y_error, error_order, controller_state):
        state, rejected = controller_state
        keep, next_t0, next_t1, made_jump, state, result = self.inner.adapt_step_size(
            t0, t1, y0, y1_candidate, args, y_error, error_order, state
        )
        held = jnp.minimum(next_t1, next_t0 + jax.lax.stop_gradient(t1 - t0))
        next_t1 = jnp.where(keep & rejected, held, next_t1)
        return keep, next_t0, next_t1, made_jump, (state, ~keep), result


# PI step control for an error estimate of order 5 (Tsit5, Dopri5): Hairer's
# exponents alpha = 0.17 on the error and beta = 0.04 on the previous one, in
# diffrax's form (alpha = (icoeff + pcoeff) / 5, beta = pcoeff / 5)
PCOEFF, ICOEFF = 0.2, 0.65


def step_controller(rtol, atol, params: Params, norm=None) -> HoldAfterRejection:
    """The adaptive step-size control of every launch: diffrax's PID
    controller with Hairer's PI coefficients (`PCOEFF`, `ICOEFF`), the
    trigger times as jump times (M2) and the step bounded across a hump (M8,
    `max_step`), ending a step at each crowbar (`CrowbarSteps`) and not
    lengthening it right after a rejection (`HoldAfterRejection`); `norm`
    None is diffrax's RMS norm. Against diffrax's default I controller this
    takes 18-20% fewer steps at the same rtol and lies on a better
    work-precision curve (`python -m benchmarks.bench_step_control`,
    docs/performance.md)."""
    extra = {} if norm is None else {"norm": norm}
    pid = diffrax.PIDController(
        rtol=rtol,
        atol=atol,
        pcoeff=PCOEFF,
        icoeff=ICOEFF,
        jump_ts=params.circuit.t_trigger,
        dtmax=max_step(params),
        **extra,
    )
    return HoldAfterRejection(CrowbarSteps(pid))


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
    start: Start = Start(),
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

    params: model parameters (M9); start: initial lateral state (M1);
    solver: any explicit diffrax solver; rtol, atol: step-size tolerances of
    the PID controller (atol in SI units of each state); t_max: give up at
    this time [s]; max_steps: solver step budget; n_save: number of output
    times, uniform from 0 to the exit time (the summary's maxima are taken
    over them); track_energy: also integrate the energy terms (State.energy).
    Returns a Solution; vmap it over params and/or start for small ensembles
    (`jaxrail.engine` runs large ones).
    """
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
    final = State.from_flat(z1, params.circuit.n_modules)
    lean_mean = final.lean / ((1.0 - LEAN_START_FRACTION) * params.launcher.L_b)
    summary = Summary(
        muzzle_velocity=final.v_y,
        exit_time=t1,
        peak_current=jnp.max(states.current),
        x_exit=final.x,
        theta_exit=final.theta,
        wear_right=final.W_1,
        wear_left=final.W_2,
        max_abs_x=jnp.max(jnp.abs(states.x)),
        max_abs_theta=jnp.max(jnp.abs(states.theta)),
        lean_mean=lean_mean,
        lean_side=lean_side(lean_mean),
        num_steps=sol.stats["num_steps"],
        result=result_code(sol.result, z1, params),
    )
    return Solution(ts=ts, states=states, summary=summary)
