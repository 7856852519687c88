"""The compiled lane kernels (jaxrail._accel.kernels) against XLA's evaluation of the
same jax.numpy functions.

The kernel writes a function's jaxpr out operation for operation in IEEE
double arithmetic, so every operation XLA also evaluates exactly must agree
bit for bit; exp (our fdlibm port against XLA's) within 1 ulp; and sums XLA
may contract into fused multiply-adds to round-off. The vector field (M1-M9)
is checked on random states of the No.04 launcher and of one with a hump and
a taper (M8), and the engine runs with either evaluation (tests/solve/test_engine.py).
"""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxrail
from jaxrail._accel import kernels
from jaxrail.physics.dynamics import vector_field
from jaxrail.physics.state import index, initial_state
from jaxrail.solve import engine

LANES = 40  # not a multiple of the vector width: the scalar remainder loop runs too


def wide_xla(fn):
    return jax.jit(jax.vmap(fn, in_axes=-1, out_axes=-1))


def lanes_last(tree, n):
    return jax.tree_util.tree_map(lambda x: jnp.moveaxis(jnp.broadcast_to(x, (n, *jnp.shape(x))), 0, -1), tree)


def mixed(x, y, flag, count, pair):
    """Most of the operations the generator writes, on float64, bool and int32.
    "exact": no product feeds a sum (XLA-CPU contracts those into fused
    multiply-adds, the kernel does not); "contracted": products that do."""
    logic = (flag & (x > 0.0)) | ~(y <= 0.0) ^ (count > 1)
    n = jnp.where(logic, count * 2 - 1, -count)
    exact = [
        jnp.where(flag, x * y, x / y),
        jnp.maximum(x, y),
        jnp.minimum(x, -y),
        jnp.clip(x, -0.5, 0.5) ** 3,
        jnp.abs(y) ** -2,
        jnp.sqrt(jnp.abs(x)),
        jnp.floor(x * 3.0) + jnp.ceil(y) + jnp.round(x) + jnp.sign(y),
        jnp.sum(pair) + jnp.max(jnp.concatenate([pair, x[None]])) + jnp.min(pair),
        n.astype(jnp.float64),
        x - 4.0 * jnp.floor(x * 0.25),
        jnp.isfinite(x).astype(jnp.float64),
    ]
    contracted = [x * y - x / y, jnp.sum(pair * x), jnp.abs(y) ** 2 + x]
    return {"exact": jnp.stack(exact), "contracted": jnp.stack(contracted), "logic": logic, "n": n}


def test_operations_match_xla():
    rng = np.random.default_rng(3)
    x = jnp.asarray(rng.normal(0.0, 2.0, LANES))
    y = jnp.asarray(rng.normal(0.0, 2.0, LANES))
    x = x.at[:3].set(jnp.array([jnp.nan, jnp.inf, -0.0]))  # NaN must propagate through max and min
    y = y.at[3].set(jnp.nan)
    flag = jnp.asarray(rng.random(LANES) < 0.5)
    count = jnp.asarray(rng.integers(-3, 4, LANES), jnp.int32)
    pair = jnp.asarray(rng.normal(0.0, 1.0, (2, LANES)))
    sds = lambda a: jax.ShapeDtypeStruct(a.shape[:-1], a.dtype)  # noqa: E731
    compiled = jax.jit(kernels.lane_kernel(mixed, *(sds(a) for a in (x, y, flag, count, pair))))
    got = compiled(x, y, flag, count, pair)
    want = wide_xla(mixed)(x, y, flag, count, pair)
    assert got["logic"].dtype == jnp.bool_ and got["n"].dtype == jnp.int32
    for key in ("exact", "logic", "n"):
        np.testing.assert_array_equal(np.asarray(got[key]), np.asarray(want[key]), err_msg=key)
    assert np.isnan(np.asarray(got["exact"])[1, 0]) and np.isnan(np.asarray(got["exact"])[2, 3])  # max, min of NaN
    c_got, c_want = np.asarray(got["contracted"])[:, 4:], np.asarray(want["contracted"])[:, 4:]
    np.testing.assert_allclose(c_got, c_want, rtol=4e-16 * 8, atol=0)


def test_exp_within_one_ulp_over_its_range():
    """Against the C library's exp (numpy's), over the range of normal
    results; overflow, underflow, infinities and NaN as XLA's exp."""
    normal = np.concatenate([np.linspace(-708.0, 709.7, 40001), np.random.default_rng(0).normal(0.0, 3.0, 4000)])
    special = np.array([0.0, -0.0, np.inf, -np.inf, np.nan, 709.79, 720.0, -746.0, -1e4])
    compiled = jax.jit(kernels.lane_kernel(jnp.exp, jax.ShapeDtypeStruct((), jnp.float64)))
    got, want = np.asarray(compiled(jnp.asarray(normal))), np.exp(normal)
    assert np.max(np.abs(got - want) / np.spacing(want)) <= 1.0
    np.testing.assert_array_equal(np.asarray(compiled(jnp.asarray(special))), np.asarray(jnp.exp(special)))


def random_lanes(scenario, n, seed):
    """n launch states spread over a launch of `scenario` (positions along
    the barrel, currents, lateral offsets and tilts that close contacts)."""
    params, start = scenario.params, scenario.start
    k = params.circuit.n_modules
    rng = np.random.default_rng(seed)
    z = np.tile(np.asarray(initial_state(params, start))[:, None], (1, n))
    z[:k] = rng.uniform(-500.0, 5000.0, (k, n))
    z[k : 2 * k] = rng.uniform(-10.0, 6e4, (k, n))
    ranges = {"y": (-0.01, 3.0), "v_y": (-1.0, 2500.0), "x": (-4e-4, 4e-4), "v_x": (-2.0, 2.0),
              "theta": (-0.02, 0.02), "omega": (-50.0, 50.0), "W_1": (0.0, 2e-4), "W_2": (0.0, 2e-4)}  # fmt: skip
    for name, (lo, hi) in ranges.items():
        z[index(k, name)] = rng.uniform(lo, hi, n)
    z[index(k, "y"), :4] = 0.0  # at rest: the interferences and static friction (M4, M5)
    z[index(k, "v_y"), :4] = 0.0
    t = rng.uniform(0.0, 4e-3, (1, n))  # before and after the module triggers (M2)
    return jnp.asarray(t), jnp.asarray(z), lanes_last(params, n)


@pytest.mark.parametrize("no", [4, 8, 11])  # No.04; a hump on both rails; a tapered bore (M8)
def test_vector_field_matches_xla(no):
    scenario = jaxrail.example(no)
    t, z, params = random_lanes(scenario, LANES, seed=no)
    sds = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape[:-1], x.dtype), (z, params))
    compiled = jax.jit(kernels.lane_kernel(vector_field, jax.ShapeDtypeStruct((), jnp.float64), *sds))
    got = np.asarray(compiled(t, z, params))
    want = np.asarray(jax.jit(engine._per_lane(engine._row_vector_field))(t, z, params))
    assert np.all(np.isfinite(want))
    # per state rate, on the scale of that rate over the lanes: the sums over
    # the modules (M2) round in another order or with fused multiply-adds
    scale = np.max(np.abs(want), axis=1, keepdims=True)
    assert np.all(np.abs(got - want) <= 1e-13 * scale), np.max(np.abs(got - want) / np.maximum(scale, 1e-300))
    assert np.mean(got == want) > 0.8  # most rates are bit for bit


def test_unsupported_operation_is_refused():
    with pytest.raises(kernels.KernelUnavailable, match="sin"):
        kernels.lane_kernel(jnp.sin, jax.ShapeDtypeStruct((), jnp.float64))


def test_argument_of_another_dtype_is_refused():
    wide = kernels.lane_kernel(lambda x: x + 1.0, jax.ShapeDtypeStruct((), jnp.float64))
    with pytest.raises(TypeError, match="float64"):
        wide(jnp.ones(8, jnp.int32))


def test_engine_falls_back_to_xla_without_a_compiler(monkeypatch, tmp_path):
    """No C++ compiler: a warning, and the engine's XLA evaluation (the same
    bits as fused=False)."""
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-compiler"))
    monkeypatch.setenv("JAXRAIL_KERNEL_DIR", str(tmp_path / "kernels"))
    monkeypatch.setattr(kernels, "_REGISTERED", {})
    monkeypatch.setattr(engine, "_warned_unavailable", False)
    params = engine.broadcast_batch(jaxrail.example(4).params, 2)
    starts = engine.broadcast_batch(jaxrail.example(4).start, 2)
    opts = dict(lanes=8, devices=1, t_max=0.3e-3)  # a short run: the first 0.3 ms
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fallback = engine.run_batch(params, starts, **opts, rtol=1.1e-6)  # another tolerance: traced anew
    assert any("XLA" in str(w.message) for w in caught)
    xla = engine.run_batch(params, starts, **opts, rtol=1.1e-6, fused=False)
    for a, b in zip(jax.tree_util.tree_leaves(fallback), jax.tree_util.tree_leaves(xla), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_an_unwritable_kernel_folder_means_xla_kernels_not_an_error(monkeypatch):
    """JAXRAIL_KERNEL_DIR that cannot be written (issue 14): KernelUnavailable,
    which the engine turns into one warning and XLA's kernels."""
    import shutil

    if shutil.which("g++") is None:
        pytest.skip("no C++ compiler")
    monkeypatch.setenv("JAXRAIL_KERNEL_DIR", "/proc/jaxrail-kernels")
    with pytest.raises(kernels.KernelUnavailable, match="cannot build a kernel in /proc/jaxrail-kernels"):
        kernels._compile("// a source no cache holds\n" + str(__import__("os").getpid()))
