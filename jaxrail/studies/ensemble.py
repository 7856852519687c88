"""Monte Carlo ensembles of launches: seeded, chunked, resumable, scaled out.

`run_ensemble(scenario, n, seed, vary, ...)` draws every launch's inputs from
declared distributions (`jaxrail.studies.sampling`), runs them through the ensemble
engine (`jaxrail.solve.engine.run_batch`) in chunks with a progress bar, and writes
one netCDF file (dimension `launch`): per-launch inputs, the engine's outputs
and result codes; the resolved configuration, distributions, seed, solver
settings and versions as attributes.

Determinism. Launch j's inputs depend only on (seed, j) (`jaxrail.studies.sampling`),
and the engine computes each launch's numbers from its own inputs alone,
bit-identically whatever its lane count or neighbours (`jaxrail.solve.engine`). Every
engine call of a run has the same shape (a short call is padded with idle
launches: uncharged capacitors, which the solver crosses in a few steps), so
nothing is recompiled. So every per-launch number is bit-identical whatever
the chunk size, lanes, number of local devices, a resume or a dask cluster
(tests/studies/test_ensemble.py checks each).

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
dealt round-robin. On CPU, `jaxrail.use_cpu_cores()` before any JAX
computation makes one device of each usable core (the command line does it).
Beyond one machine: chunks
submitted to a `dask.distributed` client and gathered into the same file
(docs/monte_carlo.md: Slurm).
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import xarray as xr

from jaxrail.errors import Interrupted, OutputError, ResumeError
from jaxrail.io.files import check_output, clean_stale_temporaries, exclusive_lock, write_text
from jaxrail.io.resources import available_memory, require_memory
from jaxrail.physics.gouging import Thresholds
from jaxrail.scenario.config import Scenario
from jaxrail.solve.engine import DEFAULT_LANES
from jaxrail.studies.checkpoint import (
    _missing_ranges,
    _write_chunk,
    checkpoint_dir,
    read_checkpoint,
    remove_stale_temporaries,
)
from jaxrail.studies.dataset import ensemble_dataset, load_ensemble
from jaxrail.studies.sampling import START_KEYS, apply_inputs, validate_inputs
from jaxrail.studies.spec import EnsembleSpec, make_spec

# launches per checkpoint and per engine call (shared by the devices): a call
# ends on a tail of few busy lanes, which costs less the longer the call
# (No.04 on 2 cores: calls of 1000 launches 532/s, of 4096 693/s,
# docs/performance.md); a killed run loses at most one chunk (~6 s there)
DEFAULT_CHUNK = 4096


@dataclasses.dataclass
class Ensemble:
    """The result of `run_ensemble`: the dataset (as written), how many
    launches this call computed (the rest came from a checkpoint), its wall
    time [s] and the file written (or None)."""

    dataset: xr.Dataset
    computed: int
    wall_time: float
    path: Path | None


def _engine_options(spec: EnsembleSpec) -> dict:
    """Keyword arguments of `engine.run_batch` for this ensemble (`devices`
    is set per call by `run_inputs`)."""
    from jaxrail.scenario.config import SOLVERS

    s = spec.solver
    opts = dict(
        solver=SOLVERS[s["method"]](),
        rtol=float(s["rtol"]),
        atol=float(s["atol"]),
        t_max=float(s["t_max"]),
        max_steps=int(s["max_steps"]),
    )
    opts["lanes"] = spec.lanes
    if spec.thresholds:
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
                f"devices: {devices} asked, {len(available)} available (on CPU one per core that this process "
                "may use; jaxrail.use_cpu_cores() makes them)"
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
    from jaxrail.solve.engine import run_batch

    devices = _local_devices(devices)
    indices = np.asarray(indices, dtype=np.int64)
    size = per_device_batch(chunk or len(indices), len(devices), spec.lanes)
    opts = _engine_options(spec)
    params, start = spec.scenario.params, spec.scenario.start

    # the engine shares each call between the devices (contiguous blocks
    # of `size`): deal the real launches round-robin so that every device
    # gets its share and the idle padding is spread too
    d = len(devices)
    opts["devices"] = d
    width = size * d
    results = []
    for g in range(0, len(indices), width):
        part = indices[g : g + width]
        slots = (np.arange(len(part)) % d) * size + np.arange(len(part)) // d
        order = np.full(width, -1)
        order[slots] = np.arange(len(part))
        real = order >= 0
        placed = np.where(real, part[np.maximum(order, 0)], part[-1])
        batch = _idle(*apply_inputs(params, start, inputs_of(placed)), ~real)
        out = flatten_outputs(run_batch(*batch, **opts))
        results.append({k: v[slots] for k, v in out.items()})
        if progress is not None:
            progress.update(len(part))
    return {k: np.concatenate([r[k] for r in results]) for k in results[0]}


def _chunk_task(spec: EnsembleSpec, start: int, stop: int, chunk: int) -> tuple[int, int, dict]:
    """One chunk on a dask worker (all its local devices)."""
    return start, stop, run_launches(spec, np.arange(start, stop), chunk=chunk)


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
    overwrite: bool = False,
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
    device; at most n); lanes: the engine's lane count (None: its default;
    at most a call's launches per device); thresholds: gouging thresholds,
    e.g. {"p_impact": 2e8} [SI];
    out: netCDF file (checkpoints in `<out>.partial/`, the lock
    `<out>.lock` held while the run writes them); resume: continue a killed
    run from its checkpoint (or return its finished file); overwrite:
    replace an existing `out` and discard a checkpoint (else both are
    refused); devices: local JAX devices (None: all, an int: the first that
    many); client: a dask.distributed Client to run the chunks on;
    progress: tqdm bar on stderr.

    Before anything runs: the destination is checked
    (`jaxrail.io.files.check_output`), the memory the run needs is
    estimated (`ensemble_memory`, refused beyond what is available), and
    every launch's inputs are drawn and validated. Raises ResumeError (a
    checkpoint that is not this run's), OutputError (a result that could
    not be written; the checkpoint is kept) or Interrupted (Ctrl-C; says
    what the checkpoint holds).
    """
    if isinstance(n, bool) or not (isinstance(n, (int, np.integer)) and n >= 1):
        raise ValueError(f"n must be a positive integer, got {n!r}")
    if isinstance(chunk, bool) or not (isinstance(chunk, (int, np.integer)) and chunk >= 1):
        raise ValueError(f"chunk must be a positive integer, got {chunk!r}")
    n, chunk = int(n), min(int(chunk), int(n))  # a chunk beyond n would only pad the call with idle launches
    if lanes is not None and (isinstance(lanes, bool) or not (isinstance(lanes, (int, np.integer)) and lanes >= 1)):
        raise ValueError(f"lanes must be a positive integer, got {lanes!r}")
    n_devices = 1 if client is not None else len(_local_devices(devices))
    share = -(-chunk // n_devices)  # a call's launches per device
    lanes = min(int(lanes or DEFAULT_LANES), share)  # more lanes than launches would only be idle
    spec = make_spec(scenario, seed, vary, default_starts=default_starts, lanes=lanes, thresholds=thresholds)
    if out is not None:
        check_output(out, "--out", force=overwrite, exist_ok=resume)
    ensemble_memory(n, chunk, len(spec.distributions) + len(START_KEYS))
    spec_hash = spec.config_hash()
    inputs = draw_inputs(spec, n)
    validate_inputs(scenario, {d.name: inputs[d.name] for d in spec.distributions})

    if out is None:
        return _run(spec, spec_hash, n, chunk, inputs, None, {}, devices, client, progress)
    out = Path(out)
    ckpt = checkpoint_dir(out)
    with exclusive_lock(out, "jaxrail ensemble"):
        clean_stale_temporaries(out)  # of a write a kill interrupted (safe under the lock)
        remove_stale_temporaries(ckpt)
        done: dict[tuple[int, int], dict] = {}
        if resume and ckpt.exists():
            done = read_checkpoint(ckpt, spec_hash, n)
        elif resume and out.exists():
            t0 = time.perf_counter()
            return Ensemble(_resume_finished(out, spec_hash, n), 0, time.perf_counter() - t0, out)
        elif ckpt.exists():
            if not overwrite:
                raise ResumeError(f"{ckpt} holds a partial run: pass --resume to continue it, or --force to discard it")
            shutil.rmtree(ckpt)
            _note(f"discarded the checkpoint {ckpt} (--force)")
        if not ckpt.exists():
            ckpt.mkdir(parents=True)
            manifest = {"config_hash": spec_hash, "fingerprint": spec.fingerprint()}
            write_text(ckpt / "manifest.json", json.dumps(manifest, indent=1))
        return _run(spec, spec_hash, n, chunk, inputs, out, done, devices, client, progress)


def _run(spec, spec_hash, n, chunk, inputs, out, done, devices, client, progress) -> Ensemble:
    """The launches `done` does not hold, checkpointed into `<out>.partial/`
    when out is given, then the dataset (written to out)."""
    from tqdm.auto import tqdm

    t0 = time.perf_counter()
    ckpt = checkpoint_dir(out) if out is not None else None
    todo = _missing_ranges(done, n, int(chunk))
    computed = sum(b - a for a, b in todo)
    bar = tqdm(
        total=n,
        initial=n - computed,
        desc=f"ensemble {spec.scenario.name}",
        unit="launch",
        file=sys.stderr,
        disable=not progress,
        dynamic_ncols=True,
    )

    def keep(start, stop, outputs):
        if ckpt is not None:
            try:
                _write_chunk(ckpt, start, stop, outputs, spec_hash)
            except OutputError as e:
                raise OutputError(f"{e}; {_kept(done, n, ckpt)}") from None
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
    except KeyboardInterrupt:
        raise Interrupted(_kept(done, n, ckpt)) from None
    finally:
        bar.close()

    ranges = sorted(done)
    outputs = {k: np.concatenate([done[r][k] for r in ranges]) for k in done[ranges[0]]}
    ds = ensemble_dataset(spec, n, inputs, outputs, spec_hash)
    if out is not None:
        from jaxrail.io.netcdf import write_netcdf_atomic

        try:
            write_netcdf_atomic(ds, out)  # fsyncs the file, renames it, fsyncs the folder ...
        except OutputError as e:
            raise OutputError(f"{e}; {_kept(done, n, ckpt)}") from None
        except KeyboardInterrupt:
            raise Interrupted(f"while writing {out}: {_kept(done, n, ckpt)}") from None
        shutil.rmtree(ckpt, ignore_errors=True)  # ... so the checkpoint goes only once the file is durable
    return Ensemble(ds, computed, time.perf_counter() - t0, Path(out) if out is not None else None)


def _kept(done: dict, n: int, ckpt: Path | None) -> str:
    """What a stopped run has kept, and how to go on."""
    if ckpt is None:
        return "nothing was saved (without --out an ensemble keeps no checkpoint)"
    k = sum(b - a for a, b in done)
    if k == 0:
        return f"no launch had finished; {ckpt}/ holds the run's manifest: rerun the same command with --resume"
    return (
        f"{len(done)} chunk(s), {k} of {n} launches, are kept in {ckpt}/: rerun the same command with --resume "
        "to continue"
    )


def _note(message: str) -> None:
    print(f"jaxrail: {message}", file=sys.stderr)


# Bytes an ensemble keeps per launch (its outputs, about 30 numbers, as
# chunks, concatenated and in the dataset; its inputs drawn and in the
# dataset) and uses per launch of one engine call (the batched parameters
# and start, the packed rows, the outputs and their copies: about 1 kB,
# taken 8 times over)
KEPT_BYTES_PER_OUTPUT = 3 * 8
KEPT_OUTPUTS = 32
ENGINE_BYTES_PER_LAUNCH = 8 * 1024
DRAW_BLOCK = 1 << 20  # launches whose inputs are drawn at once


def ensemble_memory(n: int, chunk: int, n_inputs: int, grid: bool = False) -> int:
    """The memory an ensemble of n launches in calls of `chunk` needs
    [bytes]; InputError (one line: how much, which option) if more than is
    available. The run holds every launch's inputs and outputs until the
    file is written (about 0.8 kB a launch), so --n is bounded by memory:
    a larger study is several ensembles (other --seed values). grid: the
    launches are a basin map's grid of starts (its message)."""
    per_launch = KEPT_OUTPUTS * KEPT_BYTES_PER_OUTPUT + 2 * 8 * n_inputs
    kept, call = n * per_launch, chunk * ENGINE_BYTES_PER_LAUNCH
    if kept < call:
        require_memory(kept + call, f"--chunk {chunk}: an engine call of {chunk} launches", "lower --chunk")
        return kept + call
    fit = max(1, (available_memory() - call) // per_launch)
    if grid:
        what, advice = f"a basin grid of {n} starts", f"use fewer grid points (about {fit:.3g} fit)"
    else:
        what = f"--n {n}: an ensemble keeps every launch's inputs and outputs until its file is written; it"
        advice = f"lower --n (about {fit:.3g} fit), or run the study as several ensembles of other --seed values"
    require_memory(kept + call, what, advice)
    return kept + call


def draw_inputs(spec: EnsembleSpec, n: int) -> dict[str, np.ndarray]:
    """Every launch's SI inputs (`spec.inputs`), drawn DRAW_BLOCK launches
    at a time so that the draw's intermediates stay small."""
    parts = [spec.inputs(np.arange(a, min(a + DRAW_BLOCK, n))) for a in range(0, n, DRAW_BLOCK)]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def _resume_finished(path: Path, spec_hash: str, n: int):
    """A finished results file of the same configuration and size, or a ResumeError."""
    try:
        ds = load_ensemble(path)
    except Exception as e:  # noqa: BLE001 - not netCDF, not readable: not this run's file
        raise ResumeError(
            f"{path}: exists but is not an ensemble file ({type(e).__name__}); refusing to resume over it "
            "(pass --force to replace it)"
        ) from None
    if ds.attrs.get("config_hash") != spec_hash or "launch" not in ds.sizes:
        raise ResumeError(f"{path} was made with a different configuration; refusing to resume")
    if ds.sizes["launch"] != n:
        raise ResumeError(f"{path} holds {ds.sizes['launch']} launches, not {n}; its checkpoint is gone")
    return ds
