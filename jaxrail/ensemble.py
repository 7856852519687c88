"""Monte Carlo ensembles of launches: seeded, chunked, resumable, scaled out.

`run_ensemble(scenario, n, seed, vary, ...)` draws every launch's inputs from
declared distributions (`jaxrail.sampling`), runs them through the ensemble
engine (`jaxrail.engine.run_batch`) in chunks with a progress bar, and writes
one netCDF file (dimension `launch`): per-launch inputs, the engine's outputs
and result codes; the resolved configuration, distributions, seed, solver
settings and versions as attributes.

Determinism. Launch j's inputs depend only on (seed, j) (`jaxrail.sampling`),
and the engine computes each launch's numbers from its own inputs alone,
bit-identically whatever its lane count or neighbours (`jaxrail.engine`). Every
engine call of a run has the same shape (a short call is padded with idle
launches: uncharged capacitors, which the solver crosses in a few steps), so
nothing is recompiled. So every per-launch number is bit-identical whatever
the chunk size, lanes, number of local devices, a resume or a dask cluster
(tests/test_ensemble.py checks each).

Resilience. A launch that fails (max steps, no exit, non-finite state) keeps
its `result` code and the ensemble goes on. After each chunk its outputs are
written atomically (temporary file, fsync, os.replace) into `<out>.partial/`;
a run killed at any moment resumes (`resume=True`) from the completed chunks,
losing and repeating nothing, and refuses to if the configuration hash
(resolved config, distributions, seed, solver settings, gouging thresholds,
and the source of the modules that compute a launch) differs. The results
file is written atomically, the checkpoint removed only after it, and it
holds nothing about how the run went (chunks, lanes, devices, times), so a
resumed run writes the same bytes as an uninterrupted one.

Scale-out. Local devices: each call is shared by `jax.local_devices()` (the
engine's `devices`: a `jax.sharding.Mesh` under `shard_map`), the launches
dealt round-robin; with an engine without devices, one thread per device with
its inputs committed to it (`jax.sharding.SingleDeviceSharding`). On CPU,
`JAX_NUM_CPU_DEVICES=N` (or XLA_FLAGS=--xla_force_host_platform_device_count=N)
before Python starts makes N devices of the cores. Beyond one machine: chunks
submitted to a `dask.distributed` client and gathered into the same file
(docs/monte_carlo.md: Slurm).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import re
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import xarray as xr

from jaxrail.config import Scenario
from jaxrail.sampling import START_KEYS, Distribution, apply_inputs, check_seed, sample_inputs, validate_inputs
from jaxrail.simulate import LEAN_NAMES, ResultCode

# launches per checkpoint and per engine call (shared by the devices): a call
# ends on a tail of few busy lanes, which costs less the longer the call
# (No.04 on 2 cores: calls of 1000 launches 532/s, of 4096 693/s,
# docs/performance.md); a killed run loses at most one chunk (~6 s there)
DEFAULT_CHUNK = 4096
FORMAT_VERSION = 1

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


# Modules whose source decides the per-launch numbers (hashed into the
# configuration hash, so a checkpoint is not resumed by changed code).
NUMERICS_MODULES = (
    "circuit", "contact", "dynamics", "engine", "fastmath", "friction", "gouging", "kernels",
    "params", "propulsion", "rails", "sampling", "simulate", "state", "wear",
)  # fmt: skip


@functools.lru_cache(maxsize=1)
def code_digest() -> str:
    """sha256 of the source of `NUMERICS_MODULES` (those that exist)."""
    import importlib
    import inspect

    h = hashlib.sha256()
    for name in NUMERICS_MODULES:
        try:
            module = importlib.import_module(f"jaxrail.{name}")
        except ImportError:
            continue
        h.update(name.encode())
        h.update(Path(inspect.getsourcefile(module)).read_bytes())
    return h.hexdigest()


def default_lanes() -> int:
    """The engine's default lane count (1 for an engine without lanes)."""
    from jaxrail import engine

    return int(getattr(engine, "DEFAULT_LANES", 1))


class ResumeError(ValueError):
    """A checkpoint that cannot be resumed (or would be overwritten)."""


@dataclasses.dataclass(frozen=True)
class EnsembleSpec:
    """What determines every per-launch number of an ensemble (n aside).

    scenario: the resolved scenario (its [solver] section gives rtol, atol,
    t_max, max_steps, method); seed: root of the launch keys;
    distributions: the varied inputs (`sampling.resolve_distributions`);
    lanes: the engine's lane count (None: its default; speed only, so not
    hashed); thresholds: gouging
    criterion thresholds (`jaxrail.gouging.Thresholds` keywords, SI), empty
    for the defaults."""

    scenario: Scenario
    seed: int
    distributions: tuple[Distribution, ...]
    lanes: int | None = None
    thresholds: tuple[tuple[str, float], ...] = ()

    def __post_init__(self):
        check_seed(self.seed)
        if self.lanes is None:
            object.__setattr__(self, "lanes", default_lanes())
        if not (isinstance(self.lanes, (int, np.integer)) and self.lanes >= 1):
            raise ValueError(f"lanes must be a positive integer, got {self.lanes!r}")
        object.__setattr__(self, "lanes", int(self.lanes))
        object.__setattr__(self, "thresholds", tuple(sorted((k, float(v)) for k, v in dict(self.thresholds).items())))

    @property
    def solver(self) -> dict:
        """The scenario's [solver] section without the output-only n_save."""
        return {k: v for k, v in self.scenario.config["solver"].items() if k != "n_save"}

    def fingerprint(self) -> dict:
        """Plain data hashed by `config_hash` (the number of launches aside:
        launch j does not depend on how many follow it)."""
        from jaxrail import __version__

        cfg = {s: t for s, t in self.scenario.config.items() if s != "solver"}
        return {
            "format": FORMAT_VERSION,
            "jaxrail_version": __version__,
            "config": cfg,
            "solver": self.solver,
            "distributions": [d.to_dict() for d in self.distributions],
            "seed": self.seed,
            "code": code_digest(),
            "thresholds": self.resolved_thresholds(),
        }

    def resolved_thresholds(self) -> dict | None:
        """Every gouging threshold in force (the given ones over the
        defaults of `jaxrail.gouging.Thresholds`; v_g None means each
        launch's v_cr), or None for an engine without the monitor."""
        try:
            from jaxrail.gouging import Thresholds
        except ImportError:
            return None
        t = Thresholds(**dict(self.thresholds))
        out = {}
        for f in dataclasses.fields(t):
            value = getattr(t, f.name)
            out[f.name] = None if value is None else float(np.asarray(value))
        return out

    def config_hash(self) -> str:
        text = json.dumps(self.fingerprint(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()

    def inputs(self, indices) -> dict[str, np.ndarray]:
        """SI inputs of the launches `indices`: every start key (drawn or the
        scenario's) and every varied parameter, {section.key: (len,)}."""
        indices = np.asarray(indices)
        drawn = sample_inputs(self.distributions, self.seed, indices)
        start = self.scenario.config["start"]
        out = {f"start.{k}": np.full(indices.shape, float(start[k])) for k in START_KEYS}
        out.update(drawn)
        return out


@dataclasses.dataclass
class Ensemble:
    """The result of `run_ensemble`: the dataset (as written), how many
    launches this call computed (the rest came from a checkpoint), its wall
    time [s] and the file written (or None)."""

    dataset: xr.Dataset
    computed: int
    wall_time: float
    path: Path | None


# ---------------------------------------------------------------- computing


def _engine_options(spec: EnsembleSpec) -> dict:
    """Keyword arguments of `engine.run_batch` for this ensemble (only those
    the engine takes: `lanes`, `thresholds` and `devices` exist in the lane
    engine)."""
    import inspect

    from jaxrail.config import SOLVERS
    from jaxrail.engine import run_batch

    s = spec.solver
    opts = dict(
        solver=SOLVERS[s["method"]](),
        rtol=float(s["rtol"]),
        atol=float(s["atol"]),
        t_max=float(s["t_max"]),
        max_steps=int(s["max_steps"]),
    )
    accepted = inspect.signature(run_batch).parameters
    if "lanes" in accepted:
        opts["lanes"] = spec.lanes
    if "devices" in accepted:
        opts["devices"] = 1  # set per call by run_inputs
    if spec.thresholds:
        if "thresholds" not in accepted:
            raise ValueError("this engine has no gouging thresholds")
        from jaxrail.gouging import Thresholds

        opts["thresholds"] = Thresholds(**dict(spec.thresholds))
    return opts


def _local_devices(devices) -> tuple:
    import jax

    if devices is None:
        return tuple(jax.local_devices())
    if isinstance(devices, (int, np.integer)):
        available = jax.local_devices()
        if not 1 <= devices <= len(available):
            raise ValueError(
                f"devices: {devices} asked, {len(available)} available (on CPU, set JAX_NUM_CPU_DEVICES={devices} "
                f"or XLA_FLAGS=--xla_force_host_platform_device_count={devices} before starting)"
            )
        return tuple(available[: int(devices)])
    return tuple(devices)


def per_device_batch(chunk: int, n_devices: int, lanes: int) -> int:
    """Launches per engine call and device: a chunk's share, rounded up to a
    multiple of the engine's lanes (so every call has the same shape and the
    engine always runs `lanes` lanes)."""
    share = -(-int(chunk) // int(n_devices))
    return -(-share // lanes) * lanes


def flatten_outputs(out, prefix: str = "") -> dict[str, np.ndarray]:
    """The engine's batched output as {name: numpy array (n, ...)}: a
    Summary's fields as they are, the gouging onset's as `gouge_<field>`,
    other nested modules as `<name>_<field>`."""
    if dataclasses.is_dataclass(out):
        items = {f.name: getattr(out, f.name) for f in dataclasses.fields(out)}
    elif isinstance(out, dict):
        items = dict(out)
    else:
        return {prefix.rstrip("_"): np.asarray(out)}
    flat: dict[str, np.ndarray] = {}
    for name, value in items.items():
        if value is None:
            continue
        if dataclasses.is_dataclass(value) or isinstance(value, dict):
            sub = {"summary": "", "gouging": "gouge_"}.get(name, f"{name}_") if not prefix else f"{prefix}{name}_"
            flat.update(flatten_outputs(value, sub))
        else:
            flat[f"{prefix}{name}"] = np.asarray(value)
    return flat


def _idle(params, starts, pad):
    """Padding lanes: capacitors uncharged and a centred start, so nothing
    moves and the solver strides to t_max in a few steps (results dropped)."""
    import equinox as eqx
    import jax.numpy as jnp

    mask = jnp.asarray(pad)
    params = eqx.tree_at(lambda p: p.circuit.U0, params, jnp.where(mask[:, None], 0.0, params.circuit.U0))
    zero = lambda x: jnp.where(mask, 0.0, x)  # noqa: E731
    starts = eqx.tree_at(
        lambda s: (s.x0, s.theta0, s.v_x0, s.omega0), starts, tuple(zero(getattr(starts, k)) for k in START_KEYS)
    )
    return params, starts


def run_launches(spec: EnsembleSpec, indices, *, chunk: int | None = None, devices=None, progress=None) -> dict:
    """Per-launch outputs {name: array (len(indices), ...)} of the ensemble's
    launches `indices`. Each engine call gets exactly
    `per_device_batch(chunk, ...)` launches on one device (short calls padded
    with idle launches), one thread per local device. `chunk`: the
    ensemble's chunk size (default len(indices)); `progress`: a tqdm bar to
    advance, or None."""
    return run_inputs(spec, spec.inputs, indices, chunk=chunk, devices=devices, progress=progress)


def run_inputs(spec: EnsembleSpec, inputs_of, indices, *, chunk=None, devices=None, progress=None) -> dict:
    """As `run_launches` for any inputs: `inputs_of(indices)` gives the SI
    inputs {section.key: array} of those launches (a grid, say)."""
    from jaxrail.engine import run_batch

    devices = _local_devices(devices)
    indices = np.asarray(indices, dtype=np.int64)
    size = per_device_batch(chunk or len(indices), len(devices), spec.lanes)
    opts = _engine_options(spec)
    params, start = spec.scenario.params, spec.scenario.start

    def batch_of(part, width):
        padded = np.concatenate([part, np.full(width - len(part), part[-1])])
        batch = apply_inputs(params, start, inputs_of(padded))
        return _idle(*batch, np.arange(width) >= len(part))

    def done(out, count):
        if progress is not None:
            progress.update(count)
        return out

    results = []
    if "devices" in opts:
        # the engine shares each call between the devices (contiguous blocks
        # of `size`): deal the real launches round-robin so that every
        # device gets its share and the idle padding is spread too
        d = len(devices)
        opts["devices"] = d
        width = size * d
        for g in range(0, len(indices), width):
            part = indices[g : g + width]
            slots = (np.arange(len(part)) % d) * size + np.arange(len(part)) // d
            order = np.full(width, -1)
            order[slots] = np.arange(len(part))
            real = order >= 0
            placed = np.where(real, part[np.maximum(order, 0)], part[-1])
            batch = apply_inputs(params, start, inputs_of(placed))
            batch = _idle(*batch, ~real)
            out = flatten_outputs(run_batch(*batch, **opts))
            results.append(done({k: v[slots] for k, v in out.items()}, len(part)))
    else:
        # an engine without devices: one thread per device, inputs committed to it
        import jax
        from jax.sharding import SingleDeviceSharding

        def call(device, part):
            batch = jax.device_put(batch_of(part, size), SingleDeviceSharding(device))
            out = flatten_outputs(run_batch(*batch, **opts))
            return done({k: v[: len(part)] for k, v in out.items()}, len(part))

        parts = [indices[g : g + size] for g in range(0, len(indices), size)]
        if len(devices) == 1 or len(parts) == 1:
            results = [call(devices[0], part) for part in parts]
        else:
            from concurrent.futures import ThreadPoolExecutor

            with ThreadPoolExecutor(max_workers=len(devices), thread_name_prefix="jaxrail-device") as pool:
                results = list(pool.map(call, [devices[i % len(devices)] for i in range(len(parts))], parts))
    return {k: np.concatenate([r[k] for r in results]) for k in results[0]}


def _chunk_task(spec: EnsembleSpec, start: int, stop: int, chunk: int) -> tuple[int, int, dict]:
    """One chunk on a dask worker (all its local devices)."""
    return start, stop, run_launches(spec, np.arange(start, stop), chunk=chunk)


# -------------------------------------------------------------- checkpoints

_CHUNK_FILE = re.compile(r"^chunk-(\d{10})-(\d{10})\.npz$")


def checkpoint_dir(out: str | Path) -> Path:
    out = Path(out)
    return out.with_name(out.name + ".partial")


def _atomic_write_bytes(path: Path, write) -> None:
    """Write through a temporary file beside `path`, fsync, os.replace."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600 files
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _write_chunk(ckpt: Path, start: int, stop: int, outputs: dict) -> None:
    _atomic_write_bytes(ckpt / f"chunk-{start:010d}-{stop:010d}.npz", lambda f: np.savez(f, **outputs))


def _read_checkpoint(ckpt: Path, spec_hash: str, n: int) -> dict[tuple[int, int], dict]:
    manifest = ckpt / "manifest.json"
    try:
        info = json.loads(manifest.read_text())
    except (OSError, json.JSONDecodeError):
        raise ResumeError(f"{ckpt}: no readable manifest.json; delete the directory to start afresh") from None
    if info.get("config_hash") != spec_hash:
        raise ResumeError(
            f"{ckpt}: the checkpoint was made with a different configuration "
            f"(hash {str(info.get('config_hash'))[:12]} != {spec_hash[:12]}: config, distributions, seed, "
            "solver, gouging thresholds or the simulator's code differ); refusing to resume"
        )
    chunks = {}
    for path in sorted(ckpt.iterdir()):
        m = _CHUNK_FILE.match(path.name)
        if m is None:
            continue
        start, stop = int(m.group(1)), int(m.group(2))
        if start >= n:
            continue
        with np.load(path) as f:
            data = {k: f[k] for k in f.files}
        if stop > n:
            data, stop = {k: v[: n - start] for k, v in data.items()}, n
        chunks[start, stop] = data
    return chunks


def _missing_ranges(done, n: int, chunk: int) -> list[tuple[int, int]]:
    covered = np.zeros(n, dtype=bool)
    for a, b in done:
        covered[a:b] = True
    ranges = []
    j = 0
    while j < n:
        if covered[j]:
            j += 1
            continue
        stop = j
        while stop < n and not covered[stop] and stop - j < chunk:
            stop += 1
        ranges.append((j, stop))
        j = stop
    return ranges


# ------------------------------------------------------------------ running


def make_spec(scenario, seed, vary=(), *, default_starts=True, lanes=None, thresholds=None) -> EnsembleSpec:
    """The EnsembleSpec `run_ensemble` runs for these arguments."""
    from jaxrail.sampling import resolve_distributions

    distributions = resolve_distributions(vary, default_starts)
    return EnsembleSpec(scenario, int(seed), distributions, lanes, tuple((thresholds or {}).items()))


def run_ensemble(
    scenario: Scenario,
    n: int,
    seed: int = 0,
    vary=(),
    *,
    default_starts: bool = True,
    chunk: int = DEFAULT_CHUNK,
    lanes: int | None = None,
    thresholds: dict | None = None,
    out: str | Path | None = None,
    resume: bool = False,
    devices=None,
    client=None,
    progress: bool = True,
) -> Ensemble:
    """Run n launches of `scenario` with random inputs and return (and, given
    `out`, write) the per-launch dataset.

    vary: distributions `section.key=dist(...)` (strings or Distributions);
    by default the start is x0 ~ N(0, 0.1 mm), theta0 ~ N(0, 0.1 deg)
    (`default_starts=False` keeps the scenario's start unless varied);
    chunk: launches per checkpoint (each chunk is one engine call per
    device); lanes: the engine's lane count (None: its default);
    thresholds: gouging thresholds, e.g. {"p_impact": 2e8} [SI];
    out: netCDF file (checkpoints in `<out>.partial/`); resume: continue a
    killed run from its checkpoint; devices: local JAX devices (None: all, an
    int: the first that many); client: a dask.distributed Client to run the
    chunks on; progress: tqdm bar on stderr.
    """
    from tqdm.auto import tqdm

    if not (isinstance(n, (int, np.integer)) and n >= 1):
        raise ValueError(f"n must be a positive integer, got {n!r}")
    if not (isinstance(chunk, (int, np.integer)) and chunk >= 1):
        raise ValueError(f"chunk must be a positive integer, got {chunk!r}")
    n = int(n)
    spec = make_spec(scenario, seed, vary, default_starts=default_starts, lanes=lanes, thresholds=thresholds)
    spec_hash = spec.config_hash()
    inputs = spec.inputs(np.arange(n))
    validate_inputs(scenario, {d.name: inputs[d.name] for d in spec.distributions})

    t0 = time.perf_counter()
    done: dict[tuple[int, int], dict] = {}
    ckpt = checkpoint_dir(out) if out is not None else None
    if ckpt is not None:
        if resume and ckpt.exists():
            done = _read_checkpoint(ckpt, spec_hash, n)
        elif resume and Path(out).exists():
            finished = _resume_finished(Path(out), spec_hash, n)
            if finished is not None:
                return Ensemble(finished, 0, time.perf_counter() - t0, Path(out))
        elif ckpt.exists():
            raise ResumeError(f"{ckpt} holds a partial run: pass --resume to continue it, or delete it")
        ckpt.mkdir(parents=True, exist_ok=True)
        manifest = {"config_hash": spec_hash, "fingerprint": spec.fingerprint()}
        _atomic_write_bytes(ckpt / "manifest.json", lambda f: f.write(json.dumps(manifest, indent=1).encode()))

    todo = _missing_ranges(done, n, int(chunk))
    computed = sum(b - a for a, b in todo)
    bar = tqdm(
        total=n,
        initial=n - computed,
        desc=f"ensemble {scenario.name}",
        unit="launch",
        file=sys.stderr,
        disable=not progress,
        dynamic_ncols=True,
    )

    def keep(start, stop, outputs):
        if ckpt is not None:
            _write_chunk(ckpt, start, stop, outputs)
        done[start, stop] = outputs

    try:
        if client is None:
            for start, stop in todo:
                keep(
                    start, stop, run_launches(spec, np.arange(start, stop), chunk=chunk, devices=devices, progress=bar)
                )
        else:
            from distributed import as_completed

            futures = [client.submit(_chunk_task, spec, a, b, chunk, pure=False) for a, b in todo]
            for future in as_completed(futures):
                start, stop, outputs = future.result()
                keep(start, stop, outputs)
                bar.update(stop - start)
                future.release()
    finally:
        bar.close()

    ranges = sorted(done)
    outputs = {k: np.concatenate([done[r][k] for r in ranges]) for k in done[ranges[0]]}
    ds = ensemble_dataset(spec, n, inputs, outputs, spec_hash)
    if out is not None:
        from jaxrail.io import write_netcdf_atomic

        write_netcdf_atomic(ds, out)
        shutil.rmtree(ckpt, ignore_errors=True)
    return Ensemble(ds, computed, time.perf_counter() - t0, Path(out) if out is not None else None)


def _resume_finished(path: Path, spec_hash: str, n: int):
    """A finished results file of the same configuration and size, or a ResumeError."""
    ds = load_ensemble(path)
    if ds.attrs.get("config_hash") != spec_hash:
        raise ResumeError(f"{path} was made with a different configuration; refusing to resume")
    if ds.sizes["launch"] != n:
        raise ResumeError(f"{path} holds {ds.sizes['launch']} launches, not {n}; its checkpoint is gone")
    return ds


def load_ensemble(path: str | Path) -> xr.Dataset:
    """Read an ensemble file fully into memory (and close it)."""
    with xr.open_dataset(path, engine="netcdf4") as ds:
        return ds.load()


# ------------------------------------------------------------------ dataset


def ensemble_dataset(spec: EnsembleSpec, n: int, inputs: dict, outputs: dict, spec_hash: str) -> xr.Dataset:
    """The per-launch dataset: inputs `in_<section>_<key>` and outputs, on the
    `launch` dimension; CF flag attributes on the codes; configuration,
    distributions, seed, solver and versions as attributes. Holds nothing
    that depends on how the run went (chunks, wall time, machine), so a
    resumed run writes the same file as an uninterrupted one."""
    import diffrax
    import jax

    from jaxrail import __version__
    from jaxrail.config import SCHEMA

    data = {}
    for name, values in inputs.items():
        section, key = name.split(".")
        varied = any(d.name == name for d in spec.distributions)
        data[input_variable(name)] = (
            "launch",
            values,
            {"units": SCHEMA[section][key][0], "key": name, "varied": int(varied)},
        )
    extra_units = _engine_output_units()
    for name, values in outputs.items():
        unit, long_name = OUTPUT_ATTRS.get(name, (extra_units.get(name, ""), name.replace("_", " ")))
        dims = ("launch",) + tuple(f"{name}_dim{i}" for i in range(1, values.ndim))
        attrs = {"units": unit, "long_name": long_name}
        if name == "result":
            values = values.astype(np.int8)
            attrs.update(flag_values=np.array(sorted(ResultCode.NAMES), dtype=np.int8))
            attrs.update(flag_meanings=" ".join(ResultCode.NAMES[k] for k in sorted(ResultCode.NAMES)))
        elif name == "lean_side" or name.endswith("_side"):
            values = values.astype(np.int8)
            attrs.update(flag_values=np.array([-1, 0, 1], dtype=np.int8), flag_meanings="left none right")
        elif values.dtype == np.bool_:
            values = values.astype(np.int8)
        data[name] = (dims, values, attrs)
    ds = xr.Dataset(data, coords={"launch": ("launch", np.arange(n, dtype=np.int64))})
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


def _engine_output_units() -> dict:
    """Units the gouging monitor declares for its outputs, if it exists."""
    try:
        from jaxrail import gouging
    except ImportError:
        return {}
    units = getattr(gouging, "OUTPUT_UNITS", None) or getattr(gouging, "UNITS", None) or {}
    return {k: (v[0] if isinstance(v, tuple) else v) for k, v in units.items()}
