"""Declared input distributions and seeded sampling (jaxrail.studies.sampling)."""

import json
import math

import numpy as np
import pytest
import scipy.stats

from jaxrail.errors import ConfigError
from jaxrail.scenario.config import load_scenario
from jaxrail.studies.sampling import (
    apply_inputs,
    parse_distribution,
    resolve_distributions,
    sample_inputs,
    uniform_variates,
    validate_inputs,
)

DEG = math.pi / 180


def test_parse_converts_units_to_si():
    d = parse_distribution("start.theta0_deg=normal(0, 0.1)")
    assert (d.name, d.kind) == ("start.theta0", "normal")
    assert d.args == pytest.approx((0.0, 0.1 * DEG), rel=1e-15)
    d = parse_distribution("hump.A_h_mm=uniform(0,1)")
    assert d.args == pytest.approx((0.0, 1e-3), rel=1e-15)
    # lognormal: the median carries the unit, sigma (of ln) does not
    d = parse_distribution("armature.m=lognormal(0.06, 0.1)")
    assert d.args == (0.06, 0.1)
    d = parse_distribution("start.x0_um=lognormal(50, 0.5)")
    assert d.args == pytest.approx((50e-6, 0.5), rel=1e-15)
    assert parse_distribution("friction.lambda=0.02").kind == "fixed"
    assert parse_distribution("friction.lambda=fixed(0.02)").args == (0.02,)


@pytest.mark.parametrize(
    "text, words",
    [
        ("start.x0", "section.key=dist"),
        ("nonsense.x0=normal(0,1)", "unknown section"),
        ("start.y0=normal(0,1)", "start.y0"),
        ("start.x0_mm=gauss(0,1)", "unknown distribution 'gauss'"),
        ("start.x0_mm=normal(0)", "2 argument"),
        ("start.x0_mm=normal(0,a)", "std must be a number"),
        ("start.x0_mm=normal(0,-1)", "std must be >= 0"),
        ("start.x0_mm=uniform(2,1)", "high must be >= low"),
        ("armature.m=lognormal(-1,0.1)", "median must be > 0"),
        ("start.x0_mm=normal(0,inf)", "finite"),
        ("wear.enabled=fixed(1)", "static switch"),
        ("hump.rails=fixed(1)", "static switch"),
        ("circuit.t_trigger=normal(0,1)", "trigger"),
        ("solver.rtol=fixed(1e-6)", "unknown section"),
    ],
)
def test_parse_errors_name_the_problem(text, words):
    with pytest.raises(ConfigError, match=words):
        parse_distribution(text)


def test_default_starts_and_overrides():
    names = [d.name for d in resolve_distributions()]
    assert names == ["start.theta0", "start.x0"]
    (theta, x) = resolve_distributions()
    assert x.args == pytest.approx((0.0, 1e-4)) and theta.args == pytest.approx((0.0, 0.1 * DEG))
    d = {d.name: d for d in resolve_distributions(["start.x0_mm=fixed(0)", "hump.A_h_mm=uniform(0,1)"])}
    assert d["start.x0"].kind == "fixed" and d["hump.A_h"].kind == "uniform" and "start.theta0" in d
    assert resolve_distributions(default_starts=False) == ()
    with pytest.raises(ConfigError, match="given twice"):
        resolve_distributions(["start.x0_mm=fixed(0)", "start.x0_um=fixed(0)"])


def test_launch_inputs_depend_only_on_seed_and_index():
    dists = resolve_distributions(["hump.A_h_mm=uniform(0,1)"])
    whole = sample_inputs(dists, 7, np.arange(100))
    # any subset, in any order, in pieces
    idx = np.array([99, 3, 50, 3, 0])
    part = sample_inputs(dists, 7, idx)
    pieces = [sample_inputs(dists, 7, np.arange(a, a + 10)) for a in range(0, 100, 10)]
    for name in whole:
        np.testing.assert_array_equal(part[name], whole[name][idx])
        np.testing.assert_array_equal(np.concatenate([p[name] for p in pieces]), whole[name])
    # another seed gives other draws
    assert not np.any(sample_inputs(dists, 8, np.arange(100))["start.x0"] == whole["start.x0"])
    # adding a varied key leaves the draws of the others alone
    fewer = sample_inputs(resolve_distributions(), 7, np.arange(100))
    np.testing.assert_array_equal(fewer["start.x0"], whole["start.x0"])
    # streams are independent: x0 and theta0 are not the same variates
    assert abs(np.corrcoef(whole["start.x0"], whole["start.theta0"])[0, 1]) < 0.3


def test_uniform_variates_open_interval():
    u = uniform_variates(0, np.arange(20000), ["a"])[:, 0]
    assert np.all((u > 0) & (u < 1))
    assert scipy.stats.kstest(u, "uniform").pvalue > 1e-3


@pytest.mark.parametrize(
    "text, dist",
    [
        ("start.x0_mm=normal(0.2, 0.1)", scipy.stats.norm(0.2e-3, 0.1e-3)),
        ("friction.mu_d=uniform(0.04, 0.06)", scipy.stats.uniform(0.04, 0.02)),
        ("armature.m=lognormal(0.06, 0.2)", scipy.stats.lognorm(0.2, scale=0.06)),
    ],
)
def test_samples_follow_their_distribution(text, dist):
    d = parse_distribution(text)
    x = sample_inputs([d], 11, np.arange(5000))[d.name]
    assert scipy.stats.kstest(x, dist.cdf).pvalue > 1e-3
    assert np.mean(x) == pytest.approx(dist.mean(), rel=0.05, abs=5 * dist.std() / math.sqrt(x.size))


def test_fixed_is_constant():
    d = parse_distribution("start.omega0=fixed(3.5)")
    np.testing.assert_array_equal(sample_inputs([d], 1, np.arange(5))[d.name], np.full(5, 3.5))


def test_validation_rejects_non_physical_draws():
    sc = load_scenario(example=4)
    dists = resolve_distributions(["armature.m=normal(0.06, 0.03)"])
    with pytest.raises(ConfigError, match=r"launch \d+ drew armature\.m=-.*must be > 0"):
        validate_inputs(sc, sample_inputs(dists, 0, np.arange(1000)))
    # cross-key check (mu_d <= mu_s)
    dists = resolve_distributions(["friction.mu_d=uniform(0.1, 0.3)"])
    with pytest.raises(ConfigError, match="mu_d must not exceed"):
        validate_inputs(sc, sample_inputs(dists, 0, np.arange(200)))
    validate_inputs(sc, sample_inputs(resolve_distributions(), 0, np.arange(200)))


@pytest.mark.parametrize(
    "spec, words",
    [
        ("start.x0=normal(0,1e308)", "start.x0: launch .* drew a non-finite value"),
        ("start.x0_mm=uniform(-30,30)", r"launch \d+ drew .*start\.x0=.*outside the bore"),
        ("start.theta0_deg=normal(0,30)", r"start\.theta0 must lie in \[-0\.1, 0\.1\] rad"),
        ("armature.m=lognormal(1e300,1)", "armature.m must lie in"),
        ("start.v_x0=uniform(-500,500)", "drives a contact past the rail face"),
    ],
)
def test_draws_are_held_to_the_bounds_of_the_scenario_keys(spec, words):
    """Issue 14, item 4: a --vary draw meets the same bounds as --set (one
    mechanism), the cross-key ones launch by launch."""
    sc = load_scenario(example=4)
    dists = resolve_distributions([spec])
    with pytest.raises(ConfigError, match=words) as err:
        validate_inputs(sc, sample_inputs(dists, 0, np.arange(500)))
    assert "\n" not in str(err.value)


def test_apply_inputs_sets_the_varied_leaves():
    sc = load_scenario(example=8)
    inputs = {
        "start.x0": np.array([1e-4, -2e-4]),
        "hump.A_h": np.array([1e-3, 0.5e-3]),
        "circuit.U0": np.array([10e3, 11e3]),
    }
    params, start = apply_inputs(sc.params, sc.start, inputs)
    np.testing.assert_array_equal(start.x0, inputs["start.x0"])
    np.testing.assert_array_equal(start.theta0, np.full(2, sc.start.theta0))
    np.testing.assert_array_equal(params.hump.A_h, inputs["hump.A_h"])
    assert params.hump.rails == "both"
    assert params.circuit.U0.shape == (2, 12)
    np.testing.assert_array_equal(params.circuit.U0[:, 5], inputs["circuit.U0"])
    np.testing.assert_array_equal(params.launcher.L_b, np.full(2, 3.0))


def test_integer_keys_can_be_swept(monkeypatch):
    """Issue 14, item 17: `--sweep solver.max_steps=100,200` sweeps integers
    (parsed as TOML parses them), each point's scenario holds the integer,
    and the file records [100, 200]."""
    import xarray as xr

    from jaxrail.studies import ensemble
    from jaxrail.studies.parameter_sweep import parse_sweep, sweep

    key, values = parse_sweep("solver.max_steps=100,200")
    assert key == "solver.max_steps" and values == [100, 200] and all(type(v) is int for v in values)
    assert parse_sweep("friction.mu_d=0.04,6e-2")[1] == [0.04, 0.06]
    seen = []

    def fake_run_ensemble(scenario, n, seed, vary, **kw):
        seen.append(scenario.config["solver"]["max_steps"])
        ds = xr.Dataset({"result": ("launch", np.zeros(n, np.int8))})
        ds.attrs.update(config_hash=str(len(seen)), config_json=json.dumps(scenario.config))
        return ensemble.Ensemble(ds, n, 0.0, None)

    monkeypatch.setattr(ensemble, "run_ensemble", fake_run_ensemble)
    out = sweep(load_scenario(example=4), key, values, 2, progress=False)
    assert seen == [100, 200] and all(type(v) is int for v in seen)
    assert json.loads(out.dataset.attrs["sweep_values_json"]) == [100, 200]
    assert out.dataset["sweep_value"].dtype == np.int64  # --json's sweep_values: [100, 200]
    # an integral float is that integer; a fraction is not
    assert load_scenario(overrides=[{"solver": {"max_steps": 100.0}}]).config["solver"]["max_steps"] == 100
    with pytest.raises(ConfigError, match="positive integer"):
        load_scenario(overrides=["solver.max_steps=100.5"])
