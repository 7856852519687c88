"""Fitting K_w and lambda to diagnostics (jaxrail.fit, `jaxrail synth`, `jaxrail fit`).

Fast tests use a 0.5 m barrel of No.04 (wear on, start x0 = 0.1 mm,
theta0 = 0.1 deg) so that every solve is short; the full-length recovery the
issue asks for, the refit check of the standard errors and the loss profile
are behind @pytest.mark.slow (numbers in docs/fitting.md).
"""

from __future__ import annotations

import dataclasses
import io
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
    problem = fit.make_problem(sc, data, ["K_w", "lambda", "circuit.U0"], k_r="prior")
    assert problem.names == ("K_w", "lambda", "U0", "x0", "theta0", "k_r")
    phi = jnp.array([0.3, -0.2, 0.01, 0.5, -1.0, 0.7])
    values = problem.values(phi)
    np.testing.assert_allclose(problem.phi(values), phi, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(values[:3], [0.05 * np.exp(0.3), 0.01 * np.exp(-0.2), 11e3 * np.exp(0.01)])
    np.testing.assert_allclose(values[3:5], [1e-4 + 0.5e-4, np.radians(0.1) - np.radians(0.1)], atol=1e-18)
    np.testing.assert_allclose(values[5], 2e6 * np.exp(0.7))  # k_r: phi 0 at the prior's median, the scenario's (M9)
    p, s = problem.model(phi)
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
    space, at tight solver tolerances; the loss has current, arrivals and both
    corners' wear at the muzzle (1 um sigma, so that the wear terms weigh). (The start x0, theta0 is excluded: its
    gradient misses the sensitivity reset when the armature sticks again after
    its first motion, about 0.3% here; docs/fitting.md.)"""
    sc = load_scenario(example=4, overrides=SHORT + ["solver.max_steps=100000"])
    s = synth.synthesize(sc, current_noise=0.0, arrival_noise=0.0, n_probes=4, dt=5e-6, wear_sigma=1e-6)
    data = fit.Measurements.from_records(s.current, s.arrivals, 2e3, 0.5e-6, s.wear)  # the wear residuals too (M7)
    problem = fit.make_problem(sc, data, starts="known", k_r="known", rtol=1e-11, atol=1e-13)
    phi = jnp.array([0.3, -0.2])
    _, g_rev = fit.value_and_grad(phi, problem)
    g_fwd = fit.jacobian(phi, problem).T @ fit.residuals(phi, problem)
    h = 2e-3
    steps = [(fit.loss_jit(phi + h * e, problem), fit.loss_jit(phi - h * e, problem)) for e in np.eye(2)]
    fd = np.array([(up - down) / (2 * h) for up, down in steps])
    for g in (np.asarray(g_rev), np.asarray(g_fwd)):
        rel = np.abs(g - fd) / np.abs(fd)
        assert rel[0] < 5e-4, rel  # K_w: contacts open and close, first-order derivative errors at the kinks
        assert rel[1] < 1e-4, rel  # lambda


# --------------------------------------------------------------------------
# Fits
# --------------------------------------------------------------------------


def test_noise_free_data_give_back_the_truth():
    """The launch of the perturbed truth without noise: the default fit (start
    as nuisance) recovers K_w and lambda to a small fraction of their standard
    errors, and its loss is half chi^2 plus the start's Gaussian priors."""
    truth = load_scenario(example=4, overrides=SHORT + TRUTH)
    s = synth.synthesize(truth, current_noise=0.0, arrival_noise=0.0, n_probes=6, seed=3)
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
    # the loss: half chi^2 plus the start's Gaussian priors (weight 1/sigma), as the JSON reports them;
    # the log-uniform priors of K_w and lambda are flat in the fitted log
    d = r.to_dict()
    assert set(d["nuisance"]) == {"x0", "theta0"} and d["priors"]["x0"]["kind"] == "normal"
    prior = sum(((v["estimate"] - v["prior"]["centre"]) / v["prior"]["sigma"]) ** 2 for v in d["nuisance"].values())
    assert d["loss"] == pytest.approx(0.5 * d["chi2"] + 0.5 * prior, rel=1e-12)
    # the termination test a fit out of steps is given holds at the minimum, not at the scenario's values
    # (K_w x1/1.5, lambda x1.25 off the truth), nor there with K_w held
    assert fit.gauss_newton_stationary(problem, r.phi)
    assert not fit.gauss_newton_stationary(problem, np.zeros_like(r.phi))
    held = np.array([n == "K_w" for n in problem.names])
    assert not fit.gauss_newton_stationary(problem, np.zeros_like(r.phi), held)


def test_start_intervals_cover_both_mirrored_basins():
    """Without the wear, mirrored starts give mirrored motion and the same
    current and arrivals (M10 behaviour 2), and a start prior centred on 0
    is mirror-symmetric too: the loss has two equal minima, (x0, theta0) and
    (-x0, -theta0). The 95% interval of x0 then holds both (the hull of the
    two basins: the crossing searched from the mirrored point); the profile
    between them need not stay below the level."""
    from jaxrail.fitting.intervals import half_quantile, profile_intervals

    centred = ["start.x0=0", "start.theta0=0"]
    truth = load_scenario(example=4, overrides=SHORT + TRUTH + ["start.x0=1e-4"])
    s = synth.synthesize(truth, current_noise=0.0, arrival_noise=0.0, n_probes=6, seed=3)
    problem = fit.make_problem(load_scenario(example=4, overrides=SHORT + centred), measurements(s.current, s.arrivals))
    r = fit.fit(problem, progress=False, scan=None)
    iv = profile_intervals(problem, r, names=["x0"], check_lower=False)
    x0 = r.estimates["x0"]
    assert abs(x0) > 0.2 * r.std_errors["x0"]  # two basins apart, not one at the centre
    lo, hi = iv["intervals"]["95"]["x0"]
    assert lo < -abs(x0) and abs(x0) < hi, (lo, hi, x0)
    # the mirrored basin's profile point: as low as the optimum, to the solves' round-off
    j = problem.names.index("x0")
    mirrored = float(problem.phi(jnp.asarray([-v if n in ("x0", "theta0") else v for n, v in r.estimates.items()]))[j])
    prof = dict(zip(iv["profile"]["x0"]["phi"], iv["profile"]["x0"]["delta_loss"]))
    assert abs(prof[min(prof, key=lambda a: abs(a - mirrored))]) < 0.1 * half_quantile(0.68)


def _run_cli(args):
    import contextlib
    import io

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = cli.main(args)
    return rc, out.getvalue()


@pytest.fixture(scope="module")
def cli_fit(wear_files, tmp_path_factory):
    """`jaxrail fit --wear --starts known --intervals K_w --json --plot` on the
    synthetic files: (exit code, stdout, plot path). With the start a
    nuisance the fit runs from four starts and each profile point refits
    three parameters; on this short barrel the profiles are rough (contacts
    open and close), and the intervals of K_w, lambda and x0 took 694 s in
    one process, most of it refits. (The fit with the start as nuisance:
    test_noise_free_data_give_back_the_truth; the intervals' coverage for
    both parameters: the calibration test.)"""
    plot = tmp_path_factory.mktemp("fit") / "fit.png"
    rc, out = _run_cli(_known_start_wear_args(wear_files) + ["--plot", str(plot), "--intervals", "K_w"])
    return rc, out, plot


def _fit_args(files):
    """`jaxrail fit --json` on the synthetic files of the short barrel."""
    args = ["fit", "--example", "4", "--current", str(files / "current.csv"), "--bdot", str(files / "bdot.csv")]
    return args + ["--set", SHORT[0], "--json"]


def _known_start_wear_args(files):
    """`_fit_args` with the front wear and the start known: the cli_fit fixture's problem."""
    return _fit_args(files) + ["--wear", str(files / "wear.csv"), "--starts", "known"]


def test_synth_writes_wear_and_a_probe_at_the_muzzle(wear_files):
    truth = json.loads((wear_files / "truth.json").read_text())
    w = fit.load_wear(wear_files / "wear.csv")
    assert w.corners == fit.WEAR_CORNERS and np.all(w.sigma == 10e-6)
    true = np.array([truth["wear"][c] for c in fit.WEAR_CORNERS])
    assert np.all(true > 0) and np.all(np.abs(w.depth - true) < 5 * 10e-6)  # 5 sigma of the stated noise
    arr = load_arrivals(wear_files / "bdot.csv")
    np.testing.assert_allclose(arr.positions, [0.1, 0.2, 0.3, 0.4, 0.5])
    # the muzzle probe's arrival is the exit time (to its noise, 0.5 us)
    assert abs(arr.times[-1] - truth["exit_time_s"]) < 5 * 0.5e-6
    assert truth["k_r"] == 2e6 and truth["noise"]["wear_m"] == 10e-6


def test_cli_fit_json_intervals_and_plot(cli_fit, wear_files):
    rc, out, plot = cli_fit
    assert rc == 0
    result = json.loads(out)  # exactly one JSON object on stdout
    from jaxrail.cli.fit import JSON_KEYS, JSON_OPTIONAL_KEYS

    assert JSON_KEYS <= set(result) <= JSON_KEYS | JSON_OPTIONAL_KEYS, set(result) ^ JSON_KEYS  # the documented keys
    assert set(result["estimates"]) == {"K_w", "lambda"} and result["nuisance"] == {}
    names = {"K_w"}
    assert set(result["intervals_95"]) == names == set(result["identified"]) == set(result["intervals_68"])
    assert result["converged"] is True and result["result"] == "converged" and result["wear"] is True
    assert result["kr"] == "known" and result["k_r_held"] == 2e6  # docs/model.md M9: the scenario's k_r
    assert result["n_wear"] == 2 and result["n_probes"] == 5
    assert result["priors"]["K_w"] == {"kind": "log_uniform", "low": 1e-3, "high": 1.0}
    for n in names:
        lo95, hi95 = result["intervals_95"][n]
        lo68, hi68 = result["intervals_68"][n]
        assert lo95 < lo68 < result["estimates"][n] < hi68 < hi95, n  # nested, around the estimate
    truth = json.loads((wear_files / "truth.json").read_text())
    assert 0.85 < result["reduced_chi2"] < 1.15  # the stated noise is the noise in the files
    assert set(result["chi2_parts"]) == {"current", "arrivals", "wear"}
    w = result["prediction"]["wear"]
    assert abs(w["front_right"] - truth["wear"]["front_right"]) < 5 * 10e-6
    # the log-uniform priors of K_w and lambda are flat in the fitted log: the loss is half chi^2
    assert result["loss"] == pytest.approx(0.5 * result["chi2"], rel=1e-12)
    assert result["chi2"] == pytest.approx(sum(result["chi2_parts"].values()), rel=1e-12)
    assert plot.stat().st_size > 10_000


def test_interval_ends_are_where_the_profile_crosses(cli_fit):
    """Each reported end of the 68% and 95% intervals (K_w's here) is a
    crossing of the refitted profile: among the profile points the fit
    computed (the JSON's `profile`), two lie within the root finder's
    tolerance of the end, one below the level (0.5, 1.92) and one at or
    above it. (A property of the root finding, whichever minima the refits
    found.)"""
    from jaxrail.fitting.intervals import XTOL, half_quantile

    result = json.loads(cli_fit[1])
    for n in result["intervals_95"]:
        prof = result["profile"][n]
        phi, delta = np.array(prof["phi"]), np.array(prof["delta_loss"])
        ref = {"K_w": 0.05, "lambda": 0.01}[n]  # the scenario's value: phi = ln(value / reference)
        for level in ("68", "95"):
            q = half_quantile(int(level) / 100)
            bounds = (result["priors"][n]["low"], result["priors"][n]["high"])
            for end in result[f"intervals_{level}"][n]:
                if any(end == pytest.approx(b, rel=1e-12) for b in bounds):
                    assert not result["identified"][n] or level == "68"  # open to the prior: said so at 95%
                    continue
                x = np.log(end / ref)
                near = np.abs(phi - x) <= 2 * XTOL
                assert np.any(near & (delta < q)) and np.any(near & (delta >= q)), (n, level, end)


def test_intervals_option():
    from jaxrail.cli.fit import _intervals

    assert _intervals("all") is None and _intervals("none") == [] and _intervals("K_w, lambda") == ["K_w", "lambda"]


def test_cli_fit_not_converged_exits_1_with_its_json(wear_files, capsys):
    rc, out = _run_cli(_known_start_wear_args(wear_files) + ["--max-steps", "1", "--intervals", "none"])
    result = json.loads(out)
    assert rc == 1 and result["converged"] is False and "ran out of steps" in result["result"]
    assert "not converged" in capsys.readouterr().err


@pytest.mark.slow  # two CLI fits, each compiling its own programs: 504 s under pytest -n 2 (174 s alone)
def test_cli_k_r_known_by_default_and_prior_around_the_scenario(wear_files):
    """k_r (M4) is held at the scenario's value unless --kr prior, whose
    log-normal prior has the scenario's k_r as median (docs/model.md M9)."""
    from jaxrail.cli.fit import _kr_prior

    base = _fit_args(wear_files) + ["--max-steps", "2", "--intervals", "none", "--scan", "0"]
    held = json.loads(_run_cli(base + ["--set", "contact.k_r=1e6"])[1])
    assert held["kr"] == "known" and held["k_r_held"] == 1e6 and "k_r" not in held["estimates"]
    prior = json.loads(_run_cli(base + ["--kr", "prior"])[1])
    assert set(prior["estimates"]) == {"K_w", "lambda", "x0", "theta0", "k_r"}
    kr = prior["nuisance"]["k_r"]
    assert kr["prior"] == {
        "kind": "log_normal",
        "median": pytest.approx(2e6),
        "sigma_log": pytest.approx(np.log(2) / 2),
    }
    assert 0 < kr["std_error_relative"] <= np.log(2.0) / 2 * (1 + 1e-9)  # the data can only narrow the prior
    assert _kr_prior("1e6,0.5") == (1e6, 0.5)
    with pytest.raises(SystemExit):
        cli.main(base + ["--kr-prior", "1e6,-1"])


def test_priors_are_proper_overridable_and_checked():
    sc = load_scenario(example=4, overrides=SHORT)
    data = fit.Measurements(*(jnp.linspace(0, 1e-3, 20),) * 2, jnp.array([0.2, 0.4]), jnp.array([1e-3, 2e-3]), 1.0, 1.0)
    pr = fit.make_problem(sc, data)
    lo, hi = fit.DEFAULT_PRIORS["K_w"]
    np.testing.assert_allclose(pr.values(pr.lower)[0], lo) and np.testing.assert_allclose(pr.values(pr.upper)[0], hi)
    # the hidden truths lie inside with room to spare
    assert lo * 5 <= 0.01 and 0.1 * 5 <= hi
    assert fit.DEFAULT_PRIORS["lambda"][0] * 5 <= 0.006 and 0.02 * 4 <= fit.DEFAULT_PRIORS["lambda"][1]
    own = fit.make_problem(sc, data, priors={"K_w": (0.01, 0.5)})
    assert own.prior()["K_w"] == {"kind": "log_uniform", "low": pytest.approx(0.01), "high": pytest.approx(0.5)}
    assert float(own.log_prior(jnp.zeros(4))) == 0.0
    assert float(own.log_prior(jnp.array([np.log(0.6 / 0.05), 0, 0, 0]))) == -np.inf
    for bad, msg in [({"K_w": (0.1, 0.01)}, "low < high"), ({"K_w": (0.06, 0.5)}, "outside its prior range")]:
        with pytest.raises(fit.FitError, match=msg):
            fit.make_problem(sc, data, priors=bad)
    with pytest.raises(fit.FitError, match="not fitted"):
        fit.make_problem(sc, data, priors={"U0": (1.0, 2.0)})


def test_svd_covariance_reports_infinite_variance_along_a_null_direction():
    rng = np.random.default_rng(0)
    J = rng.standard_normal((50, 3))
    np.testing.assert_allclose(fit.svd_covariance(J), np.linalg.inv(J.T @ J), rtol=1e-10)
    J[:, 2] = J[:, 0] - J[:, 1]  # the third parameter moves the data like the first minus the second
    cov = fit.svd_covariance(J)
    assert np.all(np.isinf(np.diag(cov)))  # all three touch the null direction: none has a finite variance
    K = np.column_stack([J[:, :2], np.zeros(50)])  # a parameter the data do not see at all
    cov = fit.svd_covariance(K)
    assert np.isinf(cov[2, 2]) and np.all(np.isfinite(cov[:2, :2]))
    np.testing.assert_allclose(cov[:2, :2], np.linalg.inv(K[:, :2].T @ K[:, :2]), rtol=1e-10)


def test_known_starts_are_held():
    sc = load_scenario(example=4, overrides=SHORT)
    data = fit.Measurements(*(jnp.linspace(0, 1e-3, 20),) * 2, jnp.array([0.2, 0.4]), jnp.array([1e-3, 2e-3]), 1.0, 1.0)
    problem = fit.make_problem(sc, data, starts="known")
    assert problem.names == ("K_w", "lambda") and problem.nuisance == ()
    assert float(problem.start.x0) == pytest.approx(1e-4)
    assert float(problem.params.contact.k_r) == pytest.approx(2e6)  # the scenario's
    both = fit.make_problem(sc, data, ["K_w", "x0"])  # x0 named: fitted once, with its prior
    assert both.names == ("K_w", "x0", "theta0")
    np.testing.assert_array_equal(both.prior_weight, [0.0, 1.0, 1.0])
    # k_r: a nuisance parameter with a log-normal prior with --kr prior; named, fitted once with it
    kr = fit.make_problem(sc, data, ["K_w", "contact.k_r"], starts="known", k_r="prior", k_r_prior=(1e6, 0.5))
    assert kr.names == ("K_w", "k_r") and kr.nuisance == ("k_r",)
    np.testing.assert_allclose(kr.reference, [0.05, 1e6])
    np.testing.assert_allclose(kr.prior_weight, [0.0, 2.0])
    assert kr.prior()["k_r"] == {"kind": "log_normal", "median": pytest.approx(1e6), "sigma_log": pytest.approx(0.5)}
    free = fit.make_problem(sc, data, ["K_w", "contact.k_r"], starts="known")  # named, no prior
    assert free.names == ("K_w", "k_r") and free.nuisance == () and float(free.reference[1]) == pytest.approx(2e6)
    assert free.prior()["k_r"] == {"kind": "flat"}
    with pytest.raises(fit.FitError, match="k_r must be"):
        fit.make_problem(sc, data, k_r="fixed")
    with pytest.raises(fit.FitError, match="positive median"):
        fit.make_problem(sc, data, k_r="prior", k_r_prior=(1e6, 0.0))
    with pytest.raises(fit.FitError, match="wear.enabled = false"):
        wear = dataclasses.replace(data, wear=jnp.ones(1), sigma_wear=jnp.ones(1), wear_index=(0,))
        fit.make_problem(load_scenario(example=1, overrides=SHORT), wear, ["lambda"])


# --------------------------------------------------------------------------
# Slow: the recovery at full length, refits, profile
# --------------------------------------------------------------------------


@pytest.mark.slow
def test_recovery_full_barrel_with_wear():
    """The issue's configuration on jaxrail's own data: No.04, 2 kA, 0.5 us,
    12 probes every 0.25 m (the last at the muzzle), both corners' wear at
    10 um, the start a nuisance: ln K_w within 0.6 and ln lambda within 0.4
    of the truth (about three local standard deviations of these
    diagnostics, docs/fitting.md), and the 95% profile intervals no wider
    than x4 (K_w) and x2 (lambda)."""
    base = load_scenario(example=4)
    truth = base.with_overrides({"wear": {"K_w": 0.075}, "friction": {"lambda": 0.008}})
    s = synth.synthesize(truth, positions=np.arange(1, 13) * 0.25, seed=1)
    data = fit.Measurements.from_records(s.current, s.arrivals, 2e3, 0.5e-6, s.wear)
    r, iv = fit.fit_with_intervals(fit.make_problem(base, data), names=["K_w", "lambda"])
    assert r.converged
    assert abs(np.log(r.estimates["K_w"] / 0.075)) < 0.6 and abs(np.log(r.estimates["lambda"] / 0.008)) < 0.4
    (klo, khi), (llo, lhi) = iv["intervals"]["95"]["K_w"], iv["intervals"]["95"]["lambda"]
    assert khi / klo < 4 and lhi / llo < 2


@pytest.mark.slow
def test_laplace_errors_match_refits_and_profile(files):
    base = load_scenario(example=4, overrides=SHORT)
    problem = fit.make_problem(
        base, measurements(load_current(files / "current.csv"), load_arrivals(files / "bdot.csv")), k_r="known"
    )
    r = fit.fit(problem, progress=False)
    check = fit.resampled_refits(problem, r, n=16, seed=7, resample_starts=True)
    assert check["n"] >= 14
    for n in ("lambda", "x0"):
        assert 0.6 < check["ratio"][n] < 1.6, check  # 16 refits: the sample std is good to ~20%
    prof = fit.profile(
        problem, r, "K_w", r.estimates["K_w"] * np.exp(np.array([-1.0, 0.0, 1.0]) * r.std_errors_log["K_w"])
    )
    d = np.array(prof["delta_loss"])
    assert abs(d[1]) < 1e-3 and np.all(d[[0, 2]] > 0.25) and np.all(d[[0, 2]] < 1.0)  # Laplace: 0.5 at 1 se


def test_progress_only_on_a_terminal_and_not_with_tqdm_disable(monkeypatch):
    from jaxrail.fitting.least_squares import progress_enabled

    class Tty:
        def isatty(self):
            return True

        def write(self, text):
            return len(text)

    monkeypatch.delenv("TQDM_DISABLE", raising=False)
    monkeypatch.setattr("sys.stderr", Tty())
    assert progress_enabled()
    monkeypatch.setenv("TQDM_DISABLE", "1")
    assert not progress_enabled()
    monkeypatch.delenv("TQDM_DISABLE")
    monkeypatch.setattr("sys.stderr", io.StringIO())  # a file or pipe: no progress
    assert not progress_enabled()
