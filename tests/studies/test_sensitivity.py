"""Sobol' sensitivity (jaxrail.studies.sensitivity, `jaxrail sensitivity`): the
estimator on the Ishigami function against its known indices, the Saltelli
design's layout and the profile as one input, failed rows dropped whole, and
the command's JSON against an independent recomputation from its file."""

import json
import subprocess
import sys

import numpy as np
import pytest
import xarray as xr

from jaxrail.scenario.config import load_scenario
from jaxrail.studies import sensitivity as S
from jaxrail.studies.sampling import resolve_distributions

# Ishigami (a = 7, b = 0.1) on [-pi, pi]^3: Saltelli et al., Global Sensitivity Analysis: The Primer (2008)
A, B = 7.0, 0.1
_V = A**2 / 8 + B * np.pi**4 / 5 + B**2 * np.pi**8 / 18 + 0.5
_V1 = 0.5 * (1 + B * np.pi**4 / 5) ** 2
_V2 = A**2 / 8
_V13 = B**2 * np.pi**8 * (1 / 18 - 1 / 50)
ISHIGAMI_S1 = np.array([_V1, _V2, 0.0]) / _V
ISHIGAMI_ST = np.array([_V1 + _V13, _V2, _V13]) / _V


def ishigami(x):
    return np.sin(x[:, 0]) + A * np.sin(x[:, 1]) ** 2 + B * x[:, 2] ** 4 * np.sin(x[:, 0])


def test_ishigami_indices_are_recovered():
    assert ISHIGAMI_S1 == pytest.approx([0.3139, 0.4424, 0.0], abs=1e-4)
    assert ISHIGAMI_ST == pytest.approx([0.5576, 0.4424, 0.2437], abs=1e-4)
    dists = resolve_distributions([f"start.x0=uniform({-np.pi!r}, {np.pi!r})"], default_starts=False)
    u = S.saltelli_uniforms(3, 4096, seed=3)
    x = dists[0].transform(u)  # the inputs' inverse CDF, as the design maps them
    out, n = S.sobol_indices(["x1", "x2", "x3"], ishigami(x), num_resamples=200, seed=3)
    assert n == 4096
    for i, name in enumerate(("x1", "x2", "x3")):
        e = out[name]
        assert e["S1"] == pytest.approx(ISHIGAMI_S1[i], abs=0.02) and e["ST"] == pytest.approx(ISHIGAMI_ST[i], abs=0.02)
        assert e["S1_ci"][0] < ISHIGAMI_S1[i] < e["S1_ci"][1] and e["ST_ci"][0] < ISHIGAMI_ST[i] < e["ST_ci"][1]
    # an additive function: first order = total, the independent one 0
    lin = 3 * x[:, 0] + x[:, 1]
    out, _ = S.sobol_indices(["x1", "x2", "x3"], lin, num_resamples=50)
    assert out["x1"]["S1"] == pytest.approx(0.9, abs=0.02) and out["x1"]["ST"] == pytest.approx(0.9, abs=0.02)
    assert abs(out["x3"]["S1"]) < 0.01 and out["x3"]["ST"] == pytest.approx(0.0, abs=1e-12)


def test_design_blocks_and_dropped_rows():
    d, n = 4, 16
    u = S.saltelli_uniforms(d, n, seed=1)
    blocks = u.reshape(n, d + 2, d)
    a, b = blocks[:, 0], blocks[:, -1]
    for i in range(d):
        ab = blocks[:, 1 + i]
        np.testing.assert_array_equal(ab[:, i], b[:, i])
        np.testing.assert_array_equal(np.delete(ab, i, axis=1), np.delete(a, i, axis=1))
    assert np.all((u > 0) & (u < 1))
    y = u @ np.arange(1.0, d + 1) + u[:, 0] * u[:, 1]
    y_bad = y.copy()
    y_bad[3 * (d + 2) + 2] = np.nan  # a launch of base row 3 failed: the row goes
    names = list("abcd")
    got, m = S.sobol_indices(names, y_bad, num_resamples=20, seed=0)
    want, _ = S.sobol_indices(names, np.delete(y.reshape(n, -1), 3, axis=0).ravel(), num_resamples=20, seed=0)
    assert m == n - 1 and got == want
    none, _ = S.sobol_indices(names, np.zeros_like(y))
    assert none["a"] == {"S1": None, "S1_ci": [None, None], "ST": None, "ST_ci": [None, None]}


def test_roughness_profile_is_one_input_of_the_design():
    scenario = load_scenario(example=4, overrides=['roughness.rails="both"', "roughness.modes=4"])
    dists = resolve_distributions(["friction.mu_d=uniform(0.04, 0.06)"], default_starts=False)
    names = ["friction.mu_d", S.PROFILE]
    u = S.saltelli_uniforms(2, 8, seed=5)
    inputs = S.design_inputs(scenario, dists, 5, u, names)
    coef = inputs["roughness.coef"].reshape(8, 4, 4, 4)
    mu = inputs["friction.mu_d"].reshape(8, 4)
    np.testing.assert_array_equal(coef[:, 1], coef[:, 0])  # AB^mu_d keeps A's profile
    np.testing.assert_array_equal(coef[:, 2], coef[:, 3])  # AB^profile takes B's
    assert not np.array_equal(coef[:, 0], coef[:, 3])
    np.testing.assert_array_equal(mu[:, 1], mu[:, 3])
    np.testing.assert_array_equal(mu[:, 2], mu[:, 0])
    np.testing.assert_allclose(mu, 0.04 + 0.02 * u[:, 0].reshape(8, 4), rtol=1e-15)


def _estimate(y, d):
    """Saltelli 2010 first order and Jansen total from the blocks of y
    (standardised as SALib does), written out independently."""
    y = (y - y.mean()) / y.std()
    blocks = y.reshape(-1, d + 2)
    a, b = blocks[:, 0], blocks[:, -1]
    var = np.var(np.r_[a, b])
    s1 = [np.mean(b * (blocks[:, 1 + i] - a)) / var for i in range(d)]
    st = [0.5 * np.mean((a - blocks[:, 1 + i]) ** 2) / var for i in range(d)]
    return np.array(s1), np.array(st)


def test_cli_json_matches_an_independent_computation_from_its_file(tmp_path):
    out = tmp_path / "sens.nc"
    cmd = [sys.executable, "-m", "jaxrail", "sensitivity", "--example", "4", "--set", "launcher.L_b=0.3",
           "--vary", "friction.mu_d=uniform(0.04,0.06)", "--vary", "contact.k_r=lognormal(2e6,0.2)",
           "--n", "4", "--seed", "2", "--lanes", "8", "--resamples", "50", "--out", str(out), "--json"]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=1800)
    assert done.returncode == 0, done.stderr[-2000:]
    result = json.loads(done.stdout)
    assert done.stdout.count("\n") == 1
    assert result.keys() >= {"indices", "n", "evaluations", "wall_time"}
    names = ["contact.k_r", "friction.mu_d", "start.theta0_deg", "start.x0_mm"]
    assert result["inputs"] == names and result["n"] == 4 and result["evaluations"] == 4 * (len(names) + 2)
    assert set(result["indices"]) == set(S.OUTPUTS)
    ds = xr.open_dataset(out)
    np.testing.assert_array_equal(ds["sobol_u"].values, S.saltelli_uniforms(4, 4, 2))
    np.testing.assert_allclose(ds["in_friction_mu_d"].values, 0.04 + 0.02 * ds["sobol_u"].values[:, 1], rtol=1e-15)
    for output in ("muzzle_velocity", "lean_mean"):
        s1, st = _estimate(ds[output].values, len(names))
        for i, name in enumerate(names):
            e = result["indices"][output][name]
            assert e["S1"] == pytest.approx(s1[i], abs=1e-12) and e["ST"] == pytest.approx(st[i], abs=1e-12)
            assert e["S1_ci"][0] <= e["S1"] <= e["S1_ci"][1]


@pytest.mark.parametrize(
    "args, words",
    [
        (["--example", "4", "--n", "4", "--fixed-start"], "nothing to analyse"),
        (["--example", "4", "--n", "4", "--vary", "friction.mu_d=wobbly(1)"], "unknown distribution"),
        (["--example", "4", "--n", "1", "--vary", "friction.mu_d=uniform(0.04,0.06)"], "at least 2"),
    ],
)
def test_cli_bad_input_is_one_line_exit_2(args, words, capsys):
    from jaxrail.cli.main import main

    assert main(["sensitivity", *args, "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert words in err and err.count("\n") == 1


def test_cli_refuses_an_existing_out_before_computing(tmp_path, capsys):
    """The output checks of every command (jaxrail.io.files.check_output):
    an existing --out needs --force, refused in one line, exit 2."""
    from jaxrail.cli.main import main

    existing = tmp_path / "sens.nc"
    existing.write_text("keep")
    args = ["sensitivity", "--example", "4", "--n", "4", "--vary", "friction.mu_d=uniform(0.04,0.06)"]
    assert main([*args, "--out", str(existing), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "exists; pass --force to replace it" in err and err.count("\n") == 1
    assert existing.read_text() == "keep"
