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

# Every per-launch output: name -> (unit, long name). A unit of "1" is a count
# or a code (CF's dimensionless unit); the flags below say what the codes mean.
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
    "num_accepted": ("1", "accepted solver steps"),
    "num_rejected": ("1", "rejected solver steps"),
    "result": ("1", "result code of the launch"),
    "gouge_onset": ("1", "whether gouging onset happened (M11)"),
    "gouge_time": ("s", "time of the gouging onset (M11)"),
    "gouge_position": ("m", "axial position of the mass centre at the gouging onset (M11)"),
    "gouge_side": ("1", "rail of the gouging onset (M11)"),
    "gouge_impact_pressure": ("Pa", "oblique-impact pressure Z v_n at the gouging onset (M11)"),
    "gouge_contact_pressure": ("Pa", "nominal front contact pressure N / A_f at the gouging onset (M11)"),
    "gouge_closing_speed": ("m/s", "closing speed v_n of the contact at the gouging onset (M11)"),
    "gouge_max_impact_pressure": ("Pa", "largest one-sided impact pressure at v_y >= v_g (M11)"),
    "gouge_max_contact_pressure": ("Pa", "largest one-sided front contact pressure at v_y >= v_g (M11)"),
    "gouge_y_at_v_g": ("m", "axial position where v_y first reached v_g (M11)"),
}

# CF flags of every coded variable: name -> (flag_values, flag_meanings)
FLAGS = {
    "result": (np.array([c.value for c in ResultCode], dtype=np.int8), " ".join(c.label for c in ResultCode)),
    "lean_side": (np.array([-1, 0, 1], dtype=np.int8), "left none right"),
    "gouge_side": (np.array([-1, 0, 1], dtype=np.int8), "left none right"),  # none: no onset
    "gouge_onset": (np.array([0, 1], dtype=np.int8), "no_onset onset"),
}
CONVENTIONS = "CF-1.10"


def cf_problems(ds: xr.Dataset) -> list[str]:
    """What a jaxrail results file lacks of its metadata: a `Conventions`
    attribute, `units` on every variable and coordinate, CF `flag_values`
    and `flag_meanings` (one meaning per value, every value stored among
    them) on every coded variable (int8). Empty when all is there."""
    problems = [] if str(ds.attrs.get("Conventions", "")).startswith("CF-") else ["no Conventions attribute"]
    for name, var in {**ds.data_vars, **ds.coords}.items():
        if not var.attrs.get("units"):
            problems.append(f"{name} has no units")
    for name, var in ds.data_vars.items():
        if name not in FLAGS and not (var.dtype == np.int8 or (name == "lean_side")):
            continue
        values, meanings = var.attrs.get("flag_values"), str(var.attrs.get("flag_meanings", ""))
        if values is None or len(values) != len(meanings.split()):
            problems.append(f"{name} has no flag_values/flag_meanings pair")
            continue
        stored = var.values[np.isfinite(var.values)] if var.dtype.kind == "f" else var.values
        if not set(np.unique(stored).tolist()) <= set(np.asarray(values).tolist()):
            problems.append(f"{name} holds values outside its flag_values")
    return problems


def flag_attrs(name: str) -> dict:
    """The CF flag attributes of a coded variable (empty for the others)."""
    if name not in FLAGS:
        return {}
    values, meanings = FLAGS[name]
    return {"flag_values": values, "flag_meanings": meanings}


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
        unit = SCHEMA[section][key][0]
        data[input_variable(name)] = (
            "launch",
            values,
            {
                "units": "1" if unit == "-" else unit,
                "long_name": f"input {name} of the launch ({'drawn' if varied else 'the scenario value'})",
                "key": name,
                "varied": int(varied),
            },
        )
    extra_units = {f"gouge_{k}": u for k, u in ONSET_UNITS.items()}
    for name, values in outputs.items():
        unit, long_name = OUTPUT_ATTRS.get(name, (extra_units.get(name, ""), name.replace("_", " ")))
        dims = ("launch",) + tuple(f"{name}_dim{i}" for i in range(1, values.ndim))
        attrs = {"units": unit, "long_name": long_name, **flag_attrs(name)}
        if name == "lean_side":
            values = lean_side_values(values)
        elif name in FLAGS or values.dtype == np.bool_:
            values = values.astype(np.int8)
        data[name] = (dims, values, attrs)
    launch = (
        "launch",
        np.arange(n, dtype=np.int64),
        {"units": "1", "long_name": "launch index j (inputs from seed, j)"},
    )
    ds = xr.Dataset(data, coords={"launch": launch})
    ds["lean_side"].encoding.update(LEAN_SIDE_ENCODING)
    s = spec.solver
    ds.attrs.update(
        Conventions=CONVENTIONS,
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
