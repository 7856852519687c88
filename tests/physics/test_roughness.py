"""Random rail irregularity (docs/model.md M8, jaxrail.physics.roughness): the
declared spectrum recovered from drawn profiles, the draws a function of
(seed, launch) like every other input, zero roughness and no roughness the
same launch bit for bit, mirrored profiles the mirrored launch, the compiled
lane kernels against XLA, and the [roughness] section validated."""

import sys
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate

import jaxrail
from jaxrail._accel import fastmath, kernels
from jaxrail.errors import ConfigError
from jaxrail.physics import roughness as R
from jaxrail.physics.dynamics import vector_field
from jaxrail.physics.params import Roughness
from jaxrail.scenario.config import load_scenario
from jaxrail.solve import engine
from jaxrail.solve.launch import simulate
from jaxrail.studies import sampling
from jaxrail.studies.spec import make_spec

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "accel"))
from test_kernels import random_lanes  # noqa: E402

ROUGH = ['roughness.rails="both"', "roughness.rms_um=20"]
SHORT = ["launcher.L_b=0.5"]


def test_sincos_and_log_of_fastmath():
    x = np.random.default_rng(0).uniform(-3000.0, 3000.0, 100_000)
    s, c = jax.jit(fastmath.sincos)(x)
    np.testing.assert_array_equal(np.asarray(s), np.asarray(jax.jit(fastmath.sin)(x)))
    assert np.max(np.abs(np.asarray(c) - np.cos(x))) <= np.spacing(1.0)
    np.testing.assert_array_equal(np.asarray(jax.jit(fastmath.sincos)(-x)[1]), np.asarray(c))  # cos is even
    y = np.exp(np.random.default_rng(1).uniform(np.log(1e-8), np.log(1e8), 100_000))
    assert np.max(np.abs(np.asarray(jax.jit(fastmath.log)(y)) - np.log(y))) < 1e-12


def _band_limited_correlation(s, r: Roughness):
    """sigma^2 int_band S(k) cos(k s) dk / int_band S(k) dk, the declared spectrum's R(s)."""
    k_lo, k_hi = 2 * np.pi / float(r.wavelength_max), 2 * np.pi / float(r.wavelength_min)
    ell = float(r.corr_length)
    shape = (lambda k: np.exp(-0.25 * (k * ell) ** 2)) if r.psd == "gaussian" else (lambda k: 1 / (1 + (k * ell) ** 2))
    k = np.geomspace(k_lo, k_hi, 200_001)
    total = scipy.integrate.simpson(shape(k), x=k)
    return np.array([scipy.integrate.simpson(shape(k) * np.cos(k * si), x=k) for si in s]) / total * float(r.rms) ** 2


def _first_crossing(x, y, level):
    """Where y first falls below level, linearly interpolated."""
    i = int(np.argmax(y < level))
    return x[i - 1] + (level - y[i - 1]) / (y[i] - y[i - 1]) * (x[i] - x[i - 1])


@pytest.mark.parametrize("psd, ell, coherence", [("exponential", 0.1, 0.0), ("gaussian", 0.05, 0.6)])
def test_drawn_profiles_have_the_declared_rms_correlation_and_coherence(psd, ell, coherence):
    """400 drawn profiles on 20 m of rail: their mean square, autocorrelation
    (and so the correlation length) and rail-to-rail correlation are the
    declared ones within sampling error."""
    base = Roughness(rails="both", rms=10e-6, corr_length=ell, psd=psd, modes=16, coherence=coherence,
                     wavelength_min=0.02, wavelength_max=3.0)  # fmt: skip
    n = 400
    jitter, coef = R.draw_modes(7, np.arange(n), 16)
    Y = np.arange(0.0, 20.0, 0.004)
    lags = np.array([0, 5, 10, 25, 50, 100, 200])  # grid steps: 0 to 0.8 m

    def one(j, c):
        r = eqx.tree_at(lambda r: (r.jitter, r.coef), base, (j, c))
        return jnp.stack(R.rail_profiles((jnp.asarray(Y),), r)[0])

    g = np.asarray(jax.jit(jax.vmap(one))(jnp.asarray(jitter), jnp.asarray(coef)))  # (n, 2, len(Y))
    rms = np.sqrt(np.mean(g**2))
    assert rms == pytest.approx(10e-6, rel=0.05)
    corr = np.array([np.mean(g[:, :, : g.shape[-1] - m] * g[:, :, m:]) for m in lags])
    want = _band_limited_correlation(lags * 0.004, base)
    np.testing.assert_allclose(corr / want[0], want / want[0], atol=0.05)
    # correlation length: where the estimated correlation falls to 1/e, against the declared spectrum's
    fine = np.linspace(0.0, 0.5, 501)
    est = np.array([np.mean(g[:, :, : g.shape[-1] - m] * g[:, :, m:]) for m in range(0, 126)]) / np.mean(g**2)
    ell_est = _first_crossing(np.arange(126) * 0.004, est, np.exp(-1.0))
    theory = _band_limited_correlation(fine, base)
    ell_theory = _first_crossing(fine, theory / theory[0], np.exp(-1.0))
    assert ell_est == pytest.approx(ell_theory, rel=0.1)
    assert abs(ell_theory - ell) < 0.25 * ell  # the band holds most of the declared spectrum
    rho = np.mean(g[:, 0] * g[:, 1]) / np.mean(g**2)
    assert rho == pytest.approx(coherence, abs=0.06)


def test_draws_are_inputs_of_seed_and_launch_like_any_other():
    """Launch j's draws: the sampling module's uniform variates of the named
    streams (fold_in(fold_in(key(seed), j), crc32(name))), whatever the
    chunk; a single launch's profile is that of (roughness.seed, roughness.launch)."""
    modes = 6
    u = R.draw_uniforms(11, np.arange(20), modes)
    np.testing.assert_array_equal(u, sampling.uniform_variates(11, np.arange(20), R.streams(modes)))
    np.testing.assert_array_equal(R.draw_uniforms(11, [13, 4], modes), u[[13, 4]])
    jitter, coef = R.draw_modes(11, np.arange(20), modes)
    lone = Roughness(rails="left", modes=modes, seed=11, launch=13)
    np.testing.assert_array_equal(np.asarray(lone.jitter), jitter[13])
    np.testing.assert_array_equal(np.asarray(lone.coef), coef[13])
    scenario = load_scenario(example=4, overrides=[*ROUGH, "roughness.modes=6"])
    spec = make_spec(scenario, 11)
    inputs = spec.inputs(np.arange(20))
    np.testing.assert_array_equal(inputs["roughness.coef"], coef)
    np.testing.assert_array_equal(spec.inputs(np.arange(5, 9))["roughness.jitter"], jitter[5:9])
    fixed = make_spec(scenario.with_overrides({"roughness": {"per_launch": False, "seed": 11, "launch": 13}}), 99)
    np.testing.assert_array_equal(fixed.inputs(np.arange(3))["roughness.coef"], np.stack([coef[13]] * 3))
    assert spec.inputs(np.arange(3)).keys() >= {"roughness.jitter", "roughness.coef"}
    assert "roughness.coef" not in make_spec(load_scenario(example=4), 11).inputs(np.arange(3))


def test_no_roughness_traces_none_and_zero_roughness_is_the_smooth_launch():
    smooth = load_scenario(example=4, overrides=SHORT)
    zero = smooth.with_overrides({"roughness": {"rails": "both", "rms": 0.0}})
    assert smooth.params.roughness.jitter.shape == (0,)
    t, z = 1e-3, jnp.asarray(np.random.default_rng(0).uniform(0, 1, 33))
    jaxpr = str(jax.make_jaxpr(vector_field)(t, z, smooth.params))
    assert jaxpr == str(jax.make_jaxpr(vector_field)(t, z, load_scenario(example=4, overrides=SHORT).params))
    assert len(jaxpr) < len(str(jax.make_jaxpr(vector_field)(t, z, zero.params)))
    a = simulate(smooth.params, smooth.start, n_save=11)
    b = simulate(zero.params, zero.start, n_save=11)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.parametrize("coherence", [0.0, 0.5])
def test_mirrored_profiles_and_start_give_the_mirrored_launch(coherence):
    """Swapping the two processes' draws swaps the rails' profiles exactly;
    with the mirrored start the launch is the exact mirror (x, theta, the
    wear of the two sides exchanged)."""
    sc = load_scenario(example=4, overrides=[*SHORT, *ROUGH, f"roughness.coherence={coherence}"])
    p = sc.params
    swapped = jnp.concatenate([p.roughness.coef[2:], p.roughness.coef[:2]])
    q = eqx.tree_at(lambda q: q.roughness.coef, p, swapped)
    Y = np.linspace(0.0, 0.5, 101)
    gR, gL = R.profile_on_grid(Y, p.roughness)
    hR, hL = R.profile_on_grid(Y, q.roughness)
    np.testing.assert_array_equal(gR, hL)
    np.testing.assert_array_equal(gL, hR)
    assert np.std(gR) > 1e-6 and np.max(np.abs(gR - gL)) > 1e-6
    start = sc.start
    mirror = jaxrail.Start(x0=-start.x0, theta0=-start.theta0)
    a, b = simulate(p, start, n_save=51), simulate(q, mirror, n_save=51)
    np.testing.assert_array_equal(np.asarray(a.states.x), -np.asarray(b.states.x))
    np.testing.assert_array_equal(np.asarray(a.states.theta), -np.asarray(b.states.theta))
    np.testing.assert_array_equal(np.asarray(a.states.W_1), np.asarray(b.states.W_2))
    assert float(a.summary.muzzle_velocity) == float(b.summary.muzzle_velocity)


@pytest.mark.parametrize(
    "extra",
    [
        # slow: each case compiles a kernel (minutes); the default spectrum's differs from the case below
        # in one expression of the spectral shape, and the rough ensembles of the default suite run it
        pytest.param([], marks=pytest.mark.slow),
        ['roughness.psd="gaussian"', "roughness.coherence=0.3", 'hump.rails="right"'],
    ],
)
def test_rough_vector_field_kernel_matches_xla(extra):
    scenario = load_scenario(example=11, overrides=[*ROUGH, *extra])
    lanes = 40
    t, z, params = random_lanes(scenario, lanes, seed=2)
    sds = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape[:-1], x.dtype), (z, params))
    compiled = jax.jit(kernels.lane_kernel(vector_field, jax.ShapeDtypeStruct((), jnp.float64), *sds))
    got = np.asarray(compiled(t, z, params))
    want = np.asarray(jax.jit(engine._per_lane(engine._row_vector_field))(t, z, params))
    assert np.all(np.isfinite(want))
    scale = np.max(np.abs(want), axis=1, keepdims=True)
    assert np.all(np.abs(got - want) <= 1e-13 * scale), np.max(np.abs(got - want) / np.maximum(scale, 1e-300))
    # the roughness moves the lateral rates: the test sees it
    smooth = load_scenario(example=11, overrides=extra[2:])
    _, _, p0 = random_lanes(smooth, lanes, seed=2)
    assert not np.allclose(want, np.asarray(jax.jit(engine._per_lane(engine._row_vector_field))(t, z, p0)))


@pytest.mark.parametrize(
    "override, words",
    [
        ('roughness.rails="top"', "roughness.rails must be one of"),
        ("roughness.modes=0", "positive integer"),
        ("roughness.seed=-1", "non-negative integer"),
        ("roughness.rms_um=-1", "must be >= 0"),
        ("roughness.coherence=1.5", "[0, 1]"),
        (
            "roughness.wavelength_min=4.0",
            "roughness.wavelength_min (4 m) must be smaller than roughness.wavelength_max",
        ),
        ('roughness.psd="pink"', "roughness.psd must be one of"),
        ("taper.shape=1.5", "taper.shape must lie in [-1, 1]"),
        ("roughness.rms_um=2000", "roughness.rms_um must lie in [0, 1000]"),
        ("roughness.modes=5000", "roughness.modes must be an integer in [1, 1024]"),
        ("roughness.modes=8.0", None),  # an integral float is an integer (as solver.max_steps)
        ("roughness.corr_length=0", "must be > 0"),
    ],
)
def test_roughness_section_is_validated(override, words):
    """docs/model.md, Accepted ranges: every [roughness] key bounded, one line."""
    if words is None:
        assert load_scenario(example=4, overrides=[override]).config["roughness"]["modes"] == 8
        return
    with pytest.raises(ConfigError, match=None) as err:
        load_scenario(example=4, overrides=[override])
    assert words in str(err.value) and "\n" not in str(err.value)


def test_roughness_cross_bound_holds_for_the_scenario_and_each_draw():
    """The cross-key bound 6 rms < d0 (docs/model.md, Accepted ranges), for
    one scenario and launch by launch for --vary draws (naming the launch)."""
    with pytest.raises(ConfigError, match=r"roughness.rms \(0.0006 m\) must be below launcher.d0 / 6"):
        load_scenario(example=4, overrides=["launcher.d0=3e-3", "roughness.rms_um=600"])
    scenario = load_scenario(example=4, overrides=["launcher.d0=3e-3"])
    draws = {"roughness.rms": np.array([1e-4, 4.9e-4, 5.1e-4, 2e-4])}
    sampling.validate_inputs(scenario, {"roughness.rms": draws["roughness.rms"][:2]})
    with pytest.raises(ConfigError, match="launch 2 drew") as err:
        sampling.validate_inputs(scenario, draws)
    assert "\n" not in str(err.value)


def test_roughness_keys_can_be_varied_but_not_its_switches():
    d = sampling.parse_distribution("roughness.rms_um=uniform(0, 20)")
    assert d.name == "roughness.rms" and d.args == pytest.approx((0.0, 20e-6))
    for key in ("roughness.modes=fixed(3)", "roughness.seed=2", 'roughness.rails="both"'):
        with pytest.raises(ConfigError, match="not a real-valued key"):
            sampling.parse_distribution(key)
    scenario = load_scenario(example=4, overrides=ROUGH)
    spec = make_spec(scenario, 3, ["roughness.rms_um=uniform(0, 20)"])
    inputs = spec.inputs(np.arange(4))
    params, _ = sampling.apply_inputs(scenario.params, scenario.start, inputs)
    np.testing.assert_array_equal(np.asarray(params.roughness.rms), inputs["roughness.rms"])
    np.testing.assert_array_equal(np.asarray(params.roughness.coef), inputs["roughness.coef"])
    assert params.roughness.coef.shape == (4, 4, 16)


@pytest.mark.parametrize("coherence", [0.0, 0.6])
def test_plotted_rail_profiles_are_the_model_md_formula_of_the_launchs_draws(coherence):
    """What `simulate --plot` draws (io.figures.rail_profile_grid) is M8's
    profile of the drawn (jitter, coef) of (roughness.seed, roughness.launch),
    recomputed here with NumPy from docs/model.md's formulas, on top of the
    taper; and the same draws as an ensemble of that seed gives that launch."""
    from jaxrail.io.figures import rail_profile_grid

    over = [*ROUGH, "roughness.seed=5", "roughness.launch=3", f"roughness.coherence={coherence}", "taper.Delta_d=1e-4"]
    sc = load_scenario(example=4, overrides=over)
    r = sc.params.roughness
    jitter, coef = R.draw_modes(5, [3], 16)
    np.testing.assert_array_equal(np.asarray(r.jitter), jitter[0])
    np.testing.assert_array_equal(np.asarray(r.coef), coef[0])
    Y, g_R, g_L = rail_profile_grid(sc.params, n=801)
    # docs/model.md M8: log bins of [2 pi / lambda_max, 2 pi / lambda_min], exponential S(k)
    n, sigma, ell = 16, 20e-6, 0.1
    edges = np.geomspace(2 * np.pi / 3.0, 2 * np.pi / 0.02, n + 1)
    k = edges[:-1] + jitter[0] * np.diff(edges)
    w2 = np.diff(edges) / (1 + (k * ell) ** 2)
    w = np.sqrt(w2 / w2.sum())
    a1, b1, a2, b2 = coef[0]
    phase = np.outer(Y, k)
    h1 = sigma * (np.cos(phase) @ (w * a1) + np.sin(phase) @ (w * b1))
    h2 = sigma * (np.cos(phase) @ (w * a2) + np.sin(phase) @ (w * b2))
    alpha = (np.sqrt(1 + coherence) + np.sqrt(1 - coherence)) / 2
    beta = (np.sqrt(1 + coherence) - np.sqrt(1 - coherence)) / 2
    taper = 1e-4 * Y / 3.0
    np.testing.assert_allclose(g_R, taper + alpha * h1 + beta * h2, rtol=0, atol=1e-12)
    np.testing.assert_allclose(g_L, taper + alpha * h2 + beta * h1, rtol=0, atol=1e-12)
    assert 5e-6 < np.std(g_R - taper) < 60e-6  # a profile of 20 um RMS, not a flat line
