"""The taper designed by gradients (jaxrail.studies.taper, `jaxrail taper`):
forward-mode derivatives through the ensemble engine against finite
differences where the launch is smooth, and the command's numbers against an
independent ensemble of the design it reports. Short barrels, few launches."""

import json

import numpy as np
import pytest

from jaxrail.scenario.config import load_scenario
from jaxrail.studies.ensemble import run_ensemble
from jaxrail.studies.taper import TaperProblem, gradient_check

# One smooth set-up for every test here, so that the forward-mode engine compiles once:
# No.01 without its tilt (no wear, centred), no interference to drop at the first motion, a 0.4 m barrel.
SMOOTH = ["launcher.L_b=0.4", "start.theta0=0", "contact.Delta_r=0"]
TOL = ["--rtol", "1e-9", "--atol", "1e-12"]


def test_forward_mode_matches_finite_differences_on_a_smooth_launch():
    """From the centred start and without wear both front contacts stay
    closed on the taper (no contact opens, nothing switches): the launch is
    smooth in the design, and the forward-mode derivative of the ensemble's
    mean muzzle velocity is its central difference to 1e-3.

    The steps: the adaptive solver makes v a function with noise of about
    1e-4 m/s at rtol 1e-9 (central differences in the shape scatter by 0.05
    m/s per unit at steps of 3e-4 to 3e-3, i.e. that noise over 2h), so the
    shape's step is 0.03 (noise ~2e-3 m/s per unit, 2e-4 of the derivative;
    at 0.01 the noise alone is ~1e-3); Delta_d's 1e-5 m is 2% of its value."""
    sc = load_scenario(example=1, overrides=[*SMOOTH, "solver.rtol=1e-9", "solver.atol=1e-12"])
    problem = TaperProblem(sc, 2, seed=0, default_starts=False, objective="lean", lanes=8)
    check = gradient_check(problem, np.array([0.5e-3, 0.2]), steps=(1e-5, 3e-2))
    v = check["muzzle_velocity"]
    assert v["forward_mode"]["Delta_d"] < 0 and v["forward_mode"]["shape"] != 0  # a taper costs speed
    assert v["relative_error"]["Delta_d"] < 1e-3 and v["relative_error"]["shape"] < 1e-3, v
    assert check["risk"]["forward_mode"]["Delta_d"] == 0.0  # centred: no lean at all


@pytest.fixture(scope="module")
def cli_result(tmp_path_factory):
    """The command in this process (its engines compiled once with the test
    above's): the same physics with the default random starts."""
    import contextlib
    import io

    from jaxrail.cli.main import main

    out = tmp_path_factory.mktemp("taper") / "design.nc"
    args = ["taper", "--example", "1", *[a for o in SMOOTH for a in ("--set", o)], *TOL, "--n", "2", "--seed", "1",
            "--iterations", "2", "--sweep-points", "2", "--lanes", "8", "--budget", "0.01", "--out", str(out),
            "--json", "--no-progress"]  # fmt: skip
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        assert main(args) == 0
    assert stdout.getvalue().count("\n") == 1
    return json.loads(stdout.getvalue()), out


def test_cli_json_has_the_named_keys_in_si(cli_result):
    result, _ = cli_result
    keys = {"design", "risk", "muzzle_velocity", "gouging_probability", "gouging_probability_ci", "iterations",
            "gradient_check"}  # fmt: skip
    assert keys <= result.keys()
    d = result["design"]
    assert set(d) == {"Delta_d", "shape"} and 0.0 <= d["Delta_d"] <= 2e-3 and -1.0 <= d["shape"] <= 1.0
    assert result["iterations"] == 2 and len(result["path"]) == 3 and len(result["sweep"]) == 2
    check = result["gradient_check"]
    for q in ("risk", "muzzle_velocity"):
        for k in ("forward_mode", "finite_difference"):
            assert all(np.isfinite(v) for v in check[q][k].values())
    budget = result["budget"]
    assert budget["min_muzzle_velocity"] == pytest.approx(0.99 * budget["untapered_muzzle_velocity"])
    lo, hi = result["gouging_probability_ci"]
    assert lo <= result["gouging_probability"] <= hi
    assert result["risk_unit"] == "m^2" and result["timing"]["forward_s"] > 0 and result["risk"] > 0


def test_cli_numbers_are_those_of_an_ensemble_of_its_design(cli_result):
    """Rerun independently: `run_ensemble` of the reported design, same n and
    seed, gives the reported risk (mean lean_mean^2), mean muzzle velocity
    and gouging probability."""
    result, out = cli_result
    d = result["design"]
    design = {"taper": {"Delta_d": d["Delta_d"], "shape": d["shape"]}}
    sc = load_scenario(example=1, overrides=[*SMOOTH, design, {"solver": {"rtol": 1e-9, "atol": 1e-12}}])
    ds = run_ensemble(sc, 2, seed=1, lanes=8, chunk=2, progress=False).dataset
    ok = ds["result"].values == 0
    assert result["risk"] == pytest.approx(np.mean(ds["lean_mean"].values[ok] ** 2), rel=1e-12)
    assert result["muzzle_velocity"] == pytest.approx(np.mean(ds["muzzle_velocity"].values[ok]), rel=1e-12)
    assert result["gouging_probability"] == pytest.approx(np.mean(ds["gouge_onset"].values[ok]))
    import xarray as xr

    np.testing.assert_array_equal(xr.open_dataset(out)["muzzle_velocity"].values, ds["muzzle_velocity"].values)


@pytest.mark.parametrize(
    "args, words",
    [
        (["--budget", "1.5"], "--budget must lie in (0, 1)"),
        (["--objective", "speed"], "invalid choice"),
        (["--fd-step", "1e-4"], "expected two numbers"),
        (["--vary", "friction.mu_d=uniform(0.06,0.04)"], "high must be >= low"),
    ],
)
def test_cli_bad_input_is_one_line_exit_2(args, words, capsys):
    from jaxrail.cli.main import main

    try:
        code = main(["taper", "--example", "4", "--n", "2", "--no-progress", *args])
    except SystemExit as e:  # argparse's own refusals
        code = e.code
    assert code == 2
    err = capsys.readouterr().err
    assert words in err and err.count("\n") == 1


def test_cli_refuses_bad_destinations_before_computing(tmp_path, capsys):
    """An existing --out without --force and a --plot format matplotlib
    cannot write: one line, exit 2, nothing computed (jaxrail.io.files)."""
    from jaxrail.cli.main import main

    existing = tmp_path / "design.nc"
    existing.write_text("keep")
    for extra, words in (
        (["--out", str(existing)], "exists; pass --force to replace it"),
        (["--plot", str(tmp_path / "p.nope")], "matplotlib cannot write the format"),
        (["--start", "0.003,0"], "--start 0.003,0"),
    ):
        assert main(["taper", "--example", "4", "--n", "2", "--no-progress", *extra]) == 2
        err = capsys.readouterr().err
        assert words in err and err.count("\n") == 1, err
    assert existing.read_text() == "keep"
