"""Rail geometry: humps, tapered bore and random irregularity (docs/model.md M8)."""

from __future__ import annotations

import jax.numpy as jnp

from jaxrail._accel import fastmath
from jaxrail.physics import roughness as _roughness
from jaxrail.physics.params import Hump, Launcher, Params, Taper


def hump_profile(Y, hump: Hump):
    """x_R(Y) = A_h sin(pi (Y - y_h)/tau) on y_h <= Y <= y_h + tau, else 0 [m] (M8)."""
    s = (Y - hump.y_h) / hump.tau
    inside = (s >= 0.0) & (s <= 1.0)
    return jnp.where(inside, hump.A_h * fastmath.sin(jnp.pi * jnp.clip(s, 0.0, 1.0)), 0.0)


def taper_profile(Y, taper: Taper, launcher: Launcher):
    """Inward shift Delta_d xi (1 + s (1 - xi)), xi = clip(Y, 0, L_b) / L_b,
    s = taper.shape [m] (M8): Delta_d Y / L_b for s = 0 (bit for bit), 0
    behind the breech, Delta_d at and past the muzzle."""
    clipped = jnp.clip(Y, 0.0, launcher.L_b)
    straight = taper.Delta_d * clipped / launcher.L_b
    return straight + straight * (taper.shape * (1.0 - clipped / launcher.L_b))


def inward_displacement(Y, hump: Hump, taper: Taper, launcher: Launcher):
    """Inward displacement (g_R(Y), g_L(Y)) of the right and left rail [m] (M8).

    Which rail carries the hump is static (`hump.rails`), so a hump-free run
    traces no hump at all.
    """
    g = taper_profile(Y, taper, launcher)
    if hump.rails == "none":
        return g, g
    h = hump_profile(Y, hump)
    g_R = g + h if hump.rails in ("right", "both") else g
    g_L = g + h if hump.rails in ("left", "both") else g
    return g_R, g_L


def rail_displacements(Ys, params: Params):
    """[(g_R, g_L)] [m] at each axial position of the tuple Ys (M8): taper,
    hump and, where `roughness.rails` is not "none", the random irregularity
    (`jaxrail.physics.roughness`, its spectrum computed once for all the
    positions). Without roughness each entry is `inward_displacement` alone."""
    out = [inward_displacement(Y, params.hump, params.taper, params.launcher) for Y in Ys]
    if params.roughness.rails == "none":
        return out
    rough = _roughness.rail_profiles(tuple(Ys), params.roughness)
    return [(g_R + r_R, g_L + r_L) for (g_R, g_L), (r_R, r_L) in zip(out, rough)]
