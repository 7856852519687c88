"""NUTS through the simulation (jaxrail.fitting.posterior, `jaxrail fit
--posterior`): the sampler wrapper against distributions with known moments,
the bounded-parameter transform, the netCDF and corner plot it writes, and
(slow) the CLI's JSON through the simulation."""

from __future__ import annotations

import json

import jax.numpy as jnp
import numpy as np
import pytest

from jaxrail.fitting import posterior


def test_nuts_recovers_a_correlated_gaussian(tmp_path):
    cov = np.array([[1.0, 0.9, 0.0], [0.9, 1.0, -0.3], [0.0, -0.3, 0.5]])
    prec = jnp.asarray(np.linalg.inv(cov))
    mean = np.array([1.0, -2.0, 0.5])

    def logdensity(z):
        d = z - mean
        return -0.5 * d @ prec @ d

    out = posterior.nuts(logdensity, mean, cov, draws=400, chains=4, warmup=100, seed=3)
    z = out["z"].reshape(-1, 3)
    assert out["diverging"].sum() == 0
    # Monte Carlo error of the mean with ~hundreds of effective draws: sd / sqrt(400) ~ 0.05
    np.testing.assert_allclose(z.mean(axis=0), mean, atol=0.2)
    np.testing.assert_allclose(np.cov(z.T), cov, atol=0.2)
    post = posterior.Posterior(
        ("a", "b", "c"),
        z.reshape(4, 400, 3),
        out["diverging"],
        out["acceptance"],
        out["n_steps"],
        out["step_size"],
        100,
        0.0,
    )
    s = post.summary()
    assert all(s["rhat"][n] < 1.05 for n in "abc") and all(s["ess_bulk"][n] > 200 for n in "abc"), s
    lo, hi = s["intervals_95"]["a"]
    assert lo == pytest.approx(mean[0] - 1.96, abs=0.3) and hi == pytest.approx(mean[0] + 1.96, abs=0.3)
    # what --posterior-out and --plot write: the draws round-trip through netCDF; a corner plot
    post.to_netcdf(tmp_path / "post.nc")
    idata = posterior._arviz().from_netcdf(str(tmp_path / "post.nc"))
    np.testing.assert_array_equal(idata.posterior["b"].values, z.reshape(4, 400, 3)[..., 1])
    from jaxrail.fitting.plots import plot_corner

    plot_corner(post, tmp_path / "corner.png", truths=dict(zip("abc", mean)))
    assert (tmp_path / "corner.png").stat().st_size > 10_000


def test_bounded_transform_gives_the_uniform_prior():
    """A flat density on [lo, hi] in phi, sampled in z with the log-Jacobian:
    the phi draws are uniform (mean and variance of U(lo, hi))."""
    t = posterior._Transform(jnp.array([-1.0]), jnp.array([3.0]), jnp.array([True]))
    z = jnp.array([0.3])
    np.testing.assert_allclose(t.z(t.phi(z)), z, rtol=1e-12)
    out = posterior.nuts(t.log_jacobian, np.zeros(1), np.eye(1) * 3.0, draws=1000, chains=4, warmup=100, seed=1)
    phi = np.asarray(t.phi(jnp.asarray(out["z"]))).ravel()
    assert phi.min() >= -1.0 and phi.max() <= 3.0
    assert abs(phi.mean() - 1.0) < 0.15 and abs(phi.var() / (16 / 12) - 1) < 0.15


@pytest.mark.slow  # ~10 min on one core, most of it compiling NUTS's reverse-mode gradients through the solve
def test_cli_posterior_json_netcdf_and_corner(wear_files, tmp_path):
    import contextlib
    import io

    from jaxrail import cli
    from jaxrail.fitting.posterior import _arviz

    f = wear_files
    nc, plot = tmp_path / "post.nc", tmp_path / "fit.png"
    args = ["fit", "--example", "4", "--current", str(f / "current.csv"), "--bdot", str(f / "bdot.csv")]
    args += ["--wear", str(f / "wear.csv"), "--set", "launcher.L_b=0.5", "--json", "--intervals", "none"]
    args += [
        "--posterior",
        "4",
        "--warmup",
        "2",
        "--max-tree-depth",
        "2",
        "--chains",
        "2",
        "--posterior-out",
        str(nc),
        "--plot",
        str(plot),
    ]
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = cli.main(args)
    result = json.loads(out.getvalue())
    assert rc == 0
    post = result["posterior"]
    names = {"K_w", "lambda", "x0", "theta0"}
    assert 1 <= post["mean_leapfrog_steps"] <= 3  # --max-tree-depth 2: at most 2^2 - 1 per draw
    assert post["draws"] == 4 and post["chains"] == 2 and isinstance(post["divergences"], int)
    for key in ("rhat", "ess_bulk", "ess_tail", "intervals_95"):
        assert set(post[key]) == names
    for n in names:
        lo, hi = post["intervals_95"][n]
        assert lo < hi
    idata = _arviz().from_netcdf(str(nc))
    assert idata.posterior["K_w"].shape == (2, 4)
    assert (tmp_path / "fit_corner.png").stat().st_size > 10_000
