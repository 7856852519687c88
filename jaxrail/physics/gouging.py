"""Gouging onset (docs/model.md M11), evaluated at every accepted solver step.

Gouging onset on side s (1 right rail, 2 left rail) is the first time at which
all of these hold (M11):

- speed: v_y >= v_g (default v_g = v_cr of the launch's rail, M8);
- one-sided front contact: the front contact on side s is closed (its
  compression delta_s > 0, so N_s = k_f delta_s > 0, M4) and the other front
  contact is open;
- severity: the oblique-impact pressure Z v_n of the contact's latest closing
  (v_n the closing speed d(delta_s)/dt when delta_s crossed 0 from below, Z the
  pair's effective acoustic impedance) reaches `p_impact`, or the nominal
  contact pressure N_s / A_f (A_f = a c, M7) reaches `p_contact`.

`criterion` is the pointwise test; `Monitor`, `monitor_init` and
`monitor_update` are the running state the ensemble engine (`jaxrail.solve.engine`)
carries per launch and updates at every accepted step, from the accepted state
and its time derivative (the solver's FSAL stage, so no extra vector-field
evaluation). The closing speed is the rate of compression linearly
interpolated to the zero of the gap between two accepted steps. `onset` turns
the final Monitor into the per-launch `Onset` record.

Default thresholds (`Thresholds`): v_g = v_cr; Z from handbook densities and
longitudinal sound speeds of aluminium and copper (1.23e7 Pa s/m, docs/model.md
"about 1.2e7"); p_impact = p_contact = 70 MPa, the yield strength of
annealed oxygen-free copper (the rail). docs/monte_carlo.md ("Why these
thresholds") shows the distribution of both pressures over the reference
ensembles No.04, No.08 and No.10: 70 MPa lies inside the band that tells the
launches with a rail hump from the defect-free ones, more than 3x above the
largest defect-free pressure. Because every launch records the largest
one-sided pressures above v_g (`Onset.max_*`), the gouging probability at any
other pressure threshold is a count over the results, not a rerun.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from jaxrail._accel import fastmath
from jaxrail.physics import contact, rails
from jaxrail.physics.constants import P_YIELD_CU
from jaxrail.physics.geometry import effective_impedance
from jaxrail.physics.params import Params
from jaxrail.physics.state import index

Z_AL_CU = effective_impedance()  # aluminium on copper, 1.23e7 Pa s/m


def _f64(value) -> Array:
    return jnp.asarray(value, dtype=jnp.float64)


def _f64_or_none(value):
    return None if value is None else _f64(value)


class Thresholds(eqx.Module):
    """Thresholds of the gouging criterion (M11), SI units.

    v_g: onset speed [m/s]; None (default) uses the rail's critical velocity
    v_cr of each launch (M8), about 1.47 km/s for the M9 rail.
    Z: effective acoustic impedance of the armature/rail pair [Pa s/m];
    default aluminium on copper, 1.23e7.
    p_impact: threshold on the oblique-impact pressure Z v_n [Pa].
    p_contact: threshold on the nominal front contact pressure N / A_f [Pa].
    """

    v_g: Float[Array, ""] | None = eqx.field(default=None, converter=_f64_or_none)
    Z: Float[Array, ""] = eqx.field(default=Z_AL_CU, converter=_f64)
    p_impact: Float[Array, ""] = eqx.field(default=P_YIELD_CU, converter=_f64)
    p_contact: Float[Array, ""] = eqx.field(default=P_YIELD_CU, converter=_f64)

    def onset_speed(self, params: Params) -> Array:
        """v_g [m/s]: the given value or the rail's v_cr (M8)."""
        return params.rail.v_cr if self.v_g is None else self.v_g


def front_gaps(z: Float[Array, " m"], params: Params) -> Float[Array, " 2"]:
    """Compressions (delta_1, delta_2) of the right and left front contact [m]
    (M4, with the interference of a stuck armature), positive when closed."""
    k = params.circuit.n_modules
    at = lambda name: z[index(k, name)]  # noqa: E731
    x, y, v_y, theta = at("x"), at("y"), at("v_y"), at("theta")
    arm = params.armature
    Delta_f, _ = contact.interferences(y, v_y, params.contact)
    (g_front,) = rails.rail_displacements((y + arm.eta_f,), params)
    g_rear = (0.0, 0.0)
    d1, d2, _, _ = contact.compressions(
        x, fastmath.sin(theta), arm.eta_f, arm.eta_r, g_front, g_rear, at("W_1"), at("W_2"), Delta_f, 0.0
    )
    return jnp.stack([d1, d2])


def gaps_and_rates(z, dz, params: Params) -> tuple[Array, Array]:
    """Front compressions [m] and their time derivatives along dz/dt [m/s]."""
    return jax.jvp(lambda zz: front_gaps(zz, params), (z,), (dz,))


def _of_side(left, pair):
    """pair[1] where left, else pair[0] (a select, not a gather under vmap)."""
    return jnp.where(left, pair[1], pair[0])


def criterion(v_y, gaps, v_close, params: Params, thresholds: Thresholds, v_g=None):
    """The pointwise M11 test.

    v_y: axial speed [m/s]; gaps: front compressions (delta_1, delta_2) [m];
    v_close: closing speed of each side's latest closing [m/s]; v_g: the
    onset speed [m/s] if already known (else `thresholds.onset_speed`).
    Returns (holds, side, impact_pressure [Pa], contact_pressure [Pa]): side
    +1 when only the right front contact is closed, -1 only the left, 0
    otherwise; the pressures are those of the closed side (0 when side is 0).
    """
    closed = gaps > 0.0
    right = closed[0] & ~closed[1]
    left = closed[1] & ~closed[0]
    side = jnp.where(right, 1, jnp.where(left, -1, 0)).astype(jnp.int32)
    one_sided = right | left
    area = params.armature.a * params.armature.c
    p_impact = jnp.where(one_sided, thresholds.Z * jnp.maximum(_of_side(left, v_close), 0.0), 0.0)
    p_contact = jnp.where(one_sided, params.contact.k_f * _of_side(left, gaps) / area, 0.0)
    fast = v_y >= (thresholds.onset_speed(params) if v_g is None else v_g)
    severe = (p_impact >= thresholds.p_impact) | (p_contact >= thresholds.p_contact)
    return fast & one_sided & severe, side, p_impact, p_contact


class Monitor(eqx.Module):
    """Running M11 state of one launch, updated at every accepted step.

    gaps, rates: front compressions [m] and their rates [m/s] at the last
    accepted point; v_close: closing speed of each side's latest closing [m/s]
    (0 before any); y_prev, v_prev: axial position [m] and speed [m/s] at the
    last accepted point; v_g: the onset speed [m/s] (`Thresholds.onset_speed`,
    resolved once per launch); y_at_v_g: where v_y first reached v_g [m]
    (nan if never); onset fields: as `Onset`; max_impact_pressure, max_contact_pressure:
    largest Z v_n and N/A_f of a one-sided front contact at v_y >= v_g [Pa]
    (0 if none), the quantities the thresholds cut.
    """

    gaps: Float[Array, " 2"]
    rates: Float[Array, " 2"]
    v_close: Float[Array, " 2"]
    y_prev: Float[Array, ""]
    v_prev: Float[Array, ""]
    v_g: Float[Array, ""]
    y_at_v_g: Float[Array, ""]
    onset: Bool[Array, ""]
    time: Float[Array, ""]
    position: Float[Array, ""]
    side: Int[Array, ""]
    impact_pressure: Float[Array, ""]
    contact_pressure: Float[Array, ""]
    closing_speed: Float[Array, ""]
    max_impact_pressure: Float[Array, ""]
    max_contact_pressure: Float[Array, ""]


class Onset(eqx.Module):
    """Gouging onset of a launch (M11); batched in `run_batch`'s result.

    onset: whether it happened; time [s], position: axial position y of the
    mass centre [m], side: +1 right rail, -1 left rail (0 and nan fields if
    no onset); impact_pressure: Z v_n [Pa], contact_pressure: N/A_f [Pa] and
    closing_speed: v_n [m/s], all at onset; max_impact_pressure,
    max_contact_pressure: the largest values over the launch's one-sided
    contacts at v_y >= v_g [Pa]; y_at_v_g: where v_y first reached v_g [m]
    (nan if never).
    """

    onset: Bool[Array, "*batch"]
    time: Float[Array, "*batch"]
    position: Float[Array, "*batch"]
    side: Int[Array, "*batch"]
    impact_pressure: Float[Array, "*batch"]
    contact_pressure: Float[Array, "*batch"]
    closing_speed: Float[Array, "*batch"]
    max_impact_pressure: Float[Array, "*batch"]
    max_contact_pressure: Float[Array, "*batch"]
    y_at_v_g: Float[Array, "*batch"]


# The unit of each Onset field (the ensemble file's `gouge_<field>` variables)
ONSET_UNITS = {
    "onset": "1",
    "time": "s",
    "position": "m",
    "side": "1",
    "impact_pressure": "Pa",
    "contact_pressure": "Pa",
    "closing_speed": "m/s",
    "max_impact_pressure": "Pa",
    "max_contact_pressure": "Pa",
    "y_at_v_g": "m",
}


def monitor_init(t, z, dz, params: Params, thresholds: Thresholds) -> Monitor:
    """The Monitor at the start point (t [s], state z, its rate dz)."""
    del t
    gaps, rates = gaps_and_rates(z, dz, params)
    k = params.circuit.n_modules
    nan = jnp.asarray(jnp.nan)
    zero = jnp.asarray(0.0)
    return Monitor(
        gaps=gaps,
        rates=rates,
        v_close=jnp.zeros(2),
        y_prev=z[index(k, "y")],
        v_prev=z[index(k, "v_y")],
        v_g=jnp.asarray(thresholds.onset_speed(params), jnp.float64),
        y_at_v_g=nan,
        onset=jnp.asarray(False),
        time=nan,
        position=nan,
        side=jnp.asarray(0, jnp.int32),
        impact_pressure=nan,
        contact_pressure=nan,
        closing_speed=nan,
        max_impact_pressure=zero,
        max_contact_pressure=zero,
    )


def monitor_update(m: Monitor, t, z, dz, params: Params, thresholds: Thresholds) -> Monitor:
    """The Monitor after the accepted point (t [s], state z, its rate dz)."""
    k = params.circuit.n_modules
    y, v_y = z[index(k, "y")], z[index(k, "v_y")]
    gaps, rates = gaps_and_rates(z, dz, params)
    # a closing between the two points: rate interpolated to the gap's zero
    closing = (m.gaps <= 0.0) & (gaps > 0.0)
    w = jnp.where(closing, -m.gaps / jnp.where(closing, gaps - m.gaps, 1.0), 0.0)
    v_close = jnp.where(closing, m.rates + w * (rates - m.rates), m.v_close)
    v_g = m.v_g
    holds, side, p_impact, p_contact = criterion(v_y, gaps, v_close, params, thresholds, v_g)
    reached = jnp.isnan(m.y_at_v_g) & (v_y >= v_g)
    frac = jnp.where(reached & (v_y > m.v_prev), (v_g - m.v_prev) / jnp.where(v_y > m.v_prev, v_y - m.v_prev, 1.0), 1.0)
    y_at_v_g = jnp.where(reached, m.y_prev + jnp.clip(frac, 0.0, 1.0) * (y - m.y_prev), m.y_at_v_g)
    first = holds & ~m.onset
    pick = lambda new, old: jnp.where(first, new, old)  # noqa: E731
    fast = v_y >= v_g
    return Monitor(
        gaps=gaps,
        rates=rates,
        v_close=v_close,
        y_prev=y,
        v_prev=v_y,
        v_g=v_g,
        y_at_v_g=y_at_v_g,
        onset=m.onset | holds,
        time=pick(jnp.asarray(t, jnp.float64), m.time),
        position=pick(y, m.position),
        side=pick(side, m.side),
        impact_pressure=pick(p_impact, m.impact_pressure),
        contact_pressure=pick(p_contact, m.contact_pressure),
        closing_speed=pick(_of_side(side < 0, v_close), m.closing_speed),
        max_impact_pressure=jnp.maximum(m.max_impact_pressure, jnp.where(fast, p_impact, 0.0)),
        max_contact_pressure=jnp.maximum(m.max_contact_pressure, jnp.where(fast, p_contact, 0.0)),
    )


def onset(m: Monitor) -> Onset:
    """The per-launch Onset record of a final Monitor."""
    return Onset(
        onset=m.onset,
        time=m.time,
        position=m.position,
        side=m.side,
        impact_pressure=m.impact_pressure,
        contact_pressure=m.contact_pressure,
        closing_speed=m.closing_speed,
        max_impact_pressure=m.max_impact_pressure,
        max_contact_pressure=m.max_contact_pressure,
        y_at_v_g=m.y_at_v_g,
    )
