"""The basin map of the leaning side (docs/model.md M11): a grid of starts
(x0, theta0) through the ensemble engine, and its figure."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import xarray as xr


def basin_map(
    scenario,
    x0_values,
    theta0_values,
    *,
    lanes: int | None = None,
    chunk: int | None = None,
    devices=None,
    progress: bool = True,
) -> xr.Dataset:
    """Leaning side (M11) of every start on the grid x0_values [m] x
    theta0_values [rad] (the scenario's v_x0, omega0), through the ensemble
    engine. Returns a Dataset on (theta0, x0): lean_side (+1 right, -1 left,
    0 none), lean_mean [m], wear_difference W_1 - W_2 [m], result, and the
    gouging onset and its side when the engine reports them."""
    from tqdm.auto import tqdm

    from jaxrail.solve.engine import DEFAULT_LANES
    from jaxrail.studies.ensemble import DEFAULT_CHUNK, _local_devices, ensemble_memory, run_inputs
    from jaxrail.studies.sampling import validate_inputs
    from jaxrail.studies.spec import EnsembleSpec

    x0_values = np.asarray(x0_values, dtype=float)
    theta0_values = np.asarray(theta0_values, dtype=float)
    n = x0_values.size * theta0_values.size
    if n == 0:
        raise ValueError("basin: the grid has no start")
    # a grid in calls of DEFAULT_CHUNK (its numbers do not depend on the
    # calls), its memory bounded, every start held to the scenario's bounds
    chunk = min(int(chunk or DEFAULT_CHUNK), n)
    ensemble_memory(n, chunk, 4, grid=True)
    T, X = np.meshgrid(theta0_values, x0_values, indexing="ij")
    validate_inputs(scenario, {"start.x0": X.ravel(), "start.theta0": T.ravel()}, what="basin grid")
    lanes = min(int(lanes or DEFAULT_LANES), -(-chunk // len(_local_devices(devices))))
    spec = EnsembleSpec(scenario, 0, (), lanes)
    start = scenario.config["start"]
    grid = {
        "start.x0": X.ravel(),
        "start.theta0": T.ravel(),
        "start.v_x0": np.full(n, float(start["v_x0"])),
        "start.omega0": np.full(n, float(start["omega0"])),
    }

    def inputs_of(idx):
        return {k: v[idx] for k, v in grid.items()}

    import sys

    with tqdm(total=n, desc=f"basin {scenario.name}", unit="launch", file=sys.stderr, disable=not progress) as bar:
        out = run_inputs(spec, inputs_of, np.arange(n), chunk=chunk, devices=devices, progress=bar)
    shape = X.shape

    def grid_of(name):
        return out[name].reshape(shape)

    from jaxrail.studies.dataset import CONVENTIONS, LEAN_SIDE_ENCODING, OUTPUT_ATTRS, flag_attrs, lean_side_values

    def variable(name, values, unit=None, long_name=None):
        u, ln = OUTPUT_ATTRS.get(name, (unit, long_name))
        return (("theta0", "x0"), values, {"units": unit or u, "long_name": long_name or ln, **flag_attrs(name)})

    data = {
        "lean_side": variable("lean_side", lean_side_values(grid_of("lean_side"))),
        "lean_mean": variable("lean_mean", grid_of("lean_mean")),
        "wear_difference": variable(
            "wear_difference", grid_of("wear_right") - grid_of("wear_left"), "m", "front wear W_1 - W_2 at exit"
        ),
        "muzzle_velocity": variable("muzzle_velocity", grid_of("muzzle_velocity")),
        "result": variable("result", grid_of("result").astype(np.int8)),
    }
    if "gouge_onset" in out:
        data["gouge_onset"] = variable("gouge_onset", grid_of("gouge_onset").astype(np.int8))
        data["gouge_side"] = variable("gouge_side", grid_of("gouge_side").astype(np.int8))
    import json

    from jaxrail._version import __version__

    ds = xr.Dataset(
        data,
        coords={
            "x0": ("x0", x0_values, {"units": "m", "long_name": "lateral start offset x0"}),
            "theta0": ("theta0", theta0_values, {"units": "rad", "long_name": "start rotation theta0"}),
        },
        attrs={
            "Conventions": CONVENTIONS,
            "title": f"jaxrail basin map of the leaning side, {scenario.name}",
            "scenario": scenario.name,
            "config_json": json.dumps(scenario.config),
            "lanes": spec.lanes,
            "jaxrail_version": __version__,
        },
    )
    ds["lean_side"].encoding.update(LEAN_SIDE_ENCODING)
    return ds


def plot_basin(ds: xr.Dataset, path: str | Path, title: str | None = None) -> Path:
    """The basin map as a PNG: leaning side over (x0 [mm], theta0 [deg])."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap

    from jaxrail.io.figures import save_figure

    x = ds["x0"].values * 1e3
    t = np.degrees(ds["theta0"].values)
    side = ds["lean_side"].values.astype(float)
    side[ds["result"].values != 0] = np.nan
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2), constrained_layout=True)
    cmap = ListedColormap(["#3b6fb6", "#d0d0d0", "#c8423b"])
    ax = axes[0]
    ax.pcolormesh(x, t, side, cmap=cmap, vmin=-1.5, vmax=1.5, shading="nearest")
    ax.set_xlabel("x0 [mm]")
    ax.set_ylabel("theta0 [deg]")
    ax.set_title("leaning side: red right, blue left, grey none")
    ax = axes[1]
    lean = ds["lean_mean"].values * 1e6
    finite = np.abs(lean[np.isfinite(lean)])
    lim = float(finite.max()) if finite.size and finite.max() > 0 else 1.0
    m = ax.pcolormesh(x, t, lean, cmap="RdBu_r", vmin=-lim, vmax=lim, shading="nearest")
    fig.colorbar(m, ax=ax, label="mean front position, last 20% of the barrel [um]")
    ax.set_xlabel("x0 [mm]")
    ax.set_title("lean (M11)")
    fig.suptitle(title or ds.attrs.get("title", "basin map"))
    return save_figure(fig, path, dpi=100)
