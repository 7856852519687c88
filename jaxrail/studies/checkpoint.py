"""The checkpoint of a running ensemble: one file per completed chunk in
`<out>.partial/`, beside a manifest with the run's fingerprint, so that a run
killed at any moment resumes losing and repeating nothing.

Every chunk file `chunk-<start>-<stop>.npz` carries, beside its outputs, a
`__chunk__` record: the run's configuration hash, its launch range and a
sha256 checksum over the hash, the range and every array (name, dtype,
shape, bytes). A resume verifies each chunk (`read_checkpoint`):

- a chunk that cannot be read, lacks its record or fails its checksum (a
  truncated file, a flipped byte, a zero-filled block: damage) is named on
  stderr, set aside as `<name>.damaged` and its launches computed again;
- a chunk whose checksum holds but whose hash or range is not this run's (a
  chunk of another run copied in, a renamed file), or that overlaps
  another, is refused: the resume stops with one line naming it, and
  nothing is computed;

and a file is never loaded with pickle (`allow_pickle=False`).
"""

from __future__ import annotations

import hashlib
import json
import re
import sys
from pathlib import Path

import numpy as np

from jaxrail.errors import ResumeError, excerpt
from jaxrail.io.files import read_text_checked, write_bytes

CHUNK_FORMAT = 2
RECORD = "__chunk__"
MAX_MANIFEST_BYTES = 16 << 20
_CHUNK_FILE = re.compile(r"^chunk-(\d{10})-(\d{10})\.npz$")


def checkpoint_dir(out: str | Path) -> Path:
    out = Path(out)
    return out.with_name(out.name + ".partial")


def chunk_name(start: int, stop: int) -> str:
    return f"chunk-{start:010d}-{stop:010d}.npz"


def _digest(config_hash: str, start: int, stop: int, outputs: dict) -> str:
    h = hashlib.sha256()
    h.update(f"{config_hash}:{start}:{stop}".encode())
    for name in sorted(outputs):
        a = np.ascontiguousarray(outputs[name])
        h.update(f"|{name}:{a.dtype.str}:{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _write_chunk(ckpt: Path, start: int, stop: int, outputs: dict, config_hash: str) -> Path:
    """Write one chunk's outputs with its record (hash, range, checksum)."""
    record = {
        "format": CHUNK_FORMAT,
        "config_hash": config_hash,
        "start": int(start),
        "stop": int(stop),
        "sha256": _digest(config_hash, start, stop, outputs),
    }
    meta = np.frombuffer(json.dumps(record).encode(), dtype=np.uint8)
    path = ckpt / chunk_name(start, stop)
    write_bytes(path, lambda f: np.savez(f, **outputs, **{RECORD: meta}))
    return path


class _Damaged(Exception):
    """A chunk file that is not what it was written as."""


def _load_chunk(path: Path, start: int, stop: int) -> tuple[dict, dict]:
    """(record, outputs) of a chunk file; _Damaged if it cannot be read or
    fails its checksum."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(4)
    except OSError as e:
        raise _Damaged(f"unreadable: {e.strerror or e}") from None
    if head != b"PK\x03\x04":
        raise _Damaged(f"not a zip archive: it starts with {head.hex(' ') or 'nothing'}")
    try:
        with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as f:  # our handle: closed whatever np.load does
            if not hasattr(f, "files"):
                raise _Damaged("not an .npz archive")
            names = list(f.files)
            if RECORD not in names:
                raise _Damaged("no chunk record")
            data = {k: np.asarray(f[k]) for k in names}  # each member's zip CRC is checked as it is read
    except _Damaged:
        raise
    except Exception as e:  # noqa: BLE001 - zip, CRC, format or pickle refusals: all damage
        raise _Damaged(f"{type(e).__name__}: {excerpt(str(e), 80)[1:-1]}") from None
    raw = data.pop(RECORD)
    try:
        if raw.dtype != np.uint8 or raw.ndim != 1:
            raise ValueError
        record = json.loads(raw.tobytes().decode())
        digest, config_hash = str(record["sha256"]), str(record["config_hash"])
        rec_start, rec_stop = int(record["start"]), int(record["stop"])
    except (ValueError, KeyError, TypeError, UnicodeDecodeError):
        raise _Damaged("an unreadable chunk record") from None
    if _digest(config_hash, rec_start, rec_stop, data) != digest:
        raise _Damaged("its checksum does not match its contents")
    for name, a in data.items():
        if a.dtype.hasobject or a.ndim < 1 or a.shape[0] != rec_stop - rec_start:
            raise _Damaged(f"{name} does not hold one value per launch")
    return record, data


def _note(message: str) -> None:
    print(f"jaxrail: {message}", file=sys.stderr)


def read_manifest(ckpt: Path) -> dict:
    manifest = ckpt / "manifest.json"
    try:
        info = json.loads(read_text_checked(manifest, "checkpoint manifest", MAX_MANIFEST_BYTES, ResumeError))
    except (ResumeError, json.JSONDecodeError):
        info = None
    if not isinstance(info, dict):
        raise ResumeError(
            f"{ckpt}: no readable manifest.json; delete the directory (or pass --force) to start afresh"
        ) from None
    return info


def read_checkpoint(ckpt: Path, spec_hash: str, n: int, expected: set[str] | None = None) -> dict:
    """The verified chunks {(start, stop): outputs} of a checkpoint made by
    the run of hash `spec_hash` (n launches; `expected`: the output names
    every chunk must hold). Damaged chunks are set aside (renamed
    `<name>.damaged`, said on stderr) so that their launches run again; a
    chunk of another run, one whose range is not its name's, or one that
    overlaps another raises ResumeError naming it."""
    info = read_manifest(ckpt)
    if info.get("config_hash") != spec_hash:
        raise ResumeError(
            f"{ckpt}: the checkpoint was made with a different configuration "
            f"(hash {str(info.get('config_hash'))[:12]} != {spec_hash[:12]}: config, distributions, seed, "
            "solver, gouging thresholds or the simulator's code differ); refusing to resume"
        )
    chunks: dict[tuple[int, int], dict] = {}
    names: set[str] | None = set(expected) if expected is not None else None
    for path in sorted(ckpt.iterdir()):
        m = _CHUNK_FILE.match(path.name)
        if m is None:
            continue
        start, stop = int(m.group(1)), int(m.group(2))
        if start >= n:
            continue
        if not path.is_file():
            raise ResumeError(f"{path}: not a regular file; move it away to resume")
        try:
            record, data = _load_chunk(path, start, stop)
        except _Damaged as e:
            aside = path.with_name(path.name + ".damaged")
            path.replace(aside)
            _note(f"{path} is damaged ({e}); set aside as {aside.name}, its launches {start}-{stop - 1} run again")
            continue
        if record["config_hash"] != spec_hash:
            raise ResumeError(
                f"{path}: this chunk belongs to another run (configuration hash {str(record['config_hash'])[:12]}, "
                f"this run's {spec_hash[:12]}); move it out of {ckpt.name}/ to resume"
            )
        if (record["start"], record["stop"]) != (start, stop):
            raise ResumeError(
                f"{path}: holds launches {record['start']}-{record['stop'] - 1}, not those its name says; "
                f"move it out of {ckpt.name}/ to resume"
            )
        if names is None:
            names = set(data)
        if set(data) != names:
            raise ResumeError(f"{path}: holds other outputs than this run's; move it out of {ckpt.name}/ to resume")
        for a, b in chunks:
            if a < stop and start < b:
                raise ResumeError(f"{path}: overlaps {chunk_name(a, b)}; move one of them out of {ckpt.name}/")
        if stop > n:
            data, stop = {k: v[: n - start] for k, v in data.items()}, n
        chunks[start, stop] = data
    return chunks


def remove_stale_temporaries(ckpt: Path) -> list[Path]:
    """The temporary files of writes a kill interrupted in the checkpoint
    (`.chunk-...npz.XXXX.tmp`, `.manifest.json.XXXX.tmp`): removed (call it
    under the run's lock)."""
    removed = []
    if ckpt.is_dir():
        for p in ckpt.glob(".*.tmp"):
            if p.is_file() and not p.is_symlink():
                p.unlink(missing_ok=True)
                removed.append(p)
    return removed


def _missing_ranges(done, n: int, chunk: int) -> list[tuple[int, int]]:
    """The launch ranges [start, stop) of at most `chunk` launches that the
    completed ranges `done` leave out of [0, n), in order."""
    ranges, j = [], 0
    for a, b in sorted(done) + [(n, n)]:
        while j < min(a, n):
            stop = min(j + chunk, a)
            ranges.append((j, stop))
            j = stop
        j = max(j, b)
    return ranges
