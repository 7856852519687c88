"""The ensemble's netCDF dataset (dimension `launch`): per-launch inputs
`in_<section>_<key>`, outputs with units and CF flag attributes, and the
configuration, distributions, seed, solver and versions as attributes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import xarray as xr

from jaxrail.solve.results import LEAN_NAMES, LEAN_NOT_REACHED, ResultCode
from jaxrail.studies.spec import FORMAT_VERSION, EnsembleSpec

# Known per-launch outputs: name -> (unit, long name). Outputs the engine adds
# later (the M11 gouging monitor) are written too, with the units it declares.
OUTPUT_ATTRS = {
    "muzzle_velocity": ("m/s", "axial speed at the muzzle"),
    "exit_time": ("s", "time of the muzzle exit"),
    "peak_current": ("A", "peak launcher current"),
    "x_exit": ("m", "lateral position of the mass centre at exit"),
    "theta_exit": ("rad", "rotation at exit"),
    "wear_right": ("m", "front wear depth W_1 (right) at exit"),
    "wear_left": ("m", "front wear depth W_2 (left) at exit"),
    "max_abs_x": ("m", "largest |x| during the launch"),
    "max_abs_theta": ("rad", "largest |theta| during the launch"),
    "lean_mean": ("m", "mean lateral position of the front over the last 20% of the barrel (M11)"),
    "lean_side": ("1", "leaning side (M11)"),
    "num_steps": ("1", "solver steps, accepted and rejected"),
    "result": ("1", "result code of the launch"),
}


# lean_side in files: int8 flags -1 left, 0 none, +1 right, and the fill value
# -128 (missing: the launch did not reach the muzzle); in memory, as xarray
# reads it back, float32 with NaN there
LEAN_SIDE_ENCODING = {"dtype": "int8", "_FillValue": np.int8(LEAN_NOT_REACHED)}


def lean_side_values(codes) -> np.ndarray:
    """The engine's lean_side codes as the dataset holds them: float32, NaN
    where the launch did not reach the muzzle (`LEAN_NOT_REACHED`)."""
    codes = np.asarray(codes)
    return np.where(codes == LEAN_NOT_REACHED, np.nan, codes).astype(np.float32)


def load_ensemble(path: str | Path) -> xr.Dataset:
    """Read an ensemble file fully into memory (and close it)."""
    with xr.open_dataset(path, engine="netcdf4") as ds:
        return ds.load()


def ensemble_dataset(spec: EnsembleSpec, n: int, inputs: dict, outputs: dict, spec_hash: str) -> xr.Dataset:
    """The per-launch dataset: inputs `in_<section>_<key>` and outputs, on the
    `launch` dimension; CF flag attributes on the codes; configuration,
    distributions, seed, solver and versions as attributes. Holds nothing
    that depends on how the run went (chunks, wall time, machine), so a
    resumed run writes the same file as an uninterrupted one."""
    import diffrax
    import jax

    from jaxrail._version import __version__
    from jaxrail.physics.gouging import ONSET_UNITS
    from jaxrail.scenario.config import SCHEMA

    data = {}
    for name, values in inputs.items():
        section, key = name.split(".")
        varied = any(d.name == name for d in spec.distributions)
        data[input_variable(name)] = (
            "launch",
            values,
            {"units": SCHEMA[section][key][0], "key": name, "varied": int(varied)},
        )
    extra_units = {f"gouge_{k}": u for k, u in ONSET_UNITS.items()}
    for name, values in outputs.items():
        unit, long_name = OUTPUT_ATTRS.get(name, (extra_units.get(name, ""), name.replace("_", " ")))
        dims = ("launch",) + tuple(f"{name}_dim{i}" for i in range(1, values.ndim))
        attrs = {"units": unit, "long_name": long_name}
        if name == "result":
            values = values.astype(np.int8)
            attrs.update(flag_values=np.array([c.value for c in ResultCode], dtype=np.int8))
            attrs.update(flag_meanings=" ".join(c.label for c in ResultCode))
        elif name == "lean_side":
            values = lean_side_values(values)
            attrs.update(flag_values=np.array([-1, 0, 1], dtype=np.int8), flag_meanings="left none right")
        elif name.endswith("_side"):
            values = values.astype(np.int8)
            attrs.update(flag_values=np.array([-1, 0, 1], dtype=np.int8), flag_meanings="left none right")
        elif values.dtype == np.bool_:
            values = values.astype(np.int8)
        data[name] = (dims, values, attrs)
    ds = xr.Dataset(data, coords={"launch": ("launch", np.arange(n, dtype=np.int64))})
    ds["lean_side"].encoding.update(LEAN_SIDE_ENCODING)
    s = spec.solver
    ds.attrs.update(
        title=f"jaxrail Monte Carlo ensemble {spec.scenario.name}",
        scenario=spec.scenario.name,
        n=n,
        seed=spec.seed,
        gouging_thresholds_json=json.dumps(spec.resolved_thresholds()),
        solver=s["method"],
        rtol=float(s["rtol"]),
        atol=float(s["atol"]),
        t_max=float(s["t_max"]),
        max_steps=int(s["max_steps"]),
        distributions_json=json.dumps([d.to_dict() for d in spec.distributions]),
        config_json=json.dumps(spec.scenario.config),
        config_hash=spec_hash,
        format_version=FORMAT_VERSION,
        jaxrail_version=__version__,
        jax_version=jax.__version__,
        diffrax_version=diffrax.__version__,
        lean_side_names=json.dumps({str(k): v for k, v in LEAN_NAMES.items()}),
    )
    return ds


def input_variable(name: str) -> str:
    """The dataset variable of input `section.key`: `in_section_key`."""
    return "in_" + name.replace(".", "_")
