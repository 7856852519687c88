"""The wear file (`--wear`): the recovered armature's front wear, W_1 and W_2
at the muzzle (docs/model.md M7): loading, validation with one-line errors,
the CLI's exit code 2, and the round trip of `jaxrail synth`'s wear.csv."""

from __future__ import annotations

import numpy as np
import pytest

from jaxrail import cli
from jaxrail.errors import DiagnosticsError, InputError
from jaxrail.fitting.wear_file import WearData, load_wear, write_wear

HEADER = "corner,wear_depth_m,sigma_m\n"

CASES = {
    "missing": (None, "no such file"),
    "empty": ("# nothing\n", "empty file"),
    "header": ("corner,depth,sigma\nfront_right,1e-4,1e-5\n", "is not a wear file"),
    "corner": (HEADER + "rear_right,1e-4,1e-5\n", "unknown corner 'rear_right'"),
    "twice": (HEADER + "front_right,1e-4,1e-5\nfront_right,2e-4,1e-5\n", "given twice"),
    "number": (HEADER + "front_right,abc,1e-5\n", "wear_depth_m 'abc' is not a number"),
    "nan": (HEADER + "front_left,nan,1e-5\n", "wear_depth_m is not finite"),
    "inf_sigma": (HEADER + "front_left,1e-4,inf\n", "sigma_m is not finite"),
    "negative": (HEADER + "front_right,-1e-6,1e-5\n", "is negative"),
    "sigma": (HEADER + "front_right,1e-4,0\n", "sigma_m 0 must be positive"),
    "columns": (HEADER + "front_right,1e-4\n", "2 values, but the header has 3 columns"),
    "no_rows": (HEADER, "no data rows"),
    "unit": (HEADER + "front_right,120,10\n", "um or mm?"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_wear_files_name_file_line_and_fault(tmp_path, case):
    text, message = CASES[case]
    path = tmp_path / f"{case}.csv"
    if text is not None:
        path.write_text(text)
    with pytest.raises(DiagnosticsError) as e:
        load_wear(path)
    assert str(e.value).startswith(str(path)) and message in str(e.value) and "\n" not in str(e.value)
    assert isinstance(e.value, InputError)


def test_round_trip_and_order(tmp_path):
    path = tmp_path / "w.csv"
    path.write_text("# recovered armature\n" + HEADER + "front_left,1.5e-4,2e-5\nfront_right, 6e-5 ,1e-5\n")
    w = load_wear(path)
    assert w.corners == ("front_right", "front_left")  # W_1 first (M7)
    np.testing.assert_array_equal(w.depth, [6e-5, 1.5e-4])
    np.testing.assert_array_equal(w.sigma, [1e-5, 2e-5])
    one = write_wear(WearData(("front_left",), np.array([0.0]), np.array([1e-5])), tmp_path / "one.csv")
    back = load_wear(one)
    assert back.corners == ("front_left",) and back.depth[0] == 0.0  # a zero depth is a measurement


def test_cli_bad_wear_file_exits_2_with_one_line(tmp_path, capsys):
    bad = tmp_path / "wear.csv"
    bad.write_text(HEADER + "front_right,1e-4,-1e-5\n")
    args = ["fit", "--example", "4", "--current", str(tmp_path / "c.csv"), "--bdot", str(tmp_path / "b.csv")]
    # the current file is read first: make it and the arrivals valid
    (tmp_path / "c.csv").write_text("time_s,current_A\n" + "".join(f"{k * 1e-5},{1e5 * (k + 1)}\n" for k in range(20)))
    (tmp_path / "b.csv").write_text("position_m,arrival_time_s\n0.5,1e-3\n1.0,1.5e-3\n")
    assert cli.main(args + ["--wear", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(bad) in err[0] and "sigma_m" in err[0]
