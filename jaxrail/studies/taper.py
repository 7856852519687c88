"""A taper designed by gradients (docs/monte_carlo.md, "A taper designed by
gradients"; docs/model.md M8, the taper's Delta_d and shape).

The design d = (Delta_d [m], shape s [-]) sets every launch's taper. One
ensemble of n launches, drawn once from (seed, launch) as `run_ensemble`
draws them (common random numbers: every design sees the same starts, varied
inputs and roughness profiles), is run through the ensemble engine for each
design, and two ensemble means are formed over its completed launches:

- the risk (`OBJECTIVES`):
  "lean": mean over launches of lean_mean^2 [m^2], the mean square of the
  mean lateral position of the armature front over the last 20% of the barrel
  (M11's leaning measure): how far the armature ends leaning on one rail;
  "pressure": mean over launches of w softplus((p - p_g) / w) [Pa], with
  p = max(gouge_max_impact_pressure, gouge_max_contact_pressure) the largest
  one-sided front pressure above v_g (M11), p_g the impact threshold
  (70 MPa by default) and w the softplus width (default 10 MPa);
- the mean muzzle velocity v [m/s].

Gradients: forward mode (two tangents, one per design parameter) through
the engine (`engine.run_batch`, XLA's evaluation, `fused=False`, Tsit5 with
a plain `lax` stage loop: the compiled kernels and diffrax's checkpointed
stage loop have no forward-mode rule) with the step sizes held, as diffrax
holds them: the derivative of the computed launches. `gradient_check`
compares it with central finite differences of the same ensemble on the same
engine.

Optimisation (`design_taper`): optax Adam on x = (Delta_d / 1 mm, s) of
J = risk / risk_0 + mu relu((v_min - v) / (v_0 - v_min))^2, risk_0 and v_0
the untapered design's (Delta_d = 0), v_min = (1 - budget) v_0 the stated
muzzle-velocity budget, mu = `PENALTY`; after each step x is projected onto
0 <= Delta_d <= max_delta_d, |s| <= 1 (M8's monotone tapers). The chosen
design is the iterate of least risk among those that keep the budget (else
the one that breaks it least). Its risk, mean muzzle velocity and gouging
probability (Wilson interval) come from `run_ensemble` of the design's
scenario with the same n, seed and inputs: the numbers `jaxrail ensemble
--set taper.Delta_d=... --set taper.shape=...` gives.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from jaxrail.scenario.config import Scenario

OBJECTIVES = ("lean", "pressure")
D_SCALE = 1e-3  # [m] Delta_d in the optimiser's units
PENALTY = 100.0  # mu of the budget's quadratic penalty
SOFTPLUS_WIDTH = 10e6  # [Pa] w of the pressure risk


def _risk(summary, onset, ok, objective: str, threshold, width):
    import jax.numpy as jnp

    count = jnp.maximum(jnp.sum(ok), 1)
    if objective == "lean":
        per_launch = summary.lean_mean**2
    else:
        p = jnp.maximum(onset.max_impact_pressure, onset.max_contact_pressure)
        per_launch = width * jnp.logaddexp(0.0, (p - threshold) / width)
    risk = jnp.sum(jnp.where(ok, per_launch, 0.0)) / count
    velocity = jnp.sum(jnp.where(ok, summary.muzzle_velocity, 0.0)) / count
    return jnp.stack([risk, velocity])


@dataclasses.dataclass
class TaperProblem:
    """The ensemble of a taper design (module docstring): `scenario` (its
    solver section gives rtol, atol, t_max, max_steps), n launches of seed
    `seed` with `vary` and `default_starts` as `run_ensemble`, the risk
    `objective` ("lean" or "pressure", with `threshold` [Pa], None: the
    impact threshold in force, and `width` [Pa]), gouging `thresholds`,
    engine `lanes`."""

    scenario: Scenario
    n: int
    seed: int = 0
    vary: tuple = ()
    default_starts: bool = True
    objective: str = "lean"
    thresholds: dict | None = None
    threshold: float | None = None
    width: float = SOFTPLUS_WIDTH
    lanes: int | None = None

    def __post_init__(self):
        from jaxrail.errors import InputError
        from jaxrail.studies.sampling import apply_inputs, validate_inputs
        from jaxrail.studies.spec import make_spec

        if self.objective not in OBJECTIVES:
            raise InputError(f"--objective must be one of {', '.join(OBJECTIVES)}, got {self.objective!r}")
        if not (isinstance(self.n, (int, np.integer)) and self.n >= 1):
            raise InputError(f"--n must be a positive integer, got {self.n!r}")
        self.spec = make_spec(self.scenario, self.seed, self.vary, default_starts=self.default_starts,
                              lanes=self.lanes, thresholds=self.thresholds)  # fmt: skip
        inputs = self.spec.inputs(np.arange(self.n))
        validate_inputs(self.scenario, {d.name: inputs[d.name] for d in self.spec.distributions})
        self.params, self.starts = apply_inputs(self.scenario.params, self.scenario.start, inputs)
        t = self.spec.resolved_thresholds()
        if self.threshold is None:
            self.threshold = t["p_impact"]
        self._jitted = {}

    def _options(self) -> dict:
        import diffrax

        from jaxrail.studies.ensemble import _engine_options

        opts = _engine_options(self.spec)
        # contact_steps off: steps ending just past each contact switch bias the derivatives (step_control)
        opts.update(solver=diffrax.Tsit5(scan_kind="lax"), fused=False, devices=1, contact_steps=False)
        opts["lanes"] = min(opts["lanes"], max(8, -(-self.n // 8) * 8))
        return opts

    def _means(self, x):
        """[risk, mean muzzle velocity] of the design x = (Delta_d [m], s)."""
        import equinox as eqx
        import jax.numpy as jnp

        from jaxrail.solve.engine import run_batch
        from jaxrail.solve.results import ResultCode

        n = self.n
        params = eqx.tree_at(
            lambda p: (p.taper.Delta_d, p.taper.shape),
            self.params,
            (jnp.broadcast_to(x[0], (n,)), jnp.broadcast_to(x[1], (n,))),
        )
        out = run_batch(params, self.starts, **self._options())
        ok = out.summary.result == ResultCode.MUZZLE
        return _risk(out.summary, out.gouging, ok, self.objective, self.threshold, self.width)

    def values(self, design) -> np.ndarray:
        """[risk, mean muzzle velocity] of a design (Delta_d [m], shape)."""
        import jax
        import jax.numpy as jnp

        if "values" not in self._jitted:
            self._jitted["values"] = jax.jit(self._means)
        return np.asarray(self._jitted["values"](jnp.asarray(design, jnp.float64)))

    def values_and_jacobian(self, design) -> tuple[np.ndarray, np.ndarray]:
        """[risk, v] and their Jacobian (2, 2) w.r.t. (Delta_d, shape) by
        forward mode: two tangents through one engine run."""
        import jax
        import jax.numpy as jnp

        if "jac" not in self._jitted:

            def both(x):
                return jax.vmap(lambda t: jax.jvp(self._means, (x,), (t,)), out_axes=(None, 0))(jnp.eye(2))

            self._jitted["jac"] = jax.jit(both)
        primal, tangents = self._jitted["jac"](jnp.asarray(design, jnp.float64))
        return np.asarray(primal), np.asarray(tangents).T  # rows: risk, v; columns: Delta_d, shape

    def finite_differences(self, design, steps=(1e-4, 0.1)) -> np.ndarray:
        """Central differences (2, 2) of [risk, v] on the same ensemble."""
        design = np.asarray(design, float)
        cols = []
        for i, h in enumerate(steps):
            e = np.zeros(2)
            e[i] = h
            cols.append((self.values(design + e) - self.values(design - e)) / (2.0 * h))
        return np.stack(cols, axis=1)


def gradient_check(problem: TaperProblem, design, steps=(1e-4, 0.1)) -> dict:
    """Forward-mode derivatives against central differences of the same
    ensemble at `design` (SI: d/dDelta_d per metre, d/dshape per unit)."""
    t0 = time.perf_counter()
    _, ad = problem.values_and_jacobian(design)
    fd = problem.finite_differences(design, steps)
    names = ("Delta_d", "shape")
    out = {"at": {"Delta_d": float(design[0]), "shape": float(design[1])},
           "step": {"Delta_d": float(steps[0]), "shape": float(steps[1])}}  # fmt: skip
    for row, quantity in enumerate(("risk", "muzzle_velocity")):
        entry = {"forward_mode": {}, "finite_difference": {}, "relative_error": {}}
        for col, name in enumerate(names):
            a, f = float(ad[row, col]), float(fd[row, col])
            entry["forward_mode"][name] = a
            entry["finite_difference"][name] = f
            entry["relative_error"][name] = abs(a - f) / abs(f) if f != 0 else (0.0 if a == 0 else None)
        out[quantity] = entry
    out["wall_time"] = time.perf_counter() - t0
    return out


@dataclasses.dataclass
class TaperDesign:
    """The result of `design_taper` (module docstring)."""

    design: dict
    risk: float
    muzzle_velocity: float
    gouging_probability: float | None
    gouging_probability_ci: list
    iterations: int
    gradient_check: dict
    budget: dict
    path: list
    sweep: list
    timing: dict
    feasible: bool
    dataset: object = None

    def result_counts(self) -> dict:
        """{result label: launches} of the chosen design's ensemble."""
        from jaxrail.solve.results import ResultCode

        result = self.dataset["result"].values
        return {code.label: int((result == code).sum()) for code in ResultCode}

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d.pop("dataset")
        return d


def design_taper(
    problem: TaperProblem,
    *,
    budget: float = 0.005,
    iterations: int = 20,
    learning_rate: float = 0.1,
    start=(0.5e-3, 0.0),
    max_delta_d: float = 2e-3,
    sweep_points: int = 9,
    fd_steps=(1e-4, 0.1),
    progress: bool = True,
) -> TaperDesign:
    """Optimise the taper of `problem` under the muzzle-velocity `budget` (a
    fraction of the untapered mean muzzle velocity, module docstring) by
    `iterations` Adam steps from `start` (Delta_d [m], shape); check the
    gradient at `start`; sweep Delta_d over `sweep_points` values from 0 to
    `max_delta_d` (shape 0) for the Pareto curve; evaluate the chosen design's
    gouging probability."""
    import sys

    import optax
    from tqdm.auto import tqdm

    from jaxrail.errors import InputError
    from jaxrail.studies.ensemble import DEFAULT_CHUNK, run_ensemble
    from jaxrail.studies.stats import summarize

    if not 0.0 < budget < 1.0:
        raise InputError(f"--budget must lie in (0, 1) (a fraction of the untapered muzzle velocity), got {budget}")
    if not 0.0 < max_delta_d < float(problem.scenario.config["launcher"]["d0"]):
        raise InputError(f"--max-delta-d must lie in (0, launcher.d0), got {max_delta_d}")
    start = np.array([min(max(float(start[0]), 0.0), max_delta_d), min(max(float(start[1]), -1.0), 1.0)])
    bar = tqdm(total=1 + iterations + sweep_points + 4 + 1, desc="taper", unit="ensemble", file=sys.stderr,
               disable=not progress, dynamic_ncols=True)  # fmt: skip
    timing = {}
    try:
        t0 = time.perf_counter()
        ref = problem.values(np.zeros(2))
        timing["forward_compile_and_run_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        ref = problem.values(np.zeros(2))
        timing["forward_s"] = time.perf_counter() - t0
        bar.update(1)
        risk0, v0 = float(ref[0]), float(ref[1])
        v_min = (1.0 - budget) * v0
        scale = max(risk0, 1e-300)

        def objective(values, jac):
            risk, v = values
            gap = (v_min - v) / (v0 - v_min)
            j = risk / scale + PENALTY * max(gap, 0.0) ** 2
            grad = jac[0] / scale - 2.0 * PENALTY * max(gap, 0.0) * jac[1] / (v0 - v_min)
            return j, grad * np.array([D_SCALE, 1.0])  # d J / d x, x = (Delta_d / D_SCALE, s)

        t0 = time.perf_counter()
        problem.values_and_jacobian(start)
        timing["gradient_compile_and_run_s"] = time.perf_counter() - t0
        check = gradient_check(problem, start, fd_steps)
        bar.update(4)

        opt = optax.adam(learning_rate)
        x = start / np.array([D_SCALE, 1.0])
        state = opt.init(x)
        path = []
        for it in range(iterations + 1):
            design = x * np.array([D_SCALE, 1.0])
            t0 = time.perf_counter()
            values, jac = problem.values_and_jacobian(design)
            if it == 0:
                timing["gradient_s"] = time.perf_counter() - t0
            j, g = objective(values, jac)
            path.append({"Delta_d": float(design[0]), "shape": float(design[1]), "risk": float(values[0]),
                         "muzzle_velocity": float(values[1]), "objective": float(j),
                         "gradient": {"risk": jac[0].tolist(), "muzzle_velocity": jac[1].tolist()}})  # fmt: skip
            if it == iterations:
                break
            updates, state = opt.update(g, state, x)
            x = np.asarray(optax.apply_updates(x, updates), float)
            x = np.array([min(max(x[0], 0.0), max_delta_d / D_SCALE), min(max(x[1], -1.0), 1.0)])
            bar.update(1)
        sweep = []
        for dd in np.linspace(0.0, max_delta_d, sweep_points) if sweep_points else []:
            values = problem.values(np.array([dd, 0.0]))
            sweep.append({"Delta_d": float(dd), "shape": 0.0, "risk": float(values[0]),
                          "muzzle_velocity": float(values[1])})  # fmt: skip
            bar.update(1)
        feasible = [p for p in path if p["muzzle_velocity"] >= v_min]
        chosen = min(feasible, key=lambda p: p["risk"]) if feasible else max(path, key=lambda p: p["muzzle_velocity"])
        scenario = problem.scenario.with_overrides(
            {"taper": {"Delta_d": chosen["Delta_d"], "shape": chosen["shape"]}}, "taper design"
        )
        ens = run_ensemble(scenario, problem.n, problem.seed, problem.vary, default_starts=problem.default_starts,
                           lanes=problem.lanes, thresholds=problem.thresholds, progress=False,
                           chunk=min(problem.n, DEFAULT_CHUNK))  # fmt: skip
        bar.update(1)
    finally:
        bar.close()
    ds = ens.dataset
    stats = summarize(ds)
    ok = ds["result"].values == 0
    final = _risk_numpy(ds, ok, problem)
    timing["gradient_over_forward"] = timing["gradient_s"] / timing["forward_s"] if timing["forward_s"] > 0 else None
    return TaperDesign(
        design={"Delta_d": chosen["Delta_d"], "shape": chosen["shape"]},
        risk=final[0],
        muzzle_velocity=final[1],
        gouging_probability=stats["gouging_probability"],
        gouging_probability_ci=stats["gouging_probability_ci"],
        iterations=iterations,
        gradient_check=check,
        budget={
            "fraction": budget,
            "untapered_muzzle_velocity": v0,
            "min_muzzle_velocity": v_min,
            "untapered_risk": risk0,
        },  # fmt: skip
        path=path,
        sweep=sweep,
        timing=timing,
        feasible=bool(feasible),
        dataset=ds,
    )


def _risk_numpy(ds, ok, problem: TaperProblem) -> tuple[float, float]:
    """The risk and mean muzzle velocity of an ensemble file (module
    docstring), over its completed launches."""
    m = max(int(ok.sum()), 1)
    if problem.objective == "lean":
        per_launch = ds["lean_mean"].values ** 2
    else:
        p = np.maximum(ds["gouge_max_impact_pressure"].values, ds["gouge_max_contact_pressure"].values)
        per_launch = problem.width * np.logaddexp(0.0, (p - problem.threshold) / problem.width)
    return float(np.sum(per_launch[ok]) / m), float(np.sum(ds["muzzle_velocity"].values[ok]) / m)
