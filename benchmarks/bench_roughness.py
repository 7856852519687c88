"""What the rail roughness (docs/model.md M8, random irregularity) costs the
ensemble engine (issue 16).

    python -m benchmarks.bench_roughness [--n 512] [--repeat 3] [--devices 1] [--modes 16]
        [--json benchmarks/results/bench_roughness.json]

No.04 physics, the reference starts of benchmarks/bench_ensemble.py, rtol
1e-6, atol 1e-9, the compiled lane kernels, one engine call of n launches:

  (a) smooth rails (`roughness.rails = "none"`: no roughness traced),
  (b) the same with `roughness.rails = "both"` and rms 0 (the roughness
      traced, every mode of amplitude 0: the launch of (a) bit for bit, so the
      same steps, and only the cost of evaluating the modes shows),
  (c) rough rails, rms 10 um, the default spectrum (exponential, l 0.1 m,
      20 mm - 3 m, `--modes` modes): more steps too, as the solver resolves
      the profile.

Each is warmed up (compile timed apart) and the best of `--repeat` timed
runs counts, the three interleaved so that the load of a shared machine
falls on all alike. Reported: launches/s, mean steps (accepted + rejected),
wall time x devices per step and launch, process CPU time per step, and the
ratios to (a). Also the vector field alone (one kernel call over 1024 lanes
of random states, us per lane). The load average is printed: ratios within a
run are what to read.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=512)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--devices", type=int, default=1)
    ap.add_argument("--modes", type=int, default=16)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    os.environ.setdefault("JAX_NUM_CPU_DEVICES", str(args.devices))
    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import numpy as np

    from benchmarks.bench_ensemble import best_of, reference_starts
    from jaxrail._accel import kernels
    from jaxrail.physics.dynamics import vector_field
    from jaxrail.physics.params import Start
    from jaxrail.scenario.config import load_scenario
    from jaxrail.solve import engine

    load0 = os.getloadavg()
    x0, th0 = reference_starts(args.n)
    rough = {"rails": "both", "modes": args.modes}
    cases = {
        "a_smooth": load_scenario(example=4),
        "b_traced_rms0": load_scenario(example=4, overrides=[{"roughness": {**rough, "rms": 0.0}}]),
        "c_rough_10um": load_scenario(example=4, overrides=[{"roughness": {**rough, "rms": 10e-6}}]),
    }
    batches, runs = {}, {}
    for name, sc in cases.items():
        params = engine.broadcast_batch(sc.params, args.n)
        starts = engine.broadcast_batch(Start(), args.n)
        starts = eqx.tree_at(lambda s: (s.x0, s.theta0), starts, (jnp.asarray(x0), jnp.asarray(th0)))
        batches[name] = (params, starts)

        def run(name=name):
            p, s = batches[name]
            return jax.block_until_ready(engine.run_batch(p, s, devices=args.devices))

        t0 = time.perf_counter()
        run()
        runs[name] = {"run": run, "compile": time.perf_counter() - t0, "wall": np.inf}
    for _ in range(args.repeat):  # interleaved: a shared machine's load falls on all three
        for r in runs.values():
            wall, cpu, res = best_of(r["run"], 1)
            if wall < r["wall"]:
                r.update(wall=wall, cpu=cpu, steps=np.asarray(res.summary.num_steps))
    out = {"n": args.n, "devices": args.devices, "modes": args.modes, "load_before": load0, "cases": {}}
    base = runs["a_smooth"]
    for name, r in runs.items():
        steps = float(r["steps"].mean())
        per_step = r["wall"] * args.devices / (args.n * steps) * 1e6
        out["cases"][name] = {
            "launches_per_s": args.n / r["wall"],
            "mean_steps": steps,
            "us_per_step_and_launch": per_step,
            "cpu_us_per_step_and_launch": r["cpu"] / (args.n * steps) * 1e6,
            "compile_s": r["compile"] - r["wall"],
            "time_vs_smooth": r["wall"] / base["wall"],
            "per_step_vs_smooth": per_step / (base["wall"] * args.devices / (args.n * base["steps"].mean()) * 1e6),
        }
    # the vector field alone, one kernel call over 1024 lanes
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests" / "accel"))
    from test_kernels import random_lanes

    vf = {}
    for name, sc in cases.items():
        t, z, params = random_lanes(sc, 1024, seed=0)
        sds = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape[:-1], x.dtype), (z, params))
        f = jax.jit(kernels.lane_kernel(vector_field, jax.ShapeDtypeStruct((), jnp.float64), *sds))
        f(t, z, params).block_until_ready()
        best = np.inf
        for _ in range(5):
            t0 = time.perf_counter()
            for _ in range(50):
                r = f(t, z, params)
            r.block_until_ready()
            best = min(best, (time.perf_counter() - t0) / 50 / 1024 * 1e6)
        vf[name] = best
    out["vector_field_us_per_lane"] = vf
    out["load_after"] = os.getloadavg()
    print(json.dumps(out, indent=1))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
