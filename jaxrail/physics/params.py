"""Model parameters (docs/model.md M9 defaults) as equinox Modules.

Every physical number is a float64 leaf, so a batch of parameters can be
vmapped and any of them differentiated without recompiling. Only switches that
change the traced program are static fields: `Wear.enabled` and `Hump.rails`.
All values are SI.

Each field declares, once, what the scenario schema needs to know of it
(`eqx.field(metadata=...)`): its unit, its validation rule and, where it
differs from the attribute, its TOML key (`Friction.lam` is `lambda`).
`jaxrail.scenario.config` derives the schema, the defaults and the TOML
writer from these declarations. Rules: "pos" (> 0), "nonneg" (>= 0), "real"
(finite), "frac" (in [0, 1]), "times" (a non-decreasing list of times >= 0),
"bool", or a tuple of allowed strings.

`bounds` (lo, hi), SI and inclusive, is the range the model accepts for a
key: wide (orders of magnitude around the M9 launcher), but finite, so that
every product in the vector field stays far inside float64 and the step
controller meets its tolerances (docs/model.md, "Accepted ranges"). The
bounds that tie keys together (a start inside the bore, the stored energy's
speed, ...) are `jaxrail.scenario.config.CROSS_CHECKS`.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

Scalar = Float[Array, ""]


def _f64(value) -> Array:
    return jnp.asarray(value, dtype=jnp.float64)


def _leaf(default, unit: str, rule: str = "pos", key: str | None = None, bounds: tuple[float, float] | None = None):
    """A float64 leaf with its unit, validation rule, accepted range
    `bounds` (lo, hi) [SI] and TOML key (the attribute's name unless given)."""
    return eqx.field(default=default, converter=_f64, metadata=dict(unit=unit, rule=rule, key=key, bounds=bounds))


def _switch(default, rule):
    """A static field: a switch that changes the traced program."""
    return eqx.field(default=default, static=True, metadata=dict(unit="-", rule=rule, key=None))


# The largest start angle [rad]: the contact geometry of M4 is of small
# angles (sin theta, the d0 (1 - cos theta) term dropped: 0.5% of d0 here)
THETA_MAX = 0.1
MAX_MODULES = 256  # capacitor modules K of a circuit (the state has 2K + 9 components)

_M9_TRIGGERS = (0.0,) * 4 + (0.5e-3,) * 2 + (0.9e-3,) * 2 + (1.3e-3,) * 2 + (1.7e-3,) * 2  # [s]


class Circuit(eqx.Module):
    """Pulsed power supply of K capacitor modules (M2). Arrays have shape (K,).

    t_trigger: thyristor closing time of each module [s]
    C: capacitance [F]; U0: charging voltage [V]
    L_k: series inductance [H]; R_k: series resistance [Ohm]
    """

    t_trigger: Float[Array, " K"] = _leaf(_M9_TRIGGERS, "s", "times", bounds=(0.0, 1.0))
    C: Float[Array, " K"] = _leaf((1.0e-3,) * 12, "F", bounds=(1e-9, 10.0))
    U0: Float[Array, " K"] = _leaf((11.0e3,) * 12, "V", "nonneg", bounds=(0.0, 1e6))
    L_k: Float[Array, " K"] = _leaf((25.0e-6,) * 12, "H", bounds=(1e-12, 1.0))
    R_k: Float[Array, " K"] = _leaf((4.0e-3,) * 12, "Ohm", "nonneg", bounds=(0.0, 1e3))

    @property
    def n_modules(self) -> int:
        return self.t_trigger.shape[-1]


class Launcher(eqx.Module):
    """Rails as a circuit load and as a guide (M2, M6).

    L0 [H], L_prime [H/m]: L(y) = L0 + L' y; R0 [Ohm], R_prime [Ohm/m]:
    R(y) = R0 + R' y; d0: nominal half spacing of the rails [m];
    L_b: barrel length, the muzzle is at y = L_b [m].
    """

    L0: Scalar = _leaf(0.3e-6, "H", "nonneg", bounds=(0.0, 1e-3))
    L_prime: Scalar = _leaf(0.45e-6, "H/m", bounds=(1e-9, 1e-4))
    R0: Scalar = _leaf(0.5e-3, "Ohm", "nonneg", bounds=(0.0, 1e3))
    R_prime: Scalar = _leaf(0.1e-3, "Ohm/m", "nonneg", bounds=(0.0, 1e3))
    d0: Scalar = _leaf(25e-3, "m", bounds=(1e-3, 1.0))
    L_b: Scalar = _leaf(3.0, "m", bounds=(1e-3, 1e3))


class Armature(eqx.Module):
    """Rigid C-armature (M3, M4, M6).

    m: mass [kg]; J: moment of inertia about the mass centre [kg m^2];
    a: half the contact length [m]; eps: offset of the mass centre ahead of the
    contact's geometric centre [m]; rho: pressure centre behind the mass
    centre [m]; c: thickness [m]; kappa_P: rear reaction N_P = kappa_P i^2
    [N/A^2].
    """

    m: Scalar = _leaf(0.060, "kg", bounds=(1e-6, 1e3))
    J: Scalar = _leaf(2.2e-5, "kg m^2", bounds=(1e-15, 1e3))
    a: Scalar = _leaf(10e-3, "m", bounds=(1e-5, 1.0))
    eps: Scalar = _leaf(3e-3, "m", "real", bounds=(-1.0, 1.0))
    rho: Scalar = _leaf(15e-3, "m", "real", bounds=(-1.0, 1.0))
    c: Scalar = _leaf(23e-3, "m", bounds=(1e-5, 1.0))
    kappa_P: Scalar = _leaf(1.0e-7, "N/A^2", "nonneg", bounds=(0.0, 1e-3))

    @property
    def eta_f(self) -> Scalar:
        """Axial offset of the front contacts from the mass centre [m] (M4)."""
        return self.a - self.eps

    @property
    def eta_r(self) -> Scalar:
        """Axial offset of the rear contacts from the mass centre [m] (M4)."""
        return -(self.a + self.eps)


class Contact(eqx.Module):
    """Spring-loaded sliding contacts (M4).

    k_f, k_r: front and rear stiffness [N/m]; Delta_f, Delta_r: interference
    at rest [m] (0 once the armature has moved).
    """

    k_f: Scalar = _leaf(2e8, "N/m", bounds=(1.0, 1e12))
    # 2e6, the reference arm's tip stiffness (1.98e6, docs/geometry.md): with
    # 1e6 the worn armature pivots unstably about its loaded front contact to
    # ~6 deg (2.7% arm strain) and M10's behaviours 2 and 3 fail
    # (docs/model_notes.md, docs/paper_reproduction.md).
    k_r: Scalar = _leaf(2e6, "N/m", bounds=(1.0, 1e12))
    Delta_f: Scalar = _leaf(0.0, "m", "real", bounds=(-1.0, 1.0))
    Delta_r: Scalar = _leaf(0.5e-3, "m", "real", bounds=(-1.0, 1.0))


class Friction(eqx.Module):
    """Coulomb friction mu(v) = mu_d + (mu_s - mu_d) exp(-lam v) (M5).

    mu_s, mu_d: static and dynamic coefficients [-]; lam: decay [s/m]
    (the TOML key is `lambda`).
    """

    mu_s: Scalar = _leaf(0.25, "-", "frac")
    mu_d: Scalar = _leaf(0.05, "-", "frac")
    lam: Scalar = _leaf(0.01, "s/m", "nonneg", key="lambda", bounds=(0.0, 1e3))


class Wear(eqx.Module):
    """Archard wear of the armature front (M7).

    enabled: static switch (off: no wear at all); K_w: Archard coefficient
    [-]; H: armature hardness [Pa]. The front contact area is A_f = a c.
    """

    K_w: Scalar = _leaf(5e-2, "-", "nonneg", bounds=(0.0, 10.0))
    H: Scalar = _leaf(1.2e9, "Pa", bounds=(1e6, 1e12))
    enabled: bool = _switch(False, "bool")


class Rail(eqx.Module):
    """Rail as a beam on an elastic foundation, for v_cr (M8).

    E: Young's modulus [Pa]; density [kg/m^3]; k_e: foundation modulus
    [N/m^2]; width: lateral thickness [m]; height [m].
    """

    E: Scalar = _leaf(115e9, "Pa", bounds=(1e6, 1e13))
    density: Scalar = _leaf(8900.0, "kg/m^3", bounds=(1.0, 1e5))
    k_e: Scalar = _leaf(2.7e10, "N/m^2", bounds=(1e3, 1e15))
    width: Scalar = _leaf(20e-3, "m", bounds=(1e-4, 1.0))
    height: Scalar = _leaf(56e-3, "m", bounds=(1e-4, 1.0))

    @property
    def v_cr(self) -> Scalar:
        """Critical velocity (4 E I k_e / (rho_r A_r)^2)^(1/4) [m/s] (M8)."""
        inertia = self.height * self.width**3 / 12.0
        mass_per_length = self.density * self.width * self.height
        return (4.0 * self.E * inertia * self.k_e / mass_per_length**2) ** 0.25


class Taper(eqx.Module):
    """Tapered bore (M8). Delta_d: inward shift of each rail at the muzzle [m]."""

    Delta_d: Scalar = _leaf(0.0, "m", "real", bounds=(-1.0, 1.0))


HUMP_RAILS = ("none", "right", "left", "both")


class Hump(eqx.Module):
    """Half-sine rail hump A_h sin(pi (Y - y_h)/tau) on y_h <= Y <= y_h + tau (M8).

    rails: static, which rail(s) carry it ("none", "right", "left", "both");
    y_h: start [m]; tau: length [m]; A_h: height, inward [m].
    """

    y_h: Scalar = _leaf(0.5, "m", "nonneg", bounds=(0.0, 1e3))
    tau: Scalar = _leaf(0.3, "m", bounds=(1e-6, 1e3))
    A_h: Scalar = _leaf(0.0, "m", "real", bounds=(-1.0, 1.0))
    rails: str = _switch("none", HUMP_RAILS)

    def __check_init__(self):
        if self.rails not in HUMP_RAILS:
            raise ValueError(f"hump.rails must be one of {HUMP_RAILS}, got {self.rails!r}")


class Params(eqx.Module):
    """All model parameters (M9). Defaults are docs/model.md's reference launcher."""

    circuit: Circuit = eqx.field(default_factory=Circuit)
    launcher: Launcher = eqx.field(default_factory=Launcher)
    armature: Armature = eqx.field(default_factory=Armature)
    contact: Contact = eqx.field(default_factory=Contact)
    friction: Friction = eqx.field(default_factory=Friction)
    wear: Wear = eqx.field(default_factory=Wear)
    rail: Rail = eqx.field(default_factory=Rail)
    taper: Taper = eqx.field(default_factory=Taper)
    hump: Hump = eqx.field(default_factory=Hump)


class Start(eqx.Module):
    """Initial lateral state (M1); the rest of the start is fixed by M1.

    x0: lateral offset of the mass centre [m] (+ toward the right rail);
    theta0: rotation [rad]; v_x0 [m/s]; omega0 [rad/s].
    """

    x0: Scalar = _leaf(0.0, "m", "real", bounds=(-1.0, 1.0))
    theta0: Scalar = _leaf(0.0, "rad", "real", bounds=(-THETA_MAX, THETA_MAX))
    v_x0: Scalar = _leaf(0.0, "m/s", "real", bounds=(-1e4, 1e4))
    omega0: Scalar = _leaf(0.0, "rad/s", "real", bounds=(-1e6, 1e6))
