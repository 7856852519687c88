"""Synthetic diagnostics from any scenario, for fits against known truth.

Processed form (what `jaxrail fit` reads):
- current: the launcher current (M2) sampled every `dt` from t = 0 to the
  muzzle exit, plus white Gaussian noise of `current_noise` [A];
- arrivals: the time the mass centre reaches each probe position (M1, y = p),
  plus white Gaussian noise of `arrival_noise` [s]. Default probes: `n_probes`
  at L_b (k - 1/2) / n_probes, k = 1..n_probes (or any `positions` in
  (0, L_b]; one at L_b is the muzzle event's time);
- wear: the front wear of both corners at the muzzle, W_1 (front right) and
  W_2 (front left) of the final state (M7), plus white Gaussian noise of
  `wear_sigma` [m], clipped at 0 (a measured depth is never negative); only
  for a scenario with wear on.

Raw form (`raw=True`), the traces those come from:
- Rogowski: dI/dt [A/s] from a pre-trigger baseline (t < 0) to the muzzle,
  with a constant integrator offset (`rogowski_offset` of the peak dI/dt) and
  white noise whose random walk after integration reaches `current_noise` at
  the muzzle;
- B-dot: one voltage trace per probe, V = G d/dt[i(t) S((y(t) - p)/h)], with
  S(u) = (1 + u/sqrt(1 + u^2))/2 the field of a semi-infinite current
  filament ending at the armature seen at standoff h (Biot-Savart), gain G,
  each channel's time base shifted by its own jitter ~ N(0, arrival_noise),
  plus white voltage noise of `bdot_noise` of the peak.

Everything is deterministic given `seed` (numpy's PCG64).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxrail.fitting.diagnostics import ArrivalData, BdotTraces, CurrentData, RogowskiTrace
from jaxrail.fitting.measurement import WEAR_CORNERS, arrival_times
from jaxrail.fitting.wear_file import WearData
from jaxrail.io.files import write_text
from jaxrail.physics.dynamics import forces
from jaxrail.physics.params import Params, Start
from jaxrail.physics.state import index
from jaxrail.solve.launch import solve_launch
from jaxrail.solve.results import ResultCode, result_code

SYNTH_RTOL, SYNTH_ATOL = 1e-10, 1e-12  # truth far tighter than any fit tolerance

BDOT_STANDOFF = 5e-3  # h: probe's distance from the current path [m]
BDOT_GAIN = 1e-9  # G: probe voltage per unit d(i S)/dt [V s/A]


@dataclasses.dataclass
class Synthetic:
    """Synthetic diagnostics and the truth they were made from."""

    current: CurrentData
    arrivals: ArrivalData
    truth: dict
    rogowski: RogowskiTrace | None = None
    bdot: BdotTraces | None = None
    clean_current: np.ndarray | None = None  # noise-free current at current.t [A]
    clean_arrivals: np.ndarray | None = None  # noise-free arrival times [s]
    wear: WearData | None = None  # measured front wear (scenarios with wear on)


@eqx.filter_jit
def _dense_solution(params: Params, start: Start, positions, rtol: float, atol: float, t_max: float, max_steps: int):
    sol = solve_launch(
        params,
        start,
        saveat=diffrax.SaveAt(t1=True, dense=True),
        rtol=rtol,
        atol=atol,
        t_max=t_max,
        max_steps=max_steps,
    )
    k = params.circuit.n_modules
    t1, z1 = sol.ts[-1], sol.ys[-1]
    wear = jnp.stack([z1[index(k, "W_1")], z1[index(k, "W_2")]])
    return sol, t1, arrival_times(sol, positions, k, t1), result_code(sol.result, z1), wear, z1[index(k, "v_y")]


@eqx.filter_jit
def _signals(sol, params: Params, ts):
    """i, di/dt, y, v_y at times ts [s] (0 before t = 0)."""
    k = params.circuit.n_modules
    iy, ivy = index(k, "y"), index(k, "v_y")

    def one(t):
        tc = jnp.maximum(t, 0.0)
        z = sol.evaluate(tc)
        f = forces(tc, z, params)
        on = t >= 0.0
        return jnp.where(on, f.i, 0.0), jnp.where(on, f.di, 0.0), z[iy], z[ivy]

    return jax.vmap(one)(ts)


def default_positions(L_b: float, n_probes: int) -> np.ndarray:
    """n_probes positions at the centres of n_probes equal lengths of the
    barrel, L_b (k - 1/2) / n_probes [m]: none at the muzzle, where a raw
    B-dot pulse would be cut off by the end of the launch."""
    return L_b * (np.arange(1, n_probes + 1) - 0.5) / n_probes


def synthesize(
    scenario,
    *,
    current_noise: float = 2e3,
    arrival_noise: float = 0.5e-6,
    n_probes: int = 12,
    positions=None,
    seed: int = 0,
    dt: float = 1e-6,
    raw: bool = False,
    raw_dt: float = 0.2e-6,
    pre_trigger: float = 1e-3,
    rogowski_offset: float = 0.01,
    bdot_noise: float = 1e-3,
    params: Params | None = None,
    start: Start | None = None,
    wear_sigma: float = 10e-6,
) -> Synthetic:
    """Synthetic diagnostics of `scenario` (or of explicit `params`, `start`).

    current_noise [A], arrival_noise [s]: standard deviations of the noise;
    n_probes or positions [m]: the probes; dt [s]: current sampling;
    raw: also the raw traces (raw_dt [s] B-dot sampling, pre_trigger [s] of
    baseline before t = 0, rogowski_offset and bdot_noise as fractions of the
    peak signal); wear_sigma [m]: the noise of each corner's measured wear
    (scenarios with wear on; drawn after all the other noise, so the other
    files do not depend on it). Raises ValueError if the launch does not
    reach the muzzle or a probe lies outside (0, L_b].
    """
    params = scenario.params if params is None else params
    start = scenario.start if start is None else start
    solver = scenario.config["solver"]
    L_b = float(params.launcher.L_b)
    pos = default_positions(L_b, n_probes) if positions is None else np.sort(np.asarray(positions, dtype=float))
    if pos.size and (pos[0] <= 0 or pos[-1] > L_b * (1 + 1e-12)):
        raise ValueError(f"probe positions must lie in (0, L_b = {L_b:g} m], got {pos[0]:g} .. {pos[-1]:g}")
    rng = np.random.default_rng(seed)
    sol, t1, arr, code, wear_true, v_exit = _dense_solution(
        params, start, jnp.asarray(pos), SYNTH_RTOL, SYNTH_ATOL, float(solver["t_max"]), int(solver["max_steps"]) * 4
    )
    if int(code) != ResultCode.MUZZLE:
        raise ValueError(f"the launch did not reach the muzzle ({ResultCode(int(code)).label}); no diagnostics")
    t1 = float(t1)
    t = np.arange(0.0, t1, dt)
    i_clean = np.asarray(_signals(sol, params, jnp.asarray(t))[0])
    arr = np.asarray(arr)
    current = CurrentData(t=t, current=i_clean + current_noise * rng.standard_normal(t.shape), source="synthetic")
    arrivals = ArrivalData(
        positions=pos, times=arr + arrival_noise * rng.standard_normal(pos.shape), source="synthetic"
    )
    truth = {
        "scenario": scenario.name,
        "config": scenario.config,
        "noise": {"current_A": current_noise, "arrival_s": arrival_noise},
        "seed": seed,
        "dt_s": dt,
        "exit_time_s": t1,
        "K_w": float(params.wear.K_w),
        "lambda": float(params.friction.lam),
        "x0": float(start.x0),
        "theta0": float(start.theta0),
        "k_r": float(params.contact.k_r),
        "muzzle_velocity_m_s": float(v_exit),
    }
    out = Synthetic(current, arrivals, truth, clean_current=i_clean, clean_arrivals=arr)
    wear_on = bool(params.wear.enabled)
    if raw:
        noise = (current_noise, arrival_noise, rogowski_offset, bdot_noise)
        out.rogowski, out.bdot = _raw_traces(sol, params, t1, pos, rng, dt, raw_dt, pre_trigger, *noise)
        truth["raw"] = {
            "pre_trigger_s": pre_trigger,
            "raw_dt_s": raw_dt,
            "rogowski_offset_fraction": rogowski_offset,
            "bdot_noise_fraction": bdot_noise,
            "bdot_standoff_m": BDOT_STANDOFF,
            "bdot_gain_V_s_per_A": BDOT_GAIN,
        }
    if wear_on:
        w = np.asarray(wear_true)
        measured = np.maximum(w + wear_sigma * rng.standard_normal(2), 0.0)
        out.wear = WearData(WEAR_CORNERS, measured, np.full(2, float(wear_sigma)), source="synthetic")
        truth["wear"] = {c: float(v) for c, v in zip(WEAR_CORNERS, w)}
        truth["noise"]["wear_m"] = float(wear_sigma)
    return out


def _raw_traces(sol, params, t1, pos, rng, dt, raw_dt, pre, current_noise, arrival_noise, offset, bdot_noise):
    # Rogowski: dI/dt with an integrator offset and white noise
    tr = np.arange(-round(pre / dt), round(t1 / dt)) * dt
    tr = tr[tr < t1]
    _, di, _, _ = (np.asarray(a) for a in _signals(sol, params, jnp.asarray(tr)))
    n_launch = int(np.sum(tr >= 0))
    sigma_d = current_noise / (dt * np.sqrt(n_launch))  # random walk reaches current_noise at the muzzle
    peak = np.max(np.abs(di))
    didt = di + offset * peak + sigma_d * rng.standard_normal(tr.shape)
    rogowski = RogowskiTrace(t=tr, didt=didt, source="synthetic")

    # B-dot: V = G d/dt [i S(u)], u = (y - p)/h, each channel with its own clock jitter
    tb = np.arange(-round(20e-6 / raw_dt), round(t1 / raw_dt)) * raw_dt
    tb = tb[tb < t1]
    jitter = arrival_noise * rng.standard_normal(len(pos))
    volts = np.empty((len(tb), len(pos)))
    h = BDOT_STANDOFF
    for m, (p, dj) in enumerate(zip(pos, jitter)):
        i, di_b, y, v = (np.asarray(a) for a in _signals(sol, params, jnp.asarray(np.clip(tb - dj, None, t1))))
        u = (y - p) / h
        S = 0.5 * (1.0 + u / np.sqrt(1.0 + u**2))
        dS = 0.5 * (1.0 + u**2) ** -1.5 * v / h
        volts[:, m] = BDOT_GAIN * (di_b * S + i * dS)
    volts += bdot_noise * np.max(np.abs(volts)) * rng.standard_normal(volts.shape)
    return rogowski, BdotTraces(t=tb, positions=np.asarray(pos), volts=volts, source="synthetic")


def write(synthetic: Synthetic, out_dir: str | Path) -> dict:
    """Write current.csv and bdot.csv (and with raw traces rogowski_raw.csv,
    bdot_raw.csv; with wear wear.csv), plus truth.json, atomically; returns {kind: path}."""
    from jaxrail.fitting.diagnostics import write_arrivals, write_bdot_traces, write_current, write_rogowski

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {
        "current": write_current(synthetic.current, out / "current.csv"),
        "bdot": write_arrivals(synthetic.arrivals, out / "bdot.csv"),
    }
    if synthetic.rogowski is not None:
        paths["rogowski_raw"] = write_rogowski(synthetic.rogowski, out / "rogowski_raw.csv")
    if synthetic.bdot is not None:
        paths["bdot_raw"] = write_bdot_traces(synthetic.bdot, out / "bdot_raw.csv")
    if synthetic.wear is not None:
        from jaxrail.fitting.wear_file import write_wear

        paths["wear"] = write_wear(synthetic.wear, out / "wear.csv")
    truth_path = out / "truth.json"
    write_text(truth_path, json.dumps(synthetic.truth, indent=2) + "\n")
    paths["truth"] = truth_path
    return {k: str(v) for k, v in paths.items()}
