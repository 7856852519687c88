"""The recovered armature's front wear as a diagnostic file (docs/model.md M7).

CSV with the header `corner,wear_depth_m,sigma_m` (`#` comment lines may
precede it) and one row per measured corner: `front_right` (the model's W_1
at the muzzle) and/or `front_left` (W_2), each with its own measurement
sigma [m]. Bad files raise `DiagnosticsError` (an `InputError`): one line
naming the file, the line and the fault; the command line exits 2.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from jaxrail.errors import DiagnosticsError, excerpt
from jaxrail.fitting.measurement import WEAR_CORNERS
from jaxrail.io.files import read_text_checked, write_text

WEAR_HEADER = ("corner", "wear_depth_m", "sigma_m")

MAX_WEAR_BYTES = 1 << 20  # a wear file has two rows; a larger one is refused before it is read
MAX_WEAR = 0.05  # [m]: a front worn deeper than 5 cm is no armature of this model (um or mm given as m?)


@dataclasses.dataclass
class WearData:
    """Measured front wear: corners (names of WEAR_CORNERS), depth [m], sigma [m]."""

    corners: tuple[str, ...]
    depth: np.ndarray
    sigma: np.ndarray
    source: str = ""


def load_wear(path: str | Path) -> WearData:
    """Read and validate a wear file (see the module docstring)."""
    text = read_text_checked(path, "wear file", MAX_WEAR_BYTES, DiagnosticsError)
    rows = [(j + 1, line.strip()) for j, line in enumerate(text.splitlines())]
    rows = [(j, line) for j, line in rows if line and not line.startswith("#")]
    if not rows:
        raise DiagnosticsError(f"{path}: empty file (expected the header {','.join(WEAR_HEADER)} and data rows)")
    header = tuple(h.strip() for h in rows[0][1].split(","))
    if header != WEAR_HEADER:
        expected = ",".join(WEAR_HEADER)
        raise DiagnosticsError(f"{path}: header {excerpt(rows[0][1])} is not a wear file (expected {expected})")
    corners, depth, sigma = [], [], []
    for j, line in rows[1:]:
        cells = [c.strip() for c in line.split(",")]
        if len(cells) != 3:
            raise DiagnosticsError(f"{path}:{j}: {len(cells)} values, but the header has 3 columns")
        corner = cells[0]
        if corner not in WEAR_CORNERS:
            known = " or ".join(WEAR_CORNERS)
            raise DiagnosticsError(f"{path}:{j}: unknown corner {excerpt(corner)} (expected {known})")
        if corner in corners:
            raise DiagnosticsError(f"{path}:{j}: corner {corner!r} given twice")
        values = []
        for name, cell in zip(WEAR_HEADER[1:], cells[1:]):
            try:
                v = float(cell)
            except ValueError:
                raise DiagnosticsError(f"{path}:{j}: {name} {excerpt(cell)} is not a number") from None
            if not math.isfinite(v):
                raise DiagnosticsError(f"{path}:{j}: {name} is not finite ({cell})")
            values.append(v)
        d, s = values
        if d < 0:
            raise DiagnosticsError(f"{path}:{j}: wear_depth_m {d:g} is negative")
        if d > MAX_WEAR:
            raise DiagnosticsError(f"{path}:{j}: wear_depth_m {d:g} m is deeper than {MAX_WEAR:g} m (um or mm?)")
        if not s > 0:
            raise DiagnosticsError(f"{path}:{j}: sigma_m {s:g} must be positive")
        corners.append(corner)
        depth.append(d)
        sigma.append(s)
    if not corners:
        raise DiagnosticsError(f"{path}: no data rows (expected {' and/or '.join(WEAR_CORNERS)})")
    order = np.argsort([WEAR_CORNERS.index(c) for c in corners])
    return WearData(
        tuple(corners[k] for k in order), np.asarray(depth)[order], np.asarray(sigma)[order], source=str(path)
    )


def write_wear(data: WearData, path, comment: str = "") -> Path:
    """Write a wear file (atomically)."""
    lines = [f"# {line}" for line in comment.splitlines()] if comment else []
    lines.append(",".join(WEAR_HEADER))
    lines += [f"{c},{d:.12g},{s:.12g}" for c, d, s in zip(data.corners, data.depth, data.sigma)]
    return write_text(path, "\n".join(lines) + "\n")
