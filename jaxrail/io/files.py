"""Files written atomically: a kill or a full disk never leaves a
half-written file under the final name.

`atomic_path(path)` is the one mechanism: it yields a temporary path beside
`path` for the caller to write, then fsyncs the file, renames it over `path`
and fsyncs the folder, so that the rename itself survives a power loss. The
file gets the permissions `open()` would give it (0666 less the umask, not
`mkstemp`'s 0600). `write_bytes` and `write_text` are the usual cases.

Before computing, `check_output(path, option)` checks that a result can go
to `path` (not a directory or a device, its folder writable, an existing
file replaced only with `force`), so a bad destination is refused at once,
naming the user's path. A write that fails anyway (a full disk) raises
`jaxrail.errors.OutputError` naming `path`, never the temporary file.
`clean_stale_temporaries(path)` removes the temporary files a killed writer
left beside `path`; `exclusive_lock(path)` holds `<path>.lock` so that two
runs never write one result at once.
"""

from __future__ import annotations

import contextlib
import errno
import os
import stat
import tempfile
from collections.abc import Iterator
from pathlib import Path

from jaxrail._files import read_text_checked, size_text  # noqa: F401  (the bounded reader of input files)
from jaxrail.errors import InputError, OutputError


def _fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _temporary_prefix(path: Path) -> str:
    return f".{path.name}."


TEMPORARY_SUFFIX = ".tmp"


def free_space_note(folder: Path) -> str:
    """ ", 1.2 MiB free on that file system" (or "" if unknown)."""
    try:
        st = os.statvfs(folder)
    except OSError:
        return ""
    return f", {size_text(st.f_bavail * st.f_frsize)} free there"


def output_failed(path: Path, reason) -> OutputError:
    """The OutputError of a result that could not be written to `path`."""
    if isinstance(reason, OSError):
        reason = reason.strerror or str(reason)
    note = free_space_note(path.parent) if "space" in str(reason).lower() or "HDF" in str(reason) else ""
    return OutputError(f"could not write {path}: {reason}{note}")


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """A temporary path beside `path` to write; on leaving the block it
    replaces `path` (durably: the file fsynced before the rename, the folder
    after it), on an error it is removed and `path` is left as it was. An
    OSError, the caller's writes included (a full disk), comes out as an
    OutputError naming `path`."""
    path = Path(path)
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=_temporary_prefix(path), suffix=TEMPORARY_SUFFIX)
        os.close(fd)
        umask = os.umask(0)
        os.umask(umask)
        yield Path(tmp)
        os.chmod(tmp, 0o666 & ~umask)
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    except OSError as e:
        raise output_failed(path, e) from None
    finally:
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)


def clean_stale_temporaries(path: str | Path) -> list[Path]:
    """Remove the temporary files `atomic_path` leaves beside `path` when its
    writer is killed (`.<name>.XXXXXXXX.tmp`); returns them. Safe only where
    no other writer of `path` runs: under `exclusive_lock(path)`."""
    path = Path(path)
    removed = []
    try:
        candidates = list(path.parent.glob(f"{_glob_escape(_temporary_prefix(path))}*{TEMPORARY_SUFFIX}"))
    except OSError:
        return removed
    for p in candidates:
        with contextlib.suppress(FileNotFoundError):
            if p.is_file() and not p.is_symlink():
                p.unlink()
                removed.append(p)
    return removed


def _glob_escape(text: str) -> str:
    import glob

    return glob.escape(text)


def check_output(path: str | Path, option: str, *, force: bool = False, exist_ok: bool = False) -> Path:
    """Refuse, before any computing, a destination where a result cannot go:
    an empty path, a directory, an existing non-regular file (a device, a
    FIFO: never replaced), an existing file unless `force` (or `exist_ok`,
    for a file a resume reads), a folder that is not one or cannot be
    written (probed by creating and removing a temporary file, as
    `atomic_path` will). `option` names the option in the message
    ("--out"). Returns the path."""
    text = str(path)
    if not text.strip():
        raise InputError(f"{option}: empty file name")
    path = Path(text)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        st = None
    except OSError as e:
        raise InputError(f"{option} {path}: {e.strerror or e}") from None
    if st is not None:
        if stat.S_ISDIR(st.st_mode):
            raise InputError(f"{option} {path}: is a directory; give a file name")
        if not stat.S_ISREG(st.st_mode):
            raise InputError(f"{option} {path}: exists and is not a regular file; refusing to replace it")
        if not (force or exist_ok):
            raise InputError(f"{option} {path}: exists; pass --force to replace it")
    folder = path.parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent  # atomic_path makes the missing folders
    if not folder.is_dir():
        raise InputError(f"{option} {path}: {folder} is not a directory")
    try:
        fd, probe = tempfile.mkstemp(dir=folder, prefix=_temporary_prefix(path), suffix=".probe")
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise InputError(f"{option} {path}: cannot write in {folder} ({e.strerror or e})") from None
    return path


def check_output_dir(path: str | Path, option: str, names=(), *, force: bool = False) -> Path:
    """As `check_output` for a folder of results: `path` an existing folder
    or one that can be made, writable, and none of the files `names` to be
    written in it there already unless `force`."""
    text = str(path)
    if not text.strip():
        raise InputError(f"{option}: empty folder name")
    path = Path(text)
    if path.exists() and not path.is_dir():
        raise InputError(f"{option} {path}: exists and is not a directory")
    for name in names:
        check_output(path / name, f"{option} {path}:", force=force)
    if not names:
        check_output(path / ".jaxrail-probe", option)
    return path


@contextlib.contextmanager
def exclusive_lock(path: str | Path, what: str = "run") -> Iterator[Path]:
    """Hold `<path>.lock` (an flock) while the block runs, so that a second
    run writing `path` (a resume included) is refused at once instead of
    doing the first one's work again: raises InputError naming the lock.
    The lock file is removed on leaving (the lock re-checked after taking
    it, so a file removed meanwhile is not trusted)."""
    import fcntl

    path = Path(path)
    lock = path.with_name(path.name + ".lock")
    lock.parent.mkdir(parents=True, exist_ok=True)
    while True:
        try:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o666)
        except OSError as e:
            raise InputError(f"{lock}: cannot create the lock file ({e.strerror or e})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            os.close(fd)
            if e.errno in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                holder = _lock_holder(lock)
                raise InputError(
                    f"{path}: another {what} is writing it (lock {lock}{holder}); wait for it to end, "
                    "then --resume if it was killed"
                ) from None
            raise InputError(f"{lock}: cannot lock ({e.strerror or e})") from None
        try:
            same = os.path.samestat(os.fstat(fd), os.stat(lock))
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)  # removed by its last holder between our open and flock: take the new one
    try:
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        yield lock
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(lock)
        os.close(fd)


def _lock_holder(lock: Path) -> str:
    try:
        pid = lock.read_text().strip()
    except OSError:
        return ""
    return f", held by process {pid}" if pid.isdigit() else ""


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
