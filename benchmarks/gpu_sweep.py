"""Engine throughput against ensemble size on one JAX backend (issue 15, item 5).

    python -m benchmarks.gpu_sweep --backend gpu --sizes 10000,100000,1000000 --json gpu.json
    python -m benchmarks.gpu_sweep --backend cpu --sizes 10000,100000,1000000 --json cpu.json
    python -m benchmarks.gpu_sweep --table cpu.json gpu.json

The reference ensemble of `benchmarks.bench_ensemble` (No.04, random starts,
rtol 1e-6, atol 1e-9, float64, gouging monitor on) through
`jaxrail.solve.engine.run_batch` with its default evaluation for the backend
(`fused=None`: the compiled lane kernels on CPU, XLA's evaluation on a GPU).
On CPU the batch is shared by one device per usable core
(`jaxrail.use_cpu_cores()`, `--lanes` lanes each); on a GPU it runs on the
one device with `--lanes` lanes (default 32768: a GPU needs many lanes to
be busy). Sizes above `--chunk` are run as engine calls of `--chunk`
launches, as `jaxrail ensemble` runs its chunks. Each distinct call shape is
compiled and run once first (timed apart, "warm-up"); then each size is
timed once. A size whose time, estimated from the last rate, would exceed
what is left of `--budget` seconds is skipped and its estimate printed
instead. `--table` prints the rows of several such files side by side.
`--force-xla` runs XLA's evaluation on CPU too (the GPU's code path, to test
it on a machine without a GPU).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def parse_sizes(text: str) -> list[int]:
    return [int(float(s)) for s in text.split(",") if s.strip()]


def sweep(args) -> dict:
    if args.backend == "gpu":
        os.environ.setdefault("JAX_PLATFORMS", "cuda")
    else:
        os.environ["JAX_PLATFORMS"] = "cpu"
    import jax

    import jaxrail

    if args.backend == "cpu":
        jaxrail.use_cpu_cores()
    from benchmarks.bench_ensemble import jax_batch
    from jaxrail.solve import engine

    backend = jax.default_backend()
    devices = jax.local_devices()
    if args.backend == "gpu" and backend not in ("gpu", "cuda", "rocm"):
        raise SystemExit(f"gpu_sweep: JAX's backend is {backend!r}, not a GPU (devices: {devices})")
    fused = False if args.force_xla else engine.kernels_by_default()
    lanes = args.lanes or (engine.DEFAULT_LANES if backend == "cpu" else 32768)
    info = dict(
        backend=backend,
        device=str(devices[0].device_kind),
        devices=len(devices),
        lanes=lanes,
        fused=fused,
        chunk=args.chunk,
        jax=jax.__version__,
        machine=platform.processor() or platform.machine(),
        cores=os.cpu_count(),
        load_before=os.getloadavg(),
    )
    print(f"gpu_sweep: {backend} ({info['device']} x {len(devices)}), lanes {lanes}, kernels {fused}", file=sys.stderr)

    def call(m: int, seed: int):
        params, starts = jax_batch(m, seed=seed)
        res = engine.run_batch(params, starts, lanes=lanes, fused=fused)
        return jax.block_until_ready(res)

    rows, t_left, rate, compile_s = [], float(args.budget), None, 0.0
    warmed: set[int] = set()
    for n in parse_sizes(args.sizes):
        shapes = sorted({min(args.chunk, n - lo) for lo in range(0, n, args.chunk)})
        # the estimate: this size at the last rate, and a compile like the last per new call shape
        estimate = None if rate is None else n / rate + compile_s * len(set(shapes) - warmed)
        if estimate is not None and estimate > t_left:
            rows.append(dict(n=n, skipped=True, estimate_s=estimate))
            print(f"  n = {n}: skipped (~{estimate:.0f} s, {t_left:.0f} s left)", file=sys.stderr)
            continue
        new_shapes = [m for m in shapes if m not in warmed]
        t0 = time.perf_counter()
        for m in new_shapes:
            call(m, seed=12345)
            warmed.add(m)
        warmup = time.perf_counter() - t0
        if new_shapes:
            compile_s = max(compile_s, warmup / len(new_shapes))
        steps, codes = [], []
        t0 = time.perf_counter()
        for lo in range(0, n, args.chunk):
            res = call(min(args.chunk, n - lo), seed=lo)
            steps.append(np.asarray(res.summary.num_steps))
            codes.append(np.asarray(res.summary.result))
        wall = time.perf_counter() - t0
        t_left -= wall + warmup
        rate = n / wall
        steps = np.concatenate(steps)
        rows.append(
            dict(
                n=n,
                seconds=wall,
                launches_per_s=rate,
                mean_steps=float(steps.mean()),
                ok_fraction=float(np.mean(np.concatenate(codes) == 0)),
                warmup_s=warmup,
            )
        )
        print(f"  n = {n}: {wall:.1f} s, {rate:.0f} launches/s (warm-up {warmup:.1f} s)", file=sys.stderr, flush=True)
    info["load_after"] = os.getloadavg()
    return dict(info=info, rows=rows)


def table(paths) -> str:
    runs = [json.loads(Path(p).read_text()) for p in paths]
    sizes = sorted({r["n"] for run in runs for r in run["rows"]})
    heads = []
    for run in runs:
        i = run["info"]
        kern = "kernels" if i["fused"] else "XLA"
        heads.append(f"{i['backend']}: {i['device']} x{i['devices']}, {i['lanes']} lanes, {kern}")
    lines = ["engine throughput, launches/s (No.04 reference ensemble, rtol 1e-6, atol 1e-9, float64)", ""]
    for j, h in enumerate(heads):
        i = runs[j]["info"]
        lines.append(f"  [{j}] {h}; jax {i['jax']}; load {i['load_before']} -> {i['load_after']}")
    lines.append("")
    lines.append(f"  {'n':>9s} " + " ".join(f"{f'[{j}]':>22s}" for j in range(len(runs))) + "   ratio [last]/[0]")
    for n in sizes:
        cells, rates = [], []
        for run in runs:
            r = next((r for r in run["rows"] if r["n"] == n), None)
            if r is None:
                cells.append("-")
                rates.append(None)
            elif r.get("skipped"):
                cells.append(f"skipped (~{r['estimate_s']:.0f} s)")
                rates.append(None)
            else:
                cells.append(f"{r['launches_per_s']:.0f} ({r['seconds']:.1f} s)")
                rates.append(r["launches_per_s"])
        ratio = f"{rates[-1] / rates[0]:.2f}" if len(rates) > 1 and rates[0] and rates[-1] else "-"
        lines.append(f"  {n:>9d} " + " ".join(f"{c:>22s}" for c in cells) + f"   {ratio:>8s}")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--backend", choices=("cpu", "gpu"), default="gpu")
    ap.add_argument("--sizes", default="10000,100000,1000000")
    ap.add_argument("--chunk", type=int, default=100_000, help="launches per engine call (default 100000)")
    ap.add_argument("--lanes", type=int, default=None, help="lanes per device (CPU 128, GPU 32768)")
    ap.add_argument("--budget", type=float, default=180.0, help="seconds for the timed runs (default 180)")
    ap.add_argument("--force-xla", action="store_true", help="XLA's evaluation also on CPU (the GPU's path)")
    ap.add_argument("--json", help="write the rows here")
    ap.add_argument("--table", nargs="+", metavar="JSON", help="print the rows of these files side by side")
    args = ap.parse_args(argv)
    if args.table:
        print(table(args.table))
        return 0
    out = sweep(args)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    else:
        print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
