"""The ensemble engine (jaxrail.solve.engine) against diffrax and simulate (docs/model.md
M1-M9, M11).

The engine is diffrax's Tsit5 step and PID controller run lane by lane, so
with XLA's vector field (fused=False) each launch must take exactly the
steps of `vmap(diffrax.diffeqsolve)` with the engine's controller
(simulate's, with an error norm of fixed summation order): equal step
counts, the final state and exit time (the M6 muzzle root) equal up to the
round-off of vectorising over lanes. The default compiled kernels
(jaxrail._accel.kernels, tests/accel/test_kernels.py) round some sums differently, so
their launches part from those at round-off and are held to the solver-error
test below, as simulate is. Against simulate
itself (whose norm sums in XLA's order) the trajectories part at round-off
and must agree within solver error: the engine's error against a 100x
tighter solve is at most a few times simulate's. The running maxima are at
solver resolution (compared with a fine grid of the dense solution). No
per-launch number may depend on the lane count, the chunking of a study or
the number of devices, and a failing launch is flagged without touching the
others. Speed is measured in benchmarks/, never here.
"""

import json
import os
import subprocess
import sys
import textwrap

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxrail
from jaxrail.physics.constants import DEG
from jaxrail.physics.params import Start
from jaxrail.physics.state import index
from jaxrail.solve import engine
from jaxrail.solve.launch import simulate, solve_launch
from jaxrail.solve.results import AT_MUZZLE, LEAN_NOT_REACHED, ResultCode

N = 20
NAN_LAUNCH, UNCHARGED_LAUNCH = 4, 5
GOOD = (0, 1, 2, 3)
RTOL, ATOL = 1e-6, 1e-9
# final quantities and the scale each is compared on (a lateral position on
# that of max |x|)
FINALS = {
    "muzzle_velocity": "muzzle_velocity",
    "exit_time": "exit_time",
    "x_exit": "max_abs_x",
    "lean_mean": "max_abs_x",
    "theta_exit": "max_abs_theta",
    "wear_right": "wear_right",
    "wear_left": "wear_right",
}
MAXIMA = ("peak_current", "max_abs_x", "max_abs_theta")


def reference_batch():
    """No.04 physics (M10), N random starts of the paper's magnitudes; launch
    4 has a NaN contact stiffness, launch 5 uncharged capacitors (it never
    moves, so it cannot reach the muzzle)."""
    params = engine.broadcast_batch(jaxrail.example(4).params, N)
    rng = np.random.default_rng(7)
    starts = engine.broadcast_batch(Start(), N)
    starts = eqx.tree_at(
        lambda s: (s.x0, s.theta0),
        starts,
        (jnp.asarray(rng.normal(0.0, 0.1e-3, N)), jnp.asarray(rng.normal(0.0, 0.1 * DEG, N))),
    )
    params = eqx.tree_at(lambda p: p.contact.k_f, params, params.contact.k_f.at[NAN_LAUNCH].set(jnp.nan))
    params = eqx.tree_at(lambda p: p.circuit.U0, params, params.circuit.U0.at[UNCHARGED_LAUNCH].set(0.0))
    return params, starts


def take(tree, i):
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def as_numpy(result):
    return {
        f"{group}.{name}": np.asarray(getattr(getattr(result, group), name))
        for group in ("summary", "gouging")
        for name in getattr(result, group).__dataclass_fields__
    } | {"num_accepted": np.asarray(result.num_accepted), "num_rejected": np.asarray(result.num_rejected)}


@pytest.fixture(scope="module")
def batch():
    return reference_batch()


@pytest.fixture(scope="module")
def runs(batch):
    """The batch on 8 lanes (refilled 12 times), on 24 (all at once) and cut
    into two halves."""
    params, starts = batch
    out = {
        "lanes8": engine.run_batch(params, starts, lanes=8, devices=1),
        "lanes24": engine.run_batch(params, starts, lanes=24, devices=1),
        "xla": engine.run_batch(params, starts, lanes=8, devices=1, fused=False),
    }
    half = N // 2
    cuts = (slice(0, half), slice(half, N))
    halves = [engine.run_batch(take(params, sl), take(starts, sl), lanes=8, devices=1) for sl in cuts]
    out["chunks"] = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), *halves)
    return out


@pytest.fixture(scope="module")
def references(batch):
    """Each launch alone: simulate at the engine's tolerances and 100x tighter
    (summaries on a 20001-point grid of the dense solution); and
    vmap(diffeqsolve) with the engine's own controller."""
    params, starts = batch
    sim = jax.jit(lambda p, s: simulate(p, s, rtol=RTOL, atol=ATOL, n_save=20001).summary)
    tight = jax.jit(
        lambda p, s: simulate(p, s, rtol=RTOL / 100, atol=ATOL / 100, max_steps=200000, n_save=20001).summary
    )

    @jax.jit
    def same_controller(p, s):
        sol = solve_launch(
            p, s, saveat=diffrax.SaveAt(t1=True, dense=True), controller=engine._controller(RTOL, ATOL, p)
        )
        t1 = sol.ts[-1]
        k = p.circuit.n_modules
        zs = jax.vmap(sol.evaluate)(jnp.linspace(0.0, t1, 20001))
        maxima = {
            "peak_current": jnp.max(jnp.sum(zs[:, k : 2 * k], axis=1)),
            "max_abs_x": jnp.max(jnp.abs(zs[:, index(k, "x")])),
            "max_abs_theta": jnp.max(jnp.abs(zs[:, index(k, "theta")])),
        }
        return t1, sol.ys[-1], sol.stats["num_steps"], maxima

    out = {"sim": {}, "tight": {}, "diffrax": {}}
    good = jnp.asarray(GOOD)
    # vmap(diffeqsolve) of the good launches: batched, XLA compiles the vector
    # field as the engine's, so the round-off and hence every accept/reject
    # decision is the same (unbatched, a decision whose error ratio is within
    # round-off of 1 can flip and the step counts part by a few)
    batched = jax.jit(jax.vmap(same_controller))(take(params, good), take(starts, good))
    for j, i in enumerate(GOOD):
        out["diffrax"][i] = take(batched, j)
    for i in (*GOOD, NAN_LAUNCH):
        p, s = take(params, i), take(starts, i)
        out["sim"][i] = sim(p, s)
        if i in GOOD:
            out["tight"][i] = tight(p, s)
    return out


def scale_of(summary, name, i=None):
    pick = (lambda a: a) if i is None else (lambda a: a[i])
    if name in MAXIMA:
        return abs(float(pick(getattr(summary, name))))
    if name.startswith("wear"):
        return max(abs(float(pick(summary.wear_right))), abs(float(pick(summary.wear_left))))
    return abs(float(pick(getattr(summary, FINALS[name]))))


def test_every_launch_takes_vmapped_diffeqsolves_steps(runs, references):
    got = runs["xla"].summary
    k = jaxrail.example(4).params.circuit.n_modules
    for i in GOOD:
        t1, z1, num_steps, _ = references["diffrax"][i]
        assert int(got.num_steps[i]) == int(num_steps), i
        assert int(got.result[i]) == ResultCode.MUZZLE
        ref = {
            "muzzle_velocity": z1[index(k, "v_y")],
            "exit_time": t1,
            "x_exit": z1[index(k, "x")],
            "theta_exit": z1[index(k, "theta")],
            "wear_right": z1[index(k, "W_1")],
            "wear_left": z1[index(k, "W_2")],
            "lean_mean": z1[index(k, "lean")] / (0.2 * 3.0),
        }
        for name, value in ref.items():
            diff = abs(float(getattr(got, name)[i]) - float(value))
            # round-off of the same steps, vectorised differently: far below
            # the solver tolerance
            assert diff <= 1e-2 * RTOL * scale_of(got, name, i), (name, i, diff)


@pytest.mark.parametrize("run", ["lanes8", "xla"])
def test_matches_simulate_within_solver_error(runs, references, run):
    """The engine's error against a tight solve is of the size of simulate's
    own: per quantity (final values and running maxima), the largest over
    the launches within 10x. (A launch
    solved alone can take other steps at round-off, and the lateral motion
    amplifies the difference, so either error can be small by chance in one
    launch: the per-launch errors of both lie in the same range, 1e-9 to
    7e-8 m for x_exit.) An error below the per-step tolerance atol + rtol |q|
    is within solver error in any case."""
    got = runs[run].summary
    for i in GOOD:
        sim, tight = references["sim"][i], references["tight"][i]
        assert int(got.lean_side[i]) == int(sim.lean_side) == int(tight.lean_side)
    for name in (*FINALS, *MAXIMA):
        ours = max(abs(float(getattr(got, name)[i]) - float(getattr(references["tight"][i], name))) for i in GOOD)
        theirs = max(
            abs(float(getattr(references["sim"][i], name)) - float(getattr(references["tight"][i], name))) for i in GOOD
        )
        floor = ATOL + RTOL * max(scale_of(references["tight"][i], name) for i in GOOD)
        assert ours <= 10.0 * theirs + floor, (name, ours, theirs)


def test_maxima_at_solver_resolution(runs, references):
    """Peak current, max |x|, max |theta|: the extremum over each accepted step
    of the step's cubic Hermite interpolant agrees with the same solve's dense
    solution sampled 20001 times (about 0.2 us apart; steps are ~3 us). (The
    compiled kernels' run takes other steps: its maxima are held to the
    solver-error test above.)"""
    got = runs["xla"].summary
    for i in GOOD:
        maxima = references["diffrax"][i][3]
        for name in MAXIMA:
            ref = float(maxima[name])
            assert abs(float(getattr(got, name)[i]) - ref) <= 2e-5 * ref, (name, i)


def test_lanes_and_chunks_change_no_result(runs):
    base = as_numpy(runs["lanes8"])
    for other in ("lanes24", "chunks"):
        for key, value in as_numpy(runs[other]).items():
            np.testing.assert_array_equal(value, base[key], err_msg=f"{other}: {key}")


def test_failing_launches_flagged_others_complete(runs, references):
    res = runs["lanes8"].summary
    codes = np.asarray(res.result)
    assert codes[NAN_LAUNCH] == ResultCode.FAILED
    assert int(references["sim"][NAN_LAUNCH].result) == ResultCode.FAILED
    assert codes[UNCHARGED_LAUNCH] == ResultCode.NO_EXIT
    # what a launch short of the muzzle did not reach is NaN, never t_max or 0
    for i in (NAN_LAUNCH, UNCHARGED_LAUNCH):
        for name in AT_MUZZLE[:-1]:
            assert np.isnan(float(getattr(res, name)[i])), (i, name)
        assert int(res.lean_side[i]) == LEAN_NOT_REACHED
    assert float(res.peak_current[UNCHARGED_LAUNCH]) == 0.0 and int(res.num_steps[UNCHARGED_LAUNCH]) > 0
    others = np.delete(codes, [NAN_LAUNCH, UNCHARGED_LAUNCH])
    assert np.all(others == ResultCode.MUZZLE)
    # the NaN launch fails at once: its lane goes on to the next launch
    assert int(res.num_steps[NAN_LAUNCH]) <= 1


def test_kernels_only_on_the_cpu_backend(monkeypatch):
    """fused=None (the default) means the compiled lane kernels on JAX's CPU
    backend only: they are a CPU FFI call, and on a GPU the engine runs on
    XLA's evaluation (docs/performance.md)."""
    assert jax.default_backend() == "cpu" and engine.kernels_by_default()
    for backend in ("gpu", "cuda", "rocm", "tpu"):
        monkeypatch.setattr(jax, "default_backend", lambda b=backend: b)
        assert not engine.kernels_by_default(), backend


def test_default_evaluation_follows_the_backend(batch, runs, monkeypatch):
    """The default run is the kernels' run on CPU (the fixture's lanes8 run
    passes no `fused`) and XLA's run where the backend has no kernels."""
    params, starts = batch
    monkeypatch.setattr(engine, "kernels_by_default", lambda: False)
    elsewhere = engine.run_batch(params, starts, lanes=8, devices=1)
    for key, value in as_numpy(elsewhere).items():
        np.testing.assert_array_equal(value, as_numpy(runs["xla"])[key], err_msg=key)
    explicit = engine.run_batch(params, starts, lanes=8, devices=1, fused=True)
    for key, value in as_numpy(explicit).items():
        np.testing.assert_array_equal(value, as_numpy(runs["lanes8"])[key], err_msg=key)


def test_max_steps_flags_each_launch(batch):
    params, starts = batch
    res = engine.run_batch(params, starts, lanes=8, devices=1, max_steps=120).summary
    codes, steps = np.asarray(res.result), np.asarray(res.num_steps)
    others = [i for i in range(N) if i not in (NAN_LAUNCH, UNCHARGED_LAUNCH)]
    assert np.all(codes[others] == ResultCode.MAX_STEPS)
    assert np.all(steps[others] == 120)
    assert codes[NAN_LAUNCH] == ResultCode.FAILED
    assert codes[UNCHARGED_LAUNCH] in (ResultCode.NO_EXIT, ResultCode.MAX_STEPS)


def test_long_barrels_reach_the_muzzle(batch):
    """The engine locates the muzzle with simulate's root find (M6), on a
    tolerance relative to L_b: barrels from 0.5 to 30 m (12 m among them,
    issue 14) all reach it, at exit times that grow with the barrel, and
    agree with simulate within solver error."""
    params, starts = batch
    good = jnp.asarray([i for i in range(N) if i not in (NAN_LAUNCH, UNCHARGED_LAUNCH)])
    params, starts = take(params, good), take(starts, good)
    barrels = np.sort(np.concatenate([np.geomspace(0.5, 30.0, len(good) - 1), [12.0]]))
    params = eqx.tree_at(lambda p: p.launcher.L_b, params, jnp.asarray(barrels))
    res = engine.run_batch(params, starts, lanes=8, devices=1, t_max=0.02).summary
    np.testing.assert_array_equal(np.asarray(res.result), ResultCode.MUZZLE)
    assert np.all(np.diff(np.asarray(res.exit_time)) > 0)
    for i in (int(np.argmax(barrels == 12.0)), len(barrels) - 1):
        sim = simulate(take(params, i), take(starts, i), t_max=jnp.asarray(0.02), n_save=3).summary
        assert int(sim.result) == ResultCode.MUZZLE
        assert float(res.exit_time[i]) == pytest.approx(float(sim.exit_time), rel=1e-5)
        assert float(res.muzzle_velocity[i]) == pytest.approx(float(sim.muzzle_velocity), rel=1e-5)


def test_two_devices_change_no_result(runs, tmp_path):
    """The batch shared by two host devices (shard_map) gives the same bits."""
    out = tmp_path / "two.npz"
    script = textwrap.dedent(
        f"""
        import numpy as np, jax
        import jaxrail
        from jaxrail.solve import engine
        from tests.solve.test_engine import reference_batch, as_numpy
        assert len(jax.local_devices()) == 2
        res = engine.run_batch(*reference_batch(), lanes=8, devices=2)
        np.savez({str(out)!r}, **as_numpy(res))
        """
    )
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    proc = subprocess.run([sys.executable, "-c", script], cwd=root, env=env, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-2000:]
    two = np.load(out)
    for key, value in as_numpy(runs["lanes8"]).items():
        np.testing.assert_array_equal(two[key], value, err_msg=key)


@pytest.mark.parametrize(
    "coeffs",
    [
        (0.1, -0.4, 0.9, -0.7),  # two interior extrema
        (0.0, 1.0, 0.0, 0.0),  # monotone line
        (0.3, -1.0, 1.0, 0.0),  # parabola, minimum at s = 0.5
        (0.2, 0.0, 0.0, 0.0),  # constant
        (0.0, 0.0, 0.0, 1.0),  # inflection at the start
    ],
)
def test_hermite_extrema_exact_for_cubics(coeffs):
    """For a cubic, the Hermite interpolant of its end values and slopes is
    the cubic itself: the extrema must be exact (dense sampling to compare)."""
    c0, c1, c2, c3 = coeffs
    h = 2.5e-6
    q = lambda s: c0 + c1 * s + c2 * s**2 + c3 * s**3  # noqa: E731
    dq = lambda s: (c1 + 2 * c2 * s + 3 * c3 * s**2) / h  # noqa: E731
    hi, lo = engine._hermite_extrema(q(0.0), q(1.0), dq(0.0), dq(1.0), h)
    s = np.linspace(0.0, 1.0, 200001)
    assert float(hi) == pytest.approx(q(s).max(), abs=1e-12)
    assert float(lo) == pytest.approx(q(s).min(), abs=1e-12)


@pytest.mark.parametrize(
    "coeffs",
    [
        (0.0, 0.3, -0.9, 0.2, 0.5, -0.3),  # interior maximum, quintic terms
        (0.1, -0.4, 0.9, -0.7, 0.0, 0.0),  # a cubic: two interior extrema
        (0.0, 1.0, 0.0, 0.0, 0.0, 0.0),  # monotone line
    ],
)
def test_quintic_extrema_of_quintics(coeffs):
    """With the second derivatives at the ends (a position whose rate is a
    state: x and v_x, theta and omega), the extrema are those of the quintic
    Hermite interpolant, which is exact for a quintic (to the Newton steps'
    residual: 1e-10 of the scale here)."""
    h = 2.5e-6
    c = np.asarray(coeffs)
    q = np.polynomial.Polynomial(c)
    dq, ddq = q.deriv(), q.deriv(2)
    hi, lo = engine._hermite_extrema(q(0.0), q(1.0), dq(0.0) / h, dq(1.0) / h, h, ddq(0.0) / h**2, ddq(1.0) / h**2)
    s = np.linspace(0.0, 1.0, 200001)
    assert float(hi) == pytest.approx(q(s).max(), abs=1e-10)
    assert float(lo) == pytest.approx(q(s).min(), abs=1e-10)


def test_result_is_json_ready(runs):
    """Per-launch summaries convert as simulate's do (the CLI's --json)."""
    d = take(runs["lanes8"].summary, 0).to_dict()
    json.dumps(d)
    assert d["result"] == "muzzle" and d["lean_side"] in ("right", "left", "none")


def test_the_fused_tsit5_step_is_diffrax_tsit5_step():
    """engine._tsit5_step (the step the kernels compile) against
    diffrax.Tsit5().step from states along a No.04 launch: end state and
    error estimate to round-off of the numbers they are summed from, the
    FSAL rate and every stage increment to round-off amplified by the
    vector field, so the tableau and the increments k = f dt are diffrax's
    (a wrong coefficient is off by ~k: a 0.1% error in one of b_error fails
    it; the stage times matter only across a trigger, which these 0.2 us
    steps do not cross)."""
    ex = jaxrail.example(4)
    sol = simulate(ex.params, ex.start, n_save=21)
    term = diffrax.ODETerm(engine.vector_field)
    solver = diffrax.Tsit5()
    for i in range(2, 20, 3):  # from the break-away to near the muzzle
        t0 = float(sol.ts[i])
        z0 = jax.tree_util.tree_map(lambda x: x[i], sol.states).to_flat()  # noqa: B023
        f0 = engine.vector_field(t0, z0, ex.params)
        t1 = t0 + 2e-7
        z1, err, dense, (_, f1), _ = solver.step(term, t0, t1, z0, ex.params, (False, f0), False)
        z1_, err_, f1_, ks_ = engine._tsit5_step(jnp.array([t0]), jnp.array([t1]), z0, f0, ex.params)
        k, k_ = np.asarray(dense["k"]), np.asarray(jnp.stack(ks_))
        summed = np.abs(np.asarray(z0)) + np.abs(k).sum(axis=0)  # what z1 and err are sums of, per component
        np.testing.assert_array_less(np.abs(np.asarray(z1_) - np.asarray(z1)), 1e-13 * summed + 1e-300)
        np.testing.assert_array_less(np.abs(np.asarray(err_) - np.asarray(err)), 1e-13 * summed + 1e-300)
        rate = np.maximum(np.abs(np.asarray(f0)), np.abs(np.asarray(f1)))
        np.testing.assert_array_less(np.abs(np.asarray(f1_) - np.asarray(f1)), 1e-9 * rate + 1e-300)
        np.testing.assert_array_less(np.abs(k_ - k), np.broadcast_to(1e-9 * np.abs(k).max(axis=0) + 1e-300, k.shape))
