"""Files written atomically: a kill or a full disk never leaves a
half-written file under the final name.

`atomic_path(path)` is the one mechanism: it yields a temporary path beside
`path` for the caller to write, then fsyncs the file, renames it over `path`
and fsyncs the folder, so that the rename itself survives a power loss. The
file gets the permissions `open()` would give it (0666 less the umask, not
`mkstemp`'s 0600). `write_bytes` and `write_text` are the usual cases.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

from jaxrail._files import read_text_checked, size_text  # noqa: F401  (the bounded reader of input files)


def _fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """A temporary path beside `path` to write; on leaving the block it
    replaces `path` (durably), on an error it is removed and `path` is left
    as it was."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o666 & ~umask)
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def write_bytes(path: str | Path, write) -> Path:
    """`write(f)` into a binary file opened on an atomic path; returns `path`."""
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        write(f)
    return Path(path)


def write_text(path: str | Path, text: str) -> Path:
    """`text` (UTF-8) to `path`, atomically; returns `path`."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)
