"""Peak memory of an ensemble's book-keeping at 10^5 launches.

    python benchmarks/ensemble_memory.py [--n 100000] [--chunk 4096] [--real 512]

The claim (docs/monte_carlo.md): `run_ensemble` holds only per-launch inputs
and outputs (a few hundred bytes a launch), so 10^5 launches stay far under
2 GB. Simulating 10^5 launches takes hours on a laptop, so the book-keeping
(sampling, batching, checkpoints, concatenation, the netCDF file) is measured
with a stand-in engine that returns outputs of the real engine's shapes at
once; `--real N` then runs N real launches in a fresh process to show the
engine's own footprint per chunk. Reports peak resident set size (ru_maxrss).
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def stub_run(n: int, chunk: int) -> dict:
    import jax
    import jax.numpy as jnp

    import jaxrail.solve.engine as engine
    from jaxrail.scenario.config import load_scenario
    from jaxrail.studies.dataset import load_ensemble
    from jaxrail.studies.ensemble import run_ensemble

    real = engine.run_batch
    struct = None

    @jax.jit
    def fake(params, starts):
        # outputs of the real engine's structure, made from the inputs
        x = starts.x0 + starts.theta0

        # (a call's size is its own: a chunk beyond CALL_PER_DEVICE is several calls)
        def like(s):
            col = x.reshape(-1, *[1] * (len(s.shape) - 1))
            return jnp.broadcast_to(col, (x.shape[0], *s.shape[1:])).astype(s.dtype)

        return jax.tree_util.tree_map(like, struct)

    def stand_in(params, starts, **kw):
        return fake(params, starts)

    sc = load_scenario(example=4)
    # the real engine's output structure for a batch of `chunk` (no solve: eval_shape)
    from jaxrail.studies.sampling import apply_inputs

    b = apply_inputs(sc.params, sc.start, {"start.x0": [0.0] * chunk})
    struct = jax.eval_shape(lambda p, s: real(p, s, lanes=min(chunk, engine.DEFAULT_LANES), devices=1), *b)
    engine.run_batch = stand_in
    before = rss_mb()
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "big.nc"
        ens = run_ensemble(sc, n, seed=0, chunk=chunk, lanes=engine.DEFAULT_LANES, out=out, devices=1, progress=False)
        size = out.stat().st_size
        ds = load_ensemble(out)
        assert ds.sizes["launch"] == n
    engine.run_batch = real
    return {
        "n": n,
        "chunk": chunk,
        "variables": len(ens.dataset.data_vars),
        "file_MB": size / 1e6,
        "dataset_MB": ens.dataset.nbytes / 1e6,
        "rss_after_imports_MB": before,
        "peak_rss_MB": rss_mb(),
        "wall_s": time.perf_counter() - t0,
    }


def real_run(n: int) -> dict:
    code = f"""
import json, resource, time, tempfile
from pathlib import Path
from jaxrail.scenario.config import load_scenario
from jaxrail.studies.ensemble import run_ensemble
t0 = time.perf_counter()
with tempfile.TemporaryDirectory() as tmp:
    run_ensemble(load_scenario(example=4), {n}, seed=0, chunk={n}, out=Path(tmp) / "r.nc", progress=False)
print(json.dumps({{"n": {n}, "peak_rss_MB": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                   "wall_s": time.perf_counter() - t0}}))
"""
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return json.loads(p.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--chunk", type=int, default=4096)
    ap.add_argument("--real", type=int, default=0, help="also run this many real launches (fresh process)")
    args = ap.parse_args(argv)
    report = {"bookkeeping": stub_run(args.n, args.chunk)}
    if args.real:
        report["real_engine"] = real_run(args.real)
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
