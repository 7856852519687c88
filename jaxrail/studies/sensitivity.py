"""Global sensitivity of the gouging outcome: Sobol' indices of the ensemble's
outputs with respect to its declared inputs (docs/monte_carlo.md, "What drives
gouging").

Design (Saltelli 2010, as SALib implements it; `saltelli_uniforms`): D inputs,
each a declared `Distribution` of `jaxrail.studies.sampling` (the `--vary`
keys, the default random starts unless `--fixed-start`), and, on rails with a
per-launch roughness profile (docs/model.md M8), the profile itself as one
more input, `roughness.profile`. SALib's scrambled Sobol' sequence of
dimension 2D (seeded by `seed`) gives two N x D matrices of uniforms A and B;
the design evaluates, for each base row j, A_j, then A_j with column i taken
from B_j (AB_j^i, i = 1..D), then B_j: N (D + 2) launches, in that order
(SALib's order, `calc_second_order=False`). Each uniform is mapped to its
input by the distribution's inverse CDF (`Distribution.transform`); the
profile's uniform u chooses the draws of launch floor(u 2^32) of seed `seed`
(`jaxrail.physics.roughness.draw_modes`), so A_j and B_j roll different
profiles and AB_j^i keeps A_j's unless i is the profile. Inputs of the
`fixed` kind are set but not analysed.

Outputs (`OUTPUTS`, named as in the ensemble file, SI): `gouge_onset` (the M11
indicator, 0/1), `gouge_max_impact_pressure` [Pa] (its continuous proxy: the
largest Z v_n of a one-sided front contact at v_y >= v_g, 0 if none),
`gouge_max_contact_pressure` [Pa], `lean_side` (+1, 0, -1), `lean_mean` [m],
`gouge_position` [m] (the onset position; a launch without onset counts at the
muzzle, y = L_b, so that every launch has a value) and `muzzle_velocity`
[m/s].

Estimator (`sobol_indices`): SALib's `sobol.analyze` (first order: Saltelli
et al. 2010, S_i = mean(f(B) (f(AB^i) - f(A))) / V; total: Jansen 1999,
ST_i = mean((f(A) - f(AB^i))^2) / (2 V); V the variance of f over A and B,
the outputs standardised first), with `num_resamples` bootstrap resamples of
the N base rows and a normal interval of confidence `confidence`:
S1_ci = [S1 - z s, S1 + z s], s the bootstrap standard deviation. A base row
whose D + 2 launches did not all reach the muzzle is dropped (so N is then the
count of complete rows); an output that does not vary has no indices (None).
"""

from __future__ import annotations

import dataclasses
import json
import time
import warnings

import numpy as np

from jaxrail.scenario.config import Scenario
from jaxrail.studies.sampling import START_KEYS, Distribution, resolve_distributions, roughness_inputs

PROFILE = "roughness.profile"  # the per-launch roughness profile as one input of the design
OUTPUTS = (
    "gouge_onset",
    "gouge_max_impact_pressure",
    "gouge_max_contact_pressure",
    "lean_side",
    "lean_mean",
    "gouge_position",
    "muzzle_velocity",
)
OUTPUT_UNITS = {
    "gouge_onset": "1",
    "gouge_max_impact_pressure": "Pa",
    "gouge_max_contact_pressure": "Pa",
    "lean_side": "1",
    "lean_mean": "m",
    "gouge_position": "m",
    "muzzle_velocity": "m/s",
}
_U_FLOOR = 2.0**-53  # uniforms kept inside (0, 1), so that every inverse CDF is finite


def vary_key(d: Distribution) -> str:
    """The key an input is declared with on `--vary` (`hump.A_h_mm`), its
    name in the indices."""
    return d.spec.split("=", 1)[0].strip()


def saltelli_uniforms(d: int, n: int, seed: int) -> np.ndarray:
    """The Saltelli design of SALib (`SALib.sample.sobol.sample`,
    scrambled Sobol' points of seed `seed`, no second-order rows): uniforms
    of shape (n (d + 2), d), base row j's block [A_j, AB_j^1..AB_j^d, B_j]."""
    from SALib.sample import sobol as sobol_sample

    problem = {"num_vars": d, "names": [f"x{i}" for i in range(d)], "bounds": [[0.0, 1.0]] * d}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # SALib warns when n is not a power of 2 (balance of the Sobol' points)
        u = sobol_sample.sample(problem, int(n), calc_second_order=False, scramble=True, seed=int(seed))
    return np.clip(u, _U_FLOOR, 1.0 - _U_FLOOR)


def sobol_indices(names, y: np.ndarray, *, num_resamples: int = 1000, confidence: float = 0.95, seed: int = 0):
    """Sobol' first-order and total indices of outputs y (n (d + 2),) laid
    out as `saltelli_uniforms` lays out the inputs, by SALib's
    `sobol.analyze` (module docstring); rows with a non-finite output drop
    their whole base block. Returns {name: {S1, S1_ci, ST, ST_ci}} (None
    where the output does not vary) and the number of base rows used."""
    from SALib.analyze import sobol as sobol_analyze

    names = list(names)
    d = len(names)
    y = np.asarray(y, dtype=float)
    blocks = y.reshape(-1, d + 2)
    blocks = blocks[np.all(np.isfinite(blocks), axis=1)]
    n = blocks.shape[0]
    empty = {name: {"S1": None, "S1_ci": [None, None], "ST": None, "ST_ci": [None, None]} for name in names}
    if n < 2 or np.ptp(blocks) == 0.0:
        return empty, n
    problem = {"num_vars": d, "names": names, "bounds": [[0.0, 1.0]] * d}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a constant resample divides 0 by 0: its index is nan
        res = sobol_analyze.analyze(
            problem,
            blocks.reshape(-1),
            calc_second_order=False,
            num_resamples=int(num_resamples),
            conf_level=float(confidence),
            seed=int(seed) + 1,  # SALib seeds its bootstrap only with a seed that is not 0
        )
    out = {}
    for i, name in enumerate(names):
        entry = {}
        for key in ("S1", "ST"):
            value, half = float(res[key][i]), float(res[f"{key}_conf"][i])
            entry[key] = value
            entry[f"{key}_ci"] = [value - half, value + half]
        out[name] = entry
    return out, n


def output_values(outputs: dict, L_b) -> dict[str, np.ndarray]:
    """The analysed outputs of each launch (`OUTPUTS`), NaN where the launch
    did not reach the muzzle; the onset position at the muzzle (L_b [m])
    where no onset happened."""
    from jaxrail.solve.results import ResultCode

    ok = np.asarray(outputs["result"]) == ResultCode.MUZZLE
    onset = np.asarray(outputs["gouge_onset"]).astype(bool)
    values = {}
    for name in OUTPUTS:
        v = np.asarray(outputs[name], dtype=float)
        if name == "gouge_position":
            v = np.where(onset, v, np.broadcast_to(np.asarray(L_b, float), v.shape))
        values[name] = np.where(ok, v, np.nan)
    return values


@dataclasses.dataclass
class Sensitivity:
    """The result of `run_sensitivity`: `indices` {output: {input key:
    {S1, S1_ci, ST, ST_ci}}}, the input keys (`--vary` keys, and
    `roughness.profile`), n (base rows), evaluations (launches run),
    complete (base rows all of whose launches reached the muzzle), the
    per-launch dataset, wall time [s]."""

    indices: dict
    inputs: list[str]
    n: int
    evaluations: int
    complete: int
    dataset: object
    wall_time: float

    def to_json(self) -> dict:
        return {
            "indices": self.indices,
            "inputs": self.inputs,
            "outputs": list(OUTPUTS),
            "n": self.n,
            "evaluations": self.evaluations,
            "complete": self.complete,
            "result_counts": self.result_counts(),
            "wall_time": self.wall_time,
        }

    def result_counts(self) -> dict:
        """{result label: launches} of the design (as `jaxrail ensemble`'s)."""
        from jaxrail.solve.results import ResultCode

        result = self.dataset["result"].values
        return {code.label: int((result == code).sum()) for code in ResultCode}


def design_inputs(scenario: Scenario, distributions, seed: int, u: np.ndarray, names: list[str]) -> dict:
    """SI inputs of every launch of the design (rows of `u`, columns
    `names`): the scenario's start, each distribution through its inverse
    CDF, the roughness draws (per row's profile uniform, or the scenario's
    profile)."""
    rows = u.shape[0]
    start = scenario.config["start"]
    inputs = {f"start.{k}": np.full(rows, float(start[k])) for k in START_KEYS}
    column = {name: u[:, i] for i, name in enumerate(names)}
    for d in distributions:
        key = vary_key(d)
        inputs[d.name] = d.transform(column[key]) if key in column else d.transform(np.full(rows, 0.5))
    if PROFILE in column:
        index = np.minimum(np.floor(column[PROFILE] * 2.0**32), 2.0**32 - 1).astype(np.uint64)
        inputs.update(roughness_inputs(scenario, seed, index.astype(np.uint32)))
    else:
        inputs.update(roughness_inputs(scenario, seed, np.zeros(rows, np.uint32)))
    return inputs


def run_sensitivity(
    scenario: Scenario,
    n: int,
    seed: int = 0,
    vary=(),
    *,
    default_starts: bool = True,
    chunk: int | None = None,
    lanes: int | None = None,
    thresholds: dict | None = None,
    devices=None,
    num_resamples: int = 1000,
    confidence: float = 0.95,
    out=None,
    overwrite: bool = False,
    progress: bool = True,
) -> Sensitivity:
    """Sobol' indices of `OUTPUTS` for the declared inputs of an ensemble of
    `scenario` (module docstring): n base rows, n (D + 2) launches through
    the ensemble engine; `vary`, `default_starts`, `chunk`, `lanes`,
    `thresholds`, `devices` as `run_ensemble` (`chunk`: launches per engine
    call, default all of them up to `run_ensemble`'s chunk); `out`: the per-launch netCDF
    file (the design's uniforms in `sobol_u`, the inputs and outputs as an
    ensemble file's, the design in the attribute `sensitivity_json`),
    checked before computing (an existing file only with `overwrite`); the
    memory of the n (D + 2) launches is estimated first (`ensemble_memory`)."""
    import sys

    from tqdm.auto import tqdm

    from jaxrail.errors import InputError
    from jaxrail.studies.dataset import ensemble_dataset
    from jaxrail.studies.ensemble import DEFAULT_CHUNK, ensemble_memory, run_inputs
    from jaxrail.studies.sampling import validate_inputs
    from jaxrail.studies.spec import make_spec

    if not (isinstance(n, (int, np.integer)) and n >= 2):
        raise InputError(f"--n must be an integer >= 2 (the base sample size), got {n!r}")
    t0 = time.perf_counter()
    distributions = resolve_distributions(vary, default_starts)
    analysed = [d for d in distributions if d.kind != "fixed"]
    names = [vary_key(d) for d in analysed]
    rough = scenario.config["roughness"]
    if rough["rails"] != "none" and rough["per_launch"]:
        names.append(PROFILE)
    if not names:
        raise InputError(
            "nothing to analyse: give --vary KEY=DIST (a fixed value is not an input), or drop --fixed-start"
        )
    spec = make_spec(scenario, seed, vary, default_starts=default_starts, lanes=lanes, thresholds=thresholds)
    if out is not None:  # before anything is computed (the CLI checks it with --force first)
        from jaxrail.io.files import check_output

        check_output(out, "--out", force=overwrite)
    # the design's launches held like an ensemble's, with its 2D uniforms each
    launches = n * (len(names) + 2)
    ensemble_memory(launches, min(launches, chunk or DEFAULT_CHUNK), len(distributions) + 2 * len(names))
    u = saltelli_uniforms(len(names), n, seed)
    rows = u.shape[0]
    inputs = design_inputs(scenario, distributions, seed, u, names)
    validate_inputs(scenario, {d.name: inputs[d.name] for d in distributions})

    bar = tqdm(total=rows, desc=f"sensitivity {scenario.name}", unit="launch", file=sys.stderr,
               disable=not progress, dynamic_ncols=True)  # fmt: skip
    try:
        outputs = run_inputs(
            spec,
            lambda idx: {k: v[idx] for k, v in inputs.items()},
            np.arange(rows),
            chunk=chunk or min(rows, DEFAULT_CHUNK),
            devices=devices,
            progress=bar,
        )
    finally:
        bar.close()
    values = output_values(outputs, scenario.config["launcher"]["L_b"])
    indices, complete = {}, n
    for name in OUTPUTS:
        indices[name], complete = sobol_indices(
            names, values[name], num_resamples=num_resamples, confidence=confidence, seed=seed
        )
    ds = ensemble_dataset(spec, rows, inputs, outputs, spec.config_hash())
    ds["sobol_u"] = (("launch", "sobol_input"), u, {"units": "1", "long_name": "uniform variate of each input"})
    ds = ds.assign_coords(sobol_input=("sobol_input", np.array(names, dtype=object)))
    design = {
        "design": "saltelli",
        "sampler": "SALib.sample.sobol.sample(scramble=True, calc_second_order=False)",
        "estimator": "SALib.analyze.sobol.analyze(calc_second_order=False)",
        "n": int(n),
        "inputs": names,
        "si_names": {vary_key(d): d.name for d in analysed},
        "row_order": "base row j: A_j, AB_j^1..AB_j^D, B_j",
        "outputs": list(OUTPUTS),
        "onset_position_without_onset": "L_b",
        "num_resamples": int(num_resamples),
        "confidence": float(confidence),
        "seed": int(seed),
    }
    ds.attrs.update(title=f"jaxrail Sobol' sensitivity design {scenario.name}", sensitivity_json=json.dumps(design))
    if out is not None:
        from jaxrail.io.netcdf import write_netcdf_atomic

        write_netcdf_atomic(ds, out)
    return Sensitivity(indices, names, int(n), rows, complete, ds, time.perf_counter() - t0)
