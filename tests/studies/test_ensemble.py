"""Monte Carlo ensembles (jaxrail.studies.ensemble): determinism whatever the chunk
size, devices, resume or dask cluster; resilience to failed launches and to a
SIGKILL; refusal to resume a changed configuration.

Tiny ensembles of No.04 physics on a 0.5 m barrel with 4 engine lanes keep
the file fast; every test shares the same compiled shapes where it can.
"""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

from jaxrail.errors import ConfigError, ResumeError
from jaxrail.scenario.config import load_scenario
from jaxrail.solve.results import AT_MUZZLE, ResultCode
from jaxrail.studies.checkpoint import checkpoint_dir
from jaxrail.studies.dataset import load_ensemble
from jaxrail.studies.ensemble import run_ensemble

SHORT = ["launcher.L_b=0.5"]
LANES = 4
N = 16


@pytest.fixture(scope="module")
def scenario():
    return load_scenario(example=4, overrides=SHORT)


@pytest.fixture(scope="module")
def reference(scenario, tmp_path_factory):
    """An uninterrupted run: chunk 8, one device, written to a file."""
    out = tmp_path_factory.mktemp("ref") / "ref.nc"
    ens = run_ensemble(scenario, N, seed=5, chunk=8, lanes=LANES, out=out, devices=1, progress=False)
    return ens, out


def assert_same_launches(a: xr.Dataset, b: xr.Dataset):
    assert set(a.data_vars) == set(b.data_vars)
    for k in a.data_vars:
        np.testing.assert_array_equal(a[k].values, b[k].values, err_msg=k)


def test_reference_file_is_complete(reference, scenario):
    ens, out = reference
    ds = load_ensemble(out)
    assert ds.sizes["launch"] == N and ens.computed == N
    assert not checkpoint_dir(out).exists()
    assert_same_launches(ds, ens.dataset)
    assert ds.attrs["seed"] == 5
    assert json.loads(ds.attrs["config_json"]) == scenario.config
    dists = {d["name"]: d for d in json.loads(ds.attrs["distributions_json"])}
    assert dists["start.x0"]["kind"] == "normal" and dists["start.x0"]["args_si"] == pytest.approx([0, 1e-4])
    assert ds["in_start_x0"].attrs["units"] == "m" and ds["in_start_x0"].attrs["varied"] == 1
    assert ds["in_start_v_x0"].attrs["varied"] == 0
    assert np.all(ds["result"].values == ResultCode.MUZZLE)
    # the random starts reach both sides: inputs recorded per launch as drawn
    assert np.std(ds["in_start_x0"].values) > 0
    assert set(np.unique(ds["lean_side"].values)) <= {-1, 0, 1}


@pytest.mark.parametrize("chunk, lanes", [(3, LANES), (16, 2)])
def test_chunk_size_and_lanes_change_no_number(reference, scenario, chunk, lanes):
    ens, out = reference
    other = run_ensemble(scenario, N, seed=5, chunk=chunk, lanes=lanes, devices=1, progress=False)
    assert_same_launches(other.dataset, ens.dataset)
    assert other.dataset.attrs == ens.dataset.attrs


def test_each_launch_matches_a_lone_run(reference, scenario):
    """Launch j of an ensemble is what a one-launch ensemble of its inputs gives."""
    ens, _ = reference
    ds = ens.dataset
    j = 11
    vary = [f"start.x0={float(ds['in_start_x0'][j])!r}", f"start.theta0={float(ds['in_start_theta0'][j])!r}"]
    lone = run_ensemble(scenario, 1, seed=0, vary=vary, chunk=8, lanes=LANES, devices=1, progress=False)
    for k in ("muzzle_velocity", "exit_time", "lean_mean", "wear_right", "num_steps"):
        assert lone.dataset[k].values[0] == ds[k].values[j], k


def test_failed_launches_are_flagged_and_the_rest_goes_on(reference):
    """A step budget that some launches exceed: they keep MAX_STEPS, every
    other launch is exactly as in the run without a budget."""
    ens, _ = reference
    ref = ens.dataset
    steps = ref["num_steps"].values
    budget = int(np.median(steps))
    sc = load_scenario(example=4, overrides=[*SHORT, f"solver.max_steps={budget}"])
    ds = run_ensemble(sc, N, seed=5, chunk=8, lanes=LANES, devices=1, progress=False).dataset
    over = steps > budget  # a launch needing exactly the budget still finishes
    assert over.any() and (~over).any()
    np.testing.assert_array_equal(ds["result"].values[over], ResultCode.MAX_STEPS)
    np.testing.assert_array_equal(ds["result"].values[~over], ResultCode.MUZZLE)
    for k in ("muzzle_velocity", "lean_mean", "num_steps", "x_exit"):
        np.testing.assert_array_equal(ds[k].values[~over], ref[k].values[~over], err_msg=k)
    # what the failed launches did not reach is NaN (lean_side missing), never a number
    for k in AT_MUZZLE:
        assert np.all(np.isnan(ds[k].values[over])), k
    assert np.all(ds["num_steps"].values[over] == budget) and np.all(ds["peak_current"].values[over] > 0)


def test_cli_exits_1_when_launches_fail(reference, capsys):
    """Issue 14, item 1: an ensemble with failed launches exits 1 and says
    so, unless --max-failed allows their fraction."""
    from jaxrail.cli import main

    ens, _ = reference
    budget = int(np.median(ens.dataset["num_steps"].values))
    args = ["ensemble", "--example", "4", "--set", SHORT[0], "--set", f"solver.max_steps={budget}", "--n", str(N)]
    args += ["--seed", "5", "--lanes", str(LANES), "--chunk", "8", "--devices", "1", "--no-progress", "--json"]
    assert main(args) == 1
    cap = capsys.readouterr()
    report = json.loads(cap.out)
    failed = report["failed"]
    assert 0 < failed < N and report["result_counts"]["max_steps"] == failed
    assert f"{failed} of {N} launches did not reach the muzzle" in cap.err and cap.err.count("\n") == 1
    assert main([*args, "--max-failed", str(failed / N)]) == 0
    assert capsys.readouterr().err == ""
    assert main([*args, "--max-failed", str((failed - 1) / N)]) == 1


def test_no_completed_launch_fails_whatever_max_failed(capsys):
    from jaxrail.cli._common import check_failed

    assert check_failed("ensemble", {"muzzle": 0, "no_exit": 8}, 1.0)
    err = capsys.readouterr().err
    assert "8 of 8 launches did not reach the muzzle (no_exit 8); no statistics" in err
    assert not check_failed("ensemble", {"muzzle": 7, "no_exit": 1}, 0.125)
    assert check_failed("ensemble", {"muzzle": 7, "failed": 1}, 0.1)


def test_gouging_thresholds_reach_the_engine(reference, scenario):
    """The short barrel stays below v_cr, so no launch gouges at the default
    thresholds; with v_g and the pressure thresholds lowered some do, at the
    speed and pressures asked for, and the configuration hash changes."""
    ens, _ = reference
    assert not ens.dataset["gouge_onset"].values.any()
    low = {"v_g": 300.0, "p_contact": 1e5, "p_impact": 1e5}
    ds = run_ensemble(scenario, 8, seed=5, chunk=8, lanes=LANES, devices=1, progress=False, thresholds=low).dataset
    onset = ds["gouge_onset"].values.astype(bool)
    assert onset.any()
    assert json.loads(ds.attrs["gouging_thresholds_json"])["v_g"] == 300.0
    assert ds.attrs["config_hash"] != ens.dataset.attrs["config_hash"]
    # every onset is at or above v_g, on the side it reports, past a threshold
    assert set(np.unique(ds["gouge_side"].values[onset])) <= {-1, 1}
    severe = (ds["gouge_contact_pressure"].values >= 1e5) | (ds["gouge_impact_pressure"].values >= 1e5)
    assert np.all(severe[onset])
    assert np.all(ds["gouge_position"].values[onset] >= ds["gouge_y_at_v_g"].values[onset])


def test_resume_of_a_finished_file(reference, scenario, tmp_path):
    ens, ref_out = reference
    out = tmp_path / "r.nc"
    out.write_bytes(ref_out.read_bytes())
    # a finished file of the same configuration is not recomputed ...
    again = run_ensemble(scenario, N, seed=5, chunk=8, lanes=LANES, out=out, resume=True, progress=False)
    assert again.computed == 0
    assert_same_launches(again.dataset, ens.dataset)
    # ... and one of another configuration is not taken for it
    with pytest.raises(ResumeError, match="different configuration"):
        run_ensemble(scenario, N, seed=6, chunk=8, lanes=LANES, out=out, resume=True, progress=False)


def test_partial_checkpoint_needs_resume_and_the_same_config(scenario, tmp_path):
    out = tmp_path / "p.nc"
    ckpt = checkpoint_dir(out)
    ckpt.mkdir()
    (ckpt / "manifest.json").write_text(json.dumps({"config_hash": "0" * 64}))
    with pytest.raises(ResumeError, match="pass --resume"):
        run_ensemble(scenario, N, seed=5, out=out, progress=False)
    with pytest.raises(ResumeError, match="different configuration"):
        run_ensemble(scenario, N, seed=5, out=out, resume=True, progress=False)


def test_bad_inputs_fail_before_any_launch(scenario):
    with pytest.raises(ConfigError, match="armature.m"):
        run_ensemble(scenario, 200, vary=["armature.m=normal(0.06,0.05)"], progress=False)
    with pytest.raises(ValueError, match="n must be"):
        run_ensemble(scenario, 0, progress=False)


def test_dask_local_cluster_gives_the_same_file(reference, scenario, tmp_path):
    distributed = pytest.importorskip("distributed")
    ens, ref_out = reference
    out = tmp_path / "dask.nc"
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False, dashboard_address=None) as c:
        with distributed.Client(c) as client:
            run_ensemble(scenario, N, seed=5, chunk=8, lanes=LANES, out=out, client=client, devices=1, progress=False)
    assert out.read_bytes() == ref_out.read_bytes()


# ----------------------------------------------------------- subprocesses


def _cli(args, env_extra=None, **kw):
    env = dict(os.environ, **(env_extra or {}))
    cmd = [
        sys.executable,
        "-c",
        "import sys; from jaxrail.cli import main; sys.exit(main())",
        "ensemble",
        "--example",
        "4",
        "--set",
        SHORT[0],
        *args,
    ]
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def test_two_host_devices_give_identical_results(reference, tmp_path):
    _, ref_out = reference
    out = tmp_path / "two.nc"
    args = ["--n", str(N), "--seed", "5", "--chunk", "8", "--lanes", str(LANES), "--out", str(out), "--json"]
    p = _cli([*args, "--devices", "2", "--no-progress"], {"XLA_FLAGS": "--xla_force_host_platform_device_count=2"})
    stdout, stderr = p.communicate(timeout=600)
    assert p.returncode == 0, stderr
    assert json.loads(stdout)["devices"] == 2
    assert out.read_bytes() == ref_out.read_bytes()


def test_sigkill_then_resume_gives_the_uninterrupted_file(reference, tmp_path):
    _, ref_out = reference
    out = tmp_path / "killed.nc"
    ckpt = checkpoint_dir(out)
    args = ["--n", str(N), "--seed", "5", "--chunk", "2", "--lanes", str(LANES), "--out", str(out)]
    p = _cli([*args, "--no-progress"])
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline and p.poll() is None:
        if ckpt.exists() and len(list(ckpt.glob("chunk-*.npz"))) >= 2:
            break
        time.sleep(0.01)
    assert p.poll() is None, "the run ended before it could be killed: " + p.communicate()[1]
    p.send_signal(signal.SIGKILL)
    p.communicate()
    assert p.returncode == -signal.SIGKILL
    assert not out.exists()
    kept = sorted(ckpt.glob("chunk-*.npz"))
    done = sum(int(f.stem.split("-")[2]) - int(f.stem.split("-")[1]) for f in kept)
    assert 0 < done < N

    # a changed configuration is refused, and leaves the checkpoint alone
    q = _cli([*args, "--resume", "--seed", "6"])
    _, stderr = q.communicate(timeout=600)
    assert q.returncode == 2 and "different configuration" in stderr and "Traceback" not in stderr
    assert sorted(ckpt.glob("chunk-*.npz")) == kept

    # resumed with another chunk size and lane count: only the missing launches are run
    q = _cli([*args, "--resume", "--chunk", "8", "--lanes", "8", "--json", "--no-progress"])
    stdout, stderr = q.communicate(timeout=600)
    assert q.returncode == 0, stderr
    report = json.loads(stdout)
    assert report["computed"] == N - done and report["completed"] == N
    assert not ckpt.exists()
    assert Path(out).read_bytes() == ref_out.read_bytes()


# ------------------------------------------------------------- the CLI


ENSEMBLE_KEYS = {
    "n", "completed", "failed", "gouging_probability", "gouging_probability_ci", "lean_right_fraction",
    "onset_position_quantiles", "wall_time", "trajectories_per_second", "mean_steps", "rtol", "atol",
}  # fmt: skip


def test_cli_json_contract_and_sweep(reference, capsys):
    from jaxrail.cli import main

    ens, _ = reference
    common = ["ensemble", "--example", "4", "--set", SHORT[0], "--seed", "5", "--lanes", str(LANES), "--chunk", "8"]
    assert main([*common, "--n", str(N), "--devices", "1", "--json", "--no-progress"]) == 0
    report = json.loads(capsys.readouterr().out)  # exactly one JSON object on stdout
    assert ENSEMBLE_KEYS <= set(report)
    assert (report["n"], report["completed"], report["failed"]) == (N, N, 0)
    assert report["mean_steps"] == pytest.approx(float(ens.dataset["num_steps"].values.mean()))
    assert report["lean_right_fraction"] == pytest.approx(float(np.mean(ens.dataset["lean_side"].values == 1)))
    assert len(report["gouging_probability_ci"]) == 2 and report["rtol"] == 1e-6 and report["atol"] == 1e-9

    sweep = ["--n", "8", "--devices", "1", "--sweep", "friction.mu_d=0.04,0.06", "--json", "--no-progress"]
    assert main([*common, *sweep]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["sweep_key"] == "friction.mu_d" and report["sweep_values"] == [0.04, 0.06]
    assert report["n"] == [8, 8] and len(report["gouging_probability"]) == 2


@pytest.mark.parametrize(
    "args, words",
    [
        (["--vary", "start.x0_mm=gauss(0,1)"], "unknown distribution"),
        (["--vary", "armature.m=normal(0.06,0.05)"], "armature.m"),
        (["--threshold", "p_gouge=1e8"], "--threshold"),
        (["--resume"], "--resume needs --out"),
        (["--devices", "64"], "devices"),
    ],
)
def test_cli_bad_input_is_one_line_exit_2(args, words, capsys):
    from jaxrail.cli import main

    code = main(["ensemble", "--example", "4", "--n", "200", "--no-progress", *args])
    err = capsys.readouterr().err
    assert code == 2 and words in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
