"""The compiled lane kernels' vector width: the engine with the kernels built
for 512-bit vectors (jaxrail's default, `kernels.CXX_FLAGS`) against the same
kernels built for 256-bit vectors (the default before 2026-12-25).

    python -m benchmarks.bench_vector_width [--n 2048] [--rounds 3] [--json FILE]

Each variant runs in a fresh process on one core (`taskset -c 0` where the
machine has it, one CPU device, 128 lanes, the reference ensemble of
`benchmarks.bench_ensemble`), the variants alternating round by round so
that a change of the machine's load hits both; in each process the engine is
run once (compile, and the kernels' build on a first run, timed apart) and
then timed 3 times, the best counting. Reported per round: launches/s of
each and their ratio; the median ratio counts. The results of the two are
compared too: every leaf of the engine's output must be bit for bit the same
(the vector width changes how many lanes an instruction takes, not what is
computed in a lane). On a CPU without AVX-512 both variants build the same
AVX2 code and the ratio is 1 within noise.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def child(width: int, n: int, out: str) -> dict:
    import time

    from jaxrail._accel import kernels

    flag = f"-mprefer-vector-width={width}"
    kernels.CXX_FLAGS = tuple(flag if f.startswith("-mprefer-vector-width") else f for f in kernels.CXX_FLAGS)
    import jax

    from benchmarks.bench_ensemble import best_of, jax_batch
    from jaxrail.solve import engine

    params, starts = jax_batch(n)

    def run():
        return jax.block_until_ready(engine.run_batch(params, starts, lanes=engine.DEFAULT_LANES, devices=1))

    t0 = time.perf_counter()
    result = run()
    first = time.perf_counter() - t0
    best, _, _ = best_of(run, 3)
    np.savez(out, *[np.asarray(x) for x in jax.tree_util.tree_leaves(result)])
    return dict(width=width, launches_per_s=n / best, first_call_s=first, wall_s=best)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=2048, help="launches per timed run")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--json", default=None, help="write the rounds here too")
    ap.add_argument("--_child", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--_out", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args._child is not None:
        print(json.dumps(child(args._child, args.n, args._out)))
        return 0

    pin = ["taskset", "-c", "0"] if shutil.which("taskset") else []
    env = {**os.environ, "JAX_NUM_CPU_DEVICES": "1"}
    rounds, same = [], True
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            row = {}
            for width in (256, 512) if r % 2 == 0 else (512, 256):
                out = str(Path(tmp) / f"{width}.npz")
                cmd = [*pin, sys.executable, "-m", "benchmarks.bench_vector_width", "--_child", str(width)]
                cmd += ["--n", str(args.n), "--_out", out]
                done = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, check=True)
                row[width] = json.loads(done.stdout.strip().splitlines()[-1])
            a, b = np.load(str(Path(tmp) / "256.npz")), np.load(str(Path(tmp) / "512.npz"))
            same &= all(np.array_equal(a[k], b[k], equal_nan=True) for k in a.files)
            ratio = row[512]["launches_per_s"] / row[256]["launches_per_s"]
            rounds.append(dict(round=r, **{f"w{w}": row[w] for w in row}, ratio=ratio))
            print(
                f"round {r}: 256-bit {row[256]['launches_per_s']:.0f} launches/s, "
                f"512-bit {row[512]['launches_per_s']:.0f} launches/s, ratio {ratio:.2f}",
                flush=True,
            )
    median = float(np.median([r["ratio"] for r in rounds]))
    print(f"median ratio 512/256: {median:.2f}; results bit for bit the same: {same}; load {os.getloadavg()[0]:.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps(dict(rounds=rounds, median_ratio=median, identical=same), indent=1))
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
