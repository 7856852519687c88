"""The paper's four behaviours (docs/model.md M10) in its examples No.01-11.

All eleven examples run once, in a module-scoped fixture, as four compiled
vmapped batches (`jaxrail.studies.paper.run_scenarios`; one per value of the static
switches wear.enabled and hump.rails). A few examples run a second time at a
tenth of the tolerance in the same batches (rtol is batched, not static): the
difference is the solver's error, and each behaviour must stand out of it by
a wide margin.

Behaviours 2 and 3 need the rear stiffness k_r = 2e6 N/m of M9, the arm's
geometric value (docs/model_notes.md): with 1e6 the worn armature pivots to ~6 deg
about its loaded front contact; docs/paper_reproduction.md has the numbers.
"""

import json
import math

import numpy as np
import pytest

from jaxrail.scenario.config import load_scenario
from jaxrail.solve.results import Summary
from jaxrail.studies import paper

FINE = 10.0  # reference runs at rtol / FINE estimate the solver error
REFERENCE_RUNS = (1, 2, 3, 4, 8)


@pytest.fixture(scope="module")
def all_runs():
    scenarios = {no: load_scenario(example=no) for no in paper.EXAMPLE_NUMBERS}
    for no in REFERENCE_RUNS:
        rtol = scenarios[no].config["solver"]["rtol"]
        scenarios[("fine", no)] = scenarios[no].with_overrides({"solver": {"rtol": rtol / FINE}})
    solutions = paper.run_scenarios(scenarios, progress=False)
    return {
        name: paper.ExampleRun(name if isinstance(name, int) else name[1], scenarios[name], solutions[name])
        for name in scenarios
    }


@pytest.fixture(scope="module")
def runs(all_runs):
    return {no: all_runs[no] for no in paper.EXAMPLE_NUMBERS}


@pytest.fixture(scope="module")
def fine(all_runs):
    return {no: all_runs[("fine", no)] for no in REFERENCE_RUNS}


def test_every_example_reaches_the_muzzle(runs):
    for no, run in runs.items():
        assert run.summary["result"] == "muzzle", no


# --- the measures themselves, on signals with known answers ---


def test_section_crossings_find_the_maxima_of_a_sampled_sine():
    t = np.linspace(0.0, 1.0, 801)
    w = 2 * np.pi * 7.3
    q, dq = 2.0 + 0.5 * np.sin(w * t), 0.5 * w * np.cos(w * t)
    tk, qk = paper.section_crossings(t, q, dq)
    exact = (np.pi / 2 + 2 * np.pi * np.arange(len(tk))) / w
    assert len(tk) == 8
    np.testing.assert_allclose(tk, exact, atol=1e-4)
    np.testing.assert_allclose(qk, 2.5, atol=1e-7)


def test_closure_gap_tells_closed_from_open_orbits():
    t = np.linspace(0.0, 40.0, 40001)
    w1 = 2 * np.pi
    # a closed curve: a period-3 orbit (frequencies 1 and 1/3)
    q = np.sin(w1 * t) + 0.3 * np.sin(w1 * t / 3)
    dq = w1 * np.cos(w1 * t) + 0.1 * w1 * np.cos(w1 * t / 3)
    assert paper.closure_gap(paper.section_crossings(t, q, dq)[1]) < 1e-6
    # not closed: incommensurate frequencies (quasi-periodic), and an oscillation decaying 18% a cycle
    w2 = w1 / (1 + 5**0.5)
    q = np.sin(w1 * t) + 0.3 * np.sin(w2 * t)
    dq = w1 * np.cos(w1 * t) + 0.3 * w2 * np.cos(w2 * t)
    assert paper.closure_gap(paper.section_crossings(t, q, dq)[1]) > 0.05
    q, dq = np.exp(-0.2 * t) * np.sin(w1 * t), np.exp(-0.2 * t) * (w1 * np.cos(w1 * t) - 0.2 * np.sin(w1 * t))
    assert paper.closure_gap(paper.section_crossings(t, q, dq)[1]) > 0.05


# --- behaviour 1: small starts excite coupled x-theta motion that does not close ---


def test_small_starts_excite_coupled_x_theta_motion(runs):
    arm = runs[1].scenario.params.armature
    lever = float(arm.eta_f - arm.eta_r)  # between the front and the rear contacts [m]
    s1, s2, s3 = (runs[no].summary for no in (1, 2, 3))
    theta0 = runs[1].scenario.config["start"]["theta0"]
    x0 = runs[2].scenario.config["start"]["x0"]
    hump = runs[3].scenario.config["hump"]
    # No.01 starts in theta alone and No.02 in x alone: each excites the other
    # degree of freedom beyond a tenth of its geometric equivalent (0 if uncoupled)
    assert s1["max_abs_x"] > 0.1 * lever * theta0
    assert s2["max_abs_theta"] > 0.1 * x0 / lever
    # No.03 starts at rest, centred: the hump under the right rail's contacts
    # excites both, and nothing moves before the front contact reaches it
    assert s3["max_abs_x"] > 0.1 * hump["A_h"]
    assert s3["max_abs_theta"] > 0.1 * hump["A_h"] / lever
    y, x = np.asarray(runs[3].solution.states.y), np.asarray(runs[3].solution.states.x)
    assert np.all(x[y + float(arm.eta_f) < hump["y_h"]] == 0.0)


@pytest.mark.parametrize("no", [1, 2, 3])
def test_small_start_phase_trajectories_do_not_close(no, runs, fine):
    for r, r_fine in zip(paper.return_maps(runs[no]), paper.return_maps(fine[no])):
        assert len(r) >= 10
        n = min(len(r), len(r_fine))
        solver_error = np.sqrt(np.mean((r[:n] - r_fine[:n]) ** 2)) / np.sqrt(np.mean(r**2))
        gap = paper.closure_gap(r)
        assert gap > 100 * solver_error, (gap, solver_error)
        assert gap > 0.05


# --- behaviour 2: with wear the launch ends leaning to the worn side ---


@pytest.mark.parametrize("no", [4, 5, 6, 7])
def test_wear_launch_ends_leaning_to_the_worn_side(no, runs):
    c = paper.front_contact_at_exit(runs[no])
    assert c["lean_side"] in ("right", "left")
    assert c["worn"] == c["lean_side"]
    # the front contact on the other side is open over the whole last 20%
    assert c["other_closed"] == 0.0 and c["other_min_gap"] > 0.0


@pytest.mark.parametrize("no", [4, 5, 6, 7])
def test_wear_launch_leaning_front_contact_stays_tight(no, runs):
    c = paper.front_contact_at_exit(runs[no])
    # tight: closed or within a tenth of the other side's opening, and carrying load
    assert c["tight_max_gap"] <= 0.1 * c["other_min_gap"]
    assert c["tight_closed"] > 0.0


@pytest.mark.parametrize("a, b", [(4, 7), (5, 6)])
def test_mirrored_starts_lean_to_mirrored_sides(a, b, runs):
    sa, sb = runs[a].solution.states, runs[b].solution.states
    assert runs[a].scenario.config["start"]["x0"] == -runs[b].scenario.config["start"]["x0"]
    assert runs[a].scenario.config["start"]["theta0"] == -runs[b].scenario.config["start"]["theta0"]
    for q in ("x", "theta"):
        qa, qb = np.asarray(getattr(sa, q)), np.asarray(getattr(sb, q))
        assert np.max(np.abs(qa + qb)) <= 1e-6 * np.max(np.abs(qa)), q
    for wa, wb in (("W_1", "W_2"), ("W_2", "W_1")):
        np.testing.assert_allclose(np.asarray(getattr(sa, wa)), np.asarray(getattr(sb, wb)), rtol=1e-6, atol=1e-12)
    la, lb = runs[a].summary, runs[b].summary
    assert {la["lean_side"], lb["lean_side"]} == {"right", "left"}
    assert la["muzzle_velocity"] == pytest.approx(lb["muzzle_velocity"], rel=1e-9)


# --- behaviour 3: the hump at the critical velocity raises the amplitudes ---


def _after_hump(run, y_h):
    return paper.amplitudes_after(run, y_h)


def test_hump_raises_the_lateral_amplitude(runs, fine):
    y_h = runs[8].scenario.config["hump"]["y_h"]
    x4, x8 = _after_hump(runs[4], y_h)[0], _after_hump(runs[8], y_h)[0]
    error = abs(x8 - _after_hump(fine[8], y_h)[0]) + abs(x4 - _after_hump(fine[4], y_h)[0])
    assert x8 - x4 > 10 * error, (x4, x8, error)


def test_hump_raises_the_angular_amplitude(runs, fine):
    y_h = runs[8].scenario.config["hump"]["y_h"]
    t4, t8 = _after_hump(runs[4], y_h)[1], _after_hump(runs[8], y_h)[1]
    error = abs(t8 - _after_hump(fine[8], y_h)[1]) + abs(t4 - _after_hump(fine[4], y_h)[1])
    assert t8 - t4 > 10 * error, (t4, t8, error)


def test_hump_at_the_critical_velocity_placement():
    """M9: the centred hump-free launch passes v_cr near y = 1.48 m, where No.08 puts its hump."""
    reference = load_scenario()
    assert paper.critical_velocity(reference) == pytest.approx(float(reference.params.rail.v_cr), rel=1e-12)
    y_cr = paper.hump_at_critical_velocity(reference)
    assert y_cr == pytest.approx(1.48, rel=0.02)
    assert load_scenario(example=8).config["hump"]["y_h"] == pytest.approx(y_cr, rel=0.02)


# --- behaviour 4: the taper lowers the muzzle velocity and damps the balloting ---


def test_taper_lowers_the_muzzle_velocity(runs):
    rows = paper.table_4(runs)
    assert [r["Delta_d_mm"] for r in rows] == pytest.approx([0.0, 0.5, 1.0, 2.0])
    v = [r["muzzle_velocity_m_s"] for r in rows]
    assert all(a > b for a, b in zip(v, v[1:])), v


def test_taper_makes_the_oscillation_converge_faster(runs):
    rows = paper.table_4(runs)
    rates = [r["decay_rate_1_s"] for r in rows]
    times = [r["convergence_time_ms"] for r in rows]
    assert all(a < b for a, b in zip(rates, rates[1:])), rates
    assert all(a > b for a, b in zip(times, times[1:])), times


def test_tapered_runs_agree_with_the_independent_implementation(runs):
    """Issue 3's check: the SciPy baseline of docs/model.md within 0.5% in muzzle velocity."""
    from benchmarks.baselines.model_numpy import example_params, solve_scipy

    for no in (9, 10, 11):
        ref = solve_scipy(example_params(no))
        assert ref["status"] == "muzzle"
        assert runs[no].summary["muzzle_velocity"] == pytest.approx(ref["muzzle_velocity"], rel=5e-3), no


# --- outputs and the CLI ---


def test_batched_runs_equal_single_simulate(runs):
    from jaxrail.solve.launch import simulate

    sc = runs[2].scenario
    single = simulate(sc.params, sc.start, **sc.solver_options).summary.to_dict()
    batched = runs[2].summary
    assert batched.keys() == single.keys()
    for k in single:
        if isinstance(single[k], float):
            assert batched[k] == pytest.approx(single[k], rel=1e-9, abs=1e-15), k
        else:
            assert batched[k] == single[k], k


def test_examples_command_writes_figures_table_and_one_json_object(runs, tmp_path, monkeypatch, capsys):
    """`jaxrail examples` on the fixture's runs (paper.run_examples replaced):
    it asks for all eleven examples with the --set overrides, and writes what
    it got."""
    import inspect

    from jaxrail import cli

    calls = []
    signature = inspect.signature(paper.run_examples)

    def fake_run_examples(*args, **kwargs):
        bound = signature.bind(*args, **kwargs)  # a call the real one would refuse fails here
        bound.apply_defaults()
        calls.append(dict(bound.arguments))
        return runs

    monkeypatch.setattr(paper, "run_examples", fake_run_examples)
    assert cli.main(["examples", "--out", str(tmp_path), "--json"]) == 0
    assert len(calls) == 1
    assert tuple(calls[0]["numbers"]) == tuple(range(1, 12)) and list(calls[0]["overrides"]) == []
    assert calls[0]["n_save"] is None  # the figures' default output times
    out = json.loads(capsys.readouterr().out)
    assert list(out) == [f"{no:02d}" for no in range(1, 12)]
    fields = set(Summary.__dataclass_fields__)
    for k, summary in out.items():
        assert set(summary) == fields
        assert summary["muzzle_velocity"] == runs[int(k)].summary["muzzle_velocity"]
    for name in ("fig09", "fig10", "fig12", "fig13"):
        png = (tmp_path / f"{name}.png").read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) < 400_000
    lines = (tmp_path / "table4.csv").read_text().splitlines()
    assert lines[0].startswith("example,Delta_d_mm,muzzle_velocity_m_s")
    assert [ln.split(",")[0] for ln in lines[1:]] == ["04", "09", "10", "11"]
    assert "| 04 | 0 |" in (tmp_path / "table4.md").read_text()
    assert json.loads((tmp_path / "summaries.json").read_text()) == out
    assert not list(tmp_path.glob(".*.tmp"))
    assert math.isfinite(out["08"]["lean_mean"])
    # --set reaches every example, in order; without --json, a table of the eleven
    assert cli.main(["examples", "--set", "contact.k_r=2e6", "--set", "friction.mu_d=0.06"]) == 0
    assert len(calls) == 2 and list(calls[1]["overrides"]) == ["contact.k_r=2e6", "friction.mu_d=0.06"]
    assert tuple(calls[1]["numbers"]) == tuple(range(1, 12))
    rows = capsys.readouterr().out.splitlines()[1:]
    assert [r.split()[0] for r in rows] == [f"{no:02d}" for no in range(1, 12)]
    assert float(rows[3].split()[1]) == pytest.approx(runs[4].summary["muzzle_velocity"], abs=0.006)


def test_examples_command_with_a_failed_example_exits_1_and_writes_nothing(runs, tmp_path, monkeypatch, capsys):
    """An example short of the muzzle (issue 14, item 1): '-' for what it
    did not reach, one line on stderr, exit 1, no figures or Table 4."""
    import dataclasses

    import equinox as eqx
    import jax.numpy as jnp

    from jaxrail import cli
    from jaxrail.solve.results import ResultCode

    failed = dict(runs)
    sol = runs[3].solution
    summary = eqx.tree_at(
        lambda s: (s.result, s.muzzle_velocity, s.exit_time),
        sol.summary,
        (jnp.asarray(ResultCode.NO_EXIT, jnp.int32), jnp.asarray(jnp.nan), jnp.asarray(jnp.nan)),
    )
    failed[3] = dataclasses.replace(runs[3], solution=eqx.tree_at(lambda s: s.summary, sol, summary))
    monkeypatch.setattr(paper, "run_examples", lambda **kw: failed)
    assert cli.main(["examples", "--out", str(tmp_path)]) == 1
    cap = capsys.readouterr()
    row = next(line for line in cap.out.splitlines() if line.startswith("03"))
    assert row.split()[1] == "-" and row.split()[-1] == "no_exit"
    assert "No.03 did not reach the muzzle (no_exit)" in cap.err and "nothing written to" in cap.err
    assert not list(tmp_path.iterdir())
