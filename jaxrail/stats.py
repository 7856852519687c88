"""What users measure on an ensemble: gouging probability with a confidence
interval, onset position and time distributions, leaning-side fractions, and
how they change along a parameter sweep.

Every statistic reads the per-launch dataset of `jaxrail.ensemble` (variables
`result`, `lean_side`, and the M11 onset fields `gouge_onset`, `gouge_time`,
`gouge_position`, `gouge_side` of the engine's gouging monitor). Proportions
are over the completed launches (result "muzzle"): a launch that failed has no
outcome to count.
"""

from __future__ import annotations

import json
import math
import re
import shutil
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import xarray as xr
from scipy.stats import binomtest

from jaxrail.simulate import ResultCode

if TYPE_CHECKING:
    from jaxrail.ensemble import Ensemble

QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95)


def proportion_interval(k: int, n: int, confidence: float = 0.95, method: str = "wilson") -> tuple[float, float]:
    """Confidence interval of a binomial proportion k/n: Wilson's score
    interval by default ("exact": Clopper-Pearson), from SciPy. (nan, nan)
    when n = 0."""
    k, n = int(k), int(n)
    if not 0 <= k <= n:
        raise ValueError(f"need 0 <= k <= n, got k={k}, n={n}")
    if n == 0:
        return (math.nan, math.nan)
    ci = binomtest(k, n).proportion_ci(confidence_level=confidence, method=method)
    return (float(ci.low), float(ci.high))


def quantiles(values, qs=QUANTILES) -> dict[str, float | None]:
    """{"0.05": ..., ...} of the finite values (None when there are none)."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {f"{q:g}": None for q in qs}
    return {f"{q:g}": float(x) for q, x in zip(qs, np.quantile(v, qs))}


def has_gouging(ds: xr.Dataset) -> bool:
    """Whether the ensemble carries the engine's M11 onset fields."""
    return "gouge_onset" in ds


def summarize(ds: xr.Dataset, confidence: float = 0.95, qs=QUANTILES) -> dict:
    """The statistics of one ensemble as plain data (the `--json` keys).

    n, completed (reached the muzzle), failed (the rest), result_counts;
    gouging_probability among the completed and its `confidence` Wilson
    interval (None without the gouging monitor), gouging_count,
    gouging_side_fractions (of the gouged: right, left rail);
    onset_position_quantiles [m], onset_time_quantiles [s];
    lean_right_fraction, lean_left_fraction, lean_none_fraction (of the
    completed); mean_steps (all launches); rtol, atol, seed.
    """
    result = ds["result"].values
    ok = result == ResultCode.MUZZLE
    n, completed = int(result.size), int(ok.sum())
    lean = ds["lean_side"].values[ok]
    out = {
        "n": n,
        "completed": completed,
        "failed": n - completed,
        "result_counts": {name: int((result == code).sum()) for code, name in ResultCode.NAMES.items()},
        "gouging_probability": None,
        "gouging_probability_ci": [None, None],
        "confidence": confidence,
        "gouging_count": None,
        "gouging_side_fractions": {"right": None, "left": None},
        "onset_position_quantiles": quantiles([], qs),
        "onset_time_quantiles": quantiles([], qs),
        "lean_right_fraction": _fraction(lean == 1, completed),
        "lean_left_fraction": _fraction(lean == -1, completed),
        "lean_none_fraction": _fraction(lean == 0, completed),
        "mean_steps": float(ds["num_steps"].values.mean()),
        "rtol": float(ds.attrs.get("rtol", math.nan)),
        "atol": float(ds.attrs.get("atol", math.nan)),
        "seed": int(ds.attrs["seed"]) if "seed" in ds.attrs else None,
    }
    if has_gouging(ds):
        gouged = ds["gouge_onset"].values.astype(bool) & ok
        k = int(gouged.sum())
        out["gouging_count"] = k
        out["gouging_probability"] = _fraction(gouged, completed)
        out["gouging_probability_ci"] = list(proportion_interval(k, completed, confidence))
        side = ds["gouge_side"].values[gouged]
        out["gouging_side_fractions"] = {"right": _fraction(side == 1, k), "left": _fraction(side == -1, k)}
        out["onset_position_quantiles"] = quantiles(ds["gouge_position"].values[gouged], qs)
        out["onset_time_quantiles"] = quantiles(ds["gouge_time"].values[gouged], qs)
    return out


def _fraction(mask, total: int) -> float | None:
    return float(np.sum(mask)) / total if total else None


# -------------------------------------------------------------------- sweep


def split_values(text: str) -> list[str]:
    """Split `v1,v2,...` on the commas outside parentheses, so that
    `normal(0,0.05),normal(0,0.1)` gives two distributions."""
    parts, depth, cur = [], 0, ""
    for ch in text:
        depth += (ch == "(") - (ch == ")")
        if ch == "," and depth == 0:
            parts.append(cur.strip())
            cur = ""
        else:
            cur += ch
    parts.append(cur.strip())
    if any(not p for p in parts):
        from jaxrail.config import ConfigError

        raise ConfigError(f"--sweep: empty value in {text!r}")
    return parts


def parse_sweep(text: str) -> tuple[str, list]:
    """`section.key=v1,v2,...` -> (key, values). Numbers sweep a scenario key;
    distributions (`normal(0,0.05),normal(0,0.1)`) sweep a varied input."""
    from jaxrail.config import ConfigError

    if "=" not in text:
        raise ConfigError(f"--sweep expects section.key=v1,v2,..., got {text!r}")
    key, rhs = (s.strip() for s in text.split("=", 1))
    values: list = []
    for v in split_values(rhs):
        if re.search(r"\(", v):
            values.append(v)
        else:
            try:
                values.append(float(v))
            except ValueError:
                raise ConfigError(f"--sweep {key}: {v!r} is neither a number nor a distribution") from None
    return key, values


def sweep(
    scenario,
    key: str,
    values,
    n: int,
    seed: int = 0,
    vary=(),
    *,
    out: str | Path | None = None,
    resume: bool = False,
    progress: bool = True,
    **ensemble_options,
) -> Ensemble:
    """One ensemble per value of `key` (same seed: common random starts, so
    differences between points are not sampling noise of the starts), gathered
    on a `point` dimension (coordinate `sweep_value`).

    key: `section.key` with its unit suffix (`hump.A_h_mm`); values: numbers
    (set in the scenario) or distribution texts (`normal(0, 0.05)`, replacing
    that key's distribution: a sweep of the spread of the starts).
    out: the combined netCDF file; each point's ensemble is kept in
    `<out>.points/` until the combined file is written, so `resume` continues
    a killed sweep. Other keywords go to `run_ensemble`.
    """
    from jaxrail.config import ConfigError
    from jaxrail.ensemble import Ensemble, run_ensemble
    from jaxrail.io import write_netcdf_atomic
    from jaxrail.sampling import parse_distribution

    if "." not in key:
        raise ConfigError(f"--sweep expects section.key, got {key!r}")
    section, sub = key.split(".", 1)
    values = list(values)
    if not values:
        raise ConfigError(f"--sweep {key}: no values")
    points = []
    for value in values:
        if isinstance(value, str):
            point_vary = [v for v in vary if not _same_key(v, key)] + [parse_distribution(f"{key}={value}")]
            points.append((scenario, point_vary))
        else:
            points.append((scenario.with_overrides({section: {sub: value}}, f"--sweep {key}"), list(vary)))
    points_dir = None if out is None else Path(str(out) + ".points")
    t0 = time.perf_counter()
    if resume and out is not None and Path(out).exists() and not points_dir.exists():
        return _finished_sweep(Path(out), points, key, values, n, seed, ensemble_options, t0)
    datasets, computed = [], 0
    for i, (point_scenario, point_vary) in enumerate(points):
        point_out = None if points_dir is None else points_dir / f"point{i:04d}.nc"
        ens = run_ensemble(
            point_scenario, n, seed, point_vary, out=point_out, resume=resume, progress=progress, **ensemble_options
        )
        datasets.append(ens.dataset)
        computed += ens.computed
    combined = combine_points(datasets, key, values)
    if out is not None:
        write_netcdf_atomic(combined, out)
        shutil.rmtree(points_dir, ignore_errors=True)
    return Ensemble(combined, computed, time.perf_counter() - t0, None if out is None else Path(out))


def _finished_sweep(path: Path, points, key, values, n, seed, options, t0):
    """A finished sweep file of the same points, or a ResumeError."""
    from jaxrail.ensemble import Ensemble, ResumeError, load_ensemble, make_spec

    ds = load_ensemble(path)
    kw = {k: options[k] for k in ("default_starts", "lanes", "thresholds") if k in options}
    expected = [make_spec(sc, seed, vary, **kw).config_hash() for sc, vary in points]
    labels = [v if isinstance(v, str) else float(v) for v in values]
    same = (
        ds.attrs.get("sweep_key") == key
        and json.loads(ds.attrs.get("sweep_values_json", "null")) == labels
        and json.loads(ds.attrs.get("point_config_hashes_json", "null")) == expected
    )
    if not same:
        raise ResumeError(f"{path} holds a sweep of another configuration; refusing to resume")
    if ds.sizes["launch"] != n:
        raise ResumeError(f"{path} holds {ds.sizes['launch']} launches per point, not {n}")
    return Ensemble(ds, 0, time.perf_counter() - t0, path)


def _same_key(v, key: str) -> bool:
    from jaxrail.sampling import parse_distribution

    d = v if not isinstance(v, str) else parse_distribution(v)
    return d.name == parse_distribution(f"{key}=0").name


def combine_points(datasets, key: str, values) -> xr.Dataset:
    """Per-point ensemble datasets on a new `point` dimension."""
    hashes = [d.attrs["config_hash"] for d in datasets]
    combined = xr.concat(datasets, dim="point", combine_attrs="drop_conflicts", data_vars="all", coords="minimal")
    labels = [v if isinstance(v, str) else float(v) for v in values]
    coord = np.array(labels, dtype=object if any(isinstance(v, str) for v in labels) else float)
    combined = combined.assign_coords(sweep_value=("point", coord.astype(str) if coord.dtype == object else coord))
    combined.attrs.update(
        sweep_key=key,
        sweep_values_json=json.dumps(labels),
        point_config_hashes_json=json.dumps(hashes),
        point_configs_json=json.dumps([json.loads(d.attrs["config_json"]) for d in datasets]),
    )
    return combined


def summarize_sweep(ds: xr.Dataset, confidence: float = 0.95) -> list[dict]:
    """`summarize` of every point of a sweep, each with its `sweep_value`."""
    out = []
    for i in range(ds.sizes["point"]):
        s = summarize(ds.isel(point=i), confidence)
        value = ds["sweep_value"].values[i]
        s["sweep_value"] = value.item() if hasattr(value, "item") else value
        out.append(s)
    return out
