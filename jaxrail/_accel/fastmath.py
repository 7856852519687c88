"""sin(x) from additions and multiplications, which XLA's CPU backend vectorises.

XLA-CPU lowers `jnp.sin` to a call of the C library's scalar `sin`, one lane
at a time, and it copies that call into every fused kernel that reads the
result: the vector field (M3, M4, M6) ran its sin(theta) seven times per
evaluation and lane (docs/performance.md). This is fdlibm's sin: the argument
reduced to r in [-pi/4, pi/4] by Cody and Waite's three-part pi/2, then the
minimax polynomials of fdlibm's __kernel_sin and __kernel_cos. Written in
jax.numpy, it compiles to SIMD code and costs less than one library call even
where XLA copies it. Accurate to within 1 ulp of 1 for |x| < 1e5 (against
NumPy's sin, tests/accel/test_fastmath.py); differentiable (its derivative is that
of the polynomial, cos x to the same accuracy).
"""

from __future__ import annotations

import jax.numpy as jnp

_INV_PIO2 = 6.36619772367581382433e-01
# pi/2 in three parts; the first two have 33 significant bits, so n * part is
# exact for |n| < 2**20 (fdlibm's __ieee754_rem_pio2)
_PIO2_1 = 1.57079632673412561417e00
_PIO2_2 = 6.07710050630396597660e-11
_PIO2_3 = 2.02226624879595063154e-21
_S = (
    -1.66666666666666324348e-01,
    8.33333333332248946124e-03,
    -1.98412698298579493134e-04,
    2.75573137070700676789e-06,
    -2.50507602534068634195e-08,
    1.58969099521155010221e-10,
)
_C = (
    4.16666666666666019037e-02,
    -1.38888888888741095749e-03,
    2.48015872894767294178e-05,
    -2.75573143513906633035e-07,
    2.08757232129817482790e-09,
    -1.13596475577881948265e-11,
)


def _kernel_sin(r, z):
    s1, s2, s3, s4, s5, s6 = _S
    return r + (z * r) * (s1 + z * (s2 + z * (s3 + z * (s4 + z * (s5 + z * s6)))))


def _kernel_cos(z):
    c1, c2, c3, c4, c5, c6 = _C
    poly = z * (c1 + z * (c2 + z * (c3 + z * (c4 + z * (c5 + z * c6)))))
    hz = 0.5 * z
    w = 1.0 - hz
    return w + (((1.0 - w) - hz) + z * poly)


def sin(x):
    """sin(x) [-] of x [rad], as jnp.sin (see the module docstring)."""
    n = jnp.round(x * _INV_PIO2)
    r = ((x - n * _PIO2_1) - n * _PIO2_2) - n * _PIO2_3
    z = r * r
    quadrant = n - 4.0 * jnp.floor(n * 0.25)  # n mod 4, exact for integer n, and no libm fmod
    s, c = _kernel_sin(r, z), _kernel_cos(z)
    value = jnp.where((quadrant == 0.0) | (quadrant == 2.0), s, c)
    return jnp.where(quadrant >= 2.0, -value, value)


def sincos(x):
    """(sin x, cos x) [-] of x [rad] from one argument reduction: the
    polynomials of `sin`, each quadrant's pair chosen by selects. sin is
    bit for bit `sin(x)`; cos is within 1 ulp of 1 of NumPy's for
    |x| < 1e5 (tests/physics/test_roughness.py). Used by the rail
    roughness of docs/model.md M8, whose modes need both."""
    n = jnp.round(x * _INV_PIO2)
    r = ((x - n * _PIO2_1) - n * _PIO2_2) - n * _PIO2_3
    z = r * r
    quadrant = n - 4.0 * jnp.floor(n * 0.25)
    s, c = _kernel_sin(r, z), _kernel_cos(z)
    even = (quadrant == 0.0) | (quadrant == 2.0)
    sin_value = jnp.where(even, s, c)
    sin_value = jnp.where(quadrant >= 2.0, -sin_value, sin_value)
    cos_value = jnp.where(even, c, s)
    cos_value = jnp.where((quadrant == 1.0) | (quadrant == 2.0), -cos_value, cos_value)
    return sin_value, cos_value


_LOG_ROOTS = 10  # square roots taken before the series: x^(1/1024)


def log(x):
    """ln x [-] for 1e-8 <= x <= 1e8 from square roots, a division and a
    polynomial (operations the lane kernels write and vectorise; XLA-CPU's
    own log would be a scalar library call there): y = x^(1/1024) by ten
    square roots, then ln y = 2 atanh((y - 1)/(y + 1)) by its series to the
    13th power, times 1024. Within 1e-12 of NumPy's log (absolute) over that
    range, not correctly rounded: for quantities such as the log of a band's
    wavelength ratio (docs/model.md M8, roughness modes), not for ln near 1
    to full relative precision."""
    y = x
    for _ in range(_LOG_ROOTS):
        y = jnp.sqrt(y)
    t = (y - 1.0) / (y + 1.0)
    t2 = t * t
    inner = 1.0 / 7.0 + t2 * (1.0 / 9.0 + t2 * (1.0 / 11.0 + t2 / 13.0))
    series = 1.0 + t2 * (1.0 / 3.0 + t2 * (1.0 / 5.0 + t2 * inner))
    return (2.0 ** (_LOG_ROOTS + 1)) * (t * series)
