"""A taper designed by gradients (issue 16, docs/monte_carlo.md "A taper designed
by gradients"): `jaxrail.studies.taper.design_taper` on No.04 physics with
the mean-squared-lean risk, and on No.04 physics on rough rails (sigma 30 um,
where a third of the untapered launches gouge) with the softplus-pressure
risk; the Pareto curves (gradient path beside a sweep of Delta_d 0-2 mm);
the gradient checks and the cost of a gradient against a forward ensemble.

    python experiments/taper_study.py [--n 64] [--seed 0] [--rtol 1e-8]
        [--figures docs/figures] [--parts lean pressure]

Each part's numbers go to --figures/taper_study.json as soon as it is done;
a part already there is not rerun (delete its entry to redo it).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from jaxrail.scenario.config import load_scenario
from jaxrail.studies.ensemble import run_ensemble
from jaxrail.studies.spec import code_digest
from jaxrail.studies.stats import summarize
from jaxrail.studies.taper import TaperProblem, design_taper
from jaxrail.studies.taper_plots import pareto_figure

ROUGH = {"rails": "both", "rms": 30e-6, "psd": "exponential", "corr_length": 0.1, "wavelength_min": 0.02,
         "wavelength_max": 3.0, "modes": 16}  # fmt: skip
PARTS = {
    "lean": (4, [], "lean"),
    "pressure": (4, [{"roughness": ROUGH}], "pressure"),
}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rtol", type=float, default=1e-8)
    ap.add_argument("--budget", type=float, default=0.005)
    ap.add_argument("--iterations", type=int, default=20)
    ap.add_argument("--figures", type=Path, default=Path("docs/figures"))
    ap.add_argument("--parts", nargs="*", default=list(PARTS), choices=list(PARTS))
    args = ap.parse_args(argv)
    args.figures.mkdir(parents=True, exist_ok=True)
    path = args.figures / "taper_study.json"
    results = json.loads(path.read_text()) if path.exists() else {}
    results.update(n=args.n, seed=args.seed, rtol=args.rtol, atol=args.rtol * 1e-3, budget=args.budget,
                   code_digest=code_digest())  # fmt: skip
    for part in args.parts:
        if part in results:
            continue
        no, overrides, objective = PARTS[part]
        solver = {"solver": {"rtol": args.rtol, "atol": args.rtol * 1e-3}}
        scenario = load_scenario(example=no, overrides=[*overrides, solver])
        t0 = time.perf_counter()
        problem = TaperProblem(scenario, args.n, args.seed, objective=objective)
        design = design_taper(problem, budget=args.budget, iterations=args.iterations)
        untapered = summarize(run_ensemble(scenario, args.n, args.seed, progress=False).dataset)
        entry = design.to_json()
        entry.update(objective=objective, scenario=f"No.{no:02d}", overrides=overrides,
                     wall_time_s=time.perf_counter() - t0,
                     untapered_gouging_probability=untapered["gouging_probability"],
                     untapered_gouging_probability_ci=untapered["gouging_probability_ci"])  # fmt: skip
        results[part] = entry
        path.write_text(json.dumps(results, indent=1) + "\n")
        where = " on rough rails (30 um)" if overrides else ""
        title = f"No.{no:02d}{where}: {objective} risk, n {args.n}"
        pareto_figure(design, args.figures / f"taper_pareto_{part}.png", title=title)
        d = design.design
        print(f"{part}: Delta_d {d['Delta_d'] * 1e3:.3f} mm, shape {d['shape']:+.3f}, risk {design.risk:.4g}, "
              f"v {design.muzzle_velocity:.2f} m/s, P(gouge) {design.gouging_probability} "
              f"(untapered {untapered['gouging_probability']})", flush=True)  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
