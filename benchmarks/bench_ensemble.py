"""Ensemble throughput of jaxrail against the baselines a user would pick (issues 6, 15).

    python -m benchmarks.bench_ensemble [--n 1024] [--sizes 100,1000,10000] [--full]
        [--devices N] [--lanes 128] [--naive-n 128] [--scipy-n 8] [--rounds 3]
        [--no-cli] [--no-gradients] [--json benchmarks/results/bench_ensemble.json]

About 5 minutes on 2 idle cores with the defaults (10 under load). Reference
ensemble (issue 6): No.04 physics (docs/model.md M9/M10, wear on),
x0 ~ N(0, 0.1 mm), theta0 ~ N(0, 0.1 deg), to the muzzle with the gouging
monitor on, rtol 1e-6, atol 1e-9, float64, all usable cores. Side by side in
one run, each warmed up first with compile (or cache load) timed apart:

  (a) jaxrail's engine, `engine.run_batch`, the batch shared by the local
      devices (one CPU device per usable core, `jaxrail.use_cpu_cores()`),
      (a') the same with XLA's evaluation of the vector field and monitor
      instead of the compiled lane kernels (`fused=False`, jaxrail._accel.kernels),
      and (a'') with the kernels but diffrax's own Tsit5 stage loop instead
      of the whole step as one kernel (`engine._tsit5_step`);
  (b) the naive jit(vmap(diffeqsolve)) (`simulate.solve_launch` vmapped), one
      device, as the obvious code runs;
  (c) scipy solve_ivp (RK45) with the NumPy right-hand side of
      benchmarks/baselines/model_numpy.py, one process per core;
  (d) the Numba scalar Dopri5 of benchmarks/baselines/numba_dopri5.py, prange
      over all cores, with the crowbar as docs/model.md M2 writes it (what the
      issue measured), and (d') the same with jaxrail's crowbar step control
      (`jaxrail.solve.step_control.CrowbarSteps`), the fair like-for-like baseline.

Reported: launches/s, mean and max solver steps (accepted + rejected),
per-step cost (wall time x cores / steps, and process CPU time / steps,
which a shared machine distorts less; cpu/wall shows how many cores a run
really got), compile time, ratios to Numba; the gradient rows of
`benchmarks.bench_gradients` (a fit-like loss of one launch and an ensemble
mean, against their forward solves); the engine's throughput and peak memory
against ensemble size (each size in a fresh process); and the headline
(issue 15): the marginal throughput of the CLI as a user types it,

    jaxrail ensemble --example 04 --n N --seed 3 --rtol 1e-6 --atol 1e-9

(no environment variable: all cores by default), (8704 - 512) / (t(8704) -
t(512)) with start-up and compile (persistent-cache load) in both, beside the
Numba baselines measured the same way (fresh processes, prange over all
cores), in `--rounds` alternating rounds; the median ratio counts. The
machine may be shared: the load average is printed and every ratio is taken
within this run.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

DEG = np.pi / 180.0
ROOT = Path(__file__).resolve().parent.parent


def reference_starts(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    return rng.normal(0.0, 0.1e-3, n), rng.normal(0.0, 0.1 * DEG, n)


def rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def best_of(fn, repeat: int) -> tuple[float, float, object]:
    """Best wall time of `repeat` calls, the process CPU time (all threads) of
    that call, and its output."""
    best, cpu, out = np.inf, np.inf, None
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        wall = time.perf_counter() - t0
        if wall < best:
            best, cpu = wall, time.process_time() - c0
    return best, cpu, out


# --------------------------------------------------------------------------
# (a) engine and (b) naive, in this process (devices fixed at start)
# --------------------------------------------------------------------------
def jax_batch(n: int, seed: int = 0):
    import equinox as eqx
    import jax.numpy as jnp

    import jaxrail
    from jaxrail.physics.params import Start
    from jaxrail.solve import engine

    x0, th0 = reference_starts(n, seed)
    params = engine.broadcast_batch(jaxrail.example(4).params, n)
    starts = engine.broadcast_batch(Start(), n)
    starts = eqx.tree_at(lambda s: (s.x0, s.theta0), starts, (jnp.asarray(x0), jnp.asarray(th0)))
    return params, starts


def bench_engine(n: int, lanes: int, devices: int, repeat: int, fused: bool = True, stage_loop: bool = False) -> dict:
    import diffrax
    import jax

    from jaxrail.solve import engine

    class StageLoopTsit5(diffrax.Tsit5):
        """Tsit5 by another type: the engine fuses the step of diffrax.Tsit5 itself only."""

    params, starts = jax_batch(n)
    solver = StageLoopTsit5() if stage_loop else diffrax.Tsit5()

    def run():
        res = engine.run_batch(params, starts, lanes=lanes, devices=devices, fused=fused, solver=solver)
        return jax.block_until_ready(res)

    t0 = time.perf_counter()
    run()
    first = time.perf_counter() - t0
    wall, cpu, res = best_of(run, repeat)
    steps = np.asarray(res.summary.num_steps)
    codes = np.asarray(res.summary.result)
    return dict(
        n=n,
        wall=wall,
        cpu=cpu,
        compile=first - wall,
        steps=steps,
        ok=int((codes == 0).sum()),
        cores=devices,
        gouging=float(np.asarray(res.gouging.onset).mean()),
        lean_right=float((np.asarray(res.summary.lean_side) > 0).mean()),
    )


def bench_naive(n: int, repeat: int) -> dict:
    import diffrax
    import jax

    from jaxrail.solve.launch import solve_launch

    params, starts = jax_batch(n)

    @jax.jit
    def naive(p, s):
        def one(p1, s1):
            sol = solve_launch(p1, s1, saveat=diffrax.SaveAt(t1=True))
            return sol.ys[-1], sol.stats["num_steps"], sol.result

        return jax.vmap(one)(p, s)

    run = lambda: jax.block_until_ready(naive(params, starts))  # noqa: E731
    t0 = time.perf_counter()
    run()
    first = time.perf_counter() - t0
    wall, cpu, (_, steps, _) = best_of(run, repeat)
    return dict(n=n, wall=wall, cpu=cpu, compile=first - wall, steps=np.asarray(steps), cores=1)


# --------------------------------------------------------------------------
# (c) scipy and (d) numba
# --------------------------------------------------------------------------
def _scipy_one(args):
    from benchmarks.baselines.model_numpy import example_params, solve_scipy

    x0, th0 = args
    p = example_params(4)
    p.update(x0=float(x0), theta0=float(th0))
    out = solve_scipy(p, rtol=1e-6, atol=1e-9)
    return out["num_steps"], out["nfev"], out["status"]


def bench_scipy(n: int, cores: int) -> dict:
    from multiprocessing import get_context

    x0, th0 = reference_starts(n)
    with get_context("spawn").Pool(cores) as pool:
        pool.map(_scipy_one, [(x0[0], th0[0])] * cores)  # import and warm up each worker
        t0 = time.perf_counter()
        out = pool.map(_scipy_one, list(zip(x0, th0)))
        wall = time.perf_counter() - t0
    nfev = np.array([o[1] for o in out])
    # solve_ivp's RK45 makes 6 evaluations per step (FSAL): steps = nfev / 6
    return dict(n=n, wall=wall, cpu=None, compile=0.0, steps=nfev / 6.0, cores=cores)


def numba_matrix(n: int, seed: int = 0):
    from benchmarks.baselines.model_numpy import example_params
    from benchmarks.baselines.numba_dopri5 import build_param_matrix

    x0, th0 = reference_starts(n, seed)
    return build_param_matrix(example_params(4), x0, th0)


def bench_numba(n: int, cores: int, repeat: int, crowbar_steps: bool = False) -> dict:
    import numba

    from benchmarks.baselines.numba_dopri5 import run_ensemble_numba

    numba.set_num_threads(cores)
    mat = numba_matrix(n)
    t0 = time.perf_counter()
    run_ensemble_numba(mat[:2], crowbar_steps=crowbar_steps)
    first = time.perf_counter() - t0
    wall, cpu, res = best_of(lambda: run_ensemble_numba(mat, crowbar_steps=crowbar_steps), repeat)
    steps = res["num_steps"] + res["num_rejected"]
    return dict(n=n, wall=wall, cpu=cpu, compile=first, steps=steps, cores=cores)


# --------------------------------------------------------------------------
# gradient cost (benchmarks/bench_gradients.py)
# --------------------------------------------------------------------------
def bench_gradient(repeat: int, ensemble_n: int = 32) -> dict:
    """The gradient rows: a fit-like loss of one launch (p = 2) and the mean
    muzzle velocity of an ensemble, against their forward solves."""
    from benchmarks.bench_gradients import section_ensemble, section_solve

    return dict(solve=section_solve(repeat, quick=True), ensemble=section_ensemble(ensemble_n, repeat))


# --------------------------------------------------------------------------
# size sweep (fresh process per size: peak memory is per size)
# --------------------------------------------------------------------------
def child_size(n: int, lanes: int, devices: int, chunk: int) -> dict:
    """n launches in engine calls of at most `chunk`; each distinct call shape
    is compiled (and run once) first, timed apart."""
    import jax

    from jaxrail.solve import engine

    base = rss_mb()
    shapes = sorted({min(chunk, n - lo) for lo in range(0, n, chunk)})
    t0 = time.perf_counter()
    for m in shapes:
        jax.block_until_ready(engine.run_batch(*jax_batch(m, seed=12345), lanes=lanes, devices=devices))
    warmup = time.perf_counter() - t0
    steps = []
    t0 = time.perf_counter()
    for lo in range(0, n, chunk):
        params, starts = jax_batch(min(chunk, n - lo), seed=lo)
        res = jax.block_until_ready(engine.run_batch(params, starts, lanes=lanes, devices=devices))
        steps.append(np.asarray(res.summary.num_steps))
    total = time.perf_counter() - t0
    mean_steps = float(np.mean(np.concatenate(steps)))
    return dict(n=n, total=total, warmup=warmup, rss_mb=rss_mb(), rss_base_mb=base, steps=mean_steps)


def size_sweep(sizes, lanes, devices, chunk) -> list[dict]:
    out = []
    for n in sizes:
        cmd = [sys.executable, "-m", "benchmarks.bench_ensemble", "--_child-size", str(n), "--lanes", str(lanes)]
        cmd += ["--devices", str(devices), "--chunk", str(chunk)]
        proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, env=_env(devices))
        if proc.returncode != 0:
            raise RuntimeError(proc.stderr[-2000:])
        rec = json.loads(proc.stdout.strip().splitlines()[-1])
        rec["launches_per_s"] = n / rec["total"]
        out.append(rec)
        print(f"  size {n:>7d}: {rec['total']:8.1f} s ({n / rec['total']:7.1f} launches/s; compile + warm-up "
              f"{rec['warmup']:.1f} s), peak RSS {rec['rss_mb']:.0f} MB", file=sys.stderr, flush=True)  # fmt: skip
    return out


def _env(devices: int) -> dict:
    env = dict(os.environ)
    env["JAX_NUM_CPU_DEVICES"] = str(devices)
    env.setdefault("JAX_PLATFORMS", "cpu")
    return env


def _user_env(cache_dir: str) -> dict:
    """The environment of a user's shell: no JAX device settings (the CLI
    uses every usable core by itself), the compilation cache in cache_dir."""
    env = {k: v for k, v in os.environ.items() if k not in ("JAX_NUM_CPU_DEVICES", "JAX_PLATFORMS", "XLA_FLAGS")}
    env["JAXRAIL_CACHE_DIR"] = cache_dir
    return env


# --------------------------------------------------------------------------
# the CLI's marginal throughput as a user types it (issue 15's measure)
# --------------------------------------------------------------------------
CLI_SMALL, CLI_LARGE = 512, 8704


def cli_command(n: int) -> list[str]:
    # the console script of this interpreter's environment (an environment not activated has it
    # beside python, not on PATH)
    here = Path(sys.executable).with_name("jaxrail")
    exe = str(here) if here.exists() else "jaxrail"
    return [exe, "ensemble", "--example", "04", "--n", str(n), "--seed", "3", "--rtol", "1e-6", "--atol", "1e-9"]


def cli_time(n: int, cache_dir: str) -> tuple[float, dict]:
    """Wall time of the command as typed (a fresh process) and the statistics it printed."""
    t0 = time.perf_counter()
    env = _user_env(cache_dir)
    proc = subprocess.run(cli_command(n), cwd=tempfile.gettempdir(), capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(proc.stderr[-2000:])
    stats = {}
    for line in proc.stdout.splitlines():
        key, _, value = line.partition(" ")
        stats[key] = value.strip()
    return wall, stats


def numba_time(n: int, cores: int, crowbar_steps: bool = False) -> float:
    """Numba the same way: a fresh process, import, cache load, run."""
    code = (
        "import time, numba; t0 = time.perf_counter()\n"
        "from benchmarks.bench_ensemble import numba_matrix\n"
        "from benchmarks.baselines.numba_dopri5 import run_ensemble_numba\n"
        f"numba.set_num_threads({cores}); run_ensemble_numba(numba_matrix({n}), crowbar_steps={crowbar_steps})\n"
    )
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(proc.stderr[-2000:])
    return time.perf_counter() - t0


def marginal(cores: int, rounds: int = 3, small: int = CLI_SMALL, large: int = CLI_LARGE) -> dict:
    """Rounds of (CLI small, CLI large, Numba small, Numba large, Numba' small,
    Numba' large), each a fresh process; per round the marginal throughputs
    (large - small) / (t(large) - t(small)) and their ratios; the medians."""
    per_round = []
    with tempfile.TemporaryDirectory() as cache:
        cold, _ = cli_time(small, cache)  # cold: compiles, fills the persistent cache
        # the large run's full calls (4096 launches on 2 cores) are a shape the
        # small run does not compile: warm it too, or round 1 times that compile
        cold_large, _ = cli_time(large, cache)
        numba_time(small, cores)  # the Numba cache warm too
        for j in range(rounds):
            t_cli = [cli_time(m, cache) for m in (small, large)]
            t_nb = [numba_time(m, cores) for m in (small, large)]
            t_nbc = [numba_time(m, cores, crowbar_steps=True) for m in (small, large)]
            rec = dict(
                load=os.getloadavg(),
                cli_seconds=[t for t, _ in t_cli],
                numba_seconds=t_nb,
                numba_crowbar_steps_seconds=t_nbc,
                cli_mean_steps=t_cli[1][1].get("mean_steps"),
            )
            for label, ts in (("cli", rec["cli_seconds"]), ("numba", t_nb), ("numba_crowbar_steps", t_nbc)):
                rec[f"{label}_marginal"] = (large - small) / (ts[1] - ts[0])
            rec["ratio_to_numba"] = rec["cli_marginal"] / rec["numba_marginal"]
            rec["ratio_to_numba_crowbar_steps"] = rec["cli_marginal"] / rec["numba_crowbar_steps_marginal"]
            per_round.append(rec)
            print(f"  round {j + 1}: CLI {rec['cli_marginal']:.0f}/s, numba {rec['numba_marginal']:.0f}/s, ratio "
                  f"{rec['ratio_to_numba']:.2f} (load {rec['load'][0]:.2f})", file=sys.stderr, flush=True)  # fmt: skip
    med = lambda key: float(np.median([r[key] for r in per_round]))  # noqa: E731
    return dict(
        command=" ".join(cli_command(0)).replace("--n 0", "--n N"),
        small=small,
        large=large,
        cold_small_s=cold,
        cold_large_s=cold_large,
        rounds=per_round,
        cli_marginal=med("cli_marginal"),
        numba_marginal=med("numba_marginal"),
        numba_crowbar_steps_marginal=med("numba_crowbar_steps_marginal"),
        ratio_to_numba=med("ratio_to_numba"),
        ratio_to_numba_crowbar_steps=med("ratio_to_numba_crowbar_steps"),
    )


# --------------------------------------------------------------------------
def row(name: str, r: dict, ref: dict | None) -> dict:
    steps = np.asarray(r["steps"], dtype=float)
    per_step = r["wall"] * r["cores"] / steps.sum() * 1e6
    rate = r["n"] / r["wall"]
    out = dict(
        name=name,
        n=r["n"],
        launches_per_s=rate,
        mean_steps=float(steps.mean()),
        max_steps=float(steps.max()),
        us_per_step_per_core=per_step,
        cpu_us_per_step=None if r["cpu"] is None else r["cpu"] / steps.sum() * 1e6,
        cpu_over_wall=None if r["cpu"] is None else r["cpu"] / r["wall"],
        compile_s=r["compile"],
        cores=r["cores"],
    )
    if ref is not None:
        out["throughput_vs_numba"] = rate / (ref["n"] / ref["wall"])
    return out


def print_report(results: dict) -> None:
    """Every row of the run, side by side."""
    m = results["machine"]
    print(f"\nReference ensemble (No.04, rtol 1e-6, atol 1e-9), {m['devices']} cores, load {m['load_before']} "
          f"before, {results['load_after_table']} after")  # fmt: skip
    print(f"{'':30s} {'n':>6s} {'launch/s':>9s} {'steps':>7s} {'max':>6s} {'us/step/core':>13s} "
          f"{'cpu us/step':>11s} {'cpu/wall':>8s} {'compile s':>9s} {'vs numba':>9s}")  # fmt: skip
    for r in results["table"]:
        cpu = "-" if r["cpu_us_per_step"] is None else f"{r['cpu_us_per_step']:.2f}"
        par = "-" if r["cpu_over_wall"] is None else f"{r['cpu_over_wall']:.2f}"
        print(f"{r['name']:30s} {r['n']:6d} {r['launches_per_s']:9.1f} {r['mean_steps']:7.0f} {r['max_steps']:6.0f} "
              f"{r['us_per_step_per_core']:13.2f} {cpu:>11s} {par:>8s} {r['compile_s']:9.1f} "
              f"{r['throughput_vs_numba']:9.2f}")  # fmt: skip

    if "gradient" in results:
        g = results["gradient"]
        print(f"\nGradients against their forward solve (one CPU device; load after {results['load_after_gradients']})")
        print(f"  {'':66s} {'time [s]':>9s} {'x forward':>9s} {'compile [s]':>11s}")
        for label, sec in (("one launch, fit-like loss", g["solve"]), ("ensemble mean", g["ensemble"])):
            print(f"  [{label}]")
            for name, r in sec["rows"].items():
                print(f"  {name:66s} {r['wall']:9.4f} {r['ratio']:9.2f} {r['compile']:11.1f}")

    print(f"\nEngine throughput against ensemble size (fresh process each, calls of at most 4096 launches; load "
          f"after {results['load_after_sizes']})")  # fmt: skip
    for s in results["sizes"]:
        print(f"  n = {s['n']:>7d}: {s['launches_per_s']:8.1f} launches/s over {s['total']:.1f} s, "
              f"peak RSS {s['rss_mb']:.0f} MB")  # fmt: skip

    if "marginal" in results:
        mm = results["marginal"]
        small, large = mm["small"], mm["large"]
        print(f"\n`{mm['command']}`, as typed (all cores by default), marginal throughput ({large} - {small}) / "
              f"(t({large}) - t({small})), start-up and cache load in both (cold starts, compiling, at {small}: "
              f"{mm['cold_small_s']:.1f} s, then at {large}: {mm['cold_large_s']:.1f} s):")  # fmt: skip
        dprime = "numba (d') /s"
        print(f"  {'round':>5s} {'t_cli':>15s} {'CLI /s':>8s} {'numba /s':>9s} {'ratio':>6s} {dprime:>13s} "
              f"{'ratio':>6s} {'load':>6s}")  # fmt: skip
        for j, r in enumerate(mm["rounds"]):
            t = r["cli_seconds"]
            print(f"  {j + 1:5d} {t[0]:6.1f} s {t[1]:5.1f} s {r['cli_marginal']:8.0f} {r['numba_marginal']:9.0f} "
                  f"{r['ratio_to_numba']:6.2f} {r['numba_crowbar_steps_marginal']:13.0f} "
                  f"{r['ratio_to_numba_crowbar_steps']:6.2f} {r['load'][0]:6.2f}")  # fmt: skip
        print(f"  median: CLI {mm['cli_marginal']:.0f} launches/s, {mm['ratio_to_numba']:.2f}x Numba (d) "
              f"({mm['numba_marginal']:.0f}/s), {mm['ratio_to_numba_crowbar_steps']:.2f}x Numba (d') "
              f"({mm['numba_crowbar_steps_marginal']:.0f}/s)")  # fmt: skip


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1024, help="launches for (a) and (d)")
    ap.add_argument("--naive-n", type=int, default=128, help="launches for (b)")
    ap.add_argument("--scipy-n", type=int, default=8, help="launches for (c)")
    ap.add_argument("--sizes", default="100,1000,10000", help="ensemble sizes for the engine sweep")
    ap.add_argument("--full", action="store_true", help="add 10^5 to the size sweep (long)")
    ap.add_argument("--devices", type=int, default=None, help="CPU devices = cores used (default: all usable)")
    ap.add_argument("--lanes", type=int, default=None)
    ap.add_argument("--chunk", type=int, default=4096, help="engine call size in the size sweep")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=3, help="alternating rounds of the CLI measure (median counts)")
    ap.add_argument("--cli-sizes", default=f"{CLI_SMALL},{CLI_LARGE}", help="the CLI measure's two ensemble sizes")
    ap.add_argument("--no-cli", action="store_true", help="skip the CLI marginal-throughput measure")
    ap.add_argument("--no-gradients", action="store_true", help="skip the gradient rows")
    ap.add_argument("--json", default=str(ROOT / "benchmarks" / "results" / "bench_ensemble.json"))
    ap.add_argument("--_child-size", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)

    import jaxrail

    devices = jaxrail.use_cpu_cores(args.devices)  # one CPU device per usable core, as the CLI
    from jaxrail.solve import engine

    lanes = args.lanes or engine.DEFAULT_LANES
    if args._child_size is not None:
        print(json.dumps(child_size(args._child_size, lanes, devices, args.chunk)))
        return 0

    load0 = os.getloadavg()
    cpu = platform.processor() or platform.machine()
    print(f"machine: {cpu}, {os.cpu_count()} cores ({devices} usable), load {load0}", file=sys.stderr)
    results: dict = dict(machine=dict(cores=os.cpu_count(), devices=devices, platform=platform.platform(),
                                      load_before=load0))  # fmt: skip
    print("(d) numba ...", file=sys.stderr, flush=True)
    numba_r = bench_numba(args.n, devices, args.repeat)
    print("(a) engine ...", file=sys.stderr, flush=True)
    eng = bench_engine(args.n, lanes, devices, args.repeat)
    print("(a') engine, XLA's vector field ...", file=sys.stderr, flush=True)
    eng_xla = bench_engine(args.n, lanes, devices, args.repeat, fused=False)
    print("(a'') engine, diffrax's stage loop ...", file=sys.stderr, flush=True)
    eng_loop = bench_engine(args.n, lanes, devices, args.repeat, stage_loop=True)
    print("(b) naive vmap(diffeqsolve) ...", file=sys.stderr, flush=True)
    naive = bench_naive(args.naive_n, 1)
    print("(c) scipy ...", file=sys.stderr, flush=True)
    scipy_r = bench_scipy(args.scipy_n, devices)
    print("(d) numba again, and (d') with jaxrail's crowbar steps ...", file=sys.stderr, flush=True)
    numba_r2 = bench_numba(args.n, devices, args.repeat)
    if numba_r2["wall"] < numba_r["wall"]:
        numba_r = numba_r2
    numba_cs = bench_numba(args.n, devices, args.repeat, crowbar_steps=True)
    rows = [
        row("(a) jaxrail engine", eng, numba_r),
        row("(a') engine, XLA's kernels", eng_xla, numba_r),
        row("(a'') engine, diffrax's stages", eng_loop, numba_r),
        row("(b) jit(vmap(diffeqsolve))", naive, numba_r),
        row("(c) scipy solve_ivp + NumPy", scipy_r, numba_r),
        row("(d) numba Dopri5 (prange)", numba_r, numba_r),
        row("(d') numba + crowbar steps", numba_cs, numba_r),
    ]
    results["table"] = rows
    results["engine"] = dict(
        lanes=lanes, devices=devices, gouging_fraction=eng["gouging"], lean_right_fraction=eng["lean_right"]
    )
    results["load_after_table"] = os.getloadavg()

    if not args.no_gradients:
        print("gradients ...", file=sys.stderr, flush=True)
        results["gradient"] = bench_gradient(args.repeat)
        results["load_after_gradients"] = os.getloadavg()

    sizes = [int(s) for s in args.sizes.split(",") if s]
    if args.full:
        sizes.append(100_000)
    print("size sweep ...", file=sys.stderr, flush=True)
    results["sizes"] = size_sweep(sizes, lanes, devices, args.chunk)
    results["load_after_sizes"] = os.getloadavg()

    if not args.no_cli:
        print("CLI marginal throughput, as a user types it ...", file=sys.stderr, flush=True)
        small, large = (int(v) for v in args.cli_sizes.split(","))
        results["marginal"] = marginal(devices, args.rounds, small, large)
    print_report(results)
    results["machine"]["load_after"] = os.getloadavg()
    path = Path(args.json)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(results, indent=1, default=float))
    tmp.replace(path)
    print(f"\nwrote {path}; load after {results['machine']['load_after']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
