"""Diagnostics files: loading, validation and the processing of raw traces.

Four CSV forms (comma-separated, one header line, `#` comment lines allowed
before it; SI units):

| form | header | one row |
|---|---|---|
| current | `time_s,current_A` | a sample of the launcher current |
| arrivals | `position_m,arrival_time_s` | a B-dot probe: position (from the mass centre's start, M1), arrival time |
| raw Rogowski | `time_s,dIdt_A_per_s` | a sample of dI/dt, with a pre-trigger baseline (t < 0) |
| raw B-dot | `time_s,<position in m>,...` | every probe's voltage [V]; the header names the positions |

`load_current` reads either current form (a raw one is integrated with
`integrate_rogowski`), `load_arrivals` either arrival form (raw traces go
through `pick_arrivals`). Bad files raise `DiagnosticsError` (a
`jaxrail.cli.InputError`: one line naming the file and what is wrong).
Times are relative to the first thyristor trigger of the scenario (t = 0).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
from scipy.integrate import cumulative_trapezoid

from jaxrail.errors import DiagnosticsError, excerpt
from jaxrail.io.files import read_text_checked, write_text

CURRENT_HEADER = ("time_s", "current_A")
ARRIVAL_HEADER = ("position_m", "arrival_time_s")
ROGOWSKI_HEADER = ("time_s", "dIdt_A_per_s")

MIN_CURRENT_SAMPLES = 10
MIN_PROBES = 2
MIN_BASELINE_SAMPLES = 10
MAX_TIME = 1.0  # |t| [s] beyond this is not a railgun shot (ms or us given as s?)
CURRENT_RANGE = (1e3, 1e8)  # plausible peak |current| [A]
DIDT_RANGE = (1e6, 1e13)  # plausible peak |dI/dt| [A/s]
MAX_POSITION = 100.0  # [m]
PICK_THRESHOLD = 5.0  # a B-dot pulse must exceed this many baseline noise sigmas


@dataclasses.dataclass
class CurrentData:
    """Current samples: t [s] (increasing), current [A]."""

    t: np.ndarray
    current: np.ndarray
    source: str = ""


@dataclasses.dataclass
class ArrivalData:
    """Probe arrivals: positions [m] (increasing), times [s]."""

    positions: np.ndarray
    times: np.ndarray
    source: str = ""


@dataclasses.dataclass
class RogowskiTrace:
    """A raw Rogowski trace: t [s] (increasing, with t < 0 baseline), didt [A/s]."""

    t: np.ndarray
    didt: np.ndarray
    source: str = ""


@dataclasses.dataclass
class BdotTraces:
    """Raw B-dot traces: t [s] (n,), probe positions [m] (m,), volts [V] (n, m)."""

    t: np.ndarray
    positions: np.ndarray
    volts: np.ndarray
    source: str = ""


# --------------------------------------------------------------------------
# CSV reading
# --------------------------------------------------------------------------


MAX_CSV_BYTES = 128 << 20  # a diagnostics CSV larger than this is refused (`read_text_checked`)
MAX_CSV_COLUMNS = 1024


def _read_csv(path: str | Path) -> tuple[list[str], np.ndarray]:
    """(header names, rows as a float array (n, ncol)) of a CSV file, read
    with `jaxrail.io.files.read_text_checked` (a regular file of at most
    MAX_CSV_BYTES, UTF-8, a byte-order mark dropped); messages quote at most
    a short excerpt of a bad line."""
    import array
    import io

    text = read_text_checked(path, "CSV file", MAX_CSV_BYTES, DiagnosticsError)
    lines = enumerate(io.StringIO(text, newline=None), start=1)  # lazily, any line ending
    header = None
    for _, line in lines:
        if line.strip() and not line.lstrip().startswith("#"):
            header = [h.strip() for h in line.split(",", MAX_CSV_COLUMNS)]
            break
    if header is None:
        raise DiagnosticsError(f"{path}: empty file (expected a header line and data rows)")
    if len(header) > MAX_CSV_COLUMNS:
        raise DiagnosticsError(f"{path}: the header has more than {MAX_CSV_COLUMNS} columns")
    values = array.array("d")
    for j, raw in lines:
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        cells = line.split(",", len(header))
        if len(cells) != len(header):
            count = line.count(",") + 1
            raise DiagnosticsError(f"{path}:{j}: {count} values, but the header has {len(header)} columns")
        try:
            values.extend([float(c) for c in cells])
        except ValueError:
            bad = next(c for c in cells if not _is_float(c))
            raise DiagnosticsError(f"{path}:{j}: {excerpt(bad.strip())} is not a number") from None
    data = np.frombuffer(values, dtype=float).reshape(-1, len(header)).copy()
    return header, data


def _is_float(text: str) -> bool:
    try:
        float(text)
        return True
    except ValueError:
        return False


def _check_finite(path, name: str, values: np.ndarray) -> None:
    bad = np.flatnonzero(~np.isfinite(values))
    if bad.size:
        raise DiagnosticsError(f"{path}: {name} is not finite in data row {bad[0] + 1} ({float(values[bad[0]])})")


def _check_times(path, t: np.ndarray, name: str = "time_s") -> None:
    _check_finite(path, name, t)
    steps = np.diff(t)
    bad = np.flatnonzero(steps <= 0)
    if bad.size:
        j = bad[0]
        raise DiagnosticsError(f"{path}: {name} must increase, but row {j + 2} ({t[j + 1]:g}) follows {t[j]:g}")
    if np.max(np.abs(t)) > MAX_TIME:
        raise DiagnosticsError(
            f"{path}: {name} reaches {np.max(np.abs(t)):g}; expected seconds of a launch (< {MAX_TIME:g} s): "
            "is the file in ms or us?"
        )


# --------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------


def validate_current(data: CurrentData) -> CurrentData:
    """Check a current record; returns it, or raises DiagnosticsError."""
    path, t, i = data.source, np.asarray(data.t, float), np.asarray(data.current, float)
    if t.size < MIN_CURRENT_SAMPLES:
        raise DiagnosticsError(f"{path}: {t.size} current samples; at least {MIN_CURRENT_SAMPLES} are needed")
    _check_times(path, t)
    _check_finite(path, "current_A", i)
    peak = float(np.max(np.abs(i)))
    lo, hi = CURRENT_RANGE
    if not lo <= peak <= hi:
        raise DiagnosticsError(
            f"{path}: peak |current_A| is {peak:g} A, implausible for a railgun ({lo:g} to {hi:g} A): wrong unit (kA?)"
        )
    if np.sum(t >= 0) < MIN_CURRENT_SAMPLES:
        raise DiagnosticsError(f"{path}: fewer than {MIN_CURRENT_SAMPLES} samples at t >= 0 (after the trigger)")
    return CurrentData(t, i, path)


def validate_arrivals(data: ArrivalData) -> ArrivalData:
    """Check probe arrivals (sorted by position on return) or raise DiagnosticsError."""
    path = data.source
    pos, t = np.asarray(data.positions, float), np.asarray(data.times, float)
    if pos.size < MIN_PROBES:
        raise DiagnosticsError(f"{path}: {pos.size} probe(s); at least {MIN_PROBES} are needed")
    _check_finite(path, "position_m", pos)
    _check_finite(path, "arrival_time_s", t)
    if np.any(pos <= 0) or np.any(pos > MAX_POSITION):
        bad = pos[(pos <= 0) | (pos > MAX_POSITION)][0]
        raise DiagnosticsError(f"{path}: probe position {bad:g} m must lie in (0, {MAX_POSITION:g}] m")
    order = np.argsort(pos, kind="stable")
    pos, t = pos[order], t[order]
    dup = np.flatnonzero(np.diff(pos) == 0)
    if dup.size:
        raise DiagnosticsError(f"{path}: two probes at {pos[dup[0]]:g} m")
    if np.any(t <= 0) or np.any(t > MAX_TIME):
        bad = t[(t <= 0) | (t > MAX_TIME)][0]
        raise DiagnosticsError(
            f"{path}: arrival time {bad:g} s must lie in (0, {MAX_TIME:g}] s after the trigger (ms or us given?)"
        )
    back = np.flatnonzero(np.diff(t) <= 0)
    if back.size:
        j = back[0]
        raise DiagnosticsError(
            f"{path}: the armature reaches {pos[j + 1]:g} m at {t[j + 1]:g} s, not after {pos[j]:g} m at "
            f"{t[j]:g} s; arrivals must increase with position (it never moves backwards)"
        )
    return ArrivalData(pos, t, path)


# --------------------------------------------------------------------------
# Raw traces
# --------------------------------------------------------------------------


def integrate_rogowski(trace: RogowskiTrace, *, t_trigger: float = 0.0, drift: str = "offset") -> CurrentData:
    """The current from a raw dI/dt trace [A].

    Baseline: the samples before `t_trigger` [s] (at least 10) estimate the
    integrator's offset (drift="offset") or offset and linear drift
    (drift="linear"), which are subtracted from the whole trace before the
    cumulative trapezoidal integral; the integral is then shifted to zero mean
    over the baseline. drift="none" integrates as it is.
    """
    path, t, d = trace.source, np.asarray(trace.t, float), np.asarray(trace.didt, float)
    _check_times(path, t)
    _check_finite(path, "dIdt_A_per_s", d)
    base = t < t_trigger
    if drift not in ("offset", "linear", "none"):
        raise DiagnosticsError(f"{path}: drift must be 'offset', 'linear' or 'none', got {drift!r}")
    if drift != "none" and base.sum() < MIN_BASELINE_SAMPLES:
        raise DiagnosticsError(
            f"{path}: {int(base.sum())} samples before the trigger (t < {t_trigger:g} s); "
            f"at least {MIN_BASELINE_SAMPLES} are needed for the baseline"
        )
    peak = float(np.max(np.abs(d)))
    lo, hi = DIDT_RANGE
    if not lo <= peak <= hi:
        raise DiagnosticsError(f"{path}: peak |dIdt_A_per_s| is {peak:g} A/s, implausible ({lo:g} to {hi:g} A/s)")
    if drift == "offset":
        d = d - np.mean(d[base])
    elif drift == "linear":
        slope, offset = np.polyfit(t[base], d[base], 1)
        d = d - (offset + slope * t)
    current = cumulative_trapezoid(d, t, initial=0.0)
    if drift != "none":
        current = current - np.mean(current[base])
    return validate_current(CurrentData(t, current, path))


def pick_arrivals(traces: BdotTraces, *, threshold: float = PICK_THRESHOLD) -> ArrivalData:
    """Arrival times [s] from raw B-dot traces: the peak of each probe's pulse.

    The armature carries the current past the probe, so the field there rises
    from near 0 to its full value and |V| = |dB/dt| peaks when the armature
    is abreast of the probe. Per probe: baseline and noise (median and MAD)
    from the first 5% of the trace, the polarity from the largest excursion,
    then the vertex of a least-squares polynomial (`_vertex`) through a
    window symmetric about the top sample, as wide as the pulse stays above
    80% of its peak on both sides (at least 5 samples; sub-sample time). The field's own
    rise with the current (di/dt S) shifts the peak slightly: about +0.1 us at
    0.25 m of the reference launch, a few ns beyond 0.5 m (docs/fitting.md). Raises DiagnosticsError for a probe whose
    pulse is not `threshold` noise sigmas above the baseline.
    """
    path, t, V = traces.source, np.asarray(traces.t, float), np.asarray(traces.volts, float)
    _check_times(path, t)
    n_base = max(MIN_BASELINE_SAMPLES, t.size // 20)
    if t.size < 4 * n_base:
        raise DiagnosticsError(f"{path}: {t.size} samples are too few for B-dot traces")
    times = []
    for m, p in enumerate(traces.positions):
        v = V[:, m]
        _check_finite(path, f"the trace of the probe at {p:g} m", v)
        base = np.median(v[:n_base])
        noise = 1.4826 * np.median(np.abs(v[:n_base] - base))
        w = v - base
        k = int(np.argmax(np.abs(w)))
        if not np.abs(w[k]) > threshold * max(noise, 1e-300):
            raise DiagnosticsError(f"{path}: the probe at {p:g} m shows no pulse above {threshold:g} x the noise")
        w = w * np.sign(w[k])
        left = right = 0
        while k - left > 0 and w[k - left - 1] >= 0.8 * w[k]:
            left += 1
        while k + right + 1 < t.size and w[k + right + 1] >= 0.8 * w[k]:
            right += 1
        half = max(min(left, right), 2)  # a window symmetric about the top sample
        lo, hi = k - half, k + half + 1
        if lo < 0 or hi > t.size:
            raise DiagnosticsError(f"{path}: the pulse of the probe at {p:g} m lies at the edge of the record")
        times.append(_vertex(t[lo:hi] - t[k], w[lo:hi]) + t[k])
    return validate_arrivals(ArrivalData(np.asarray(traces.positions, float), np.asarray(times), path))


def _vertex(tc: np.ndarray, w: np.ndarray) -> float:
    """Time of the vertex of a least-squares parabola through a pulse top (tc
    relative to the top sample). A window placed off the true peak by up to
    half a sample leaves a bias of a few per cent of the sample interval (the
    pulse flattens faster than a parabola); a quartic would remove it but
    triples the scatter from noise, which dominates in practice."""
    scale = max(np.max(np.abs(tc)), 1e-300)
    x = tc / scale
    a, b, _ = np.polyfit(x, w, 2)
    return float(scale * np.clip(-b / (2 * a), x[0], x[-1])) if a < 0 else 0.0


# --------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------


def _header_is(header, expected) -> bool:
    return tuple(h.lower() for h in header) == tuple(e.lower() for e in expected)


def load_current(path: str | Path, *, drift: str = "offset") -> CurrentData:
    """A current record from `time_s,current_A` or a raw `time_s,dIdt_A_per_s`
    trace (integrated by `integrate_rogowski` with this `drift`)."""
    header, data = _read_csv(path)
    if _header_is(header, CURRENT_HEADER):
        return validate_current(CurrentData(data[:, 0], data[:, 1], str(path)))
    if _header_is(header, ROGOWSKI_HEADER):
        return integrate_rogowski(RogowskiTrace(data[:, 0], data[:, 1], str(path)), drift=drift)
    raise DiagnosticsError(
        f"{path}: header {excerpt(','.join(header))} is not a current file "
        f"(expected {','.join(CURRENT_HEADER)} or raw {','.join(ROGOWSKI_HEADER)})"
    )


def load_arrivals(path: str | Path) -> ArrivalData:
    """Probe arrivals from `position_m,arrival_time_s` or raw B-dot traces
    `time_s,<position in m>,...` (picked by `pick_arrivals`)."""
    header, data = _read_csv(path)
    if _header_is(header, ARRIVAL_HEADER):
        return validate_arrivals(ArrivalData(data[:, 0], data[:, 1], str(path)))
    if len(header) >= 2 and header[0].lower() == "time_s":
        positions = []
        for j, h in enumerate(header[1:], start=2):
            if not _is_float(h) or not math.isfinite(float(h)):
                raise DiagnosticsError(
                    f"{path}: column {j} header {excerpt(h)} is not a probe position in m "
                    f"(expected {','.join(ARRIVAL_HEADER)} or raw B-dot traces time_s,<position in m>,...)"
                )
            positions.append(float(h))
        if data.shape[0] == 0:
            raise DiagnosticsError(f"{path}: no data rows")
        return pick_arrivals(BdotTraces(data[:, 0], np.asarray(positions), data[:, 1:], str(path)))
    raise DiagnosticsError(
        f"{path}: header {excerpt(','.join(header))} is not an arrival file "
        f"(expected {','.join(ARRIVAL_HEADER)} or raw B-dot traces time_s,<position in m>,...)"
    )


# --------------------------------------------------------------------------
# Writing (atomic: temporary file beside the target, then rename)
# --------------------------------------------------------------------------


def _table(header, columns, comment: str = "") -> str:
    lines = [f"# {line}" for line in comment.splitlines()] if comment else []
    lines.append(",".join(header))
    rows = np.column_stack(columns)
    lines += [",".join(f"{v:.12g}" for v in row) for row in rows]
    return "\n".join(lines) + "\n"


def write_current(data: CurrentData, path, comment: str = "") -> Path:
    return write_text(path, _table(CURRENT_HEADER, [data.t, data.current], comment))


def write_arrivals(data: ArrivalData, path, comment: str = "") -> Path:
    return write_text(path, _table(ARRIVAL_HEADER, [data.positions, data.times], comment))


def write_rogowski(trace: RogowskiTrace, path, comment: str = "") -> Path:
    return write_text(path, _table(ROGOWSKI_HEADER, [trace.t, trace.didt], comment))


def write_bdot_traces(traces: BdotTraces, path, comment: str = "") -> Path:
    header = ["time_s"] + [f"{p:.6g}" for p in traces.positions]
    return write_text(path, _table(header, [traces.t, traces.volts], comment))
