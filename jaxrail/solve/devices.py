"""The devices an ensemble is shared across: all the CPU cores by default.

JAX makes one CPU device of all the cores, and the ensemble engine
(`jaxrail.solve.engine.run_batch`) runs one device's share of a batch on one
core. `use_cpu_cores()` makes JAX's CPU backend one device per core this
process may use (its CPU affinity, not merely `os.cpu_count()`), so that the
engine shares each batch across all of them. The numbers of every launch are
bit-identical whatever the device count (tests/solve/test_engine.py).

It must run before JAX computes anything: `import jaxrail` computes nothing,
so call `jaxrail.use_cpu_cores()` right after it. The command line does this
for every command that runs an ensemble.
"""

from __future__ import annotations

import os
import re

import jax


def usable_cpus() -> int:
    """The number of CPUs this process may run on (its affinity mask)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _count_from_environment() -> int | None:
    """A CPU device count the user set for JAX before Python started."""
    if os.environ.get("JAX_NUM_CPU_DEVICES"):
        return int(os.environ["JAX_NUM_CPU_DEVICES"])
    m = re.search(r"--xla_force_host_platform_device_count=(\d+)", os.environ.get("XLA_FLAGS", ""))
    return int(m.group(1)) if m else None


def use_cpu_cores(n: int | None = None, *, strict: bool = True) -> int:
    """Make JAX's CPU backend `n` devices (default: one per usable CPU, or
    the count set by JAX_NUM_CPU_DEVICES or XLA_FLAGS' host device count if
    the user set one) and return the number of CPU devices.

    Call it before any JAX computation; afterwards it only checks: when JAX
    has already started with another number of CPU devices it raises
    RuntimeError saying what to do, or with `strict=False` returns the
    number JAX has (the command line run inside a process that already
    computed, such as a test or a notebook).
    """
    want = n if n is not None else _count_from_environment() or usable_cpus()
    if not (isinstance(want, int) and want >= 1):
        raise ValueError(f"the number of CPU devices must be a positive integer, got {want!r}")
    try:
        jax.config.update("jax_num_cpu_devices", want)
    except RuntimeError:  # the backends are up: only the count they have
        have = len(jax.devices("cpu"))
        if have != want and strict:
            raise RuntimeError(
                f"JAX has already started with {have} CPU device(s), not {want}: call jaxrail.use_cpu_cores() "
                f"right after `import jaxrail`, before any JAX computation, or start Python with "
                f"JAX_NUM_CPU_DEVICES={want}"
            ) from None
        return have
    return want
