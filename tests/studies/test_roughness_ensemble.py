"""Ensembles on rough rails (docs/model.md M8): each launch's profile drawn from
(seed, launch), written to the file, the same whatever the chunking, and a
launch replayed from (roughness.seed, roughness.launch) alone; `--vary` on a
roughness key; the taper's shape parameter (M8) at its default is M8's
straight taper bit for bit.

Tiny ensembles of No.04 physics on a 0.5 m barrel with 4 engine lanes."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrail.physics import rails
from jaxrail.physics.params import Launcher, Taper
from jaxrail.scenario.config import load_scenario
from jaxrail.studies.dataset import load_ensemble
from jaxrail.studies.ensemble import run_ensemble

ROUGH = ["launcher.L_b=0.5", 'roughness.rails="both"', "roughness.rms_um=20", "roughness.modes=8"]
OPTS = dict(lanes=4, devices=1, progress=False, chunk=4)  # every engine call of one shape: one compile


@pytest.fixture(scope="module")
def scenario():
    return load_scenario(example=4, overrides=ROUGH)


@pytest.fixture(scope="module")
def reference(scenario, tmp_path_factory):
    out = tmp_path_factory.mktemp("rough") / "rough.nc"
    run_ensemble(scenario, 8, seed=4, out=out, **OPTS)
    return load_ensemble(out)


def test_file_holds_each_launchs_draws_and_chunks_change_nothing(reference, scenario):
    ds = reference
    assert ds["in_roughness_coef"].dims == ("launch", "roughness_coef", "roughness_mode")
    assert ds["in_roughness_jitter"].shape == (8, 8)
    coef = ds["in_roughness_coef"].values
    assert len({c.tobytes() for c in coef}) == 8  # a profile of its own per launch
    from jaxrail.studies.dataset import cf_problems

    assert cf_problems(ds) == []  # the draws carry units like every variable (issue 14's metadata)
    assert ds["in_roughness_coef"].attrs["units"] == "1" and "M8" in ds["in_roughness_coef"].attrs["long_name"]
    other = run_ensemble(scenario, 8, seed=4, **{**OPTS, "chunk": 3}).dataset
    for k in ds.data_vars:
        np.testing.assert_array_equal(other[k].values, ds[k].values, err_msg=k)


def test_a_launch_is_replayed_from_its_seed_and_index(reference, scenario):
    """Launch j, rerun alone as launch `roughness.launch` = j of seed 4
    (every launch of the one-launch ensemble gets that profile), with its
    start fixed: the same numbers bit for bit."""
    ds = reference
    j = 5
    replay = scenario.with_overrides({"roughness": {"per_launch": False, "seed": 4, "launch": j}})
    vary = [f"start.x0={float(ds['in_start_x0'][j])!r}", f"start.theta0={float(ds['in_start_theta0'][j])!r}"]
    lone = run_ensemble(replay, 1, seed=0, vary=vary, **OPTS).dataset
    np.testing.assert_array_equal(lone["in_roughness_coef"].values[0], ds["in_roughness_coef"].values[j])
    for k in ("muzzle_velocity", "exit_time", "lean_mean", "wear_right", "num_steps", "gouge_max_contact_pressure"):
        assert lone[k].values[0] == ds[k].values[j], k


def test_zero_roughness_ensemble_is_the_smooth_one(scenario):
    """rms 0 on both rails: the numbers of the smooth ensemble, bit for bit
    (the engine's compiled kernels included)."""
    zero = scenario.with_overrides({"roughness": {"rms": 0.0}})
    smooth = load_scenario(example=4, overrides=["launcher.L_b=0.5"])
    a = run_ensemble(zero, 4, seed=4, **OPTS).dataset
    b = run_ensemble(smooth, 4, seed=4, **OPTS).dataset
    for k in b.data_vars:
        np.testing.assert_array_equal(a[k].values, b[k].values, err_msg=k)


def test_varied_roughness_amplitude_reaches_each_launch(scenario):
    ds = run_ensemble(scenario, 4, seed=4, vary=["roughness.rms_um=uniform(0, 40)"], **OPTS).dataset
    rms = ds["in_roughness_rms"].values
    assert ds["in_roughness_rms"].attrs["varied"] == 1 and np.all((rms >= 0) & (rms <= 40e-6))
    assert len(set(rms)) == 4


def test_taper_shape_default_is_the_straight_taper_and_keeps_the_muzzle_shift():
    Y = jnp.linspace(-0.1, 3.2, 331)
    lau = Launcher()
    straight = np.asarray(Taper(Delta_d=1e-3).Delta_d * jnp.clip(Y, 0.0, lau.L_b) / lau.L_b)
    np.testing.assert_array_equal(np.asarray(rails.taper_profile(Y, Taper(Delta_d=1e-3), lau)), straight)
    for s in (-1.0, -0.4, 0.7, 1.0):
        g = np.asarray(rails.taper_profile(Y, Taper(Delta_d=1e-3, shape=s), lau))
        assert g[Y >= lau.L_b] == pytest.approx(1e-3, rel=1e-15) and np.all(g[Y <= 0] == 0)
        assert np.all(np.diff(g) >= -1e-18)  # monotone for |s| <= 1
        slope = jax.grad(lambda y, s=s: rails.taper_profile(y, Taper(Delta_d=1e-3, shape=s), lau))(1e-9)
        assert float(slope) == pytest.approx(1e-3 * (1 + s) / 3.0, rel=1e-6)
