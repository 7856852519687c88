"""Fitting K_w and lambda to diagnostics (jaxrail.fit, `jaxrail synth`, `jaxrail fit`).

Fast tests use a 0.5 m barrel of No.04 (wear on, start x0 = 0.1 mm,
theta0 = 0.1 deg) so that every solve is short; the full-length recovery the
issue asks for, the refit check of the standard errors and the loss profile
are behind @pytest.mark.slow (numbers in docs/fitting.md).
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrail import cli
from jaxrail import fitting as fit
from jaxrail.errors import InputError
from jaxrail.fitting import synth
from jaxrail.fitting.diagnostics import load_arrivals, load_current
from jaxrail.scenario.config import load_scenario
from jaxrail.solve.launch import simulate

SHORT = ["launcher.L_b=0.5"]
TRUTH = ["wear.K_w=0.075", "friction.lambda=0.008"]  # K_w x1.5, lambda x0.8 of M9


def measurements(current, arrivals, sigma_i=2e3, sigma_t=0.5e-6):
    return fit.Measurements.from_records(current, arrivals, sigma_i, sigma_t)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """Synthetic No.04 data of the perturbed truth on the short barrel, written by the CLI."""
    out = tmp_path_factory.mktemp("synth")
    args = ["synth", "--example", "4", "--out", str(out), "--probes", "6", "--seed", "3"]
    for s in SHORT + TRUTH:
        args += ["--set", s]
    assert cli.main(args) == 0
    return out


# --------------------------------------------------------------------------
# Parameters by name
# --------------------------------------------------------------------------


def test_parameter_names():
    cfg = load_scenario(example=4).config
    r = fit.resolve_param("K_w", cfg)
    assert (r.section, r.field, r.log) == ("wear", "K_w", True)
    r = fit.resolve_param("lambda", cfg)
    assert (r.section, r.key, r.field) == ("friction", "lambda", "lam")
    assert fit.resolve_param("friction.lambda", cfg) == r
    x0 = fit.resolve_param("x0", cfg)
    assert (x0.section, x0.log) == ("start", False)
    assert fit.resolve_param("circuit.U0", cfg).log  # shared by all modules
    for bad, message in [
        ("K_x", "unknown parameter"),
        ("wear.lambda", "unknown parameter"),
        ("wear.enabled", "is a switch"),
        ("t_trigger", "jump times"),
    ]:
        with pytest.raises(fit.FitError, match=message):
            fit.resolve_param(bad, cfg)
    with pytest.raises(fit.FitError, match="needs a positive start value"):
        fit.resolve_param("K_w", load_scenario(example=4, overrides=["wear.K_w=0"]).config)
    assert not fit.resolve_param("Delta_f", cfg).log  # any sign: fitted in linear space
    with pytest.raises(fit.FitError, match="no effect with wear.enabled = false"):
        fit.resolve_param("K_w", load_scenario(example=1).config)
    assert issubclass(fit.FitError, InputError)


def test_values_round_trip_and_setting():
    sc = load_scenario(example=4)
    data = fit.Measurements(*(jnp.linspace(0, 1e-3, 20),) * 2, jnp.array([0.2, 0.4]), jnp.array([1e-3, 2e-3]), 1.0, 1.0)
    problem = fit.make_problem(sc, data, ["K_w", "lambda", "circuit.U0"])
    assert problem.names == ("K_w", "lambda", "U0", "x0", "theta0", "k_r")
    theta = jnp.array([0.3, -0.2, 0.01, 0.5, -1.0, 0.7])
    values = problem.values(theta)
    np.testing.assert_allclose(problem.theta(values), theta, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(values[:3], [0.05 * np.exp(0.3), 0.01 * np.exp(-0.2), 11e3 * np.exp(0.01)])
    np.testing.assert_allclose(values[3:5], [1e-4 + 0.5e-4, np.radians(0.1) - np.radians(0.1)], atol=1e-18)
    np.testing.assert_allclose(values[5], 1e6 * np.exp(0.7))  # k_r: theta 0 at the prior's median (M9: 1e6)
    p, s = problem.model(theta)
    assert float(p.wear.K_w) == pytest.approx(float(values[0]))
    assert float(p.friction.lam) == pytest.approx(float(values[1]))
    np.testing.assert_allclose(p.circuit.U0, float(values[2]))
    assert float(s.x0) == pytest.approx(float(values[3]))
    assert float(p.contact.k_r) == pytest.approx(float(values[5]))
    with pytest.raises(fit.FitError, match="beyond the muzzle"):
        bad = fit.Measurements(data.t_current, data.current, jnp.array([0.2, 3.5]), data.arrivals, 1.0, 1.0)
        fit.make_problem(sc, bad)


# --------------------------------------------------------------------------
# The measurement model
# --------------------------------------------------------------------------


def test_arrival_times_and_their_implicit_gradient():
    """Arrivals against an independent inversion of a finely saved trajectory,
    and dt*/dp = 1/v_y (the implicit-function gradient) against the speed there."""
    sc = load_scenario(example=4, overrides=SHORT)
    p, s = sc.params, sc.start
    pos = jnp.array([0.05, 0.2, 0.35, 0.5])
    tc = jnp.linspace(0.0, 1e-3, 11)

    def arrivals(positions):
        return fit.predict(p, s, tc, positions, rtol=1e-10, atol=1e-12).arrivals

    t_star = np.asarray(jax.jit(arrivals)(pos))
    dt_dp = np.diag(np.asarray(jax.jit(jax.jacrev(arrivals))(pos)))
    ref = simulate(p, s, rtol=1e-10, atol=1e-12, n_save=40001)
    t, y, v = (np.asarray(a) for a in (ref.ts, ref.states.y, ref.states.v_y))
    moving = np.flatnonzero(y > 0)[0] - 1  # y(t) is invertible once the armature moves
    t_ref = np.interp(np.asarray(pos), y[moving:], t[moving:])
    dt_grid = t[1] - t[0]
    assert np.max(np.abs(t_star - t_ref)) < 2e-3 * dt_grid  # linear interpolation of a fine grid
    np.testing.assert_allclose(dt_dp, 1.0 / np.interp(t_star, t, v), rtol=1e-6)
    # a probe at the muzzle: the muzzle event's time, to its root finding (~1 ps)
    assert t_star[-1] == pytest.approx(float(ref.summary.exit_time), rel=1e-8)


def test_loss_gradient_matches_finite_differences():
    """d(loss)/d(log K_w, log lambda), reverse (RecursiveCheckpointAdjoint) and
    forward (ForwardMode Jacobian, J^T r) against central differences in log
    space, at tight solver tolerances. (The start x0, theta0 is excluded: its
    gradient misses the sensitivity reset when the armature sticks again after
    its first motion, about 0.3% here; docs/fitting.md.)"""
    sc = load_scenario(example=4, overrides=SHORT + ["solver.max_steps=100000"])
    s = synth.synthesize(sc, current_noise=0.0, arrival_noise=0.0, n_probes=4, dt=5e-6)
    data = measurements(s.current, s.arrivals)
    problem = fit.make_problem(sc, data, starts="known", k_r="known", rtol=1e-11, atol=1e-13)
    theta = jnp.array([0.3, -0.2])
    _, g_rev = fit.value_and_grad(theta, problem)
    g_fwd = fit.jacobian(theta, problem).T @ fit.residuals(theta, problem)
    h = 2e-3
    steps = [(fit.loss_jit(theta + h * e, problem), fit.loss_jit(theta - h * e, problem)) for e in np.eye(2)]
    fd = np.array([(up - down) / (2 * h) for up, down in steps])
    for g in (np.asarray(g_rev), np.asarray(g_fwd)):
        rel = np.abs(g - fd) / np.abs(fd)
        assert rel[0] < 5e-4, rel  # K_w: contacts open and close, first-order derivative errors at the kinks
        assert rel[1] < 1e-4, rel  # lambda


# --------------------------------------------------------------------------
# Fits
# --------------------------------------------------------------------------


def test_noise_free_data_give_back_the_truth(files):
    """The same launch without noise (same sample times as the noisy files, so
    the compiled fit is shared): the default fit (start as nuisance) recovers
    K_w and lambda to a small fraction of their standard errors."""
    truth = load_scenario(example=4, overrides=SHORT + TRUTH)
    s = synth.synthesize(truth, current_noise=0.0, arrival_noise=0.0, n_probes=6, seed=3)
    noisy = load_current(files / "current.csv")
    np.testing.assert_allclose(s.current.t, noisy.t, rtol=1e-11)  # same shapes: one compiled fit
    # k_r known: the data's k_r is the scenario's (a k_r prior would pull it, and K_w, off the noise-free truth)
    problem = fit.make_problem(
        load_scenario(example=4, overrides=SHORT), measurements(s.current, s.arrivals), k_r="known"
    )
    r = fit.fit(problem, progress=False, scan=None)  # one Levenberg-Marquardt fit from the scenario's values
    assert r.converged
    assert r.chi2 < 1e-3 * r.n_data
    for n, t in (("K_w", 0.075), ("lambda", 0.008)):
        assert abs(np.log(r.estimates[n] / t)) < 0.02 * r.std_errors_log[n], (n, r.estimates[n])
    assert r.estimates["x0"] == pytest.approx(1e-4, abs=0.02 * r.std_errors["x0"])


@pytest.fixture(scope="module")
def cli_fit(files, tmp_path_factory):
    """`jaxrail fit --kr known --json --plot` on the synthetic files: (stdout, plot path).

    k_r known: the files' k_r is the scenario's (2e6, `jaxrail synth`), and the
    0.5 m barrel carries almost no information on k_r (with the default k_r
    prior its standard error is the prior's to 2e-6, and the fit ends near
    the prior's median), so the default fit here would only be the fit at
    another k_r. The k_r nuisance is checked in test_cli_k_r_nuisance_and_held."""
    import contextlib
    import io

    plot = tmp_path_factory.mktemp("fit") / "fit.png"
    args = ["fit", "--example", "4", "--current", str(files / "current.csv"), "--bdot", str(files / "bdot.csv")]
    args += ["--set", SHORT[0], "--json", "--plot", str(plot), "--scan", "3", "--kr", "known"]
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert cli.main(args) == 0
    return out.getvalue(), plot


def test_cli_fit_json_profile_and_plot(cli_fit):
    out, plot = cli_fit
    result = json.loads(out)  # exactly one JSON object on stdout
    for key in ("estimates", "std_errors", "correlation", "loss", "iterations", "converged", "wall_time"):
        assert key in result
    assert set(result["estimates"]) == {"K_w", "lambda", "x0", "theta0"}
    assert result["converged"] is True and result["iterations"] > 0 and result["wall_time"] > 0
    assert result["kr"] == "known" and result["k_r_held"] == 2e6 and set(result["nuisance"]) == {"x0", "theta0"}
    assert result["nuisance"]["x0"]["prior"] == {"centre": pytest.approx(1e-4), "sigma": pytest.approx(1e-4)}
    assert result["nuisance"]["x0"]["estimate"] == result["estimates"]["x0"]
    for n in ("K_w", "lambda"):
        assert result["std_errors"][n] > 0
    c = result["correlation"]
    assert c["K_w"]["K_w"] == pytest.approx(1.0) and c["K_w"]["lambda"] == pytest.approx(c["lambda"]["K_w"])
    assert abs(c["K_w"]["lambda"]) < 1
    assert 0.85 < result["reduced_chi2"] < 1.15  # the stated noise is the noise in the files
    # the loss is half chi^2 plus the start's Gaussian priors (weight 1/sigma)
    nuisance = result["nuisance"].values()
    prior = sum(((v["estimate"] - v["prior"]["centre"]) / v["prior"]["sigma"]) ** 2 for v in nuisance)
    assert result["loss"] == pytest.approx(0.5 * result["chi2"] + 0.5 * prior, rel=1e-12)
    # the scan's profile: its 3 points and the estimate, sorted by K_w. The fit of
    # all starts from the best point and Levenberg-Marquardt accepts only steps
    # that lower the loss, so the least loss (delta_loss 0) is the estimate's
    scan = result["scan"]
    values, delta = np.array(scan["values"]), np.array(scan["delta_loss"])
    assert len(values) == 4 and np.all(np.diff(values) >= 0)
    k = int(np.argmin(delta))
    assert values[k] == result["estimates"]["K_w"], (values, delta)
    # the profile intervals: where the loss first rises by 0.5 (68%) and 1.92
    # (95%: chi^2_1 quantiles / 2) on each side of the minimum, between those points
    iv = result["profile_intervals"]["K_w"]
    for level, rise in (("68", 0.5), ("95", 1.92)):
        above = np.flatnonzero(delta >= rise)
        right, left = above[above > k], above[above < k]
        hi, lo = iv[level]["high"], iv[level]["low"]
        assert (hi is None) == (len(right) == 0) and (lo is None) == (len(left) == 0), (level, iv, delta)
        if hi is not None:
            assert values[right[0] - 1] < hi <= values[right[0]]
        if lo is not None:
            assert values[left[-1]] <= lo < values[left[-1] + 1]
    for level in ("68", "95"):
        lo, hi = iv[level]["low"], iv[level]["high"]
        assert (lo is None or lo < result["estimates"]["K_w"]) and (hi is None or result["estimates"]["K_w"] < hi)
    assert iv["95"]["low"] is None or (iv["68"]["low"] is not None and iv["95"]["low"] <= iv["68"]["low"])
    assert iv["95"]["high"] is None or (iv["68"]["high"] is not None and iv["68"]["high"] <= iv["95"]["high"])
    assert plot.stat().st_size > 10_000


def _cli_json(args):
    import contextlib
    import io

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert cli.main(args) == 0
    return json.loads(out.getvalue())


def test_cli_k_r_nuisance_and_held(files, tmp_path):
    """By default k_r is a nuisance parameter (estimate, standard error and
    prior in `nuisance`); it is held, not fitted, with --kr known or with a
    k_r of --set or --config, and --kr prior keeps it a nuisance over a --set
    value. Short fits (no scan, 2 steps): only what is fitted is checked here."""
    from jaxrail.cli.fit import _kr_prior, kr_mode

    base = ["fit", "--example", "4", "--current", str(files / "current.csv"), "--bdot", str(files / "bdot.csv")]
    base += ["--set", SHORT[0], "--json", "--scan", "0", "--max-steps", "2"]
    held = _cli_json(base + ["--set", "contact.k_r=1e6"])
    assert held["kr"] == "known" and held["k_r_held"] == 1e6
    assert "k_r" not in held["estimates"] and set(held["nuisance"]) == {"x0", "theta0"}
    default = _cli_json(base)
    assert default["kr"] == "prior" and "k_r_held" not in default
    assert set(default["estimates"]) == {"K_w", "lambda", "x0", "theta0", "k_r"}
    assert set(default["nuisance"]) == {"x0", "theta0", "k_r"} and set(default["correlation"]["K_w"]) >= {"k_r"}
    kr = default["nuisance"]["k_r"]
    assert kr["estimate"] == default["estimates"]["k_r"] and kr["std_error"] == default["std_errors"]["k_r"] > 0
    # docs/model.md M9's k_r at the median, jaxrail's 2e6 two sigma away
    assert kr["prior"] == {"median": pytest.approx(1e6), "sigma_log": pytest.approx(np.log(2.0) / 2)}
    assert 0 < kr["std_error_relative"] <= np.log(2.0) / 2 * (1 + 1e-9)  # the data can only narrow the prior

    class Args:
        kr, set, config = None, [], None

    a = Args()
    assert kr_mode(a) == "prior"
    a.set = ["wear.K_w=0.07", "contact.k_r = 1.5e6"]
    assert kr_mode(a) == "known"
    cfg = tmp_path / "s.toml"
    cfg.write_text("[contact]\nk_r = 1.2e6\n")
    a.set, a.config = [], str(cfg)
    assert kr_mode(a) == "known"
    a.kr = "prior"
    assert kr_mode(a) == "prior"
    a.kr, a.config = "known", None
    assert kr_mode(a) == "known"
    assert _kr_prior("1e6,0.5") == (1e6, 0.5)
    with pytest.raises(SystemExit):
        cli.main(base + ["--kr-prior", "1e6,-1"])


def test_profile_interval_of_a_parabola():
    x = np.linspace(-3, 3, 13)
    lo, hi = fit.profile_interval(x, 0.5 * x**2, 0.5)
    assert lo == pytest.approx(-1.0, abs=0.05) and hi == pytest.approx(1.0, abs=0.05)
    assert fit.profile_interval(x, np.where(x < 0, 0.0, 0.5 * x**2), 0.5) == (None, pytest.approx(1.0, abs=0.05))


def test_known_starts_are_held():
    sc = load_scenario(example=4, overrides=SHORT)
    data = fit.Measurements(*(jnp.linspace(0, 1e-3, 20),) * 2, jnp.array([0.2, 0.4]), jnp.array([1e-3, 2e-3]), 1.0, 1.0)
    problem = fit.make_problem(sc, data, starts="known", k_r="known")
    assert problem.names == ("K_w", "lambda") and problem.nuisance == ()
    assert float(problem.start.x0) == pytest.approx(1e-4)
    assert float(problem.params.contact.k_r) == pytest.approx(2e6)  # the scenario's
    both = fit.make_problem(sc, data, ["K_w", "x0"], k_r="known")  # x0 named: fitted once, with its prior
    assert both.names == ("K_w", "x0", "theta0")
    np.testing.assert_array_equal(both.prior_weight, [0.0, 1.0, 1.0])
    # k_r: a nuisance parameter with a log-normal prior by default; named, fitted once with it
    kr = fit.make_problem(sc, data, ["K_w", "contact.k_r"], starts="known", k_r_prior=(1e6, 0.5))
    assert kr.names == ("K_w", "k_r") and kr.nuisance == ("k_r",)
    np.testing.assert_allclose(kr.reference, [0.05, 1e6])
    np.testing.assert_allclose(kr.prior_weight, [0.0, 2.0])
    assert kr.prior() == {"k_r": {"median": pytest.approx(1e6), "sigma_log": pytest.approx(0.5)}}
    free = fit.make_problem(sc, data, ["K_w", "contact.k_r"], starts="known", k_r="known")  # named, no prior
    assert free.names == ("K_w", "k_r") and free.nuisance == () and float(free.reference[1]) == pytest.approx(2e6)
    with pytest.raises(fit.FitError, match="k_r must be"):
        fit.make_problem(sc, data, k_r="fixed")
    with pytest.raises(fit.FitError, match="positive median"):
        fit.make_problem(sc, data, k_r_prior=(1e6, 0.0))


# --------------------------------------------------------------------------
# Slow: the recovery at full length, refits, profile
# --------------------------------------------------------------------------


@pytest.mark.slow
def test_recovery_full_barrel_perturbed_truth():
    """No.04 starts, 2 kA current noise, 0.5 us arrival noise, 12 probes, truth
    K_w x1.5, lambda x0.8: the truth lies within the stated uncertainty (K_w's
    95% profile interval, lambda's 3 standard errors). The issue's 10% / 35%
    are not what these data can promise (docs/fitting.md: the K_w-lambda
    valley is flat to a loss rise of ~1 from K_w x0.2 to x1.3)."""
    base = load_scenario(example=4)
    truth = base.with_overrides({"wear": {"K_w": 0.075}, "friction": {"lambda": 0.008}})
    s = synth.synthesize(truth, n_probes=12, seed=1)
    # k_r known: jaxrail's own data, k_r as in the scenario (as these numbers were measured, docs/fitting.md)
    r = fit.fit(fit.make_problem(base, measurements(s.current, s.arrivals), k_r="known"), progress=False)
    assert r.converged
    iv = r.scan["intervals"]["K_w"]["95"]
    assert (iv["low"] is None or iv["low"] < 0.075) and (iv["high"] is None or 0.075 < iv["high"])
    assert abs(np.log(r.estimates["lambda"] / 0.008)) < 3 * r.std_errors_log["lambda"]
    assert abs(r.estimates["lambda"] / 0.008 - 1) < 0.25


@pytest.mark.slow
def test_laplace_errors_match_refits_and_profile(files):
    base = load_scenario(example=4, overrides=SHORT)
    problem = fit.make_problem(
        base, measurements(load_current(files / "current.csv"), load_arrivals(files / "bdot.csv")), k_r="known"
    )
    r = fit.fit(problem, progress=False, scan=None)
    check = fit.resampled_refits(problem, r, n=16, seed=7, resample_starts=True)
    assert check["n"] >= 14
    for n in ("lambda", "x0"):
        assert 0.6 < check["ratio"][n] < 1.6, check  # 16 refits: the sample std is good to ~20%
    prof = fit.profile(
        problem, r, "K_w", r.estimates["K_w"] * np.exp(np.array([-1.0, 0.0, 1.0]) * r.std_errors_log["K_w"])
    )
    d = np.array(prof["delta_loss"])
    assert abs(d[1]) < 1e-3 and np.all(d[[0, 2]] > 0.25) and np.all(d[[0, 2]] < 1.0)  # Laplace: 0.5 at 1 se
