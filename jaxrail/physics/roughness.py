"""Random rail irregularity: a stationary Gaussian profile of each rail surface
with a declared spectrum (docs/model.md M8, "Random irregularity").

Each rail's inward displacement gets, beside the taper and the hump, a sum of
N spectral modes (N = `Roughness.modes`, a static switch)

    h(Y) = sigma sum_j w_j (a_j cos(k_j Y) + b_j sin(k_j Y))              [m]

with a_j, b_j independent standard normal draws (so h is Gaussian for any N,
amplitudes Rayleigh and phases uniform), the wavenumbers k_j one per
logarithmic bin of the band [2 pi / wavelength_max, 2 pi / wavelength_min],
each placed uniformly at random in its bin (the `jitter` draws), and the
weights w_j^2 = S(k_j) dk_j / sum_i S(k_i) dk_i from the one-sided power
spectral density S of the declared correlation form:

- "exponential": R(s) = sigma^2 exp(-|s| / l), S(k) = (2 sigma^2 l / pi) / (1 + k^2 l^2)
- "gaussian":    R(s) = sigma^2 exp(-s^2 / l^2), S(k) = (sigma^2 l / sqrt(pi)) exp(-k^2 l^2 / 4)

So each profile's expected mean square is sigma^2 exactly (the band-limited
RMS), and its expected autocorrelation is sigma^2 sum_j w_j^2 cos(k_j s),
the band-limited R(s) up to the binning (averaged over the jitter, a bin's
term is the integral of S(k) cos(k s) over the bin). Two independent
processes h_1, h_2 are mixed into the rails with the declared `coherence` c
(the correlation coefficient of the two rails' profiles at one Y),

    g_R += alpha h_1 + beta h_2,   g_L += alpha h_2 + beta h_1,
    alpha = (sqrt(1 + c) + sqrt(1 - c)) / 2,   beta = (sqrt(1 + c) - sqrt(1 - c)) / 2

(alpha^2 + beta^2 = 1, 2 alpha beta = c), so swapping the two processes'
draws mirrors the rails exactly, and c = 0 (the default) gives independent
rails, g_R += h_1 and g_L += h_2 bit for bit.

Inside the vector field everything is a pure function of Y and the leaves
(differentiable in Y, sigma, l, the band and c), written with the operations
the compiled lane kernels vectorise (`jaxrail._accel.fastmath.sincos`,
`fastmath.log`, sqrt, exp): 2N sines and cosines per evaluation of both
contacts, the weights recomputed from the leaves each time.

The draws (`jitter` (N,), `coef` (4, N): a_j, b_j of h_1, then of h_2) come
from (seed, launch) like every other ensemble input
(`jaxrail.studies.sampling`): launch j's uniform variate of stream `name` is
the threefry draw of fold_in(fold_in(key(seed), j), crc32(name)), with the
stream names `STREAMS`; the normals are ndtri of the uniforms (NumPy/SciPy,
elementwise). The profile of a single launch (`jaxrail simulate`) is launch
`roughness.launch` of seed `roughness.seed`, the same profile an ensemble of
that seed gives that launch.
"""

from __future__ import annotations

import math
import zlib

import jax
import jax.numpy as jnp
import numpy as np
import scipy.special

from jaxrail._accel import fastmath

DRAWS = ("jitter", "coef")  # the per-launch draws of a Roughness (leaves without a TOML key)
N_COEF = 4  # a, b of process 1, then a, b of process 2


def streams(modes: int) -> list[str]:
    """The stream names of one launch's draws, in the order of
    `draw_uniforms`' last axis: jitter[j] for j < modes, then coef[c][j]."""
    names = [f"roughness.jitter[{j}]" for j in range(modes)]
    names += [f"roughness.coef[{c}][{j}]" for c in range(N_COEF) for j in range(modes)]
    return names


def _stream_id(name: str) -> int:
    return zlib.crc32(name.encode()) & 0x7FFFFFFF


@jax.jit
def _bits(seed_key, indices, stream_ids):
    def one(j):
        k = jax.random.fold_in(seed_key, j)
        return jax.vmap(lambda s: jax.random.bits(jax.random.fold_in(k, s), (), jnp.uint64))(stream_ids)

    return jax.vmap(one)(indices)


def draw_uniforms(seed: int, indices, modes: int) -> np.ndarray:
    """Uniform variates in (0, 1) of the launches `indices`, shape
    (len(indices), 5 modes), as `jaxrail.studies.sampling.uniform_variates`
    draws them for the names `streams(modes)`: entry (a, b) depends only on
    (seed, indices[a], streams(modes)[b])."""
    indices = np.asarray(indices, dtype=np.uint32).reshape(-1)
    names = streams(modes)
    if indices.size == 0 or modes == 0:
        return np.zeros((indices.size, len(names)))
    ids = jnp.asarray([_stream_id(n) for n in names], dtype=jnp.uint32)
    bits = np.asarray(_bits(jax.random.key(int(seed)), jnp.asarray(indices), ids))
    return ((bits >> np.uint64(11)).astype(np.float64) + 0.5) * 2.0**-53


def draw_modes(seed: int, indices, modes: int) -> tuple[np.ndarray, np.ndarray]:
    """The draws of the launches `indices`: jitter (len, modes) uniform in
    (0, 1) and coef (len, 4, modes) standard normal, float64."""
    u = draw_uniforms(seed, indices, modes)
    jitter = u[:, :modes]
    coef = scipy.special.ndtri(u[:, modes:]).reshape(-1, N_COEF, modes)
    return jitter, coef


def spectrum(roughness):
    """The N modes of the declared spectrum: wavenumbers k_j [rad/m] (jittered
    in their logarithmic bins) and amplitudes sigma w_j [m] per unit normal
    coefficient, arrays (N,). Array operations over the modes, so that the
    traced program does not grow with N."""
    n = roughness.jitter.shape[-1]
    k_lo = (2.0 * math.pi) / roughness.wavelength_max
    log_ratio = fastmath.log(roughness.wavelength_max / roughness.wavelength_min)
    edges = k_lo * jnp.exp(log_ratio * (np.arange(n) / n))  # lower bin edges (a constant grid, no iota)
    widths = edges * (jnp.exp(log_ratio / n) - 1.0)
    k = edges + roughness.jitter * widths
    kl = k * roughness.corr_length
    shape = jnp.exp(-0.25 * (kl * kl)) if roughness.psd == "gaussian" else 1.0 / (1.0 + kl * kl)
    weights = shape * widths
    return k, roughness.rms * jnp.sqrt(weights / jnp.sum(weights))


def mixing(coherence):
    """(alpha, beta) of the two rails' mix of the processes (module docstring)."""
    p, q = jnp.sqrt(1.0 + coherence), jnp.sqrt(1.0 - coherence)
    return 0.5 * (p + q), 0.5 * (p - q)


def processes(Ys, roughness):
    """The two independent processes, an array (2, points, ...) [m] of h_1,
    h_2 at each axial position (or array of positions, all of one shape) of
    the tuple Ys, the spectrum computed once for all. One elementwise
    expression serves both processes (as `rail_profiles` serves both rails),
    so that however XLA contracts products into fused multiply-adds it does
    so alike for both: swapping their draws swaps them exactly."""
    k, amp = spectrum(roughness)
    coef = amp * roughness.coef  # (4, N): a_1, b_1, a_2, b_2 in metres
    a, b = coef[0::2], coef[1::2]  # (2, N): per process
    Y = jnp.stack([jnp.asarray(y, jnp.float64) for y in Ys])
    s, c = fastmath.sincos(Y[..., None] * k)  # (points, ..., N)
    extra = (None,) * Y.ndim
    return jnp.sum(a[(slice(None), *extra)] * c + b[(slice(None), *extra)] * s, axis=-1)


def rail_profiles(Ys, roughness):
    """[(dg_R, dg_L)] [m], the roughness's inward displacement of the right
    and left rail, at each axial position of the tuple Ys (M8). A rail that
    `roughness.rails` does not name gets exactly 0."""
    rails = roughness.rails
    alpha, beta = mixing(roughness.coherence)
    h = processes(Ys, roughness)
    g = alpha * h + beta * jnp.stack([h[1], h[0]])  # (alpha h_1 + beta h_2, alpha h_2 + beta h_1)
    zero = jnp.zeros_like(g[0, 0])
    out = []
    for i in range(len(Ys)):
        right = g[0, i] if rails in ("right", "both") else zero
        left = g[1, i] if rails in ("left", "both") else zero
        out.append((right, left))
    return out


def profile_on_grid(Y: np.ndarray, roughness) -> tuple[np.ndarray, np.ndarray]:
    """(dg_R, dg_L) [m] on a grid of axial positions Y [m] (figures, tests)."""
    fn = jax.jit(jax.vmap(lambda y: jnp.stack(rail_profiles((y,), roughness)[0])))
    out = np.asarray(fn(jnp.asarray(Y, jnp.float64)))
    return out[:, 0], out[:, 1]
