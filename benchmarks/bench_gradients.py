"""The cost of gradients through solves against the forward solve (issue 15, item 3).

    python -m benchmarks.bench_gradients [--repeat 3] [--ensemble-n 32] [--sections solve,fit,ensemble]
        [--json benchmarks/results/bench_gradients.json]

Every row is timed in this one process, each function jitted, run once
(compile and first run timed apart, "compile"), then timed `--repeat` times
in interleaved rounds (every function once per round, so that a change of
the machine's load hits all of them alike); the best time counts, and each
row's cost is given as a ratio to its section's forward solve of the same
round structure. The load average is printed beside them.

Sections (No.04, float64, one CPU device):

- solve: a scalar loss of one launch, half the sum of squares of the
  current at 200 times against a target, with respect to p = 2 (K_w,
  lambda) and p = 4 (and mu_d, k_r) parameters through
  `jaxrail.solve.launch.solve_launch`: reverse mode (`jax.grad`) with
  diffrax's RecursiveCheckpointAdjoint and its default number of
  checkpoints, and with as many checkpoints as a launch takes steps; forward
  mode (`jax.jacfwd` with `diffrax.ForwardMode`, all p directions in one
  vmapped pass); forward mode one direction at a time (`jax.jvp` p times).
- fit: the fit's own loss and residuals (`jaxrail.fitting.problem`, synthetic
  No.04 data): `value_and_grad` (reverse), the gradient as J^T r from the
  forward-mode Jacobian `jacobian` (what Levenberg-Marquardt uses), against
  the residuals alone, for the fit's default problem (K_w, lambda with the
  start and k_r as nuisance parameters: p = 5) and for p = 2.
- ensemble: the mean muzzle velocity of n launches (random starts as the
  reference ensemble's) with respect to (K_w, lambda), through
  `jax.vmap(solve_launch)`: forward, forward mode, reverse mode; beside the
  ensemble engine's forward run of the same n launches (`run_batch`, one
  device), the cost of the ensemble as `jaxrail ensemble` computes it.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
P2 = ("K_w", "lambda")
P4 = ("K_w", "lambda", "mu_d", "k_r")


def _setters():
    return {
        "K_w": lambda p: p.wear.K_w,
        "lambda": lambda p: p.friction.lam,
        "mu_d": lambda p: p.friction.mu_d,
        "k_r": lambda p: p.contact.k_r,
    }


def with_values(params, names, values):
    """Params with the named parameters set to `values` (a traced vector)."""
    import equinox as eqx

    getters = [_setters()[n] for n in names]
    return eqx.tree_at(lambda p: tuple(g(p) for g in getters), params, tuple(values[j] for j in range(len(names))))


def time_rows(fns: dict, args: dict, repeat: int) -> dict:
    """Compile-and-first-run, then the best of `repeat` interleaved rounds."""
    import jax

    out = {}
    for name, f in fns.items():
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args[name]))
        out[name] = dict(first=time.perf_counter() - t0, wall=np.inf)
        print(f"  {name}: first call {out[name]['first']:.1f} s", file=sys.stderr, flush=True)
    for _ in range(repeat):
        for name, f in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(f(*args[name]))
            out[name]["wall"] = min(out[name]["wall"], time.perf_counter() - t0)
    for r in out.values():
        r["compile"] = r["first"] - r["wall"]
    return out


# --------------------------------------------------------------------------
def section_solve(repeat: int, quick: bool = False) -> dict:
    """quick: p = 2 only, and the default reverse mode and forward mode alone."""
    import diffrax
    import jax
    import jax.numpy as jnp

    import jaxrail
    from jaxrail.solve.launch import solve_launch

    sc = jaxrail.example(4)
    k = sc.params.circuit.n_modules
    ts = jnp.linspace(0.0, 3.0e-3, 200)
    RCA = diffrax.RecursiveCheckpointAdjoint

    def current(names, theta, adjoint):
        params = with_values(sc.params, names, theta)
        sol = solve_launch(params, sc.start, saveat=diffrax.SaveAt(ts=ts), adjoint=adjoint)
        return jnp.sum(sol.ys[:, k : 2 * k], axis=1), sol.stats["num_steps"]

    steps = None
    fns, args, info = {}, {}, {}
    for names in (P2,) if quick else (P2, P4):
        p = len(names)
        theta0 = jnp.array([float(_setters()[n](sc.params)) for n in names])
        target, n_steps = jax.jit(lambda t, names=names: current(names, t, RCA()))(theta0 * 1.1)
        steps = int(n_steps)
        # checkpoints: at least the steps of a launch, so that reverse mode recomputes none
        many = int(2 ** np.ceil(np.log2(2 * steps)))

        def loss(theta, adjoint, names=names, target=target):
            return 0.5 * jnp.sum(((current(names, theta, adjoint)[0] - target) / 1e3) ** 2)

        def jvps(theta, names=names, loss=loss):
            fwd = lambda t: loss(t, diffrax.ForwardMode())  # noqa: E731
            return jnp.stack([jax.jvp(fwd, (theta,), (e,))[1] for e in jnp.eye(len(names))])

        rows = {
            f"forward (loss), p={p}": jax.jit(lambda t, loss=loss: loss(t, RCA())),
            f"reverse, RecursiveCheckpointAdjoint(), p={p}": jax.jit(jax.grad(lambda t, loss=loss: loss(t, RCA()))),
            f"reverse, RecursiveCheckpointAdjoint(checkpoints={many}), p={p}": jax.jit(
                jax.grad(lambda t, loss=loss, many=many: loss(t, RCA(checkpoints=many)))
            ),
            f"forward mode, jacfwd + ForwardMode, p={p}": jax.jit(
                jax.jacfwd(lambda t, loss=loss: loss(t, diffrax.ForwardMode()))
            ),
            f"forward mode, {p} x jvp + ForwardMode, p={p}": jax.jit(jvps),
        }
        if quick:
            rows = {name: f for name, f in rows.items() if "checkpoints=" not in name and "x jvp" not in name}
        for name, f in rows.items():
            fns[name], args[name], info[name] = f, (theta0,), dict(p=p, forward=f"forward (loss), p={p}")
    res = time_rows(fns, args, repeat)
    for name, r in res.items():
        r.update(info[name])
        r["ratio"] = r["wall"] / res[info[name]["forward"]]["wall"]
    return dict(rows=res, steps=steps)


def section_fit(repeat: int) -> dict:
    import diffrax
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    from jaxrail.fitting import problem as fp
    from jaxrail.fitting import synth
    from jaxrail.fitting.measurement import Measurements
    from jaxrail.scenario.config import load_scenario

    sc = load_scenario(example=4)
    s = synth.synthesize(sc, seed=0)
    data = Measurements.from_records(s.current, s.arrivals, 2e3, 0.5e-6)
    fns, args, info = {}, {}, {}
    problems = {
        "default (K_w, lambda; start, k_r nuisance)": fp.make_problem(sc, data),
        "K_w, lambda (start, k_r known)": fp.make_problem(sc, data, starts="known", k_r="known"),
    }
    for label, problem in problems.items():
        p = len(problem.refs)
        theta = jnp.zeros(p) + 0.05
        fwd = f"residuals (forward), {label}, p={p}"

        def jtr(theta, problem):
            return fp.jacobian(theta, problem).T @ fp.residuals_jit(theta, problem)

        @eqx.filter_jit
        def value_and_grad_fwd(theta, problem):
            # loss and gradient from one forward-mode pass: the residuals'
            # primal comes out of jacfwd as its aux, the gradient is J^T r
            res = lambda t: fp.residuals(t, problem, diffrax.ForwardMode())  # noqa: E731
            J, r = jax.jacfwd(lambda t: (lambda r: (r, r))(res(t)), has_aux=True)(theta)
            return 0.5 * jnp.sum(r**2), J.T @ r

        rows = {
            fwd: fp.residuals_jit,
            f"value_and_grad (reverse), {label}, p={p}": fp.value_and_grad,
            f"jacobian (jacfwd + ForwardMode), {label}, p={p}": fp.jacobian,
            f"J^T r (jacobian + residuals), {label}, p={p}": jtr,
            f"value and J^T r in one jacfwd pass (proposed), {label}, p={p}": value_and_grad_fwd,
        }
        for name, f in rows.items():
            fns[name], args[name], info[name] = f, (theta, problem), dict(p=p, forward=fwd)
    res = time_rows(fns, args, repeat)
    for name, r in res.items():
        r.update(info[name])
        r["ratio"] = r["wall"] / res[info[name]["forward"]]["wall"]
    return dict(rows=res, n_current=int(problems["default (K_w, lambda; start, k_r nuisance)"].data.t_current.shape[0]))


def section_ensemble(n: int, repeat: int) -> dict:
    import diffrax
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    import jaxrail
    from benchmarks.bench_ensemble import reference_starts
    from jaxrail.physics.params import Start
    from jaxrail.physics.state import index
    from jaxrail.solve import engine
    from jaxrail.solve.launch import solve_launch

    base = jaxrail.example(4).params
    k = base.circuit.n_modules
    x0, th0 = reference_starts(n)
    starts = Start(x0=jnp.asarray(x0), theta0=jnp.asarray(th0), v_x0=jnp.zeros(n), omega0=jnp.zeros(n))
    theta0 = jnp.array([float(base.wear.K_w), float(base.friction.lam)])
    RCA = diffrax.RecursiveCheckpointAdjoint

    def mean_velocity(theta, adjoint):
        params = with_values(base, P2, theta)

        def one(s):
            sol = solve_launch(params, s, saveat=diffrax.SaveAt(t1=True), adjoint=adjoint)
            return sol.ys[-1][index(k, "v_y")]

        return jnp.mean(jax.vmap(one)(starts))

    batched = engine.broadcast_batch(base, n)
    b_starts = engine.broadcast_batch(Start(), n)
    b_starts = eqx.tree_at(lambda s: (s.x0, s.theta0), b_starts, (jnp.asarray(x0), jnp.asarray(th0)))

    def engine_mean(params, starts):
        return jnp.mean(engine.run_batch(params, starts, devices=1).summary.muzzle_velocity)

    fwd = "forward, jit(vmap(solve_launch))"
    rows = {
        fwd: (jax.jit(lambda t: mean_velocity(t, RCA())), (theta0,)),
        "forward mode, jacfwd(vmap) + ForwardMode": (
            jax.jit(jax.jacfwd(lambda t: mean_velocity(t, diffrax.ForwardMode()))),
            (theta0,),
        ),
        "reverse, grad(vmap) + RecursiveCheckpointAdjoint()": (
            jax.jit(jax.grad(lambda t: mean_velocity(t, RCA()))),
            (theta0,),
        ),
        "forward, the engine (run_batch, 1 device, kernels)": (engine_mean, (batched, b_starts)),
    }
    res = time_rows({k_: v[0] for k_, v in rows.items()}, {k_: v[1] for k_, v in rows.items()}, repeat)
    for r in res.values():
        r["ratio"] = r["wall"] / res[fwd]["wall"]
        r["ratio_to_engine"] = r["wall"] / res["forward, the engine (run_batch, 1 device, kernels)"]["wall"]
    return dict(rows=res, n=n)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3, help="interleaved timed rounds (best counts)")
    ap.add_argument("--ensemble-n", type=int, default=32, help="launches in the ensemble section")
    ap.add_argument("--sections", default="solve,fit,ensemble")
    ap.add_argument("--json", default=str(ROOT / "benchmarks" / "results" / "bench_gradients.json"))
    args = ap.parse_args(argv)

    import jax

    import jaxrail  # noqa: F401  (float64)

    jax.config.update("jax_num_cpu_devices", 1)
    sections = [s for s in args.sections.split(",") if s]
    load0 = os.getloadavg()
    print(f"machine: {os.cpu_count()} cores, load {load0}", file=sys.stderr)
    results: dict = dict(load_before=load0)
    runners = dict(
        solve=lambda: section_solve(args.repeat),
        fit=lambda: section_fit(args.repeat),
        ensemble=lambda: section_ensemble(args.ensemble_n, args.repeat),
    )
    for name in sections:
        print(f"{name} ...", file=sys.stderr, flush=True)
        results[name] = runners[name]()
        results[name]["load_after"] = os.getloadavg()
    results["load_after"] = os.getloadavg()
    print_table(results)
    path = Path(args.json)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(results, indent=1, default=float))
    print(f"\nwrote {path}")
    return 0


def print_table(results: dict) -> None:
    print(f"\nGradient cost against the forward solve (load {results['load_before']} before, "
          f"{results['load_after']} after)")  # fmt: skip
    for name in ("solve", "fit", "ensemble"):
        if name not in results:
            continue
        sec = results[name]
        extra = {"solve": f"{sec.get('steps')} solver steps", "fit": f"{sec.get('n_current')} current samples",
                 "ensemble": f"n = {sec.get('n')} launches"}[name]  # fmt: skip
        print(f"\n[{name}] ({extra}; load after {sec['load_after']})")
        print(f"  {'':66s} {'time [s]':>9s} {'x forward':>9s} {'compile [s]':>11s}")
        for row, r in sec["rows"].items():
            print(f"  {row:66s} {r['wall']:9.4f} {r['ratio']:9.2f} {r['compile']:11.1f}")


if __name__ == "__main__":
    sys.exit(main())
