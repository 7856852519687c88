"""The ensemble engine (jaxrail.engine) against simulate (MODEL.md M1-M9, M11).

The engine runs diffrax's own solver step and step-size controller, so every
launch must take exactly `simulate`'s steps: the step counts must be equal
and the final state and exit time (the M6 muzzle root) equal to round-off. Its running
maxima are at solver resolution and are compared with a fine grid of
simulate's dense solution. No per-launch number may depend on the lane
count, the chunking of a study or the number of devices, and a failing
launch is flagged without touching the others. Speed is measured in
benchmarks/, never here.
"""

import json
import os
import subprocess
import sys
import textwrap

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxrail
from jaxrail import engine
from jaxrail.params import DEG, Start
from jaxrail.simulate import ResultCode, simulate

N = 6
NAN_LAUNCH, UNCHARGED_LAUNCH = 4, 5
EXACT = ("num_steps", "result", "lean_side")
# The same steps give the same numbers. Both programs batch the launches the
# same way, and they agree to the last bit today; the test allows round-off
# (1e-12 of each quantity's own scale, a lateral position on that of max |x|,
# far below solver error), since XLA is free to vectorise a sum differently.
ROUNDOFF = {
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
    """No.04 physics (M10), random starts of the paper's magnitudes; launch 4
    has a NaN contact stiffness, launch 5 uncharged capacitors (it never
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
    params, starts = batch
    out = {
        "lanes2": engine.run_batch(params, starts, lanes=2),
        "lanes6": engine.run_batch(params, starts, lanes=N),
    }
    halves = [engine.run_batch(take(params, sl), take(starts, sl), lanes=2) for sl in (slice(0, 3), slice(3, N))]
    out["chunks"] = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), *halves)
    return out


@pytest.fixture(scope="module")
def references(batch):
    """vmap(simulate) of the batch (the naive ensemble: every launch in
    lockstep), summaries on a 20001-point grid."""
    params, starts = batch
    summary = jax.vmap(lambda p, s: simulate(p, s, n_save=20001).summary)(params, starts)
    return [take(summary, i) for i in range(N)]


def test_every_launch_takes_simulates_steps(runs, references):
    got = runs["lanes2"].summary
    for i in range(N):
        if i == NAN_LAUNCH:
            continue
        for name in EXACT:
            np.testing.assert_array_equal(getattr(got, name)[i], getattr(references[i], name), err_msg=f"{name}[{i}]")
        ref = references[i]
        wear_scale = max(float(ref.wear_right), float(ref.wear_left))
        for name, scale_of in ROUNDOFF.items():
            scale = wear_scale if name.startswith("wear") else abs(float(getattr(ref, scale_of)))
            diff = abs(float(getattr(got, name)[i]) - float(getattr(ref, name)))
            assert diff <= 1e-12 * scale, (name, i, diff, scale)


def test_maxima_at_solver_resolution(runs, references):
    """Peak current, max |x|, max |theta|: the extremum over each accepted step
    of the step's cubic Hermite interpolant agrees with simulate's dense
    solution sampled 20001 times (about 0.2 us apart, steps are ~3 us)."""
    got = runs["lanes2"].summary
    for i in range(4):
        for name in MAXIMA:
            ref = float(getattr(references[i], name))
            assert abs(float(getattr(got, name)[i]) - ref) <= 2e-5 * ref, (name, i)


def test_lanes_and_chunks_change_no_result(runs):
    base = as_numpy(runs["lanes2"])
    for other in ("lanes6", "chunks"):
        for key, value in as_numpy(runs[other]).items():
            np.testing.assert_array_equal(value, base[key], err_msg=f"{other}: {key}")


def test_failing_launches_flagged_others_complete(runs, references):
    res = runs["lanes2"].summary
    codes = np.asarray(res.result)
    assert codes[NAN_LAUNCH] == ResultCode.FAILED
    assert int(references[NAN_LAUNCH].result) == ResultCode.FAILED
    assert codes[UNCHARGED_LAUNCH] == ResultCode.NO_EXIT
    assert float(res.exit_time[UNCHARGED_LAUNCH]) == pytest.approx(10e-3, rel=1e-12)
    assert np.all(codes[:4] == ResultCode.MUZZLE)
    # the NaN launch fails at once: its lane goes on to the next launch
    assert int(res.num_steps[NAN_LAUNCH]) <= 1


def test_max_steps_flags_each_launch(batch):
    params, starts = batch
    res = engine.run_batch(params, starts, lanes=2, max_steps=120).summary
    codes, steps = np.asarray(res.result), np.asarray(res.num_steps)
    assert np.all(codes[:4] == ResultCode.MAX_STEPS)
    assert np.all(steps[:4] == 120)
    assert codes[NAN_LAUNCH] == ResultCode.FAILED
    assert codes[UNCHARGED_LAUNCH] in (ResultCode.NO_EXIT, ResultCode.MAX_STEPS)


def test_two_devices_change_no_result(runs, tmp_path):
    """The batch shared by two host devices (shard_map) gives the same bits."""
    out = tmp_path / "two.npz"
    script = textwrap.dedent(
        f"""
        import numpy as np, jax
        import jaxrail
        from jaxrail import engine
        from tests.test_engine import reference_batch, as_numpy
        assert len(jax.local_devices()) == 2
        res = engine.run_batch(*reference_batch(), lanes=2, devices=2)
        np.savez({str(out)!r}, **as_numpy(res))
        """
    )
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    proc = subprocess.run([sys.executable, "-c", script], cwd=root, env=env, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-2000:]
    two = np.load(out)
    for key, value in as_numpy(runs["lanes2"]).items():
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


def test_result_is_json_ready(runs):
    """Per-launch summaries convert as simulate's do (the CLI's --json)."""
    d = take(runs["lanes2"].summary, 0).to_dict()
    json.dumps(d)
    assert d["result"] == "muzzle" and d["lean_side"] in ("right", "left", "none")
