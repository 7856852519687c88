"""Where along the barrel gouging starts (issue 16, docs/monte_carlo.md "Where
along the barrel gouging starts"): the M11 onset-position distribution and the
probability of onset along the barrel on rough rails (docs/model.md M8,
random irregularity), against the roughness amplitude, with and without the
v_cr hump of No.08, beside the paper's craters at 1.60, 1.69 and 2.78 m; and
what makes the hump's gouging probability fall again with a larger hump
(the criterion's quantities against the hump amplitude).

    python experiments/gouging_along_barrel.py [--n 400] [--seed 0]
        [--work out/gouging_along_barrel] [--figures docs/figures] [--skip rough hump mechanism profiles]

Every ensemble is written (resumably, `sweep(..., resume=True)`) under
--work; rerunning after a kill continues where it stopped, and a finished
part costs nothing. The numbers quoted in the docs go to
--figures/gouging_along_barrel.json, written after each part. Every point of
a sweep uses the same seed: the same random starts and, on rough rails, the
same drawn profiles scaled by the amplitude (common random numbers).
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import time
from pathlib import Path

os.environ.setdefault("JAX_NUM_CPU_DEVICES", str(len(os.sched_getaffinity(0))))

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from jaxrail.physics import gouging, roughness  # noqa: E402
from jaxrail.scenario.config import load_scenario  # noqa: E402
from jaxrail.solve.launch import simulate  # noqa: E402
from jaxrail.solve.results import ResultCode  # noqa: E402
from jaxrail.studies.parameter_sweep import sweep  # noqa: E402
from jaxrail.studies.spec import code_digest  # noqa: E402
from jaxrail.studies.stats import proportion_interval, summarize_sweep  # noqa: E402

PAPER_CRATERS = (1.60, 1.69, 2.78)  # [m] the paper's Fig. 7
PAPER_V_CR = 1.48  # [m] where the paper's armature reaches v_cr
RMS_UM = (0.0, 10.0, 15.0, 20.0, 25.0, 30.0, 40.0, 50.0, 80.0)
HUMP_MM = (0.0, 0.1, 0.25, 0.5, 0.75, 1.0, 1.5)  # docs/monte_carlo.md's hump sweep
ROUGH = {"rails": "both", "psd": "exponential", "corr_length": 0.1, "wavelength_min": 0.02, "wavelength_max": 3.0,
         "modes": 16, "coherence": 0.0}  # fmt: skip
NEAR = 0.05  # [m] an onset "at" a crater: within 5 cm of it


def rough_scenario(no: int):
    return load_scenario(example=no, overrides=[{"roughness": dict(ROUGH)}])


def along_barrel(ds, L_b: float) -> dict:
    """Per point: onset statistics along the barrel and against the paper."""
    out = []
    for i in range(ds.sizes["point"]):
        p = ds.isel(point=i)
        ok = p["result"].values == ResultCode.MUZZLE
        on = p["gouge_onset"].values.astype(bool) & ok
        y = p["gouge_position"].values[on]
        side = p["gouge_side"].values[on]
        lean = p["lean_side"].values[on]
        m = int(ok.sum())
        k = int(on.sum())
        q = np.quantile(y, [0.05, 0.5, 0.95]).tolist() if k else [None] * 3
        entry = {
            "rms_um": float(p["sweep_value"].values),
            "completed": m,
            "gouged": k,
            "gouging_probability": k / m if m else None,
            "gouging_probability_ci": list(proportion_interval(k, m)),
            "onset_q05_q50_q95": q,
            "onset_halfway_or_later_fraction": float(np.mean(y >= 0.5 * L_b)) if k else None,
            "onset_min_max": [float(y.min()), float(y.max())] if k else [None, None],
            "y_at_v_g_median": float(np.nanmedian(p["gouge_y_at_v_g"].values[ok])),
            "side_right_fraction": float(np.mean(side == 1)) if k else None,
            "gouged_side_is_final_lean_fraction": float(np.mean(side == lean)) if k else None,
            "craters": {},
        }
        for c in PAPER_CRATERS:
            near = np.abs(y - c) <= NEAR
            entry["craters"][f"{c:.2f}"] = {
                "inside_5_95": bool(k and q[0] <= c <= q[2]),
                "fraction_of_launches_with_onset_within_5cm": float(np.sum(near)) / m if m else None,
            }
        out.append(entry)
    return out


def barrel_figure(results: dict, datasets: dict, path: Path, L_b: float) -> None:
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.3), constrained_layout=True)
    ax = axes[0]
    for (label, key), color in zip((("no hump", "rough"), ("1 mm hump at v_cr", "rough_hump")), ("C3", "C0")):
        pts = results[key]
        x = np.array([p["rms_um"] for p in pts])
        pr = np.array([p["gouging_probability"] for p in pts])
        lo = np.array([p["gouging_probability_ci"][0] for p in pts])
        hi = np.array([p["gouging_probability_ci"][1] for p in pts])
        ax.errorbar(x, pr, yerr=[pr - lo, hi - pr], fmt="o-", capsize=3, color=color, label=label)
    ax.set_xlabel("roughness RMS sigma [um] (both rails)")
    ax.set_ylabel("gouging probability (95% Wilson)")
    ax.set_ylim(-0.02, 1.02)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    ax.set_title("P(gouge) against roughness")

    for ax, key, title in ((axes[1], "rough", "no hump"), (axes[2], "rough_hump", "1 mm hump at v_cr (1.48-1.51 m)")):
        ds = datasets[key]
        rows, labels = [], []
        for i in range(ds.sizes["point"]):
            p = ds.isel(point=i)
            on = p["gouge_onset"].values.astype(bool) & (p["result"].values == ResultCode.MUZZLE)
            rows.append(p["gouge_position"].values[on])
            labels.append(f"{float(p['sweep_value'].values):g}")
        pos = np.arange(len(rows))
        for j, y in enumerate(rows):
            if y.size:
                jitter = (np.random.default_rng(j).random(y.size) - 0.5) * 0.5
                ax.plot(y, j + jitter, ".", ms=2.5, color="C0", alpha=0.6)
                q = np.quantile(y, [0.05, 0.5, 0.95])
                ax.plot([q[0], q[2]], [j, j], "-", color="k", lw=1.2)
                ax.plot(q[1], j, "|", color="k", ms=10, mew=2)
        for c in PAPER_CRATERS:
            ax.axvline(c, color="C3", lw=1.2, ls="--")
        ax.axvline(results["y_at_v_g"], color="0.4", lw=1, ls=":")
        ax.axvspan(0, 0.5 * L_b, color="0.93", zorder=0)
        ax.text(0.05, len(rows) - 0.4, "first half", fontsize=8, color="0.4")
        ax.text(results["y_at_v_g"] + 0.02, -0.6, "v_cr", fontsize=8, color="0.4")
        ax.text(PAPER_CRATERS[-1] - 0.02, len(rows) - 0.4, "paper's craters", fontsize=8, color="C3", ha="right")
        ax.set_yticks(pos, labels)
        ax.set_ylim(-0.8, len(rows) - 0.2)
        ax.set_xlim(0, L_b)
        ax.set_xlabel("onset position y [m] (dots: launches; bar: 5-95%, tick: median)")
        ax.set_ylabel("roughness RMS [um]")
        ax.set_title(f"where gouging starts, {title}")
        ax.grid(alpha=0.3, axis="x")
    fig.savefig(path, dpi=90)
    plt.close(fig)


def cumulative_figure(datasets: dict, path: Path, L_b: float) -> None:
    """P(onset before y) along the barrel, each roughness amplitude."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8), constrained_layout=True, sharey=True)
    y = np.linspace(0.0, L_b, 601)
    for ax, key, title in ((axes[0], "rough", "no hump"), (axes[1], "rough_hump", "1 mm hump at v_cr")):
        ds = datasets[key]
        cmap = plt.get_cmap("viridis")
        for i in range(ds.sizes["point"]):
            p = ds.isel(point=i)
            ok = p["result"].values == ResultCode.MUZZLE
            on = p["gouge_onset"].values.astype(bool) & ok
            pos = np.sort(p["gouge_position"].values[on])
            frac = np.searchsorted(pos, y, side="right") / max(int(ok.sum()), 1)
            ax.plot(y, frac, color=cmap(i / max(ds.sizes["point"] - 1, 1)), label=f"{float(p['sweep_value']):g} um")
        for c in PAPER_CRATERS:
            ax.axvline(c, color="C3", lw=1, ls="--")
        ax.set_xlabel("axial position y [m]")
        ax.set_title(f"P(onset before y), {title}")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("fraction of launches gouged before y")
    axes[1].legend(fontsize=7, ncol=2, title="roughness RMS")
    fig.savefig(path, dpi=90)
    plt.close(fig)


def hump_mechanism(ds, thresholds: dict) -> list[dict]:
    """Per hump amplitude: what the M11 thresholds cut, which of them makes
    the onsets, and the front wear the hump leaves."""
    out = []
    for i in range(ds.sizes["point"]):
        p = ds.isel(point=i)
        ok = p["result"].values == ResultCode.MUZZLE
        imp = p["gouge_max_impact_pressure"].values[ok]
        con = p["gouge_max_contact_pressure"].values[ok]
        by_imp, by_con = imp >= thresholds["p_impact"], con >= thresholds["p_contact"]
        on = p["gouge_onset"].values.astype(bool)[ok]
        wear = (p["wear_right"].values + p["wear_left"].values)[ok]
        out.append({
            "A_h_mm": float(p["sweep_value"].values),
            "gouging_probability": float(np.mean(on)),
            "impact_only": float(np.mean(by_imp & ~by_con)),
            "contact_only": float(np.mean(by_con & ~by_imp)),
            "both": float(np.mean(by_imp & by_con)),
            "max_rule_matches_onset": bool(np.array_equal(on, by_imp | by_con)),
            "never_one_sided_above_v_g": float(np.mean((imp == 0) & (con == 0))),
            "impact_q50_q90_MPa": [float(np.quantile(imp, q) / 1e6) for q in (0.5, 0.9)],
            "contact_q50_q90_MPa": [float(np.quantile(con, q) / 1e6) for q in (0.5, 0.9)],
            "front_wear_sum_mean_um": float(np.mean(wear) * 1e6),
            "onset_median_m": float(np.median(p["gouge_position"].values[ok][on])) if on.any() else None,
        })  # fmt: skip
    return out


def first_closings(amplitudes_mm, n_starts: int = 64, seed: int = 0, n_save: int = 12001) -> dict:
    """No.08 physics, n_starts random starts (the ensembles' distributions),
    each amplitude: the front's free play when the armature leaves the hump
    (delta_1 + delta_2 = -(W_1 + W_2) there: the two front gaps together, M4),
    and the first closing of a front contact after the hump: where, and at
    what closing speed v_n (the rate of delta at its zero, M11) and impact
    pressure Z v_n. From `simulate` on a grid of n_save times (3.5 ms /
    12000 = 0.3 us); the traces of the first start are kept for the figure."""
    import jax

    rng = np.random.default_rng(seed)
    x0 = rng.normal(0.0, 0.1e-3, n_starts)
    th0 = rng.normal(0.0, np.radians(0.1), n_starts)
    x0[0], th0[0] = 1e-4, np.radians(0.1)  # No.08's own start first
    out = {"A_h_mm": [], "free_play_um": [], "first_closing_after_hump_m": [], "first_closing_speed": [],
           "first_closing_impact_MPa": [], "closes_within_10cm": [], "traces": {}}  # fmt: skip
    for a in amplitudes_mm:
        sc = load_scenario(example=8, overrides=[f"hump.A_h_mm={a}"])
        p = sc.params
        end = float(p.hump.y_h + p.hump.tau)
        starts = sc.start.__class__(x0=x0, theta0=th0, v_x0=np.zeros(n_starts), omega0=np.zeros(n_starts))
        sol = jax.vmap(functools.partial(simulate, n_save=n_save), in_axes=(None, 0))(p, starts)
        z = np.asarray(sol.states.to_flat())
        t = np.asarray(sol.ts)
        y, play, where, speed = np.asarray(sol.states.y), [], [], []
        for j in range(n_starts):
            gaps = np.asarray(jax.vmap(gouging.front_gaps, in_axes=(0, None))(z[j], p))
            after = np.nonzero(y[j] >= end)[0]
            i0 = after[0]
            play.append(float(-(gaps[i0, 0] + gaps[i0, 1]) * 1e6))
            closing = (gaps[i0:-1] <= 0.0) & (gaps[i0 + 1 :] > 0.0)
            hits = np.argwhere(closing)
            if hits.size:
                i, side = hits[0][0] + i0, hits[0][1]
                where.append(float(y[j, i + 1] - end))
                speed.append(float((gaps[i + 1, side] - gaps[i, side]) / (t[j, i + 1] - t[j, i])))
            else:
                where.append(np.nan)
                speed.append(np.nan)
            if j == 0:
                out["traces"][a] = {"y": y[0], "gaps": gaps}
        out["A_h_mm"].append(float(a))
        out["free_play_um"].append(play)
        out["first_closing_after_hump_m"].append(where)
        out["first_closing_speed"].append(speed)
        out["first_closing_impact_MPa"].append((np.asarray(speed) * gouging.Z_AL_CU / 1e6).tolist())
        out["closes_within_10cm"].append(float(np.mean(np.asarray(where) <= 0.1)))
    return out


def mechanism_figure(points: list[dict], closings: dict, thresholds: dict, path: Path) -> None:
    fig, axes = plt.subplots(2, 3, figsize=(16, 8), constrained_layout=True)
    a = np.array([p["A_h_mm"] for p in points])
    ax = axes[0, 0]
    ax.plot(a, [p["gouging_probability"] for p in points], "o-", color="k", label="P(gouge)")
    ax.plot(a, [p["impact_only"] for p in points], "s--", color="C3", label="by the impact pressure alone")
    ax.plot(a, [p["contact_only"] for p in points], "^--", color="C0", label="by the contact pressure alone")
    ax.plot(a, [p["both"] for p in points], "v:", color="C4", label="by both")
    ax.plot(a, [p["never_one_sided_above_v_g"] for p in points], "x-", color="0.5", label="never one-sided above v_g")
    ax.set_xlabel("hump amplitude A_h [mm]")
    ax.set_ylabel("fraction of launches (400)")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    ax.set_title("(a) which threshold makes the onsets")
    ax = axes[0, 1]
    for key, color, label in (("impact_q50_q90_MPa", "C3", "Z v_n"), ("contact_q50_q90_MPa", "C0", "N/A_f")):
        q = np.array([p[key] for p in points])
        ax.plot(a, q[:, 0], "o-", color=color, label=f"largest one-sided {label} above v_g: median")
        ax.plot(a, q[:, 1], "o--", color=color, label=f"{label}: 90% quantile")
    ax.axhline(thresholds["p_impact"] / 1e6, color="k", ls=":", lw=1)
    ax.text(a[-1], thresholds["p_impact"] / 1e6 * 1.08, "threshold 70 MPa", ha="right", fontsize=8)
    ax.set_xlabel("hump amplitude A_h [mm]")
    ax.set_ylabel("pressure [MPa]")
    ax.set_yscale("log")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3, which="both")
    ax.set_title("(b) the criterion's quantities per launch (400)")
    ax = axes[0, 2]
    c = closings
    ca = np.array(c["A_h_mm"])
    play = np.array(c["free_play_um"])
    ax.plot(ca, np.median(play, axis=1), "o-", color="C2", label="free play of the front leaving the hump (median)")
    ax.fill_between(ca, np.quantile(play, 0.1, axis=1), np.quantile(play, 0.9, axis=1), color="C2", alpha=0.2)
    ax.plot(
        ca, [p["front_wear_sum_mean_um"] for p in points], "s:", color="C2", label="W_1 + W_2 at the muzzle (mean, 400)"
    )
    ax.plot(ca, 1e3 * ca, "k:", lw=1, label="A_h")
    ax.set_xlabel("hump amplitude A_h [mm]")
    ax.set_ylabel("[um]")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    ax.set_title("(c) the hump wears both fronts: free play = -(delta_1 + delta_2)")
    ax = axes[1, 0]
    where = np.array(c["first_closing_after_hump_m"])
    imp = np.array(c["first_closing_impact_MPa"])
    ax.plot(ca, np.nanmedian(where, axis=1) * 100, "o-", color="C1", label="distance to the first closing (median)")
    ax.fill_between(ca, np.nanquantile(where, 0.1, axis=1) * 100, np.nanquantile(where, 0.9, axis=1) * 100,
                    color="C1", alpha=0.2)  # fmt: skip
    ax.set_xlabel("hump amplitude A_h [mm]")
    ax.set_ylabel("first front closing after the hump [cm past it]", color="C1")
    ax.grid(alpha=0.3)
    ax2 = ax.twinx()
    ax2.plot(ca, np.nanmedian(imp, axis=1), "s-", color="C3", label="its Z v_n (median)")
    ax2.plot(ca, np.nanquantile(imp, 0.9, axis=1), "s--", color="C3", label="its Z v_n (90%)")
    ax2.axhline(thresholds["p_impact"] / 1e6, color="k", ls=":", lw=1)
    ax2.set_ylabel("impact pressure of that closing [MPa]", color="C3")
    ax2.set_yscale("log")
    ax2.legend(fontsize=7, loc="upper right")
    ax.set_title(f"(d) the first closing after the hump ({play.shape[1]} starts)")
    ax = axes[1, 1]
    for amp, color in ((0.25, "C1"), (1.5, "C5")):
        tr = c["traces"].get(amp)
        if tr is None:
            continue
        y, g = tr["y"], tr["gaps"] * 1e6
        sel = (y > 1.40) & (y < 2.2)
        ax.plot(y[sel], g[sel, 0], "-", color=color, lw=0.9, label=f"A_h {amp} mm: right front delta_1")
        ax.plot(y[sel], g[sel, 1], "--", color=color, lw=0.9, label=f"A_h {amp} mm: left front delta_2")
    ax.axhline(0, color="k", lw=0.8)
    ax.axvspan(1.48, 1.51, color="0.9", zorder=0)
    ax.set_xlabel("axial position y [m] (hump shaded)")
    ax.set_ylabel("front compression [um] (> 0 closed)")
    ax.set_ylim(-900, 300)
    ax.legend(fontsize=7, loc="lower right")
    ax.grid(alpha=0.3)
    ax.set_title("(e) No.08's start: the front gaps after the hump")
    ax = axes[1, 2]
    ax.plot(ca, c["closes_within_10cm"], "o-", color="C1", label="a front closes within 10 cm of the hump")
    ax.plot(a, [p["gouging_probability"] for p in points], "o-", color="k", label="P(gouge) (400)")
    ax.set_xlabel("hump amplitude A_h [mm]")
    ax.set_ylabel("fraction of launches")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    ax.set_title("(f) a quick return to a rail, against P(gouge)")
    fig.savefig(path, dpi=85)
    plt.close(fig)


def profiles_figure(path: Path) -> dict:
    """Drawn profiles of the study's spectrum, and the modes against the declared PSD."""
    r = load_scenario(example=4, overrides=[{"roughness": {**ROUGH, "rms": 20e-6}}]).params.roughness
    Y = np.linspace(0.0, 3.0, 3001)
    fig, axes = plt.subplots(1, 2, figsize=(12, 3.6), constrained_layout=True)
    ax = axes[0]
    jitter, coef = roughness.draw_modes(0, np.arange(3), 16)
    import equinox as eqx

    stats = []
    for j in range(3):
        rj = eqx.tree_at(lambda q: (q.jitter, q.coef), r, (jitter[j], coef[j]))
        gR, gL = roughness.profile_on_grid(Y, rj)
        ax.plot(Y, gR * 1e6, lw=0.8, color=f"C{j}", label=f"launch {j}: right")
        ax.plot(Y, gL * 1e6, lw=0.8, ls="--", color=f"C{j}", label=f"launch {j}: left")
        stats.append(float(np.sqrt(np.mean(gR**2)) * 1e6))
    ax.set_xlabel("axial position Y [m]")
    ax.set_ylabel("inward displacement [um]")
    ax.set_title("drawn profiles, sigma 20 um, exponential, l 0.1 m, 20 mm - 3 m, 16 modes")
    ax.legend(fontsize=6, ncol=3)
    ax.grid(alpha=0.3)
    ax = axes[1]
    import jax

    k, amp = (np.asarray(v) for v in jax.jit(roughness.spectrum)(r))
    ell = float(r.corr_length)
    kk = np.geomspace(2 * np.pi / 3.0, 2 * np.pi / 0.02, 400)
    S = (2 * 20e-6**2 * ell / np.pi) / (1 + (kk * ell) ** 2)
    ax.loglog(2 * np.pi / kk, np.sqrt(S * kk * np.log(150) / 16) * 1e6, "k-", lw=1,
              label="declared: sqrt(S(k) dk) of a bin [um]")  # fmt: skip
    ax.loglog(2 * np.pi / k, amp * 1e6, "o", color="C3", label="the 16 modes' amplitudes sigma w_j (launch 0)")
    for f_hz, name in ((13.0e3, "front lateral 13 kHz"), (4.7e3, "rocking 4.7 kHz"), (1.3e3, "rear lateral 1.3 kHz")):
        ax.axvline(1470.0 / f_hz, color="0.5", ls=":", lw=1)
        ax.text(1470.0 / f_hz, ax.get_ylim()[0] * 1.5, f" {name}\n at v_cr", fontsize=7, color="0.4")
    ax.set_xlabel("wavelength [m]")
    ax.set_ylabel("amplitude [um]")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3, which="both")
    ax.set_title("the spectrum: modes against the declared PSD")
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return {"rms_of_drawn_right_profiles_um": stats}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=400, help="launches per ensemble")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--work", type=Path, default=Path("out/gouging_along_barrel"))
    ap.add_argument("--figures", type=Path, default=Path("docs/figures"))
    ap.add_argument("--skip", nargs="*", default=[], choices=["rough", "hump", "mechanism", "profiles"])
    args = ap.parse_args(argv)
    args.work.mkdir(parents=True, exist_ok=True)
    args.figures.mkdir(parents=True, exist_ok=True)
    results_path = args.figures / "gouging_along_barrel.json"
    results = json.loads(results_path.read_text()) if results_path.exists() else {}
    results.update(n=args.n, seed=args.seed, roughness=ROUGH, rms_um=list(RMS_UM), code_digest=code_digest(),
                   paper_craters_m=list(PAPER_CRATERS))  # fmt: skip
    L_b = float(load_scenario(example=4).config["launcher"]["L_b"])

    def save():
        results_path.write_text(json.dumps(results, indent=1) + "\n")

    if "profiles" not in args.skip:
        results["profiles"] = profiles_figure(args.figures / "roughness_profiles.png")
        save()

    if "rough" not in args.skip:
        datasets = {}
        for key, no in (("rough", 4), ("rough_hump", 8)):
            t0 = time.perf_counter()
            ens = sweep(rough_scenario(no), "roughness.rms_um", RMS_UM, args.n, args.seed,
                        out=args.work / f"sweep_{key}.nc", resume=True)  # fmt: skip
            datasets[key] = ens.dataset
            results[key] = along_barrel(ens.dataset, L_b)
            results[f"{key}_summary"] = [
                {
                    k: s[k]
                    for k in (
                        "sweep_value",
                        "lean_right_fraction",
                        "lean_left_fraction",
                        "lean_none_fraction",
                        "mean_steps",
                        "gouging_side_fractions",
                    )
                }  # fmt: skip
                for s in summarize_sweep(ens.dataset)
            ]
            results[f"{key}_wall_s"] = time.perf_counter() - t0  # 0 where resumed from a finished file
            print(f"{key}: {results[f'{key}_wall_s']:.0f} s", flush=True)
            save()
        results["y_at_v_g"] = float(np.nanmedian(datasets["rough"]["gouge_y_at_v_g"].values))
        barrel_figure(results, datasets, args.figures / "gouging_along_barrel.png", L_b)
        cumulative_figure(datasets, args.figures / "gouging_along_barrel_cumulative.png", L_b)
        save()

    if "hump" not in args.skip:
        t0 = time.perf_counter()
        ens = sweep(load_scenario(example=8), "hump.A_h_mm", HUMP_MM, args.n, args.seed,
                    out=args.work / "sweep_hump.nc", resume=True)  # fmt: skip
        thresholds = json.loads(ens.dataset.attrs["gouging_thresholds_json"])
        results["hump_mechanism"] = hump_mechanism(ens.dataset, thresholds)
        results["thresholds"] = thresholds
        results["hump_wall_s"] = time.perf_counter() - t0
        print(f"hump: {results['hump_wall_s']:.0f} s", flush=True)
        save()
        if "mechanism" not in args.skip:
            t0 = time.perf_counter()
            closings = first_closings(HUMP_MM)
            med = lambda key: [float(np.nanmedian(v)) for v in closings[key]]  # noqa: E731
            results["hump_first_closings"] = {
                "A_h_mm": closings["A_h_mm"],
                "free_play_um_median": med("free_play_um"),
                "first_closing_after_hump_m_median": med("first_closing_after_hump_m"),
                "first_closing_impact_MPa_median": med("first_closing_impact_MPa"),
                "first_closing_impact_MPa_q90": [
                    float(np.nanquantile(v, 0.9)) for v in closings["first_closing_impact_MPa"]
                ],
                "closes_within_10cm": closings["closes_within_10cm"],
                "starts": len(closings["free_play_um"][0]),
            }
            mechanism_figure(
                results["hump_mechanism"], closings, thresholds, args.figures / "gouging_hump_mechanism.png"
            )
            print(f"mechanism: {time.perf_counter() - t0:.0f} s", flush=True)
            save()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
