"""`jaxrail design` (jaxrail.fitting.design): expected uncertainty per set of
diagnostics. Invariants of the expected Fisher information: adding a
diagnostic never widens an expected interval, leaving a probe out never
narrows one; bad input is one line and exit 2."""

from __future__ import annotations

import contextlib
import io
import json

import numpy as np
import pytest

from jaxrail import cli

BASE = ["design", "--example", "4", "--set", "launcher.L_b=0.5", "--probes", "0.1:0.5:0.1", "--draws", "2"]


@pytest.fixture(scope="module")
def design_json():
    out = io.StringIO()
    args = BASE + ["--json", "--diagnostics", "current,arrivals", "--diagnostics", "current,arrivals,wear"]
    args += ["--diagnostics", "current,arrivals,wear,muzzle_velocity", "--diagnostics", "wear"]
    with contextlib.redirect_stdout(out):
        assert cli.main(args) == 0
    return json.loads(out.getvalue())


def test_design_json_and_fisher_invariants(design_json):
    d = design_json
    assert d["jacobian"] == "secant" and d["parameters"] == ["K_w", "lambda", "x0", "theta0"]
    np.testing.assert_allclose(d["positions"], [0.1, 0.2, 0.3, 0.4, 0.5])
    rows = {tuple(r["diagnostics"]): r for r in d["sets"]}
    base, wear, allfour = (
        rows[k]["sd"]
        for k in [
            ("current", "arrivals"),
            ("current", "arrivals", "wear"),
            ("current", "arrivals", "wear", "muzzle_velocity"),
        ]
    )
    for n in d["parameters"]:
        assert wear[n] <= base[n] * (1 + 1e-9) and allfour[n] <= wear[n] * (1 + 1e-9), n
        assert rows[("current", "arrivals")]["width_95"][n] > 0
    # the nuisance start's expected sd never exceeds its prior's (1 in phi units)
    assert base["x0"] <= 1 + 1e-9 and base["theta0"] <= 1 + 1e-9
    w = rows[("current", "arrivals")]["width_95"]["K_w"]
    assert w == pytest.approx(np.exp(3.92 * base["K_w"]), rel=1e-9)
    full = wear
    for r in d["probes"]["rows"]:
        for n in ("K_w", "lambda"):
            assert r["sd_without"][n] >= full[n] * (1 - 1e-9) and r["sd_increase_without"][n] >= -1e-9
            assert r["fisher"][n] >= 0


def test_design_bad_input_is_one_line(capsys):
    for extra, message in [
        (["--diagnostics", "current,voltage"], "--diagnostics"),
        (["--probes", "0.1:0.9:0.1"], "beyond the muzzle"),
    ]:
        assert cli.main(BASE + extra) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0]
    assert cli.main(["design", "--example", "1"]) == 2
    assert "wear.enabled = false" in capsys.readouterr().err


@pytest.mark.slow  # a second compile of the forward-mode Jacobian through the launch: 78 s of a 2-worker run
def test_design_local_jacobian():
    """--jacobian local (forward-mode autodiff at the point, through
    diffrax.ForwardMode): the same keys and the same invariant (the wear
    never widens an expected interval)."""
    out = io.StringIO()
    args = BASE + ["--json", "--jacobian", "local", "--diagnostics", "current,arrivals"]
    with contextlib.redirect_stdout(out):
        assert cli.main(args + ["--diagnostics", "current,arrivals,wear"]) == 0
    d = json.loads(out.getvalue())
    assert d["jacobian"] == "local" and d["secant_steps"] is None
    without, with_wear = (r["sd"] for r in d["sets"])
    for n in d["parameters"]:
        assert 0 < with_wear[n] <= without[n] * (1 + 1e-9), n
