"""Work against achieved accuracy of jaxrail's step-size control and of the
Numba baseline (docs/performance.md, issue 15 item 2).

    python -m benchmarks.bench_step_control [--n 32] [--rtols 1e-4,...,1e-8]
        [--plot docs/figures/work_precision.png] [--json benchmarks/results/bench_step_control.json] [--replot]

Reference-ensemble launches (No.04, x0 ~ N(0, 0.1 mm), theta0 ~ N(0, 0.1
deg), seed 5) solved by the ensemble engine (`run_batch`, as `jaxrail
ensemble` runs them: its maxima and wear are what a user gets) at each rtol
with atol = rtol / 1000, under each step-size control:

  (i)   diffrax's default PID coefficients (an I controller) with the crowbar
        step boundary (`CrowbarSteps`, margin 1e-3);
  (ii)  the previous control: Hairer's PI coefficients, no longer step right
        after a rejection (`HoldAfterRejection`), the crowbar margin 1e-3;
  (iii) jaxrail's control now (`step_control.step_controller`): (ii) with a
        step boundary at every predicted contact switch and the break-away
        (`ContactSteps`) and the crowbar margin 1e-5;

and by the Numba scalar Dopri5 baseline (benchmarks/baselines/numba_dopri5.py),
(d) with M2's crowbar and (d') with jaxrail's crowbar steps. Work is the mean
number of solver steps per launch (accepted + rejected; Tsit5 and Dopri5
both make 6 evaluations of the vector field per step); the error is the RMS
over the launches of the relative error against an rtol 1e-12 solve of (ii)
of the muzzle velocity, the front wear (the larger of |dW_1|, |dW_2| over the
larger final wear) and max |x| (the engine's maxima; Numba's max |x| is taken
at its step ends only). Fewer steps at an equal or smaller achieved error is
a real gain; fewer steps at a larger one would only be a looser tolerance.
Steps and errors are deterministic: machine load does not move them. Each
control runs in a fresh process (its own compile).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
CONTROLS = {
    "diffrax_I": "(i) diffrax default I + crowbar steps",
    "previous": "(ii) previous: PI + hold, crowbar 1e-3",
    "jaxrail": "(iii) jaxrail now: + contact steps, crowbar 1e-5",
}
NUMBA = {"numba": "(d) Numba Dopri5, M2's crowbar", "numba_cs": "(d') Numba Dopri5 + crowbar steps"}
QUANTITIES = ("v", "W", "x")


def controller_factory(name: str):
    """The engine's controller under `name` (a function of rtol, atol, params, switch_times)."""
    import diffrax

    from jaxrail.solve import engine
    from jaxrail.solve.step_control import ICOEFF, PCOEFF, CrowbarSteps, HoldAfterRejection, max_step

    if name == "jaxrail":
        return engine._controller

    def factory(rtol, atol, params, switch_times=None):
        kw = dict(rtol=rtol, atol=atol, jump_ts=params.circuit.t_trigger, dtmax=max_step(params), norm=engine._rms_norm)
        if name == "diffrax_I":
            return CrowbarSteps(diffrax.PIDController(**kw), margin=1e-3)
        return HoldAfterRejection(CrowbarSteps(diffrax.PIDController(pcoeff=PCOEFF, icoeff=ICOEFF, **kw), margin=1e-3))

    return factory


def child(name: str, n: int, rtols: list[float], reference: bool) -> dict:
    """Solve the launches under one control at each rtol (a fresh process:
    the engine's controller is replaced before it is first traced)."""
    import jax.numpy as jnp

    from benchmarks.bench_ensemble import jax_batch
    from jaxrail.solve import engine

    engine._controller = controller_factory(name)
    params, starts = jax_batch(n, seed=5)
    out = {}
    for rtol in rtols:
        res = engine.run_batch(
            params,
            starts,
            rtol=jnp.asarray(rtol),  # traced: one compile for every rtol
            atol=jnp.asarray(rtol * 1e-3),
            max_steps=400_000 if reference else 16384,
            devices=1,
            lanes=32,
        )
        s = res.summary
        out[repr(rtol)] = dict(
            v=np.asarray(s.muzzle_velocity).tolist(),
            W1=np.asarray(s.wear_right).tolist(),
            W2=np.asarray(s.wear_left).tolist(),
            x=np.asarray(s.max_abs_x).tolist(),
            steps=np.asarray(s.num_steps).tolist(),
            rejected=np.asarray(res.num_rejected).tolist(),
            codes=np.asarray(s.result).tolist(),
        )
    return out


def numba_runs(n: int, rtols: list[float], crowbar_steps: bool) -> dict:
    from benchmarks.baselines.numba_dopri5 import run_ensemble_numba
    from benchmarks.bench_ensemble import numba_matrix

    mat = numba_matrix(n, seed=5)
    out = {}
    for rtol in rtols:
        r = run_ensemble_numba(mat, rtol=rtol, atol=rtol * 1e-3, crowbar_steps=crowbar_steps)
        out[repr(rtol)] = dict(
            v=r["muzzle_velocity"].tolist(),
            W1=r["wear_right"].tolist(),
            W2=r["wear_left"].tolist(),
            x=r["max_abs_x"].tolist(),
            steps=(r["num_steps"] + r["num_rejected"]).tolist(),
            rejected=r["num_rejected"].tolist(),
            codes=r["status"].tolist(),
        )
    return out


def errors(run: dict, ref: dict) -> dict:
    R = {k: np.asarray(v, dtype=float) for k, v in ref.items()}
    v = np.abs(np.asarray(run["v"]) - R["v"]) / R["v"]
    w = np.maximum(np.abs(np.asarray(run["W1"]) - R["W1"]), np.abs(np.asarray(run["W2"]) - R["W2"]))
    w = w / np.maximum(R["W1"], R["W2"])
    x = np.abs(np.asarray(run["x"]) - R["x"]) / R["x"]
    rms = lambda a: float(np.sqrt(np.mean(a**2)))  # noqa: E731
    work = dict(steps=float(np.mean(run["steps"])), rejected=float(np.mean(run["rejected"])))
    return dict(v=rms(v), W=rms(w), x=rms(x), **work)


def steps_at(curve: list[dict], q: str, level: float) -> float:
    """Steps at an achieved error `level` (log-log interpolation; nan outside the curve)."""
    le = np.log10([c[q] for c in curve])
    ls = np.log10([c["steps"] for c in curve])
    o = np.argsort(le)
    if not le[o][0] <= np.log10(level) <= le[o][-1]:
        return np.nan
    return float(10 ** np.interp(np.log10(level), le[o], ls[o]))


def matched(curve: list[dict], base: list[dict], q: str) -> tuple[float, float, float]:
    """Geometric mean over the common error range of steps(curve) / steps(base)
    at matched achieved error in quantity q; and that range."""
    lo = max(min(c[q] for c in curve), min(c[q] for c in base))
    hi = min(max(c[q] for c in curve), max(c[q] for c in base))
    if not hi > lo * 2.0:
        return np.nan, lo, hi
    levels = np.geomspace(lo, hi, 9)
    r = [np.log10(steps_at(curve, q, L) / steps_at(base, q, L)) for L in levels]
    return float(10 ** np.nanmean(r)), lo, hi


def plot(curves: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = {**CONTROLS, **NUMBA}
    styles = {"diffrax_I": "o:", "previous": "s--", "jaxrail": "D-", "numba": "^-.", "numba_cs": "v-."}
    titles = {"v": "muzzle velocity", "W": "front wear", "x": "max |x|"}
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.2))
    for ax, q in zip(axes, QUANTITIES):
        for key, curve in curves.items():
            ax.loglog([c["steps"] for c in curve], [c[q] for c in curve], styles[key], label=names[key], ms=4)
        ax.set_xlabel("mean solver steps per launch (accepted + rejected)")
        ax.set_ylabel(f"RMS relative error, {titles[q]}")
        ax.set_title(titles[q] + (" (Numba: at step ends)" if q == "x" else ""))
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle("Work-precision, No.04 reference ensemble (32 launches), rtol 1e-4 .. 1e-8, atol = rtol / 1000")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=32, help="launches (default 32)")
    ap.add_argument("--rtols", default="1e-4,3.16e-5,1e-5,3.16e-6,1e-6,3.16e-7,1e-7,3.16e-8,1e-8")
    ap.add_argument("--plot", default=str(ROOT / "docs" / "figures" / "work_precision.png"))
    ap.add_argument("--json", default=str(ROOT / "benchmarks" / "results" / "bench_step_control.json"))
    ap.add_argument("--replot", action="store_true", help="only redraw the plot from --json")
    ap.add_argument("--_child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--_reference", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    rtols = [float(r) for r in args.rtols.split(",")]

    if args.replot:
        plot(json.loads(Path(args.json).read_text())["curves"], Path(args.plot))
        return 0
    if args._child:
        import jaxrail

        jaxrail.use_cpu_cores(1)
        print(json.dumps(child(args._child, args.n, rtols, args._reference)))
        return 0

    def run_child(name, rtol_list, reference=False):
        cmd = [sys.executable, "-m", "benchmarks.bench_step_control", "--_child", name, "--n", str(args.n)]
        cmd += ["--rtols", ",".join(map(repr, rtol_list))] + (["--_reference"] if reference else [])
        proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
        if proc.returncode != 0:
            raise RuntimeError(proc.stderr[-3000:])
        return json.loads(proc.stdout.strip().splitlines()[-1])

    print("reference (rtol 1e-12 under (ii); (iii) at 1e-12 beside it) ...", file=sys.stderr, flush=True)
    ref = run_child("previous", [1e-12], reference=True)[repr(1e-12)]
    ref_check = run_child("jaxrail", [1e-12], reference=True)[repr(1e-12)]
    raw = {}
    for key in CONTROLS:
        print(f"{CONTROLS[key]} ...", file=sys.stderr, flush=True)
        raw[key] = run_child(key, rtols)
    print("Numba ...", file=sys.stderr, flush=True)
    raw["numba"] = numba_runs(args.n, rtols, crowbar_steps=False)
    raw["numba_cs"] = numba_runs(args.n, rtols, crowbar_steps=True)

    curves = {}
    for key, runs in raw.items():
        curves[key] = []
        for rtol in rtols:
            run = runs[repr(rtol)]
            e = errors(run, ref)
            e.update(rtol=rtol, complete=bool(np.all(np.asarray(run["codes"]) == 0)))
            curves[key].append(e)
    ref_err = errors(ref_check, ref)
    print(f"\nreference: (iii) against (ii) at rtol 1e-12: v {ref_err['v']:.1e}, W {ref_err['W']:.1e}, "
          f"x {ref_err['x']:.1e} (the reference's own uncertainty)")  # fmt: skip
    names = {**CONTROLS, **NUMBA}
    print(f"\n{'rtol':>8s} {'control':<62s} {'steps':>7s} {'rejected':>8s} {'v err':>9s} {'W err':>9s} {'x err':>9s}")
    for key, curve in curves.items():
        for c in curve:
            flag = "" if c["complete"] else "  (not all at the muzzle)"
            print(f"{c['rtol']:8.1e} {names[key]:<62s} {c['steps']:7.1f} {c['rejected']:8.1f} {c['v']:9.2e} "
                  f"{c['W']:9.2e} {c['x']:9.2e}{flag}")  # fmt: skip
    print("\nsteps at matched achieved error against (ii), geometric mean over the common error range:")
    summary = {}
    for key, curve in curves.items():
        parts, summary[key] = [], {}
        for q in QUANTITIES:
            g, lo, hi = matched(curve, curves["previous"], q)
            summary[key][q] = dict(ratio=g, lo=lo, hi=hi)
            parts.append(f"{q} {g:5.2f} [{lo:.0e}, {hi:.0e}]")
        print(f"  {names[key]:<62s} " + "   ".join(parts))
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(dict(curves=curves, summary=summary, reference_check=ref_err), indent=1))
    if args.plot:
        plot(curves, Path(args.plot))
        print(f"\nplot: {args.plot}")
    print(f"results: {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
