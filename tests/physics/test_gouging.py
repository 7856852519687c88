"""Gouging onset (docs/model.md M11): the criterion on hand-made cases, the closing
speed of the running monitor, and the monitor inside the ensemble engine
against a dense reference built from the dense solution of the same solve.
"""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxrail
from jaxrail.physics import gouging
from jaxrail.physics.dynamics import vector_field
from jaxrail.physics.geometry import effective_impedance
from jaxrail.physics.params import Params, Start
from jaxrail.physics.state import index, initial_state
from jaxrail.solve import engine
from jaxrail.solve.launch import solve_launch

P = Params()  # M9: v_cr ~ 1.47 km/s, A_f = 10 mm x 23 mm, k_f = 2e8 N/m
AREA = float(P.armature.a * P.armature.c)
K = P.circuit.n_modules


def crit(v_y, gaps, v_close=(0.0, 0.0), thresholds=gouging.Thresholds()):
    return gouging.criterion(jnp.asarray(v_y), jnp.asarray(gaps), jnp.asarray(v_close), P, thresholds)


def test_impedance_of_aluminium_on_copper():
    """M11's Z of the pair from handbook densities and sound speeds, and the
    limits of the series formula: equal partners halve Z, a rigid partner
    leaves the softer one's."""
    z_al, z_cu = 2700.0 * 6420.0, 8900.0 * 4760.0  # rho c_L [Pa s/m]
    assert gouging.Z_AL_CU == pytest.approx(z_al * z_cu / (z_al + z_cu), rel=1e-12)
    assert 1.1e7 < gouging.Z_AL_CU < 1.3e7  # docs/model.md M11: about 1.2e7 Pa s/m
    assert effective_impedance(3.0e7, 3.0e7) == pytest.approx(1.5e7, rel=1e-15)
    assert effective_impedance(1.7e7, 1e30) == pytest.approx(1.7e7, rel=1e-12)
    assert float(gouging.Thresholds().onset_speed(P)) == pytest.approx(float(P.rail.v_cr))


def test_one_sided_contact_above_v_g_triggers():
    gap = 0.2e-3  # N/A_f = 2e8 * 2e-4 / 2.3e-4 = 174 MPa
    holds, side, p_impact, p_contact = crit(1600.0, (gap, -0.05e-3))
    assert bool(holds) and int(side) == 1
    assert float(p_contact) == pytest.approx(2e8 * gap / AREA)
    assert float(p_impact) == 0.0


def test_below_v_g_does_not_trigger():
    holds, side, *_ = crit(1400.0, (0.2e-3, -0.05e-3))
    assert not bool(holds) and int(side) == 1
    # an explicit onset speed below the launch speed does
    holds, *_ = crit(1400.0, (0.2e-3, -0.05e-3), thresholds=gouging.Thresholds(v_g=1000.0))
    assert bool(holds)


def test_both_or_neither_front_contact_does_not_trigger():
    for gaps in ((0.2e-3, 0.1e-3), (-0.1e-3, -0.2e-3)):
        holds, side, p_impact, p_contact = crit(1600.0, gaps, (50.0, 50.0))
        assert not bool(holds) and int(side) == 0 and float(p_impact) == 0.0 and float(p_contact) == 0.0


def test_mirrored_contact_gives_the_mirrored_side():
    right = crit(1600.0, (0.2e-3, -0.05e-3), (3.0, 7.0))
    left = crit(1600.0, (-0.05e-3, 0.2e-3), (7.0, 3.0))
    assert int(right[1]) == 1 and int(left[1]) == -1
    for a, b in zip(right[2:], left[2:]):
        assert float(a) == float(b)


def test_impact_pressure_alone_triggers():
    """A light contact (N/A_f ~ 9 MPa) struck at 10 m/s: Z v_n ~ 123 MPa."""
    holds, side, p_impact, p_contact = crit(1600.0, (1e-5, -1e-5), (10.0, 0.0))
    assert float(p_contact) < 70e6 < float(p_impact) == pytest.approx(gouging.Z_AL_CU * 10.0)
    assert bool(holds) and int(side) == 1
    holds, *_ = crit(1600.0, (1e-5, -1e-5), (1.0, 0.0))
    assert not bool(holds)


def lateral_point(x, v_x, y=2.0, v_y=1600.0):
    """A state with lateral offset x [m] and speed v_x [m/s] (theta = 0, no
    wear, no taper or hump): front gaps (x, -x), their rates (v_x, -v_x)."""
    z = initial_state(P, Start())
    z = z.at[index(K, "x")].set(x).at[index(K, "y")].set(y).at[index(K, "v_y")].set(v_y)
    dz = jnp.zeros_like(z).at[index(K, "x")].set(v_x).at[index(K, "y")].set(v_y)
    return z, dz


def test_closing_speed_interpolated_to_the_closing():
    """The right front gap goes from -1 um to +1 um while its rate goes from 2
    to 4 m/s: it closed half-way, at 3 m/s; the left contact opened."""
    thr = gouging.Thresholds(p_impact=30e6)
    z0, dz0 = lateral_point(-1e-6, 2.0)
    m = gouging.monitor_init(0.0, z0, dz0, P, thr)
    z1, dz1 = lateral_point(1e-6, 4.0)
    m = gouging.monitor_update(m, 1e-6, z1, dz1, P, thr)
    assert float(m.v_close[0]) == pytest.approx(3.0, rel=1e-12)
    assert float(m.v_close[1]) == 0.0  # the left one never closed
    on = gouging.onset(m)
    assert bool(on.onset) and int(on.side) == 1 and float(on.time) == 1e-6
    assert float(on.closing_speed) == pytest.approx(3.0)
    assert float(on.impact_pressure) == pytest.approx(3.0 * gouging.Z_AL_CU)
    assert float(on.position) == 2.0
    # with the default thresholds (70 MPa) a 37 MPa impact is no onset
    default = gouging.Thresholds()
    m = gouging.monitor_update(gouging.monitor_init(0.0, z0, dz0, P, default), 1e-6, z1, dz1, P, default)
    assert not bool(m.onset) and float(m.max_impact_pressure) == pytest.approx(3.0 * gouging.Z_AL_CU)


def mirrored_pair():
    """No.08 (a hump on both rails at the critical-velocity position) from its
    start and from the mirrored start, with M9's k_r = 1e6: with it this start
    gouges (with the default 2e6 it is one of No.08's ~80% that do not), and
    these tests are about the monitor, which needs an onset to look at."""
    sc = jaxrail.load_scenario(example=8, overrides=["contact.k_r=1e6"])
    params = engine.broadcast_batch(sc.params, 2)
    s = sc.start
    starts = engine.broadcast_batch(Start(), 2)
    starts = eqx.tree_at(
        lambda t: (t.x0, t.theta0), starts, (jnp.stack([s.x0, -s.x0]), jnp.stack([s.theta0, -s.theta0]))
    )
    return sc.params, params, starts


@pytest.fixture(scope="module")
def hump_runs():
    """The mirrored pair with the compiled kernels (the default) and with
    XLA's evaluation, which takes exactly diffeqsolve's steps."""
    p, params, starts = mirrored_pair()
    return p, starts, engine.run_batch(params, starts, lanes=2), engine.run_batch(params, starts, lanes=2, fused=False)


def test_mirrored_launch_gives_the_mirrored_onset(hump_runs):
    _, _, res, _ = hump_runs
    g = res.gouging
    assert bool(g.onset[0]) and bool(g.onset[1])
    assert int(g.side[0]) == -int(g.side[1]) != 0
    for name in ("time", "position", "impact_pressure", "contact_pressure", "closing_speed", "y_at_v_g"):
        a, b = np.asarray(getattr(g, name))
        assert a == pytest.approx(b, rel=1e-9), name
    assert int(res.summary.lean_side[0]) == -int(res.summary.lean_side[1])


def dense_reference_onset(p, start, thresholds):
    """The M11 onset on a 0.01 us grid of the dense solution of diffeqsolve
    with the engine's step-size controller, and that solve's accepted step
    times: the last grid time before the onset (the onset lies in the grid
    interval after it: a step that ends just past a contact's closing, as
    `ContactSteps` makes them, can end inside that interval), its side, the
    step times."""

    def solve(p, s):  # the engine's own controller: the same steps as the engine
        return solve_launch(
            p, s, saveat=diffrax.SaveAt(steps=True, dense=True), controller=engine._controller(1e-6, 1e-9, p)
        )

    sol = jax.jit(solve)(p, start)
    ts = np.asarray(sol.ts)
    ts = ts[np.isfinite(ts)]
    ys = np.asarray(sol.ys)[: len(ts)]
    v_g = float(thresholds.onset_speed(p))
    t_fast = ts[np.argmax(ys[:, index(K, "v_y")] >= v_g)]
    grid = np.arange(t_fast - 50e-6, ts[-1], 1e-8)
    zs = jax.jit(jax.vmap(sol.evaluate))(jnp.asarray(grid))
    dzs = jax.jit(jax.vmap(lambda t, z: vector_field(t, z, p)))(jnp.asarray(grid), zs)
    gaps, rates = jax.jit(jax.vmap(lambda z, dz: gouging.gaps_and_rates(z, dz, p)))(zs, dzs)
    gaps, rates = np.asarray(gaps), np.asarray(rates)
    # closing speed of each side's latest closing before each grid point
    v_close = np.zeros_like(gaps)
    for s in range(2):
        g, r = gaps[:, s], rates[:, s]
        closing = np.nonzero((g[:-1] <= 0.0) & (g[1:] > 0.0))[0]
        w = -g[closing] / (g[closing + 1] - g[closing])
        speed = r[closing] + w * (r[closing + 1] - r[closing])
        latest = np.full(len(g), -1)
        latest[closing + 1] = np.arange(len(closing))
        latest = np.maximum.accumulate(latest)
        v_close[:, s] = np.where(latest >= 0, speed[np.maximum(latest, 0)], 0.0)
    holds, side, _, _ = jax.vmap(lambda v, g, c: gouging.criterion(v, g, c, p, thresholds))(
        zs[:, index(K, "v_y")], jnp.asarray(gaps), jnp.asarray(v_close)
    )
    first = int(np.argmax(np.asarray(holds)))
    assert bool(holds[first]) and first > 0, "no onset on the dense grid"
    return grid[first - 1], int(side[first]), ts


def test_onset_at_solver_resolution(hump_runs):
    """The engine's onset is the first or second accepted step after the last
    time before the onset on a 0.01 us grid of the dense solution (steps are ~1.5 us there), on the
    same side; the launch itself took exactly the reference solve's steps.
    With the compiled kernels the steps part at round-off: the onset is on
    the same side within the same two steps' time."""
    p, starts, res, xla = hump_runs
    start = jax.tree_util.tree_map(lambda x: x[0], starts)
    thresholds = gouging.Thresholds()
    t_before, side_dense, ts = dense_reference_onset(p, start, thresholds)
    after = ts[ts > t_before]
    t_engine = float(xla.gouging.time[0])
    assert int(xla.gouging.side[0]) == side_dense
    assert t_engine in (after[0], after[1])
    assert int(xla.num_accepted[0]) == len(ts)
    assert int(res.gouging.side[0]) == side_dense
    assert after[0] - (after[1] - after[0]) <= float(res.gouging.time[0]) <= after[1] + (after[1] - after[0])
