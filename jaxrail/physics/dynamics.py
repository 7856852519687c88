"""The vector field of the launch: equations of motion (docs/model.md M6) assembled
from the circuit (M2), propulsion (M3), contacts (M4), friction (M5), wear (M7)
and rail geometry (M8).

`vector_field(t, z, params)` is a pure function of time, the flat state of
`jaxrail.physics.state` and the parameters; diffrax's `ODETerm` takes it as it is.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from jaxrail._accel import fastmath
from jaxrail.physics import contact, friction, propulsion, rails, wear
from jaxrail.physics.circuit import circuit_rates, load_resistance
from jaxrail.physics.params import Params
from jaxrail.physics.state import MECH, N_ENERGY, n_states

LEAN_START_FRACTION = 0.8  # leaning side: mean over the last 20% of the barrel (M11)


class Forces(eqx.Module):
    """Every force and rate of the launch at one (t, z), SI units.

    Kept apart from `vector_field` so that tests, the figures and the
    synthetic diagnostics read the numbers the solver integrates.

    du, di_k: capacitor-voltage [V/s] and module-current [A/s] rates (K,);
    di: di/dt of the launcher current [A/s]; i: launcher current [A];
    i_k: module currents [A]; T: propulsion force [N]; N_P: rear reaction
    [N]; deltas: compressions delta_1..delta_4 [m]; N: normal forces
    N_1..N_4 [N]; mu: friction coefficient in force [-]; a_x, a_y: lateral
    and axial acceleration [m/s^2]; dy: axial speed as integrated [m/s];
    alpha: angular acceleration [rad/s^2]; dW: front wear rates (dW_1, dW_2)
    [m/s]; x_front: lateral position of the front [m]; dlean: rate of the
    lean integral [m^2/s]; sin_theta [-]; state: the mechanical state
    (x, v_x, y, v_y, theta, omega, W_1, W_2) read from z.
    """

    du: Array
    di_k: Array
    di: Array
    i: Array
    i_k: Array
    T: Array
    N_P: Array
    deltas: tuple[Array, Array, Array, Array]
    N: tuple[Array, Array, Array, Array]
    mu: Array
    a_x: Array
    dy: Array
    a_y: Array
    alpha: Array
    dW: tuple[Array, Array]
    x_front: Array
    dlean: Array
    sin_theta: Array
    state: tuple[Array, ...]


def forces(t, z: Float[Array, " n"], params: Params) -> Forces:
    """All forces and rates at time t [s] and flat state z (M1-M8, M11)."""
    k = params.circuit.n_modules
    u, i_k = z[:k], z[k : 2 * k]
    x, v_x, y, v_y, theta, omega, W_1, W_2 = (z[2 * k + j] for j in range(len(MECH)))
    arm, lau = params.armature, params.launcher

    # M2: circuit
    du, di_k, di = circuit_rates(t, u, i_k, y, v_y, params.circuit, lau)
    i = jnp.sum(i_k)

    # M3: propulsion and the rear reaction of the arms
    T = propulsion.propulsion_force(i, lau.L_prime)
    N_P = propulsion.rear_reaction(i, arm.kappa_P)

    # M8: rail geometry at the front and rear contacts
    eta_f, eta_r = arm.eta_f, arm.eta_r
    g_front, g_rear = rails.rail_displacements((y + eta_f, y + eta_r), params)

    # M4: contacts; the interferences act only before the first motion
    Delta_f, Delta_r = contact.interferences(y, v_y, params.contact)
    sin_theta = fastmath.sin(theta)
    deltas = contact.compressions(x, sin_theta, eta_f, eta_r, g_front, g_rear, W_1, W_2, Delta_f, Delta_r)
    N1, N2, N3, N4 = contact.normal_forces(deltas, N_P, params.contact)
    N_total = (N1 + N2) + (N3 + N4)

    # M5: friction
    mu = friction.effective_coefficient(v_y, T, N_total, params.friction)

    # M6: equations of motion
    # Lateral sums are written as differences of mirror pairs, so a mirrored
    # start gives the exactly mirrored motion in floating point.
    lateral = (N2 - N1) + (N4 - N3)
    a_x = lateral / arm.m
    # At rest the static friction holds it exactly until T > mu_s sum N (M5);
    # it never moves backwards: a step that overshoots v_y below 0 is rest.
    a_y = jnp.where(
        v_y > 0.0,
        (T - mu * N_total) / arm.m,
        jnp.maximum(T - params.friction.mu_s * N_total, 0.0) / arm.m,
    )
    dy = jnp.maximum(v_y, 0.0)
    moment = (
        eta_f * (N1 - N2)
        + eta_r * (N3 - N4)
        + lau.d0 * mu * lateral
        + propulsion.propulsion_moment(T, arm.rho, sin_theta)
    )
    alpha = moment / arm.J

    # M7: wear of the front
    if params.wear.enabled:
        dW_1 = wear.front_wear_rate(N1, v_y, params.wear, arm.a, arm.c)
        dW_2 = wear.front_wear_rate(N2, v_y, params.wear, arm.a, arm.c)
    else:
        dW_1 = dW_2 = jnp.zeros_like(v_y)

    # M11: front lateral position, integrated over the last 20% of the barrel
    x_front = x - eta_f * sin_theta
    dlean = jnp.where(y >= LEAN_START_FRACTION * lau.L_b, x_front * v_y, 0.0)

    return Forces(
        du=du,
        di_k=di_k,
        di=di,
        i=i,
        T=T,
        N_P=N_P,
        deltas=deltas,
        N=(N1, N2, N3, N4),
        mu=mu,
        a_x=a_x,
        dy=dy,
        a_y=a_y,
        alpha=alpha,
        dW=(dW_1, dW_2),
        x_front=x_front,
        dlean=dlean,
        state=(x, v_x, y, v_y, theta, omega, W_1, W_2),
        i_k=i_k,
        sin_theta=sin_theta,
    )


def vector_field(t, z: Float[Array, " n"], params: Params) -> Float[Array, " n"]:
    """dz/dt for the flat state z (M1) [SI units per second]."""
    f = forces(t, z, params)
    x, v_x, y, v_y, theta, omega, W_1, W_2 = f.state
    mech = jnp.stack([v_x, f.a_x, f.dy, f.a_y, omega, f.alpha, *f.dW, f.dlean])
    parts = [f.du, f.di_k, mech]
    k = params.circuit.n_modules
    if z.shape[-1] == n_states(k) + N_ENERGY:
        parts.append(energy_rates(f, params))
    return jnp.concatenate(parts)


def energy_rates(f: Forces, params: Params) -> Float[Array, " 3"]:
    """Rates of the energy integrals [W]: resistive loss, friction dissipation
    (sliding of every contact, its rotation included) and the power of the
    propulsion moment T rho sin(theta) omega (not drawn through the circuit)."""
    x, v_x, y, v_y, theta, omega, W_1, W_2 = f.state
    i_k, i = f.i_k, f.i
    resistive = jnp.sum(params.circuit.R_k * i_k**2) + load_resistance(y, params.launcher) * i**2
    N1, N2, N3, N4 = f.N
    d0 = params.launcher.d0
    friction_power = f.mu * (((N1 + N2) + (N3 + N4)) * v_y - d0 * omega * ((N2 - N1) + (N4 - N3)))
    torque_power = propulsion.propulsion_moment(f.T, params.armature.rho, f.sin_theta) * omega
    return jnp.stack([resistive, friction_power, torque_power])
