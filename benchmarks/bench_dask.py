"""The dask path against the local run (docs/performance.md, issue 15 item 7).

    python -m benchmarks.bench_dask [--n 2048] [--chunk 256] [--rounds 2]

The reference ensemble (No.04, rtol 1e-6, atol 1e-9, the default start
distribution, seed 3) of n launches in chunks of `chunk`, run four ways in
this one process, each warmed up first (compile, or the persistent cache's
load, on every worker) and timed as the best of `rounds`:

  local-1  run_ensemble(devices=1): the chunks one after the other on one core;
  dask-1   a LocalCluster of 1 worker process (1 thread, 1 CPU device);
  local-2  run_ensemble(): both cores as two JAX devices sharing each chunk;
  dask-2   a LocalCluster of 2 worker processes, a chunk each at a time.

dask-1 against local-1 runs the same engine calls (a chunk on one device)
one after the other, so (t_dask1 - t_local1) / chunks is the overhead of a
chunk on the dask path (submitting it, pickling the spec there and the
outputs back, the scheduler's round trip); dask-2 against local-2 is what a
user of two cores gets either way. The files' launches are checked
identical (the run's determinism). Times are wall seconds, launches/s.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, default=2048)
    p.add_argument("--chunk", type=int, default=256)
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--json", help="write the results here")
    a = p.parse_args(argv)

    import jaxrail

    jaxrail.use_cpu_cores()
    import distributed
    import numpy as np

    from jaxrail.cli._common import enable_compilation_cache
    from jaxrail.scenario.config import load_scenario
    from jaxrail.studies.ensemble import run_ensemble

    enable_compilation_cache()
    scenario = load_scenario(example=4)
    opts = dict(seed=3, chunk=a.chunk, progress=False)

    def timed(**kw):
        run_ensemble(scenario, a.chunk * 2, **opts, **kw)  # warm-up: compile or load on every worker
        best, ds = float("inf"), None
        for _ in range(a.rounds):
            t0 = time.perf_counter()
            ds = run_ensemble(scenario, a.n, **opts, **kw).dataset
            best = min(best, time.perf_counter() - t0)
        return best, ds

    rows = {}
    rows["local-1"] = timed(devices=1)
    rows["local-2"] = timed()
    for workers in (1, 2):
        with (
            distributed.LocalCluster(
                n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=":0", scheduler_port=0
            ) as cluster,
            distributed.Client(cluster) as client,
        ):
            client.run(enable_compilation_cache)
            rows[f"dask-{workers}"] = timed(client=client)
    ref = rows["local-1"][1]
    for name, (_, ds) in rows.items():
        for k in ds.data_vars:
            np.testing.assert_array_equal(ds[k].values, ref[k].values, err_msg=f"{name}: {k}")
    chunks = -(-a.n // a.chunk)
    result = {
        "n": a.n,
        "chunk": a.chunk,
        "chunks": chunks,
        "load_average": os.getloadavg(),
        "seconds": {k: t for k, (t, _) in rows.items()},
        "launches_per_second": {k: a.n / t for k, (t, _) in rows.items()},
        "dask_overhead_per_chunk_s": (rows["dask-1"][0] - rows["local-1"][0]) / chunks,
        "dask2_over_local2": rows["dask-2"][0] / rows["local-2"][0],
    }
    print(f"n = {a.n}, chunk = {a.chunk} ({chunks} chunks), load average {result['load_average'][0]:.1f}")
    print(f"{'run':10s} {'wall [s]':>9s} {'launches/s':>11s}")
    for k, t in result["seconds"].items():
        print(f"{k:10s} {t:9.2f} {a.n / t:11.0f}")
    print(f"dask overhead per chunk (dask-1 - local-1) / chunks: {result['dask_overhead_per_chunk_s'] * 1e3:.0f} ms")
    print(f"dask-2 / local-2 wall time: {result['dask2_over_local2']:.2f}")
    print("launches identical in all four: yes")
    if a.json:
        Path(a.json).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
