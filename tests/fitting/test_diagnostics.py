"""Diagnostics files: loaders and their one-line errors, Rogowski integration
with baseline and drift correction, the B-dot arrival picker, and the
synthetic raw traces against their own truth (jaxrail.fitting.diagnostics, synth)."""

from __future__ import annotations

import numpy as np
import pytest

from jaxrail import cli
from jaxrail.cli._common import EXIT_BAD_INPUT
from jaxrail.errors import DiagnosticsError, InputError
from jaxrail.fitting.diagnostics import (
    ArrivalData,
    BdotTraces,
    CurrentData,
    RogowskiTrace,
    integrate_rogowski,
    load_arrivals,
    load_current,
    pick_arrivals,
    write_arrivals,
    write_bdot_traces,
    write_current,
    write_rogowski,
)


def _current(n=200, peak=5e5, t_end=3e-3):
    t = np.linspace(0.0, t_end, n)
    return CurrentData(t, peak * np.sin(np.pi * t / t_end) ** 2)


def test_round_trip_and_sorting(tmp_path):
    c = _current()
    write_current(c, tmp_path / "c.csv", comment="made by a test\nsecond line")
    back = load_current(tmp_path / "c.csv")
    np.testing.assert_allclose(back.t, c.t, rtol=1e-11, atol=1e-18)
    np.testing.assert_allclose(back.current, c.current, rtol=1e-11, atol=1e-6)
    a = ArrivalData(np.array([2.0, 0.5, 1.0]), np.array([3e-3, 1.5e-3, 2e-3]))
    write_arrivals(a, tmp_path / "a.csv")
    back = load_arrivals(tmp_path / "a.csv")
    np.testing.assert_array_equal(back.positions, [0.5, 1.0, 2.0])  # sorted by position
    np.testing.assert_allclose(back.times, [1.5e-3, 2e-3, 3e-3])


def _write(path, text):
    path.write_text(text)
    return path


GOOD_ROWS = "".join(f"{k * 1e-5},{1e5 * k}\n" for k in range(20))

CURRENT_CASES = {
    "missing": (None, "no such file"),
    "empty": ("# only a comment\n", "empty file"),
    "header": ("t,I\n" + GOOD_ROWS, "is not a current file"),
    "number": ("time_s,current_A\n0,1e5\n1e-5,abc\n" + GOOD_ROWS, ":3: 'abc' is not a number"),
    "columns": ("time_s,current_A\n0,1e5,7\n", "3 values, but the header has 2 columns"),
    "order": ("time_s,current_A\n" + GOOD_ROWS + "1e-5,2e5\n", "time_s must increase"),
    "nan": ("time_s,current_A\n" + GOOD_ROWS.replace(",500000.0", ",nan"), "current_A is not finite"),
    "few": ("time_s,current_A\n0,1e5\n1e-5,2e5\n", "at least 10 are needed"),
    "kA": ("time_s,current_A\n" + "".join(f"{k * 1e-5},{0.5 * k}\n" for k in range(20)), "wrong unit (kA?)"),
    "ms": ("time_s,current_A\n" + "".join(f"{k * 0.2},{1e5 * k}\n" for k in range(20)), "ms or us"),
}


@pytest.mark.parametrize("case", sorted(CURRENT_CASES))
def test_current_file_errors_name_file_and_fault(tmp_path, case):
    text, message = CURRENT_CASES[case]
    path = tmp_path / f"{case}.csv"
    if text is not None:
        _write(path, text)
    with pytest.raises(DiagnosticsError) as e:
        load_current(path)
    assert str(e.value).startswith(str(path))
    assert message in str(e.value)
    assert "\n" not in str(e.value)


ARRIVAL_CASES = {
    "one probe": ("position_m,arrival_time_s\n1.0,2e-3\n", "at least 2 are needed"),
    "duplicate": ("position_m,arrival_time_s\n1.0,2e-3\n1.0,2.1e-3\n", "two probes at 1 m"),
    "backwards": ("position_m,arrival_time_s\n1.0,2e-3\n2.0,1.9e-3\n", "never moves backwards"),
    "negative": ("position_m,arrival_time_s\n-1.0,2e-3\n2.0,3e-3\n", "must lie in (0, 100] m"),
    "ms": ("position_m,arrival_time_s\n1.0,2.0\n2.0,3.0\n", "ms or us given"),
    "header": ("pos,t\n1.0,2e-3\n2.0,3e-3\n", "is not an arrival file"),
    "raw header": ("time_s,1.0,probe2\n0,0,0\n", "column 3 header 'probe2' is not a probe position"),
}


@pytest.mark.parametrize("case", sorted(ARRIVAL_CASES))
def test_arrival_file_errors(tmp_path, case):
    text, message = ARRIVAL_CASES[case]
    path = _write(tmp_path / "a.csv", text)
    with pytest.raises(DiagnosticsError) as e:
        load_arrivals(path)
    assert str(e.value).startswith(str(path)) and message in str(e.value)


def test_cli_reports_a_bad_file_in_one_line_exit_2(tmp_path, capsys):
    assert issubclass(DiagnosticsError, InputError)
    good = tmp_path / "a.csv"
    write_arrivals(ArrivalData(np.array([1.0, 2.0]), np.array([2e-3, 3e-3])), good)
    bad = _write(tmp_path / "c.csv", CURRENT_CASES["kA"][0])
    code = cli.main(["fit", "--example", "4", "--current", str(bad), "--bdot", str(good), "--json"])
    out, err = capsys.readouterr()
    assert code == EXIT_BAD_INPUT
    assert out == ""
    assert err.count("\n") == 1 and str(bad) in err and "implausible" in err


# --------------------------------------------------------------------------
# Rogowski integration
# --------------------------------------------------------------------------


def _rogowski(offset, slope, sigma_d, seed=0, dt=1e-6, pre=1e-3, T=3e-3, peak=5e5):
    """Analytic I = peak sin^2(pi t / T) on [0, T], its dI/dt with an integrator
    offset, a linear baseline drift and white noise."""
    t = np.arange(-round(pre / dt), round(T / dt) + 1) * dt
    on = (t >= 0) & (t <= T)
    current = np.where(on, peak * np.sin(np.pi * t / T) ** 2, 0.0)
    didt = np.where(on, peak * np.pi / T * np.sin(2 * np.pi * t / T), 0.0)
    rng = np.random.default_rng(seed)
    return t, current, didt + offset + slope * t + sigma_d * rng.standard_normal(t.shape)


def test_rogowski_offset_is_removed_within_the_noise_bound():
    dt, sigma_d = 1e-6, 3e7
    t, current, didt = _rogowski(offset=5e7, slope=0.0, sigma_d=sigma_d)
    out = integrate_rogowski(RogowskiTrace(t, didt, "r.csv"))
    n_pre = np.sum(t < 0)
    # error of the integral: random walk of the noise (since the baseline window's
    # start) plus the offset estimate's error times t
    walk = (sigma_d * dt) ** 2 * (np.maximum(t / dt, 0) + n_pre)
    bound = 4 * np.sqrt(walk + (sigma_d / np.sqrt(n_pre) * t) ** 2)
    err = np.abs(out.current - current)
    assert np.all(err[t >= 0] < bound[t >= 0] + 1.0)
    raw = integrate_rogowski(RogowskiTrace(t, didt, "r.csv"), drift="none")
    assert np.max(np.abs(raw.current - current)) > 5 * np.max(bound)  # the correction matters


def test_rogowski_linear_drift():
    t, current, didt = _rogowski(offset=1e7, slope=2e10, sigma_d=1e4)
    lin = integrate_rogowski(RogowskiTrace(t, didt, "r.csv"), drift="linear")
    off = integrate_rogowski(RogowskiTrace(t, didt, "r.csv"), drift="offset")
    assert np.max(np.abs(lin.current - current)) < 50.0  # [A], of a 500 kA pulse
    assert np.max(np.abs(off.current - current)) > 50 * np.max(np.abs(lin.current - current))


def test_rogowski_needs_a_baseline(tmp_path):
    t = np.arange(0, 200) * 1e-5
    path = tmp_path / "r.csv"
    write_rogowski(RogowskiTrace(t, 1e9 * np.ones_like(t)), path)
    with pytest.raises(DiagnosticsError, match="samples before the trigger"):
        load_current(path)


# --------------------------------------------------------------------------
# B-dot arrival picker
# --------------------------------------------------------------------------


def _bdot(positions, dt=0.2e-6, v=1500.0, h=5e-3, t0=13.7e-9, noise=0.0, seed=0):
    """Constant current, constant speed: V = G i S'(u) v / h peaks exactly at y = p."""
    t = np.arange(0, 4000) * dt + t0
    y = v * t
    rng = np.random.default_rng(seed)
    V = np.empty((t.size, len(positions)))
    for m, p in enumerate(positions):
        u = (y - p) / h
        V[:, m] = 1e-9 * 4e5 * 0.5 * (1 + u**2) ** -1.5 * v / h
    peak = V.max()
    V += noise * peak * rng.standard_normal(V.shape)
    return BdotTraces(t, np.asarray(positions), V, "b.csv"), np.asarray(positions) / v


def test_picker_finds_the_peak_between_samples(tmp_path):
    traces, true = _bdot([0.3, 0.5, 0.7, 0.9, 1.1])
    path = tmp_path / "b.csv"
    write_bdot_traces(traces, path)
    got = load_arrivals(path)  # through the file: header positions, parsing, picking
    np.testing.assert_allclose(got.positions, traces.positions)
    # the parabola's window sits up to half a sample off the peak: a bias of a
    # few per cent of the 0.2 us sample interval, no more
    assert np.max(np.abs(got.times - true)) < 0.05 * 0.2e-6


def test_picker_with_noise_and_inverted_polarity():
    traces, true = _bdot([0.3, 0.5, 0.7, 0.9], noise=1e-2, seed=1)
    traces.volts = -traces.volts
    got = pick_arrivals(traces)
    assert np.max(np.abs(got.times - true)) < 100e-9  # scatter ~20 ns at 1% noise


def test_picker_rejects_a_trace_without_pulse():
    traces, _ = _bdot([0.3, 0.5])
    traces.volts[:, 1] = np.random.default_rng(0).standard_normal(traces.t.size)
    with pytest.raises(DiagnosticsError, match="probe at 0.5 m shows no pulse"):
        pick_arrivals(traces)


# --------------------------------------------------------------------------
# Synthetic raw traces of a real launch against their truth
# --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def raw_synthetic():
    from jaxrail.fitting.synth import synthesize
    from jaxrail.scenario.config import load_scenario

    scenario = load_scenario(example=4, overrides=["launcher.L_b=1.0"])
    return synthesize(scenario, n_probes=4, arrival_noise=0.0, current_noise=2e3, raw=True, seed=4)


def test_synthetic_raw_traces_give_back_the_truth(raw_synthetic):
    s = raw_synthetic
    picked = pick_arrivals(s.bdot)
    # no jitter: what remains is the picker's bias (the di/dt S term, largest at low speed)
    assert np.max(np.abs(picked.times - s.clean_arrivals)) < 0.2e-6
    assert np.max(np.abs(picked.times - s.clean_arrivals)[1:]) < 0.05e-6
    current = integrate_rogowski(s.rogowski)
    on = current.t >= 0
    err = current.current[on] - np.interp(current.t[on], s.current.t, s.clean_current)
    n_pre, n_on = np.sum(~on), np.sum(on)
    # random walk reaching 2 kA at the muzzle plus the offset estimated from n_pre samples
    bound = 4 * 2e3 * np.sqrt(1 + n_on / n_pre)
    assert np.max(np.abs(err)) < bound
    assert np.max(np.abs(s.clean_current)) > 20 * bound


def test_synthetic_noise_is_as_stated(raw_synthetic):
    s = raw_synthetic
    r = s.current.current - s.clean_current
    assert abs(np.std(r) / 2e3 - 1) < 5 / np.sqrt(r.size)
    assert abs(np.mean(r)) < 5 * 2e3 / np.sqrt(r.size)


# ------------------------------------------------- files that are not files (issue 14, items 8, 13, 14)


def _fifo(tmp_path):
    import os

    path = tmp_path / "fifo"
    os.mkfifo(path)
    return path


def test_special_files_are_refused_at_once(tmp_path):
    """A FIFO with no writer, a device and a directory are refused before a
    byte is read (no hang, no read until memory runs out)."""
    for path, kind in ((_fifo(tmp_path), "is a FIFO"), ("/dev/zero", "is a character device"), (tmp_path, "is a dir")):
        with pytest.raises(DiagnosticsError, match=kind) as e:
            load_current(path)
        assert str(e.value).startswith(str(path)) and "not a regular file" in str(e.value)


def test_a_large_garbage_file_gets_a_short_message(tmp_path):
    """50 MB of garbage: one short line quoting an excerpt; NULs are named;
    beyond MAX_CSV_BYTES the file is refused by its size."""
    from jaxrail.fitting.diagnostics import MAX_CSV_BYTES

    rng = np.random.default_rng(0)
    junk = rng.integers(33, 127, 50_000_000, dtype=np.uint8)
    junk[::997] = ord(",")
    path = tmp_path / "junk.csv"
    path.write_bytes(b"time_s,current_A\n" + junk.tobytes())
    with pytest.raises(DiagnosticsError) as e:
        load_current(path)
    assert len(str(e.value)) < 300 and "\n" not in str(e.value)
    one_line = tmp_path / "line.csv"
    one_line.write_bytes(junk.tobytes())  # a 50 MB header
    with pytest.raises(DiagnosticsError, match="is not a current file|more than 1024 columns") as e:
        load_current(one_line)
    assert len(str(e.value)) < 400
    nul = tmp_path / "nul.csv"
    nul.write_bytes(b"\0" * 1_000_000)
    with pytest.raises(DiagnosticsError, match="NUL byte at offset 0"):
        load_current(nul)
    big = tmp_path / "big.csv"
    with open(big, "wb") as f:
        f.truncate(MAX_CSV_BYTES + 1)  # sparse: claims its size without the disk
    with pytest.raises(DiagnosticsError, match="MiB, more than the 128 MiB"):
        load_current(big)


def test_utf8_byte_order_mark_is_accepted_utf16_is_named(tmp_path):
    text = "time_s,current_A\n" + GOOD_ROWS
    bom = tmp_path / "bom.csv"
    bom.write_bytes(b"\xef\xbb\xbf" + text.encode())
    data = load_current(bom)
    assert data.t.size == 20
    utf16 = tmp_path / "utf16.csv"
    utf16.write_bytes(text.encode("utf-16"))
    with pytest.raises(DiagnosticsError, match="is UTF-16 text .*save it as UTF-8"):
        load_current(utf16)
    crlf = tmp_path / "crlf.csv"
    crlf.write_bytes(text.replace("\n", "\r\n").encode())
    assert load_current(crlf).t.size == 20
