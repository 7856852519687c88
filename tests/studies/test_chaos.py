"""Chaos measures (jaxrail.studies.chaos): FTLE of linear systems with known
exponents, forward-mode tangents through the solver against twin
trajectories, and the basin map of the leaning side."""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrail.physics.dynamics import vector_field
from jaxrail.physics.params import Start
from jaxrail.physics.state import index, initial_state
from jaxrail.scenario.config import load_scenario
from jaxrail.studies.basin import basin_map, plot_basin
from jaxrail.studies.chaos import (
    ftle_from_transition,
    lateral_ftle,
    lateral_scales,
    tangent_ftle,
    time_grid,
    twin_growth,
)


def _linear(A):
    A = jnp.asarray(A, dtype=jnp.float64)
    return lambda t, z, args: A @ z


def test_linear_spiral_has_its_growth_rate_as_exponent():
    """dz/dt = [[a, -w], [w, a]] z: Phi = e^{at} R(wt), sigma_max = e^{at}
    at every t, so the FTLE is a exactly."""
    a, w = 0.7, 5.0
    ts = np.linspace(0.1, 3.0, 12)
    lam, phi = tangent_ftle(_linear([[a, -w], [w, a]]), jnp.array([1.0, 0.3]), None, ts)
    np.testing.assert_allclose(lam, a, rtol=1e-7)
    expected = np.exp(a * ts)[:, None, None] * np.array(
        [[np.cos(w * ts), -np.sin(w * ts)], [np.sin(w * ts), np.cos(w * ts)]]
    ).transpose(2, 0, 1)
    np.testing.assert_allclose(phi, expected, rtol=1e-7, atol=1e-9)


def test_non_normal_system_converges_to_the_largest_eigenvalue():
    """Upper-triangular A with eigenvalues 0.5, -1: the FTLE is not 0.5 at
    short times (transient growth of a non-normal matrix) but tends to it as
    ln(sigma_max)/t = 0.5 + O(1/t), known in closed form from expm."""
    import scipy.linalg

    A = np.array([[0.5, 4.0], [0.0, -1.0]])
    ts = np.array([0.2, 1.0, 5.0, 20.0])
    lam, _ = tangent_ftle(_linear(A), jnp.array([0.0, 1.0]), None, ts)
    exact = [np.log(np.linalg.svd(scipy.linalg.expm(A * t), compute_uv=False)[0]) / t for t in ts]
    np.testing.assert_allclose(lam, exact, rtol=1e-6)
    assert abs(lam[-1] - 0.5) < 0.1 < abs(lam[0] - 0.5)


def test_scales_change_the_norm_not_the_asymptotic_rate():
    phi = np.array([np.diag([np.exp(2.0 * t), np.exp(-t)]) for t in (1.0, 2.0)])
    lam = ftle_from_transition(phi, [1.0, 2.0], scales=[3.0, 1e-3])
    np.testing.assert_allclose(lam, 2.0, rtol=1e-12)


RTOL_TIGHT = 3e-10


@pytest.fixture(scope="module")
def short_no04():
    sc = load_scenario(example=4, overrides=["launcher.L_b=0.5"])
    ts = time_grid(sc.params, sc.start, 12, rtol=RTOL_TIGHT, atol=RTOL_TIGHT * 1e-3)
    return sc, ts, lateral_ftle(sc.params, sc.start, ts, rtol=RTOL_TIGHT, atol=RTOL_TIGHT * 1e-3)


def test_jvp_tangent_is_the_derivative_of_the_computed_trajectory():
    """On a fixed step grid the solver is a smooth map of the start between
    the rare starts where a stage crosses a contact's kink, and central
    differences of twin trajectories converge to the forward-mode tangent as
    h -> 0."""
    sc = load_scenario(example=4, overrides=["launcher.L_b=0.5"])
    p = sc.params
    k = p.circuit.n_modules
    idx = jnp.array([index(k, n) for n in ("x", "v_x", "theta", "omega")])
    ts = jnp.linspace(0.1e-3, 0.8e-3, 8)
    steps = diffrax.StepTo(ts=jnp.linspace(0.0, 0.8e-3, 40001))

    def flow(x0):
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(vector_field),
            diffrax.Tsit5(),
            0.0,
            0.8e-3,
            None,
            initial_state(p, Start(x0=x0, theta0=sc.start.theta0)),
            args=p,
            stepsize_controller=steps,
            saveat=diffrax.SaveAt(ts=ts),
            adjoint=diffrax.ForwardMode(),
            max_steps=50000,
        )
        return sol.ys[:, idx]

    x0 = sc.start.x0
    _, tangent = jax.jit(lambda x: jax.jvp(flow, (x,), (jnp.ones_like(x),)))(x0)
    f = jax.jit(flow)
    s = lateral_scales(p)
    errors = []
    for h in (1e-7, 1e-10):
        fd = (f(x0 + h) - f(x0 - h)) / (2 * h)
        errors.append(np.max(np.linalg.norm(s * (fd - tangent), axis=1) / np.linalg.norm(s * tangent, axis=1)))
    assert errors[1] < 1e-6 < errors[0]


def _tangent_error(sc, ts, r, direction, rtol, h=1e-7):
    """Largest |S (twin difference - Phi dl0)| / (sigma_max |S dl0|) over ts:
    the tangent's error against twin trajectories h apart, relative to the
    largest growth (a directional growth can pass near zero)."""
    from jaxrail.studies.chaos import _lateral_solution, _start_vector

    flow = jax.jit(lambda l0: _lateral_solution(sc.params, sc.start, jnp.asarray(ts), rtol, rtol * 1e-3, 200_000)(l0))
    v = np.asarray(direction, dtype=float)
    dl = 0.5 * h * v / np.linalg.norm(r.scales * v)
    l0 = np.asarray(_start_vector(sc.start))
    diff = np.asarray(flow(jnp.asarray(l0 + dl))) - np.asarray(flow(jnp.asarray(l0 - dl)))
    sigma = np.exp(r.ftle * ts)
    return np.max(np.linalg.norm(r.scales * (diff - r.phi @ (2 * dl)), axis=1) / (sigma * h))


def test_lateral_tangents_converge_to_twin_trajectories(short_no04):
    """The jvp tangent is the derivative of the computed trajectory, which
    steps across the contacts' kinks (k_f = 2e8 N/m) only to the solver's
    accuracy; twin trajectories 1e-7 m apart follow the true flow. So the two
    differ by a discretisation error that shrinks with the tolerance: 5-10%
    of the largest growth at rtol 1e-7, under 1% at 3e-10 (the difference
    hardly depends on h here: it is not the finite difference's)."""
    sc, ts, tight = short_no04
    loose = lateral_ftle(sc.params, sc.start, ts, rtol=1e-7, atol=1e-10)
    for direction in (np.array([1.0, 0, 0, 0]), tight.direction / tight.scales):
        e_loose = _tangent_error(sc, ts, loose, direction, 1e-7)
        e_tight = _tangent_error(sc, ts, tight, direction, RTOL_TIGHT)
        assert e_tight < 0.01 and e_tight < 0.5 * e_loose
    # and the growth along a direction, from twin_growth, matches it
    v = np.array([0, 0, 1.0, 0])
    twin = twin_growth(sc.params, sc.start, ts, v, 1e-7, rtol=RTOL_TIGHT, atol=RTOL_TIGHT * 1e-3)
    assert np.max(np.abs(twin - tight.growth(v)) / np.exp(tight.ftle * ts)) < 0.01


def test_ftle_is_the_largest_growth(short_no04):
    sc, ts, r = short_no04
    sigma = np.exp(r.ftle * ts)
    rng = np.random.default_rng(0)
    for v in rng.normal(size=(20, 4)):
        assert np.all(r.growth(v / r.scales) <= sigma * (1 + 1e-12))
    np.testing.assert_allclose(r.growth(r.direction / r.scales)[-1], sigma[-1], rtol=1e-10)
    assert np.all(np.isfinite(r.ftle)) and r.lateral.shape == (len(ts), 4)


def test_grid_must_lie_inside_the_launch(short_no04):
    sc, ts, _ = short_no04
    with pytest.raises(ValueError, match="before the last time"):
        lateral_ftle(sc.params, sc.start, np.array([ts[0], 2 * ts[-1]]), rtol=1e-8, atol=1e-11)


def test_basin_map_is_mirror_symmetric(tmp_path):
    """Mirrored starts give mirrored motion (M10 behaviour 2): the leaning
    side at (-x0, -theta0) is the opposite of that at (x0, theta0). Both
    sides occur on this grid (a map of "none" everywhere is mirror symmetric
    too), each the sign of its lean (M11)."""
    sc = load_scenario(example=4, overrides=["launcher.L_b=0.5"])
    x0 = np.array([-0.1e-3, -0.03e-3, 0.03e-3, 0.1e-3])
    theta0 = np.radians([-0.1, 0.1])
    ds = basin_map(sc, x0, theta0, lanes=4, devices=1, progress=False)
    side = ds["lean_side"].values
    assert side.shape == (2, 4) and np.all(ds["result"].values == 0)
    lean = ds["lean_mean"].values
    assert np.all(np.abs(lean) > 1e-6)  # measured: 14 to 52 um
    np.testing.assert_array_equal(side, np.sign(lean))
    assert set(np.unique(side)) == {-1, 1}
    np.testing.assert_array_equal(side, -side[::-1, ::-1])
    np.testing.assert_allclose(ds["lean_mean"].values, -ds["lean_mean"].values[::-1, ::-1], rtol=1e-6, atol=1e-12)
    png = plot_basin(ds, tmp_path / "basin.png")
    assert png.stat().st_size > 1000
    from jaxrail.studies.dataset import cf_problems

    assert cf_problems(ds) == []  # the basin file's units and flags too (issue 14)
