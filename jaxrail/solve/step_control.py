"""The adaptive step-size control of every launch (docs/model.md M2, M4, M5, M8).

diffrax's PID controller with Hairer's PI coefficients, the module trigger
times as jump times (M2) and the step bounded across a rail hump (M8),
wrapped by three controllers of ours: `CrowbarSteps` ends a step at each module's crowbar, `ContactSteps` at
each predicted opening or closing of a contact and at the break-away, and
`HoldAfterRejection` does not lengthen the step right after a rejection.
Controllers wrap controllers, as diffrax's own `ClipStepSizeController` does.
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp

from jaxrail._accel import fastmath
from jaxrail.physics import contact, propulsion, rails
from jaxrail.physics.params import Params
from jaxrail.physics.state import MECH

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


CROWBAR_MARGIN = 1e-5  # a step ends this fraction past the predicted crowbar (1e-3 before: docs/performance.md)
CONTACT_MARGIN = 1e-3  # ... and this fraction past a predicted contact switch or break-away


class CrowbarSteps(_Wrapper):
    """Step-size control that ends a step at each module's crowbar (M2).

    Wraps diffrax's controller (`inner`) and shortens its next step to end
    just past the predicted crowbar u_k = 0 of any discharging module, from
    the state at the step's start: t_k is the first root of
    u_k C_k - i_k t - a_k t^2 / 2 (du_k/dt = -i_k / C_k with i_k rising at
    a_k, its slope over the step just tried), the step ends at
    (1 + margin) t_k (the next steps refine the crossing; margin 1e-5: with
    1e-3 the kink left in the last 1e-3 of the step held the muzzle
    velocity's error near 4e-7 from rtol 1e-5 to 1e-7, docs/performance.md). The capacitor
    voltage seen by the circuit, max(u_k, 0), has a kink there
    (`jaxrail.physics.circuit.circuit_rates`); inside a step the kink costs the
    error estimate its order, and without this the solver either rejects
    step after step around it or, at rtol 1e-6, leaves errors ~20x its
    tolerance in the muzzle velocity (docs/performance.md). The predicted
    step is held out of the derivatives (as diffrax holds its step sizes).
    """

    margin: float = eqx.field(static=True, default=CROWBAR_MARGIN)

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


def switch_functions(z, params: Params):
    """The functions of the flat state z whose sign changes are the kinks and
    the jump of the vector field (M4, M5): the four contact forces before
    the clamp max(., 0) (k_f delta_1, k_f delta_2, k_r delta_3 + N_P,
    k_r delta_4 + N_P, as `jaxrail.physics.contact.normal_forces` clamps
    them) and, at rest, the break-away margin T - mu_s sum N (the
    interferences and the static friction let go there: the acceleration
    jumps); 1 once the armature moves."""
    k = params.circuit.n_modules
    x, v_x, y, v_y, theta, omega, W_1, W_2 = (z[2 * k + j] for j in range(len(MECH)))
    arm, lau, c = params.armature, params.launcher, params.contact
    i = jnp.sum(z[k : 2 * k])
    N_P = propulsion.rear_reaction(i, arm.kappa_P)
    g_front = rails.inward_displacement(y + arm.eta_f, params.hump, params.taper, lau)
    g_rear = rails.inward_displacement(y + arm.eta_r, params.hump, params.taper, lau)
    Delta_f, Delta_r = contact.interferences(y, v_y, c)
    sin_theta = fastmath.sin(theta)
    d1, d2, d3, d4 = contact.compressions(
        x, sin_theta, arm.eta_f, arm.eta_r, g_front, g_rear, W_1, W_2, Delta_f, Delta_r
    )
    pre = jnp.stack([c.k_f * d1, c.k_f * d2, c.k_r * d3 + N_P, c.k_r * d4 + N_P])
    N = jnp.maximum(pre, 0.0)
    N_total = (N[0] + N[1]) + (N[2] + N[3])  # in mirror-symmetric order, as the vector field sums it (M10)
    at_rest = (y <= 0.0) & (v_y <= 0.0)
    margin = propulsion.propulsion_force(i, lau.L_prime) - params.friction.mu_s * N_total
    return jnp.concatenate([pre, jnp.where(at_rest, margin, 1.0)[None]])


def _first_root(c, r, a):
    """First positive root of c + r t + a t^2 / 2, elementwise (inf where none),
    by the stable quadratic formula."""
    A, B = 0.5 * a, r
    disc = B * B - 4.0 * A * c
    real = disc >= 0.0
    sq = jnp.sqrt(jnp.where(real, disc, 0.0))
    q = -0.5 * (B + jnp.where(B >= 0.0, sq, -sq))
    safe = lambda v: jnp.where(v != 0.0, v, 1.0)  # noqa: E731
    r1 = jnp.where(A != 0.0, q / safe(A), jnp.where(B != 0.0, -c / safe(B), -1.0))
    r2 = jnp.where(q != 0.0, c / safe(q), -1.0)
    return jnp.minimum(jnp.where(real & (r1 > 0.0), r1, jnp.inf), jnp.where(real & (r2 > 0.0), r2, jnp.inf))


def switch_times(t0, t1, y0, y1, params: Params):
    """Predicted time [s] to the first sign change of any `switch_functions`
    from the start of the next step, for either outcome of the step [t0, t1]
    just tried: (from t1 if the step is kept, from t0 if it is rejected);
    inf where none is predicted.

    Each function is followed as c + r t + a t^2 / 2: c its value, r its rate
    (the jvp along the state's rate, whose kinematic part, x' = v_x,
    y' = v_y, theta' = omega, u_k' = -i_k / C_k, is exact and whose other
    components are their slopes over the step just tried), a the change of
    r over that step divided by its length."""
    k = params.circuit.n_modules
    h = t1 - t0
    chord = (y1 - y0) / h
    j = {name: 2 * k + m for m, name in enumerate(MECH)}

    def rate(z):  # (written with slices and stacks, no scatter: it compiles as a lane kernel)
        kinematic = [z[j["v_x"]], chord[j["v_x"]], jnp.maximum(z[j["v_y"]], 0.0), chord[j["v_y"]]]
        kinematic += [z[j["omega"]], chord[j["omega"]]]
        parts = [-z[k : 2 * k] / params.circuit.C, chord[k : 2 * k], jnp.stack(kinematic), chord[j["W_1"] :]]
        return jnp.concatenate(parts)

    def switches(z):
        return switch_functions(z, params)

    c0, r0 = jax.jvp(switches, (y0,), (rate(y0),))
    c1, r1 = jax.jvp(switches, (y1,), (rate(y1),))
    a = (r1 - r0) / h
    return jnp.min(_first_root(c1, r1, a)), jnp.min(_first_root(c0, r0, a))


class ContactSteps(_Wrapper):
    """Step-size control that ends a step just past each predicted opening or
    closing of a contact (M4) and past the break-away (M5).

    The contact forces max(k delta, 0) have kinks where a contact opens or
    closes, tens of times per launch as the armature balloting moves from
    one front contact to the other, and at the break-away the static
    friction and the interferences let go, a jump in the acceleration. A
    kink inside a step costs the error estimate its order: diffrax's
    controller then rejected a step or several at each (189 of 693 steps of
    a No.04 launch were rejected, most of them there, docs/performance.md).
    This wraps the controller (`inner`) and shortens its next step to end at
    (1 + margin) times the predicted time of the first sign change of
    `switch_functions` (`switch_times`); the next steps refine it, as
    `CrowbarSteps` does for the crowbar. `times`: the result of
    `switch_times` for this step where it is already computed (the ensemble
    engine evaluates it for all lanes at once, as a compiled kernel); None:
    computed here. The predicted step is held out of the derivatives (as
    diffrax holds its step sizes).
    """

    margin: float = eqx.field(static=True, default=CONTACT_MARGIN)
    times: tuple | None = None

    def adapt_step_size(self, t0, t1, y0, y1_candidate, args, y_error, error_order, controller_state):
        keep, next_t0, next_t1, made_jump, controller_state, result = self.inner.adapt_step_size(
            t0, t1, y0, y1_candidate, args, y_error, error_order, controller_state
        )
        if self.times is None:
            times = switch_times(*jax.lax.stop_gradient((t0, t1, y0, y1_candidate)), args)
        else:
            times = self.times
        tau = jax.lax.stop_gradient(jnp.where(keep, times[0], times[1]))
        next_t1 = jnp.minimum(next_t1, next_t0 + (1.0 + self.margin) * tau)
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


def step_controller(rtol, atol, params: Params, norm=None, switch_times=None, contact_steps=True) -> HoldAfterRejection:
    """The adaptive step-size control of every launch: diffrax's PID
    controller with Hairer's PI coefficients (`PCOEFF`, `ICOEFF`), the
    trigger times as jump times (M2) and the step bounded across a hump (M8,
    `max_step`), ending a step at each crowbar (`CrowbarSteps`), at each
    contact switch and the break-away (`ContactSteps`; switch_times: its
    times where already computed, else None) and not lengthening it right
    after a rejection (`HoldAfterRejection`); `norm` None is diffrax's RMS
    norm. At matched achieved error in the muzzle velocity, the wear and
    max |x| this takes 0.5-0.7 of the steps of the previous control (the PI
    coefficients, the hold and a crowbar margin of 1e-3), which itself took
    18-20% fewer than diffrax's default I controller at the same rtol
    (`python -m benchmarks.bench_step_control`, docs/performance.md).

    contact_steps False leaves `ContactSteps` out, for solves that are
    differentiated: steps that end just past each contact switch bias the
    forward-mode derivatives (3e-4 of d v_muzzle / d taper shape through
    diffeqsolve, 9e-4 through the engine, against 7e-5 and 1e-4 without,
    central differences stable to 3e-5), although the values are better."""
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
    inner = CrowbarSteps(pid)
    return HoldAfterRejection(ContactSteps(inner, times=switch_times) if contact_steps else inner)
