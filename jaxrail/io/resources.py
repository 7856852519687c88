"""Memory a job may plan for, and the one-line refusal of a job that would
need more: estimated before anything is allocated, so that a size asked
for by mistake (`--n 1e12`, `solver.n_save=1e9`, `synth --dt 1e-12`) ends
at once with how much it would need and which option to change, instead
of a MemoryError, an XLA RESOURCE_EXHAUSTED or the machine swapping.

`available_memory()` is what the machine (and the process's cgroup) has
free now; `require_memory(nbytes, what, advice)` raises InputError when
`nbytes` exceeds it.
"""

from __future__ import annotations

import os
from pathlib import Path

from jaxrail._files import size_text
from jaxrail.errors import InputError


def _meminfo_available() -> int | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def _cgroup_available() -> int | None:
    """What the process's memory cgroup (v2, else v1) still allows."""
    pairs = (
        ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
        ("/sys/fs/cgroup/memory/memory.limit_in_bytes", "/sys/fs/cgroup/memory/memory.usage_in_bytes"),
    )
    for limit_file, usage_file in pairs:
        try:
            limit = Path(limit_file).read_text().strip()
            usage = int(Path(usage_file).read_text().strip())
        except (OSError, ValueError):
            continue
        if limit == "max" or not limit.isdigit() or int(limit) >= 1 << 60:
            return None
        return max(int(limit) - usage, 0)
    return None


def available_memory() -> int:
    """Bytes of memory this process may still use: MemAvailable, or less
    where a cgroup limits the process; the physical memory elsewhere."""
    known = [m for m in (_meminfo_available(), _cgroup_available()) if m is not None]
    if known:
        return min(known)
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return 1 << 34  # 16 GiB when nothing says


def require_memory(nbytes: float, what: str, advice: str) -> None:
    """InputError, one line: `what` would need about `nbytes`, more than the
    memory available; `advice` says which option to change."""
    avail = available_memory()
    if nbytes > avail:
        raise InputError(
            f"{what} would need about {size_text(int(min(nbytes, 2**80)))} of memory, more than the "
            f"{size_text(avail)} available; {advice}"
        )
