"""Scenario validation (strict schema, outside jit) and the M10 examples."""

import math

import numpy as np
import pytest

import jaxrail
from jaxrail.errors import ConfigError
from jaxrail.scenario.config import defaults, load_scenario, parse_override, to_toml


def _write(tmp_path, text, name="s.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


BAD = [
    ("[armature]\nmass = 0.06\n", "unknown key 'armature.mass'"),
    ("[armatur]\nm = 0.06\n", "unknown section [armatur]"),
    ("[armature]\nm = -0.06\n", "armature.m must be > 0"),
    ('[armature]\nm = "heavy"\n', "armature.m must be a number"),
    ("[armature]\nm = nan\n", "armature.m must be finite"),
    ("[contact]\nk_f = inf\n", "contact.k_f must be finite"),
    ("[circuit]\nC = 0.0\n", "circuit.C must be > 0"),
    ("[circuit]\nt_trigger = [0.0, 1e-3, 0.5e-3]\n", "circuit.t_trigger must be in non-decreasing order"),
    ("[circuit]\nt_trigger = [0.0, -1e-3]\n", "circuit.t_trigger must be >= 0"),
    ("[circuit]\nU0 = [1e4, 1e4]\n", "circuit.U0 has 2 values but circuit.t_trigger defines 12 modules"),
    ("[start]\nx0 = 1e-4\nx0_mm = 0.1\n", "start.x0 given twice"),
    ("[start]\nx0_deg = 0.1\n", "unknown key 'start.x0_deg'"),
    ('[hump]\nrails = "top"\n', "hump.rails must be one of none, right, left, both"),
    ("[wear]\nenabled = 1\n", "wear.enabled must be true or false"),
    ("[friction]\nmu_s = 1.5\n", "friction.mu_s must lie in [0, 1]"),
    ("[friction]\nmu_d = 0.3\n", "friction.mu_d must not exceed friction.mu_s"),
    ("[solver]\nmax_steps = 10.5\n", "solver.max_steps must be a positive integer"),
    ('[solver]\nmethod = "euler"\n', "solver.method must be one of"),
    ("[launcher]\nL_b = [3.0]\n", "launcher.L_b must be a number, got a list"),
    ("armature = 3\n", "[armature] must be a table"),
    ("[armature\nm = 1\n", "not valid TOML"),
    # issue 14, items 4 and 6: every key bounded by what the model can represent
    ("[circuit]\nU0 = 1e308\n", "circuit.U0 must lie in [0, 1e+06] V"),
    ("[start]\nx0 = 1\n", "outside the bore: they must stay within launcher.d0 = 0.025 m"),
    ("[start]\nx0_mm = 24.5\ntheta0_deg = 5\n", "outside the bore"),
    ("[start]\ntheta0_deg = 1e308\n", "start.theta0_deg must lie in [-5.72958, 5.72958]"),
    ("[armature]\nm = 1e308\n", "armature.m must lie in [1e-06, 1000] kg"),
    ("[armature]\neps = -0.02\n", "armature.eps (-0.02 m) must be larger than -armature.a"),
    ("[contact]\nDelta_r = 0.03\n", "contact.Delta_r (0.03 m) must be smaller than launcher.d0"),
    ("[hump]\nA_h_mm = -30\n", "hump.A_h (-0.03 m) must be smaller than launcher.d0"),
    ("[start]\nv_x0 = 1e3\n", "drives a contact past the rail face"),
    ("[circuit]\nC = 10\nU0 = 1e6\n[armature]\nm = 1e-6\n", "beyond the speed of light"),
    ("[circuit]\nU0 = 1" + "0" * 400 + "\n", "circuit.U0 = 1000000"),
    ("[circuit]\nU0 = 1" + "0" * 400 + "\n", "is beyond any float64 [V]"),
    ("[solver]\nmax_steps = 100000000000000000000\n", "solver.max_steps must be an integer in [1, 2147483647]"),
    ("[solver]\nmax_steps = 1e20\n", "solver.max_steps must be an integer in [1, 2147483647], got 1e+20"),
    ("[solver]\nrtol = 1e-300\n", "solver.rtol must lie in [1e-14, 0.5]"),
    ("[solver]\nn_save = 1\n", "solver.n_save must be an integer in [2, 2147483647]"),
    ("[circuit]\nt_trigger = [" + "0.0, " * 300 + "0.0]\n", "a circuit has at most 256 modules"),
    ('[hump]\nrails = "' + "x" * 10**6 + '"\n', "(1000000 characters)"),
]


@pytest.mark.parametrize("text, message", BAD)
def test_bad_input_is_rejected_naming_the_key(tmp_path, text, message):
    with pytest.raises(ConfigError) as err:
        load_scenario(config=_write(tmp_path, text))
    assert message in str(err.value)
    assert "\n" not in str(err.value) and len(str(err.value)) < 400


def test_missing_file_and_bad_override():
    with pytest.raises(ConfigError, match="no such file"):
        load_scenario(config="/nonexistent/run.toml")
    with pytest.raises(ConfigError, match="section.key=value"):
        load_scenario(overrides=["theta0=1"])
    with pytest.raises(ConfigError, match="unknown example 12"):
        load_scenario(example=12)


def test_units_in_key_names_are_converted():
    s = load_scenario(overrides=["start.theta0_deg=0.5", "start.x0_mm=0.2", "circuit.t_trigger_ms=[0, 0.5]"])
    assert math.isclose(float(s.start.theta0), 0.5 * math.pi / 180)
    assert math.isclose(float(s.start.x0), 0.2e-3)
    np.testing.assert_allclose(s.params.circuit.t_trigger, [0.0, 0.5e-3])
    assert s.params.circuit.n_modules == 2  # scalars broadcast to the modules
    np.testing.assert_allclose(s.params.circuit.C, [1e-3, 1e-3])


def test_override_values_parse_as_toml_or_words():
    assert parse_override("hump.rails=both") == {"hump": {"rails": "both"}}
    assert parse_override("wear.enabled=true") == {"wear": {"enabled": True}}
    assert parse_override("circuit.U0=[1, 2]") == {"circuit": {"U0": [1, 2]}}


def test_resolution_order_and_round_trip(tmp_path):
    """defaults < example < file < --set; `config show` output loads back."""
    path = _write(tmp_path, "[start]\nx0_mm = 0.3\n[wear]\nK_w = 0.1\n")
    s = load_scenario(example=4, config=path, overrides=["wear.K_w=0.2"])
    assert math.isclose(float(s.start.x0), 0.3e-3)  # file over example
    assert math.isclose(float(s.start.theta0), 0.1 * math.pi / 180)  # example kept
    assert math.isclose(float(s.params.wear.K_w), 0.2)  # --set over file
    assert s.params.wear.enabled
    again = load_scenario(config=_write(tmp_path, to_toml(s.config), "round.toml"))
    assert again.config == s.config


def test_defaults_are_model_md_m9():
    d = defaults()
    assert len(d["circuit"]["t_trigger"]) == 12
    assert sorted(set(d["circuit"]["t_trigger"])) == [0.0, 0.5e-3, 0.9e-3, 1.3e-3, 1.7e-3]
    assert d["armature"]["m"] == 0.06 and d["launcher"]["L_b"] == 3.0 and d["friction"]["lambda"] == 0.01
    assert abs(float(jaxrail.Params().rail.v_cr) - 1470) < 10  # M8: v_cr ~ 1.47 km/s


def test_examples_are_the_papers_set_ups():
    """M10: No.01-11 as the paper describes them."""
    deg = math.pi / 180
    e = {no: jaxrail.example(no) for no in range(1, 12)}
    assert float(e[1].start.theta0) == pytest.approx(0.1 * deg) and float(e[1].start.x0) == 0.0
    assert float(e[2].start.x0) == pytest.approx(1e-4) and float(e[2].start.theta0) == 0.0
    assert e[3].params.hump.rails == "right" and float(e[3].params.hump.A_h) == pytest.approx(0.2e-3)
    signs = {4: (1, 1), 5: (1, -1), 6: (-1, 1), 7: (-1, -1)}
    for no, (sx, st) in signs.items():
        assert e[no].params.wear.enabled
        assert float(e[no].start.x0) == pytest.approx(sx * 1e-4)
        assert float(e[no].start.theta0) == pytest.approx(st * 0.1 * deg)
    assert e[8].params.hump.rails == "both" and float(e[8].params.hump.y_h) == pytest.approx(1.48)
    for no, dd in ((9, 0.5e-3), (10, 1e-3), (11, 2e-3)):
        assert float(e[no].params.taper.Delta_d) == pytest.approx(dd) and e[no].params.wear.enabled
    for no in (1, 2, 3):
        assert not e[no].params.wear.enabled and float(e[no].params.taper.Delta_d) == 0.0


def test_every_number_has_bounds_that_hold_its_default():
    """Item 4's mechanism: each numeric key declares its accepted range once
    (jaxrail.physics.params, SolverOptions); the defaults and every example
    lie inside it, and docs/model.md's table states each range."""
    from pathlib import Path

    from jaxrail.scenario.config import BOUNDS, SCHEMA, defaults

    doc = (Path(__file__).resolve().parents[2] / "docs" / "model.md").read_text()
    d = defaults()
    for section, keys in SCHEMA.items():
        for key, (_unit, rule) in keys.items():
            if rule == "bool" or isinstance(rule, tuple):
                continue
            if rule == "frac":
                continue  # [0, 1] by the rule
            lo, hi = BOUNDS[section][key]
            values = d[section][key] if isinstance(d[section][key], list) else [d[section][key]]
            assert all(lo <= v <= hi for v in values), (section, key)
            assert f"| `{section}.{key}` | {lo:g} | {hi:g} |" in doc, (section, key)
    for no in range(1, 12):
        jaxrail.example(no)  # each loads through the same checks


def test_scenario_file_reading_is_bounded(tmp_path):
    """Issue 14, items 8 and 14: special files are refused at once, a file
    over 1 MiB by its size, a UTF-8 byte-order mark is accepted and UTF-16
    named."""
    import os

    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)
    for path, kind in ((fifo, "is a FIFO"), ("/dev/zero", "is a character device"), (tmp_path, "is a directory")):
        with pytest.raises(ConfigError, match=kind):
            load_scenario(config=path)
    big = _write(tmp_path, "# " + "x" * (1 << 20) + "\n", "big.toml")
    with pytest.raises(ConfigError, match="more than the 1 MiB a scenario file may be"):
        load_scenario(config=big)
    bom = tmp_path / "bom.toml"
    bom.write_bytes(b"\xef\xbb\xbf[armature]\nm = 0.07\n")
    assert load_scenario(config=bom).config["armature"]["m"] == 0.07
    utf16 = tmp_path / "utf16.toml"
    utf16.write_bytes("[armature]\nm = 0.07\n".encode("utf-16"))
    with pytest.raises(ConfigError, match="is UTF-16 text"):
        load_scenario(config=utf16)
    latin = _write(tmp_path, "", "latin.toml")
    latin.write_bytes(b"# caf\xe9\n")
    with pytest.raises(ConfigError, match="not UTF-8 text .byte 0xE9 at offset 5."):
        load_scenario(config=latin)


def test_config_from_stdin(monkeypatch):
    import io
    import sys

    from jaxrail import _files

    monkeypatch.setattr(sys, "stdin", io.TextIOWrapper(io.BytesIO(b"[armature]\nm = 0.08\n")))
    monkeypatch.setattr(_files, "_stdin_text", {})
    s = load_scenario(config="-")
    assert s.name == "stdin" and s.config["armature"]["m"] == 0.08
    assert load_scenario(config="-").config == s.config  # read once, the same text again
