"""What drives gouging (issue 16, docs/monte_carlo.md "What drives gouging"):
Sobol' first-order and total indices of the gouging outcome of No.08 physics
(wear, a hump at v_cr) on rough rails, with respect to the start, the wear,
friction and contact parameters, the hump amplitude, the roughness amplitude
and the drawn roughness profile; their convergence with the base sample size
N; a bar chart.

    python experiments/sensitivity_study.py [--n 512] [--seed 0]
        [--work out/sensitivity_study] [--figures docs/figures]

One design of N base rows is run (`jaxrail.studies.sensitivity`, N (D + 2)
launches); the scrambled Sobol' points of a smaller N are the first rows of
the larger design's, so the indices at N/2, N/4, ... come from the first
blocks of the same file (the convergence costs no extra launch). The
launches are written to --work/design_N.nc and not rerun if it exists.
The numbers quoted in the docs go to --figures/sensitivity_study.json.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("JAX_NUM_CPU_DEVICES", str(len(os.sched_getaffinity(0))))

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from jaxrail.scenario.config import load_scenario  # noqa: E402
from jaxrail.studies import sensitivity as S  # noqa: E402
from jaxrail.studies.dataset import load_ensemble  # noqa: E402
from jaxrail.studies.spec import code_digest  # noqa: E402

ROUGH = {"rails": "both", "psd": "exponential", "corr_length": 0.1, "wavelength_min": 0.02, "wavelength_max": 3.0,
         "modes": 16}  # fmt: skip
VARY = (
    "wear.K_w=lognormal(0.05, 0.3)",
    "friction.lambda=uniform(0.005, 0.015)",
    "contact.k_r=lognormal(2e6, 0.2)",
    "contact.Delta_r_mm=uniform(0.3, 0.7)",
    "friction.mu_s=uniform(0.2, 0.3)",
    "friction.mu_d=uniform(0.04, 0.06)",
    "hump.A_h_mm=uniform(0, 1.5)",
    "roughness.rms_um=uniform(0, 50)",
)
SHOWN = ("gouge_onset", "gouge_max_impact_pressure", "lean_side", "gouge_position", "muzzle_velocity")
LABELS = {
    "gouge_onset": "gouging (0/1)",
    "gouge_max_impact_pressure": "largest impact pressure",
    "lean_side": "leaning side",
    "gouge_position": "onset position",
    "muzzle_velocity": "muzzle velocity",
}


def indices_of(ds, names, n_rows, resamples, seed):
    L_b = json.loads(ds.attrs["config_json"])["launcher"]["L_b"]
    values = S.output_values({k: ds[k].values for k in (*S.OUTPUTS, "result")}, L_b)
    rows = n_rows * (len(names) + 2)
    return {o: S.sobol_indices(names, values[o][:rows], num_resamples=resamples, seed=seed)[0] for o in S.OUTPUTS}


def bar_chart(indices, names, path: Path, n: int) -> None:
    fig, axes = plt.subplots(1, len(SHOWN), figsize=(18, 4.6), constrained_layout=True, sharey=True)
    y = np.arange(len(names))
    for ax, out in zip(axes, SHOWN):
        e = indices[out]
        for k, (key, color, dy) in enumerate((("S1", "C0", -0.18), ("ST", "C3", 0.18))):
            v = np.array([np.nan if e[i][key] is None else e[i][key] for i in names])
            ci = np.array([[np.nan, np.nan] if e[i][f"{key}_ci"][0] is None else e[i][f"{key}_ci"] for i in names])
            ax.barh(y + dy, v, height=0.34, color=color, label="first order S1" if k == 0 else "total ST")
            ax.errorbar(v, y + dy, xerr=[v - ci[:, 0], ci[:, 1] - v], fmt="none", ecolor="k", lw=0.8, capsize=2)
        ax.axvline(0, color="k", lw=0.6)
        ax.set_xlim(-0.1, 1.05)
        ax.set_title(LABELS[out])
        ax.grid(alpha=0.3, axis="x")
    axes[0].set_yticks(y, names)
    axes[0].invert_yaxis()
    axes[0].legend(fontsize=8, loc="lower right")
    fig.suptitle(f"Sobol' indices, No.08 physics on rough rails, N = {n} ({n * (len(names) + 2)} launches), "
                 "95% bootstrap intervals")  # fmt: skip
    fig.savefig(path, dpi=85)
    plt.close(fig)


def convergence_figure(conv, names, path: Path) -> None:
    outs = ("gouge_onset", "gouge_max_impact_pressure", "muzzle_velocity")
    fig, axes = plt.subplots(2, len(outs), figsize=(15, 7), constrained_layout=True, sharex=True)
    ns = np.array(sorted(int(k) for k in conv))
    for col, out in enumerate(outs):
        for row, key in enumerate(("S1", "ST")):
            ax = axes[row, col]
            for j, name in enumerate(names):
                entries = [conv[str(n)][out][name] for n in ns]
                v = np.array([np.nan if e[key] is None else e[key] for e in entries], dtype=float)
                ci = np.array([[np.nan if c is None else c for c in e[f"{key}_ci"]] for e in entries], dtype=float)
                ax.plot(ns, v, marker="o", ms=3, color=f"C{j % 10}", ls="-" if j < 10 else "--", label=name)
                ax.fill_between(ns, ci[:, 0], ci[:, 1], color=f"C{j % 10}", alpha=0.08)
            ax.set_xscale("log", base=2)
            ax.set_title(f"{LABELS[out]}: {key}")
            ax.grid(alpha=0.3)
            if row == 1:
                ax.set_xlabel("base sample size N")
    axes[0, 0].legend(fontsize=6, ncol=2)
    fig.savefig(path, dpi=85)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=512, help="base sample size of the design")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--resamples", type=int, default=1000)
    ap.add_argument("--work", type=Path, default=Path("out/sensitivity_study"))
    ap.add_argument("--figures", type=Path, default=Path("docs/figures"))
    args = ap.parse_args(argv)
    args.work.mkdir(parents=True, exist_ok=True)
    scenario = load_scenario(example=8, overrides=[{"roughness": dict(ROUGH)}])
    design = args.work / f"design_{args.n}.nc"
    t0 = time.perf_counter()
    if not design.exists():
        result = S.run_sensitivity(scenario, args.n, args.seed, VARY, num_resamples=args.resamples, out=design)
        wall = result.wall_time
    else:
        wall = None
    ds = load_ensemble(design)
    names = json.loads(ds.attrs["sensitivity_json"])["inputs"]
    conv = {}
    n = 16
    while n <= args.n:
        conv[str(n)] = indices_of(ds, names, n, args.resamples, args.seed)
        n *= 2
    final = conv[str(args.n)]
    ok = ds["result"].values == 0
    results = {
        "n": args.n,
        "evaluations": int(ds.sizes["launch"]),
        "failed": int((~ok).sum()),
        "seed": args.seed,
        "vary": list(VARY),
        "roughness": ROUGH,
        "inputs": names,
        "gouging_fraction": float(np.mean(ds["gouge_onset"].values[ok])),
        "indices": final,
        "convergence": conv,
        "wall_time_s": wall,
        "code_digest": code_digest(),
    }
    args.figures.mkdir(parents=True, exist_ok=True)
    (args.figures / "sensitivity_study.json").write_text(json.dumps(results, indent=1) + "\n")
    bar_chart(final, names, args.figures / "sensitivity_bars.png", args.n)
    convergence_figure(conv, names, args.figures / "sensitivity_convergence.png")
    print(f"done in {time.perf_counter() - t0:.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
