"""Monte Carlo ensembles (jaxrail.studies.ensemble): determinism whatever the chunk
size, devices, resume or dask cluster; resilience to failed launches and to a
SIGKILL; refusal to resume a changed configuration.

Tiny ensembles of No.04 physics on a 0.5 m barrel with 4 engine lanes keep
the file fast; every test shares the same compiled shapes where it can.
"""

import dataclasses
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
from jaxrail.studies.dataset import cf_problems, load_ensemble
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
    # each launch's side is M11's: the sign of its lean, "none" (0) below 1 um
    lean = ds["lean_mean"].values
    np.testing.assert_array_equal(ds["lean_side"].values, np.where(np.abs(lean) < 1e-6, 0, np.sign(lean)))
    assert {-1, 1} <= set(np.unique(ds["lean_side"].values))  # 9 left, 7 right, |lean| >= 2.9 um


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
    """The chunks on two dask worker processes: the spec is pickled across a
    process boundary, each worker runs the engine in its own JAX, and the
    outputs are pickled back; the file is byte-identical to the local run's.
    The workers inherit the environment (JAXRAIL_KERNEL_DIR for the fused
    kernels, JAXRAIL_CACHE_DIR) and use the CLI's persistent compilation
    cache: each compiles the engine (~20 s of CPU) only where the cache
    lacks it (~7 s with it)."""
    distributed = pytest.importorskip("distributed")
    from jaxrail.cli._common import enable_compilation_cache

    ens, ref_out = reference
    out = tmp_path / "dask.nc"
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0", scheduler_port=0
    ) as c:
        with distributed.Client(c) as client:
            pids = client.run(os.getpid)
            kernel_dirs = client.run(os.environ.get, "JAXRAIL_KERNEL_DIR")
            client.run(enable_compilation_cache)
            run_ensemble(scenario, N, seed=5, chunk=8, lanes=LANES, out=out, client=client, devices=1, progress=False)
    assert len(set(pids.values())) == 2 and os.getpid() not in pids.values()  # two other processes
    assert set(kernel_dirs.values()) == {os.environ.get("JAXRAIL_KERNEL_DIR")}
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


@pytest.mark.slow  # a second process compiling the chunk for two devices, 46 s; the engine: test_engine's two devices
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


# ------------------------------------- checkpoints, outputs, interrupts (issue 14)

CLI_ARGS = ["--seed", "5", "--chunk", "8", "--lanes", str(LANES), "--devices", "1", "--no-progress"]


def _ensemble_cli(*args):
    from jaxrail.cli import main

    return main(["ensemble", "--example", "4", "--set", SHORT[0], *args])


def _interrupt_after(monkeypatch, chunks: int):
    """Ctrl-C as the engine starts chunk number `chunks` + 1."""
    import jaxrail.studies.ensemble as E

    real, calls = E.run_launches, []

    def run_launches(*a, **kw):
        if len(calls) == chunks:
            raise KeyboardInterrupt
        calls.append(1)
        return real(*a, **kw)

    monkeypatch.setattr(E, "run_launches", run_launches)


def _partial(scenario, out, monkeypatch, seed=5, n=N, chunks=1):
    """A run of `out` stopped by Ctrl-C after `chunks` chunks of 8."""
    from jaxrail.errors import Interrupted

    _interrupt_after(monkeypatch, chunks)
    with pytest.raises(Interrupted, match=f"{chunks} chunk"):
        run_ensemble(scenario, n, seed=seed, chunk=8, lanes=LANES, out=out, devices=1, progress=False)
    monkeypatch.undo()
    return checkpoint_dir(out)


def test_ctrl_c_says_what_was_saved_then_resume_completes(reference, tmp_path, monkeypatch, capsys):
    """Item 12: Ctrl-C during an ensemble: one line saying what the
    checkpoint keeps and how to go on, exit 130; the resume runs the rest
    and writes the uninterrupted file."""
    _, ref_out = reference
    out = tmp_path / "int.nc"
    _interrupt_after(monkeypatch, 1)
    assert _ensemble_cli("--n", str(N), *CLI_ARGS, "--out", str(out)) == 130
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "Traceback" not in err
    assert f"interrupted: 1 chunk(s), 8 of {N} launches, are kept in {checkpoint_dir(out)}/" in err
    assert "--resume" in err and not out.exists()
    monkeypatch.undo()
    assert _ensemble_cli("--n", str(N), *CLI_ARGS, "--out", str(out), "--resume", "--json") == 0
    assert json.loads(capsys.readouterr().out)["computed"] == N - 8
    assert out.read_bytes() == ref_out.read_bytes()


def test_resume_refuses_a_chunk_of_another_run(scenario, tmp_path, monkeypatch, capsys):
    """Item 3: a chunk of a seed-8 run copied into a seed-7 run's checkpoint
    is refused, naming the chunk; nothing is computed."""
    ckpt7 = _partial(scenario, tmp_path / "s7.nc", monkeypatch, seed=7)
    ckpt8 = _partial(scenario, tmp_path / "s8.nc", monkeypatch, seed=8, n=24, chunks=2)
    name = "chunk-0000000008-0000000016.npz"
    (ckpt7 / name).write_bytes((ckpt8 / name).read_bytes())
    capsys.readouterr()
    assert _ensemble_cli("--n", str(N), *CLI_ARGS, "--seed", "7", "--out", str(tmp_path / "s7.nc"), "--resume") == 2
    err = capsys.readouterr().err.strip()
    assert f"{ckpt7 / name}: this chunk belongs to another run" in err and err.count("\n") == 0
    # a chunk renamed to another range is refused too
    (ckpt7 / name).unlink()
    (ckpt7 / "chunk-0000000000-0000000008.npz").rename(ckpt7 / name)
    with pytest.raises(ResumeError, match="holds launches 0-7, not those its name says"):
        run_ensemble(scenario, N, seed=7, chunk=8, lanes=LANES, out=tmp_path / "s7.nc", resume=True, progress=False)


@pytest.mark.parametrize("damage", ["truncated", "flipped byte", "zero-filled"])
def test_a_damaged_chunk_is_set_aside_and_run_again(reference, scenario, tmp_path, monkeypatch, capsys, damage):
    """Item 5: a damaged chunk (never unpickled) is named on stderr, set
    aside as .damaged and recomputed; the file is the uninterrupted one."""
    _, ref_out = reference
    out = tmp_path / "d.nc"
    ckpt = _partial(scenario, out, monkeypatch)
    chunk = ckpt / "chunk-0000000000-0000000008.npz"
    data = bytearray(chunk.read_bytes())
    if damage == "truncated":
        data = data[: len(data) // 2]
    elif damage == "flipped byte":
        data[len(data) // 3] ^= 0x40
    else:
        data = bytearray(len(data))
    chunk.write_bytes(bytes(data))
    capsys.readouterr()
    ens = run_ensemble(scenario, N, seed=5, chunk=8, lanes=LANES, out=out, resume=True, devices=1, progress=False)
    err = capsys.readouterr().err
    assert f"{chunk} is damaged" in err and "set aside as chunk-0000000000-0000000008.npz.damaged" in err
    assert ens.computed == N and out.read_bytes() == ref_out.read_bytes()


def test_stale_temporaries_are_cleaned_and_the_file_is_durable_before_the_checkpoint_goes(
    reference, scenario, tmp_path, monkeypatch
):
    """Item 16: the temporaries a kill left (beside the file, in the
    checkpoint) are removed on resume; the results file is fsynced, renamed
    and its folder fsynced before the checkpoint is deleted."""
    import os
    import shutil

    _, ref_out = reference
    out = tmp_path / "t.nc"
    ckpt = _partial(scenario, out, monkeypatch)
    stale = [tmp_path / ".t.nc.k1ll3d00.tmp", ckpt / ".chunk-0000000008-0000000016.npz.abcdefgh.tmp"]
    for p in stale:
        p.write_bytes(b"half written")
    events = []
    real_fsync, real_replace, real_rmtree = os.fsync, os.replace, shutil.rmtree

    def fsync(fd):
        events.append(("fsync", os.readlink(f"/proc/self/fd/{fd}")))
        return real_fsync(fd)

    def replace(a, b):
        events.append(("replace", str(b)))
        return real_replace(a, b)

    def rmtree(path, *a, **kw):
        events.append(("rmtree", str(path)))
        return real_rmtree(path, *a, **kw)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    monkeypatch.setattr(shutil, "rmtree", rmtree)
    run_ensemble(scenario, N, seed=5, chunk=8, lanes=LANES, out=out, resume=True, devices=1, progress=False)
    monkeypatch.undo()
    assert not any(p.exists() for p in stale) and out.read_bytes() == ref_out.read_bytes()
    final = events.index(("replace", str(out)))
    assert events[final - 1][0] == "fsync" and events[final - 1][1].endswith(".tmp")  # the file, before the rename
    assert events[final + 1] == ("fsync", str(tmp_path))  # the folder, after it
    assert events[final + 2 :] == [("rmtree", str(ckpt))]  # and only then the checkpoint


def test_a_second_run_on_the_same_out_is_refused_by_the_lock(scenario, tmp_path, monkeypatch):
    """Two identical runs on one --out: the second, even with --resume, is
    refused at once instead of redoing the first's work."""
    from jaxrail.errors import InputError
    from jaxrail.io.files import exclusive_lock

    out = tmp_path / "l.nc"
    _partial(scenario, out, monkeypatch)
    with exclusive_lock(out, "jaxrail ensemble") as lock:
        assert lock == tmp_path / "l.nc.lock"
        with pytest.raises(InputError, match=r"another jaxrail ensemble is writing it \(lock .*l\.nc\.lock, held by"):
            run_ensemble(scenario, N, seed=5, chunk=8, lanes=LANES, out=out, resume=True, progress=False)
    assert not (tmp_path / "l.nc.lock").exists()


def test_disk_full_at_the_final_write_keeps_the_checkpoint(reference, tmp_path, monkeypatch, capsys):
    """Item 10: the final write fails (the netCDF library's HDF error of a
    full disk): one line naming the file, exit 3, the checkpoint kept; a
    resume then writes the file without computing."""
    _, ref_out = reference
    out = tmp_path / "full.nc"

    def to_netcdf(self, *a, **kw):
        raise RuntimeError("NetCDF: HDF error")

    monkeypatch.setattr(xr.Dataset, "to_netcdf", to_netcdf)
    assert _ensemble_cli("--n", str(N), *CLI_ARGS, "--out", str(out)) == 3
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"jaxrail ensemble: error: could not write {out}: NetCDF: HDF error") and "\n" not in err
    assert f"2 chunk(s), {N} of {N} launches, are kept in {checkpoint_dir(out)}/" in err
    assert not out.exists() and not list(tmp_path.glob(".*.tmp"))
    monkeypatch.undo()
    assert _ensemble_cli("--n", str(N), *CLI_ARGS, "--out", str(out), "--resume", "--json") == 0
    assert json.loads(capsys.readouterr().out)["computed"] == 0
    assert out.read_bytes() == ref_out.read_bytes()


def test_out_is_checked_before_any_launch(tmp_path, capsys):
    """Item 9 and --force: an existing directory, /proc, an unrelated
    existing file are refused at once, naming the user's path."""
    unrelated = tmp_path / "notes.nc"
    unrelated.write_text("my notes")
    cases = [
        ([str(tmp_path)], f"--out {tmp_path}: is a directory"),
        (["/proc/x.nc"], "--out /proc/x.nc: cannot write in /proc"),
        ([str(unrelated)], f"--out {unrelated}: exists; pass --force to replace it"),
        ([str(unrelated), "--resume"], f"{unrelated}: exists but is not an ensemble file"),
    ]
    for args, words in cases:
        assert _ensemble_cli("--n", str(N), *CLI_ARGS, "--out", *args) == 2
        err = capsys.readouterr().err.strip()
        assert words in err and err.count("\n") == 0 and ".tmp" not in err, err
    assert unrelated.read_text() == "my notes"


def test_force_replaces_an_existing_file(reference, tmp_path, capsys):
    _, ref_out = reference
    out = tmp_path / "f.nc"
    out.write_text("old")
    assert _ensemble_cli("--n", str(N), *CLI_ARGS, "--out", str(out), "--force") == 0
    assert out.read_bytes() == ref_out.read_bytes()


def test_sizes_are_bounded_before_anything_is_allocated(scenario, monkeypatch, capsys):
    """Item 7: --n beyond memory is refused with how much and what to
    change; --chunk and --lanes beyond n are clamped to it (no call padded
    to 1e8 launches)."""
    import jaxrail.studies.ensemble as E

    assert _ensemble_cli("--n", "1000000000000", "--no-progress") == 2
    err = capsys.readouterr().err
    assert "--n 1000000000000" in err and "TiB of memory, more than the" in err and "lower --n" in err
    seen = []

    def run_launches(spec, indices, *, chunk=None, devices=None, progress=None):
        seen.append((spec.lanes, chunk, E.per_device_batch(chunk, 1, spec.lanes)))
        raise KeyboardInterrupt

    monkeypatch.setattr(E, "run_launches", run_launches)
    from jaxrail.errors import Interrupted

    with pytest.raises(Interrupted, match="nothing was saved"):
        run_ensemble(scenario, 8, chunk=10**8, lanes=10**8, devices=1, progress=False)
    assert seen == [(8, 8, 8)]


def test_every_variable_of_the_file_has_units_and_every_flag_its_meanings(reference):
    """The ensemble file's metadata (issue 14): units on each variable (the
    step counters "1"), CF flags on each code, Conventions; read back from
    the file itself."""
    _, out = reference
    ds = load_ensemble(out)
    assert cf_problems(ds) == []
    assert {"result", "lean_side", "gouge_side", "gouge_onset"} <= set(ds.data_vars)
    assert ds["num_accepted"].attrs["units"] == "1" and ds["gouge_position"].attrs["units"] == "m"
    assert ds["gouge_onset"].attrs["flag_meanings"] == "no_onset onset"
    import netCDF4

    with netCDF4.Dataset(out) as nc:
        assert nc["lean_side"].dtype == np.int8 and nc["lean_side"]._FillValue == -128


def test_the_check_finds_a_missing_unit(reference):
    ens, _ = reference
    ds = ens.dataset.copy()
    ds["num_rejected"].attrs["units"] = ""
    del ds["gouge_onset"].attrs["flag_meanings"]
    del ds.attrs["Conventions"]
    assert cf_problems(ds) == [
        "no Conventions attribute",
        "num_rejected has no units",
        "gouge_onset has no flag_values/flag_meanings pair",
    ]


def _no_compiler(monkeypatch):
    """This process as one without a C++ compiler: the kernels unavailable."""
    from jaxrail.solve import engine

    monkeypatch.setattr(engine, "kernels_unavailable", lambda: "no C++ compiler 'g++' found (set CXX)")


def test_the_kernels_setting_is_in_the_fingerprint(scenario):
    """Issue 15, item 4: the compiled lane kernels and XLA's evaluation agree
    to round-off only, so which one computed the launches is hashed."""
    from jaxrail.studies.spec import make_spec

    off = make_spec(scenario, 5, kernels="off")
    on = dataclasses.replace(off, kernels=True)  # (as where a compiler builds them)
    assert on.fingerprint()["kernels"] is True and off.fingerprint()["kernels"] is False
    assert on.config_hash() != off.config_hash()


def test_a_resume_with_the_other_kernels_setting_is_refused(reference, scenario, tmp_path, monkeypatch, capsys):
    """Issue 15, item 4: a checkpoint made with the kernels, resumed where
    --kernels resolves otherwise (off; auto on a machine without a compiler)
    is refused, saying which setting it was made with, before anything is
    computed; with the same setting it completes to the uninterrupted file."""
    from jaxrail.solve import engine

    if engine.kernels_unavailable() is not None:
        pytest.skip(f"needs the compiled kernels ({engine.kernels_unavailable()})")
    _, ref_out = reference
    out = tmp_path / "k.nc"
    ckpt = _partial(scenario, out, monkeypatch)
    assert json.loads((ckpt / "manifest.json").read_text())["fingerprint"]["kernels"] is True
    before = sorted(p.name for p in ckpt.iterdir())
    assert _ensemble_cli("--n", str(N), *CLI_ARGS, "--out", str(out), "--resume", "--kernels", "off") == 2
    err = capsys.readouterr().err.strip()
    assert "computed with --kernels on, this run's resolve to --kernels off" in err and err.count("\n") == 0
    _no_compiler(monkeypatch)  # auto, where the kernels cannot be built: XLA's evaluation, refused too
    with pytest.raises(ResumeError, match="resume with --kernels on on a machine with a C"):
        run_ensemble(scenario, N, seed=5, chunk=8, lanes=LANES, out=out, resume=True, devices=1, progress=False)
    monkeypatch.undo()
    assert sorted(p.name for p in ckpt.iterdir()) == before  # nothing computed, nothing set aside
    assert _ensemble_cli("--n", str(N), *CLI_ARGS, "--out", str(out), "--resume", "--kernels", "on") == 0
    assert out.read_bytes() == ref_out.read_bytes()


def test_kernels_on_without_a_compiler_is_one_line_exit_2(monkeypatch, capsys, tmp_path):
    _no_compiler(monkeypatch)
    assert _ensemble_cli("--n", "4", *CLI_ARGS, "--kernels", "on", "--out", str(tmp_path / "x.nc")) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "--kernels on: the compiled lane kernels cannot be used: no C++ compiler" in err
    assert not (tmp_path / "x.nc").exists() and not checkpoint_dir(tmp_path / "x.nc").exists()


def test_a_worker_without_the_kernels_refuses_a_kernels_run(scenario, monkeypatch):
    """A dask worker (any process running a spec's launches) that cannot
    build the kernels a spec records refuses instead of running XLA's
    evaluation into the same file."""
    from jaxrail.errors import InputError
    from jaxrail.studies.ensemble import run_launches
    from jaxrail.studies.spec import make_spec

    spec = dataclasses.replace(make_spec(scenario, 5, lanes=LANES, kernels="off"), kernels=True)
    _no_compiler(monkeypatch)
    with pytest.raises(InputError, match="rerun with --kernels off"):
        run_launches(spec, np.arange(4), devices=1)


class _Stream:
    def __init__(self, tty):
        self.tty = tty

    def isatty(self):
        return self.tty


@pytest.mark.parametrize(
    "requested, tty, env, shown",
    [
        (True, True, None, True),
        (True, False, None, False),  # stderr a file or a pipe
        (False, True, None, False),  # --no-progress
        (True, True, "1", False),
        (True, True, "True", False),
        (True, True, "0", True),
        (True, True, "", True),
    ],
)
def test_the_progress_bar_only_on_a_terminal_without_tqdm_disable(monkeypatch, requested, tty, env, shown):
    """Issue 15, item 6: the switch, not the timing."""
    from jaxrail.studies.ensemble import progress_enabled

    monkeypatch.delenv("TQDM_DISABLE", raising=False)
    if env is not None:
        monkeypatch.setenv("TQDM_DISABLE", env)
    assert progress_enabled(requested, _Stream(tty)) is shown


def test_the_progress_bar_moves_within_a_chunk_and_says_compiling(scenario, monkeypatch):
    """Issue 15, item 6: a chunk of more than CALL_PER_DEVICE launches per
    device is run as several engine calls, the bar advanced after each, and
    says it is compiling during a shape's first call; the launches are
    bit-identical to one call of the whole chunk."""
    import jaxrail.studies.ensemble as E
    from jaxrail.studies.spec import make_spec

    class Bar:
        def __init__(self):
            self.events = []

        def update(self, k):
            self.events.append(k)

        def set_postfix_str(self, text, refresh=True):
            self.events.append(text)

    spec = make_spec(scenario, 5, lanes=LANES)
    whole = E.run_launches(spec, np.arange(8), chunk=8, devices=1)  # one call (the reference's shape)
    monkeypatch.setattr(E, "CALL_PER_DEVICE", 4)
    monkeypatch.setattr(E, "_compiled", set())
    bar = Bar()
    parts = E.run_launches(spec, np.arange(8), chunk=8, devices=1, progress=bar)
    assert bar.events == ["compiling (first call)", "", 4, 4]
    for k in whole:
        np.testing.assert_array_equal(parts[k], whole[k], err_msg=k)
