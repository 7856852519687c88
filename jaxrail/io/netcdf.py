"""Trajectories of single launches as netCDF (xarray), written atomically."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import xarray as xr

from jaxrail.errors import excerpt
from jaxrail.io.files import atomic_path, output_failed
from jaxrail.solve.results import Solution

_VARIABLES = {
    # name: (State field, unit, long name)
    "u": ("u", "V", "capacitor voltage of each module"),
    "i_module": ("i", "A", "inductor current of each module"),
    "x": ("x", "m", "lateral position of the mass centre (+ toward the right rail)"),
    "v_x": ("v_x", "m/s", "lateral speed"),
    "y": ("y", "m", "axial position of the mass centre"),
    "v_y": ("v_y", "m/s", "axial speed"),
    "theta": ("theta", "rad", "rotation in the rail plane (counter-clockwise)"),
    "omega": ("omega", "rad/s", "angular speed"),
    "W_1": ("W_1", "m", "front wear depth, right contact"),
    "W_2": ("W_2", "m", "front wear depth, left contact"),
}


def trajectory_dataset(solution: Solution, config: dict, name: str = "") -> xr.Dataset:
    """One launch as an xarray Dataset: units as attributes, the resolved
    configuration (JSON) and the summary in the file's attributes."""
    from jaxrail._version import __version__

    states = solution.states
    data = {}
    for var, (field, unit, long_name) in _VARIABLES.items():
        values = np.asarray(getattr(states, field))
        dims = ("time", "module") if values.ndim == 2 else ("time",)
        data[var] = (dims, values, {"units": unit, "long_name": long_name})
    data["current"] = ("time", np.asarray(states.current), {"units": "A", "long_name": "launcher current"})
    ds = xr.Dataset(data, coords={"time": ("time", np.asarray(solution.ts), {"units": "s", "long_name": "time"})})
    summary = solution.summary.to_dict()  # None for what the launch did not reach
    ds.attrs.update(
        Conventions="CF-1.10",
        title=f"jaxrail launch {name}".strip(),
        jaxrail_version=__version__,
        config_json=json.dumps(config),
        summary_json=json.dumps(summary),
        **{f"summary_{k}": math.nan if v is None else v for k, v in summary.items()},
    )
    return ds


def write_netcdf_atomic(ds: xr.Dataset, path: str | Path) -> Path:
    """Write `ds` to netCDF at `path` atomically (`jaxrail.io.files`); a
    write that fails (a full disk: the netCDF library's "HDF error") raises
    OutputError naming `path`, and `path` is left as it was."""
    with atomic_path(path) as tmp:
        try:
            ds.to_netcdf(tmp, engine="netcdf4")
        except RuntimeError as e:  # netCDF4 reports a failed write (ENOSPC, EFBIG) as "NetCDF: HDF error"
            raise output_failed(Path(path), excerpt(str(e), 120)[1:-1]) from None
    return Path(path)
