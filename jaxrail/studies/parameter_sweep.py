"""Parameter sweeps: one ensemble per value of a scenario key or of a varied
input's distribution, gathered on a `point` dimension (same seed at every
point: common random numbers)."""

from __future__ import annotations

import json
import re
import shutil
import time
from pathlib import Path

import numpy as np
import xarray as xr

from jaxrail.studies.ensemble import Ensemble

MAX_POINTS = 1000  # values of one --sweep (each an ensemble)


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
    from jaxrail.errors import ConfigError, excerpt

    if len(parts) > MAX_POINTS:
        raise ConfigError(f"--sweep: {len(parts)} values; a sweep has at most {MAX_POINTS} points")
    if any(not p for p in parts):
        raise ConfigError(f"--sweep: empty value in {excerpt(text)}")
    return parts


def parse_sweep(text: str) -> tuple[str, list]:
    """`section.key=v1,v2,...` -> (key, values). Numbers sweep a scenario key;
    distributions (`normal(0,0.05),normal(0,0.1)`) sweep a varied input."""
    from jaxrail.errors import ConfigError, excerpt

    if "=" not in text:
        raise ConfigError(f"--sweep expects section.key=v1,v2,..., got {excerpt(text)}")
    key, rhs = (s.strip() for s in text.split("=", 1))
    values: list = []
    for v in split_values(rhs):
        if re.search(r"\(", v):
            values.append(v)
            continue
        number = _number(v)  # an integer stays one: integer keys (solver.max_steps) can be swept
        if number is None:
            raise ConfigError(f"--sweep {key}: {excerpt(v)} is neither a number nor a distribution")
        values.append(number)
    return key, values


def _number(text: str) -> int | float | None:
    """A number written as TOML writes it (`100`, `1e-3`, `1_000`), or as
    Python's float() reads it; None otherwise."""
    import tomllib

    try:
        value = tomllib.loads(f"v = {text}")["v"]
    except (tomllib.TOMLDecodeError, ValueError):
        value = None
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return value
    try:
        return float(text)
    except ValueError:
        return None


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
    overwrite: bool = False,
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
    a killed sweep (`<out>.lock` held meanwhile); overwrite: replace an
    existing `out` and discard a partial sweep. Other keywords go to
    `run_ensemble`.
    """
    from jaxrail.errors import ConfigError, Interrupted, OutputError, ResumeError, excerpt
    from jaxrail.io.files import check_output, clean_stale_temporaries, exclusive_lock
    from jaxrail.io.netcdf import write_netcdf_atomic
    from jaxrail.studies.ensemble import DEFAULT_CHUNK, Ensemble, ensemble_memory
    from jaxrail.studies.sampling import START_KEYS, parse_distribution

    if "." not in key:
        raise ConfigError(f"--sweep expects section.key, got {excerpt(key)}")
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
    chunk = min(int(ensemble_options.get("chunk", DEFAULT_CHUNK)), int(n))
    ensemble_memory(int(n) * len(points), chunk, len(START_KEYS) + 2 + len(vary))  # every point's dataset is kept
    t0 = time.perf_counter()
    if out is None:
        return _run_points(points, key, values, n, seed, None, resume, progress, ensemble_options, t0)
    out = Path(out)
    check_output(out, "--out", force=overwrite, exist_ok=resume)
    points_dir = Path(str(out) + ".points")
    with exclusive_lock(out, "jaxrail ensemble --sweep"):
        clean_stale_temporaries(out)
        if resume and out.exists() and not points_dir.exists():
            return _finished_sweep(out, points, key, values, n, seed, ensemble_options, t0)
        if points_dir.exists() and not resume:
            if not overwrite:
                raise ResumeError(
                    f"{points_dir} holds a partial sweep: pass --resume to continue it, or --force to discard it"
                )
            shutil.rmtree(points_dir)
        try:
            ens = _run_points(points, key, values, n, seed, points_dir, resume, progress, ensemble_options, t0)
        except Interrupted as e:
            raise Interrupted(f"{e} (the points done are kept in {points_dir}/)") from None
        try:
            write_netcdf_atomic(ens.dataset, out)
        except OutputError as e:
            raise OutputError(f"{e}; every point is kept in {points_dir}/: rerun with --resume to write it") from None
        shutil.rmtree(points_dir, ignore_errors=True)
        return Ensemble(ens.dataset, ens.computed, time.perf_counter() - t0, out)


def _run_points(points, key, values, n, seed, points_dir, resume, progress, options, t0):
    from jaxrail.studies.ensemble import Ensemble, run_ensemble

    datasets, computed = [], 0
    for i, (point_scenario, point_vary) in enumerate(points):
        point_out = None if points_dir is None else points_dir / f"point{i:04d}.nc"
        ens = run_ensemble(
            point_scenario, n, seed, point_vary, out=point_out, resume=resume, progress=progress, **options
        )
        datasets.append(ens.dataset)
        computed += ens.computed
    combined = combine_points(datasets, key, values)
    return Ensemble(combined, computed, time.perf_counter() - t0, None)


def _finished_sweep(path: Path, points, key, values, n, seed, options, t0):
    """A finished sweep file of the same points, or a ResumeError."""
    from jaxrail.errors import ResumeError
    from jaxrail.studies.dataset import load_ensemble
    from jaxrail.studies.ensemble import Ensemble
    from jaxrail.studies.spec import make_spec

    try:
        ds = load_ensemble(path)
    except Exception as e:  # noqa: BLE001 - not netCDF: not this sweep's file
        raise ResumeError(
            f"{path}: exists but is not a sweep file ({type(e).__name__}); refusing to resume over it"
        ) from None
    kw = {k: options[k] for k in ("default_starts", "lanes", "thresholds") if k in options}
    expected = [make_spec(sc, seed, vary, **kw).config_hash() for sc, vary in points]
    labels = _labels(values)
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


def _unit_of(key: str) -> str:
    """The unit of `section.key` as written (`hump.A_h_mm`: mm)."""
    from jaxrail.scenario.config import SCHEMA, SUFFIXES

    section, _, name = key.partition(".")
    if name in SCHEMA.get(section, {}):
        unit = SCHEMA[section][name][0]
        return "1" if unit == "-" else unit
    for suffix in SUFFIXES:
        if name.endswith(suffix):
            return suffix[1:]
    return "1"


def _labels(values) -> list:
    """The sweep's values as its file records them: distributions as text,
    integers as integers, other numbers as floats."""
    return [v if isinstance(v, (str, int)) and not isinstance(v, bool) else float(v) for v in values]


def _same_key(v, key: str) -> bool:
    from jaxrail.studies.sampling import parse_distribution

    d = v if not isinstance(v, str) else parse_distribution(v)
    return d.name == parse_distribution(f"{key}=0").name


def combine_points(datasets, key: str, values) -> xr.Dataset:
    """Per-point ensemble datasets on a new `point` dimension."""
    hashes = [d.attrs["config_hash"] for d in datasets]
    combined = xr.concat(datasets, dim="point", combine_attrs="drop_conflicts", data_vars="all", coords="minimal")
    labels = _labels(values)
    if any(isinstance(v, str) for v in labels):
        coord = np.array(labels, dtype=object)
    else:
        coord = np.array(labels, dtype=np.int64 if all(isinstance(v, int) for v in labels) else float)
    unit = _unit_of(key)
    combined = combined.assign_coords(
        sweep_value=(
            "point",
            coord.astype(str) if coord.dtype == object else coord,
            {"units": unit, "long_name": f"the swept {key} (a value, or a distribution in {unit})"},
        )
    )
    combined.attrs.update(
        sweep_key=key,
        sweep_values_json=json.dumps(labels),
        point_config_hashes_json=json.dumps(hashes),
        point_configs_json=json.dumps([json.loads(d.attrs["config_json"]) for d in datasets]),
    )
    return combined
