"""The command line: --json contract, files written, one-line errors with exit 2."""

import json
import math
import subprocess
import sys

import pytest
import xarray as xr

from jaxrail.cli import main
from jaxrail.solve.results import AT_MUZZLE

SIMULATE_KEYS = {
    "muzzle_velocity",
    "exit_time",
    "peak_current",
    "x_exit",
    "theta_exit",
    "wear_right",
    "wear_left",
    "max_abs_x",
    "max_abs_theta",
    "lean_side",
    "num_steps",
}
SHORT = ["--set", "launcher.L_b=0.5"]  # a short barrel keeps the test fast


def test_simulate_json_out_and_plot(tmp_path, capsys):
    out, png = tmp_path / "run.nc", tmp_path / "run.png"
    assert main(["simulate", "--example", "4", *SHORT, "--json", "--out", str(out), "--plot", str(png)]) == 0
    stdout = capsys.readouterr().out
    summary = json.loads(stdout)  # exactly one JSON object
    assert SIMULATE_KEYS <= set(summary)
    assert summary["lean_side"] in ("right", "left", "none") and summary["result"] == "muzzle"
    assert 0 < summary["exit_time"] < 3e-3 and summary["muzzle_velocity"] > 100
    ds = xr.open_dataset(out)
    assert ds["x"].attrs["units"] == "m" and ds["current"].attrs["units"] == "A"
    assert ds.attrs["Conventions"].startswith("CF-") and all(v.attrs.get("units") for v in ds.variables.values())
    assert json.loads(ds.attrs["config_json"])["launcher"]["L_b"] == 0.5
    assert float(ds["y"][-1]) == pytest.approx(0.5, rel=1e-9)
    assert json.loads(ds.attrs["summary_json"])["num_steps"] == summary["num_steps"]
    ds.close()
    assert png.stat().st_size > 10_000


def test_config_show_json_lists_every_default_with_units(capsys):
    assert main(["config", "show", "--example", "8", "--json"]) == 0
    obj = json.loads(capsys.readouterr().out)
    assert obj["config"]["hump"]["rails"] == "both"
    assert obj["units"]["armature"]["J"] == "kg m^2"
    assert obj["bounds"]["start"]["theta0"] == [-0.1, 0.1] and obj["bounds"]["friction"]["mu_s"] == [0, 1]
    assert set(obj["config"]) == set(obj["units"])
    for section, keys in obj["config"].items():
        assert set(keys) == set(obj["units"][section])


@pytest.mark.parametrize(
    "args, needle",
    [
        (["simulate", "--config", "/no/such.toml"], "/no/such.toml"),
        (["simulate", "--set", "armature.m=-1"], "armature.m"),
        (["simulate", "--example", "99"], "example"),
        (["simulate", "--rtol", "-1"], "--rtol"),
        (["simulate", "--bogus"], "--bogus"),
    ],
)
def test_bad_input_one_line_exit_2(args, needle, capsys):
    with pytest.raises(SystemExit) as e:
        sys.exit(main(args))
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and "\n" not in err and "Traceback" not in err


def test_console_script_reports_bad_config_without_traceback(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[armature]\nm = 0\n")
    cmd = [sys.executable, "-m", "jaxrail", "simulate", "--config", str(bad)]
    r = subprocess.run(cmd, capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stdout == ""
    assert r.stderr.strip().count("\n") == 0 and "armature.m must be > 0" in r.stderr


BASIN_KEYS = {
    "n", "shape", "completed", "failed", "lean_right_fraction", "lean_left_fraction", "lean_none_fraction",
    "wall_time", "out", "plot",
}  # fmt: skip


def test_basin_json_map_and_figure(tmp_path, capsys):
    """`jaxrail basin` on 2 x 4 grids of No.04 starts (0.5 m barrel): the grid
    in SI, a centred one in exact mirror pairs, hence a mirror-symmetric map;
    the JSON fractions are those of the file's map (on a grid off the centre,
    where the two sides' fractions differ)."""
    import numpy as np

    out, png = tmp_path / "basin.nc", tmp_path / "basin.png"
    args = ["basin", "--example", "4", *SHORT, "--x0-mm=-0.1,0.1,4", "--theta0-deg=-0.1,0.1,2"]
    args += ["--lanes", "4", "--devices", "1", "--no-progress", "--json", "--out", str(out), "--plot", str(png)]
    assert main(args) == 0
    summary = json.loads(capsys.readouterr().out)  # exactly one JSON object
    assert set(summary) == BASIN_KEYS
    assert (summary["n"], summary["shape"], summary["completed"], summary["failed"]) == (8, [2, 4], 8, 0)
    assert (summary["out"], summary["plot"]) == (str(out), str(png)) and summary["wall_time"] > 0
    with xr.open_dataset(out) as ds:
        x0, theta0 = ds["x0"].values, ds["theta0"].values
        side, lean = ds["lean_side"].values, ds["lean_mean"].values
        wear, result = ds["wear_difference"].values, ds["result"].values
        assert ds["x0"].attrs["units"] == "m" and ds["theta0"].attrs["units"] == "rad"
        assert json.loads(ds.attrs["config_json"])["launcher"]["L_b"] == 0.5
    np.testing.assert_allclose(x0, np.array([-0.1, -0.1 / 3, 0.1 / 3, 0.1]) * 1e-3, rtol=1e-12)
    np.testing.assert_allclose(theta0, np.radians([-0.1, 0.1]), rtol=1e-12)
    np.testing.assert_array_equal(x0, -x0[::-1])  # exact mirror pairs
    np.testing.assert_array_equal(theta0, -theta0[::-1])
    assert side.shape == (2, 4) and np.all(result == 0)
    np.testing.assert_array_equal(side, np.where(np.abs(lean) < 1e-6, 0, np.sign(lean)))  # M11
    np.testing.assert_array_equal(side, -side[::-1, ::-1])  # mirrored starts, mirrored motion
    np.testing.assert_allclose(lean, -lean[::-1, ::-1], rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(wear, -wear[::-1, ::-1], rtol=1e-6, atol=1e-12)
    assert set(np.unique(side)) == {-1, 1}
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    # a grid off the centre (the same engine shapes: no new compilation)
    args = ["basin", "--example", "4", *SHORT, "--x0-mm=0.1,0.2,4", "--theta0-deg=0.1,0.2,2"]
    args += ["--lanes", "4", "--devices", "1", "--no-progress", "--json", "--out", str(out)]
    assert main(args) == 0
    summary = json.loads(capsys.readouterr().out)
    with xr.open_dataset(out) as ds:
        np.testing.assert_allclose(ds["x0"].values, np.linspace(0.1e-3, 0.2e-3, 4), rtol=1e-12)
        side, lean = ds["lean_side"].values, ds["lean_mean"].values
    np.testing.assert_array_equal(side, np.where(np.abs(lean) < 1e-6, 0, np.sign(lean)))
    assert np.mean(side == 1) != np.mean(side == -1)  # so that a swap of the two would show
    for key, value in (("right", 1), ("left", -1), ("none", 0)):
        assert summary[f"lean_{key}_fraction"] == np.mean(side == value), key
    assert summary["plot"] is None


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--x0-mm=0.2,-0.2,5"], "--x0-mm"),  # LO > HI
        (["--theta0-deg=-0.1,0.1,0"], "--theta0-deg"),  # N < 1
        (["--x0-mm", "0.1,0.2"], "--x0-mm"),  # no N
        (["--lanes", "0"], "--lanes"),
        (["--set", "armature.m=-1"], "armature.m"),
        (["--devices", "64"], "devices"),
    ],
)
def test_basin_bad_input_one_line_exit_2(args, needle, capsys):
    base = ["basin", "--example", "4", *SHORT, "--x0-mm=-0.1,0.1,2", "--theta0-deg=0,0,1", "--no-progress"]
    with pytest.raises(SystemExit) as e:
        sys.exit(main([*base, *args]))
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and "\n" not in err and "Traceback" not in err


def test_launch_short_of_the_muzzle_prints_null_and_exits_1(tmp_path, capsys):
    """Issue 14, item 1: t_max passes before the muzzle. Nothing it did not
    reach is printed or stored as a number; stderr says so; exit 1. The
    trajectory it ran is still written, marked with its result."""
    out, png = tmp_path / "short.nc", tmp_path / "short.png"
    args = ["simulate", "--example", "4", "--set", "solver.t_max=1e-4", "--out", str(out), "--plot", str(png)]
    assert main([*args, "--json"]) == 1
    cap = capsys.readouterr()
    summary = json.loads(cap.out)
    assert summary["result"] == "no_exit"
    assert all(summary[k] is None for k in AT_MUZZLE)
    assert summary["peak_current"] > 0 and summary["max_abs_x"] > 0 and summary["num_steps"] > 0
    err = cap.err.strip()
    assert "\n" not in err and "did not reach the muzzle" in err and "no_exit" in err
    with xr.open_dataset(out) as ds:
        assert ds.attrs["summary_result"] == "no_exit"
        assert math.isnan(ds.attrs["summary_muzzle_velocity"]) and math.isnan(ds.attrs["summary_exit_time"])
        assert json.loads(ds.attrs["summary_json"])["muzzle_velocity"] is None
    assert png.stat().st_size > 10_000


def test_table_shows_a_dash_for_what_was_not_reached(capsys):
    assert main(["simulate", "--example", "4", "--set", "solver.max_steps=10"]) == 1
    cap = capsys.readouterr()
    rows = dict(line.split(None, 1) for line in cap.out.splitlines())
    assert rows["result"] == "max_steps" and rows["num_steps"] == "10"
    assert all(rows[k] == "-" for k in AT_MUZZLE)
    assert "solver steps" in cap.err and cap.err.count("\n") == 1


def test_basin_counts_failed_starts_and_exits_1(tmp_path, monkeypatch, capsys):
    """A basin map whose starts partly failed: the fractions are over the
    completed starts, the failed ones are counted and blank in the figure,
    and the command exits 1 unless --max-failed allows them."""
    import numpy as np

    from jaxrail.studies import basin

    def fake_basin_map(scenario, x0, theta0, **kw):
        shape = (len(theta0), len(x0))
        result = np.array([[0, 0], [0, 1]], dtype=np.int8)
        side = np.where(result == 0, np.array([[1.0, -1.0], [1.0, 0.0]]), np.nan).astype(np.float32)
        lean = np.where(result == 0, 1e-5 * side, np.nan)
        dims = ("theta0", "x0")
        data = {"lean_side": (dims, side), "lean_mean": (dims, lean), "result": (dims, result)}
        data.update(wear_difference=(dims, lean), muzzle_velocity=(dims, np.where(result == 0, 800.0, np.nan)))
        assert shape == result.shape
        return xr.Dataset(data, coords={"x0": ("x0", x0), "theta0": ("theta0", theta0)})

    monkeypatch.setattr(basin, "basin_map", fake_basin_map)
    png = tmp_path / "b.png"
    args = ["basin", "--example", "4", "--x0-mm=-0.1,0.1,2", "--theta0-deg=-0.1,0.1,2", "--json"]
    assert main([*args, "--plot", str(png)]) == 1
    cap = capsys.readouterr()
    report = json.loads(cap.out)
    assert (report["completed"], report["failed"], report["result_counts"]["no_exit"]) == (3, 1, 1)
    assert report["lean_right_fraction"] == pytest.approx(2 / 3)
    assert "1 of 4 launches did not reach the muzzle" in cap.err
    assert png.stat().st_size > 1000
    assert main([*args, "--max-failed", "0.25"]) == 0


def test_fifo_and_device_inputs_are_refused_without_hanging(tmp_path):
    """Issue 14, item 8: a FIFO with no writer as --config or fit --current,
    /dev/zero as --config: one line, exit 2, at once (the timeout catches a
    hang)."""
    import os

    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    good = tmp_path / "a.csv"
    good.write_text("position_m,arrival_time_s\n1,1e-3\n2,2e-3\n")
    runs = [
        (["simulate", "--config", str(fifo)], "is a FIFO"),
        (["simulate", "--config", "/dev/zero"], "is a character device"),
        (["fit", "--example", "4", "--current", str(fifo), "--bdot", str(good)], "is a FIFO"),
    ]
    for args, words in runs:
        r = subprocess.run([sys.executable, "-m", "jaxrail", *args], capture_output=True, text=True, timeout=120)
        assert r.returncode == 2 and words in r.stderr and r.stderr.count("\n") == 1, (args, r.stderr[-500:])


def test_output_paths_are_checked_before_the_launch(tmp_path, capsys):
    """Items 9 and 11: a directory, /proc, an unknown figure format and an
    existing file (without --force) are refused at once, naming the user's
    path; a figure without a suffix is a PNG whose real name is reported."""
    existing = tmp_path / "old.nc"
    existing.write_text("keep me")
    cases = [
        (["--out", str(tmp_path)], f"--out {tmp_path}: is a directory"),
        (["--out", "/proc/x.nc"], "--out /proc/x.nc: cannot write in /proc"),
        (["--out", "/dev/null"], "--out /dev/null: exists and is not a regular file"),
        (["--plot", str(tmp_path / "a.xyz")], "matplotlib cannot write the format 'xyz'"),
        (["--out", str(existing)], f"--out {existing}: exists; pass --force to replace it"),
    ]
    for args, words in cases:
        assert main(["simulate", "--example", "4", *SHORT, *args]) == 2
        err = capsys.readouterr().err.strip()
        assert words in err and err.count("\n") == 0 and ".tmp" not in err, err
    assert existing.read_text() == "keep me"
    noext = tmp_path / "noext"
    assert main(["simulate", "--example", "4", *SHORT, "--plot", str(noext)]) == 0
    err = capsys.readouterr().err
    assert f"figure written to {noext}.png" in err
    assert (tmp_path / "noext.png").read_bytes()[:4] == b"\x89PNG" and not noext.exists()
    assert main(["simulate", "--example", "4", *SHORT, "--plot", str(noext)]) == 2  # it exists now
    assert main(["simulate", "--example", "4", *SHORT, "--plot", str(noext), "--force"]) == 0


def test_sizes_beyond_memory_are_refused_before_allocating(tmp_path, capsys):
    """Item 7: simulate's n_save and max_steps, synth's --dt."""
    for args, words in [
        (["simulate", "--set", "solver.n_save=1000000000"], "solver.n_save = 1000000000"),
        (["simulate", "--set", "solver.max_steps=2000000000"], "solver.max_steps = 2000000000"),
        (["synth", "--example", "4", "--out", str(tmp_path / "s"), "--dt", "1e-12"], "raise --dt"),
    ]:
        assert main(args) == 2
        err = capsys.readouterr().err.strip()
        assert words in err and "of memory, more than the" in err and err.count("\n") == 0, err
    assert not (tmp_path / "s").exists()


@pytest.mark.parametrize("redirect, words", [(">&-", "standard output is closed"), ("> /dev/full", "No space")])
def test_stdout_that_cannot_take_the_result(redirect, words):
    """Item 15: a closed stdout or /dev/full: an error naming stdout, exit
    3 (never the bad-input code, never an empty name)."""
    cmd = f"{sys.executable} -m jaxrail config show --json {redirect}"
    r = subprocess.run(["bash", "-c", cmd], stderr=subprocess.PIPE, text=True)
    assert r.returncode == 3 and words in r.stderr and r.stderr.count("\n") == 1, r.stderr
    assert ": :" not in r.stderr


def test_a_broken_pipe_ends_quietly():
    cmd = [sys.executable, "-m", "jaxrail", "config", "show", "--json"]
    with subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE) as p:
        p.stdout.close()  # the reader is gone before the result is written
        err = p.stderr.read()
    assert p.returncode == 3 and err == b""


def test_counts_accept_integral_floats_and_every_grid_start_is_bounded(capsys):
    """`--n 1e12` is the integer it says (then refused by its memory); a
    basin grid is held to the scenario's bounds (a start outside the bore)
    and to memory; thresholds to what a pressure or speed can be."""
    from jaxrail.cli._common import int_in, positive_int

    assert positive_int("1e3") == 1000 and positive_int("4096") == 4096 and int_in(0, 10)("1e1") == 10
    for bad in ("1.5", "0", "1e400", "nan", "x"):
        with pytest.raises(Exception, match="expected"):
            positive_int(bad)
    for args, words in [
        (["ensemble", "--example", "4", "--n", "1e12", "--no-progress"], "--n 1000000000000"),
        (["basin", "--example", "4", "--x0-mm=-1000,1000,3", "--theta0-deg=0,0,1"], "basin grid: launch 0 drew"),
        (["basin", "--example", "4", "--x0-mm=-1,1,100000000", "--theta0-deg=0,0,1000000"], "a basin grid of 1"),
        (["ensemble", "--example", "4", "--n", "8", "--threshold", "Z=1e300"], "--threshold Z: at most 1e+12"),
    ]:
        assert main(args) == 2
        err = capsys.readouterr().err.strip()
        assert words in err and err.count("\n") == 0, err


def test_an_unwritable_compilation_cache_is_one_warning():
    env = dict(__import__("os").environ, JAXRAIL_CACHE_DIR="/proc/jaxrail-cache")
    r = subprocess.run(
        [sys.executable, "-m", "jaxrail", "config", "show", "--json"], capture_output=True, text=True, env=env
    )
    assert r.returncode == 0 and json.loads(r.stdout)["name"] == "defaults"
    assert r.stderr.count("\n") == 1 and "no compilation cache (/proc/jaxrail-cache" in r.stderr


def test_a_closed_stderr_never_puts_messages_into_stdout():
    cmd = f"{sys.executable} -m jaxrail config show --set start.x0=9 --json 2>&-"
    r = subprocess.run(["bash", "-c", cmd], stdout=subprocess.PIPE, text=True)
    assert r.returncode == 2 and r.stdout == ""
