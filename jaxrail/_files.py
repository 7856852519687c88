"""Reading the user's input files, bounded: below every layer that reads one
(the scenario TOML, the diagnostics CSVs), so that each reads them the same
way. `jaxrail.io.files` re-exports `read_text_checked`.

`read_text_checked(path, what, max_bytes)` refuses, with one line naming the
file, what is not a regular file (a directory, a FIFO, a device, a socket:
opened without blocking and checked before a byte is read, so `/dev/zero`
or a FIFO with no writer is refused at once), a file larger than `max_bytes`
(at most `max_bytes + 1` bytes are ever read, whatever the file claims),
NUL bytes, and bytes that are not UTF-8 (a UTF-16 or UTF-32 byte-order mark
is named); a UTF-8 byte-order mark is dropped. `-` reads standard input the
same way (once per process: a second read of `-` gets the same text).
"""

from __future__ import annotations

import codecs
import os
import stat
import sys
from pathlib import Path

STDIN = "-"

_BOMS = (
    (codecs.BOM_UTF32_LE, "UTF-32"),  # before UTF-16 LE, whose mark it starts with
    (codecs.BOM_UTF32_BE, "UTF-32"),
    (codecs.BOM_UTF16_LE, "UTF-16"),
    (codecs.BOM_UTF16_BE, "UTF-16"),
)
_KINDS = (
    (stat.S_ISDIR, "a directory"),
    (stat.S_ISFIFO, "a FIFO (named pipe)"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
    (stat.S_ISSOCK, "a socket"),
)
_stdin_text: dict[str, bytes] = {}


def size_text(n: int) -> str:
    """A byte count for people: 512 bytes, 1.5 MiB, 7.3 TiB."""
    if n < 1024:
        return f"{n} bytes"
    for unit in ("KiB", "MiB", "GiB", "TiB", "PiB"):
        n /= 1024
        if n < 1024 or unit == "PiB":
            return f"{n:.3g} {unit}"
    raise AssertionError  # unreachable


def _read_bytes(path: str, what: str, max_bytes: int, error) -> bytes:
    if path == STDIN:
        if STDIN not in _stdin_text:
            stream = getattr(sys.stdin, "buffer", None)
            if stream is None:
                raise error(f"{what} '-': standard input is closed")
            _stdin_text[STDIN] = stream.read(max_bytes + 1)
        data = _stdin_text[STDIN]
        if len(data) > max_bytes:
            raise error(f"{what} '-': standard input holds more than {size_text(max_bytes)}, more than a {what} may")
        return data
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_NOCTTY", 0) | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise error(f"{path}: no such file") from None
    except PermissionError:
        raise error(f"{path}: permission denied") from None
    except OSError as e:
        raise error(f"{path}: cannot open the {what} ({e.strerror or e})") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            kind = next((name for test, name in _KINDS if test(st.st_mode)), "not a regular file")
            hint = ", expected a TOML file" if what == "scenario file" and kind == "a directory" else ""
            raise error(f"{path}: is {kind}, not a regular file (a {what}){hint}")
        if st.st_size > max_bytes:
            raise error(f"{path}: is {size_text(st.st_size)}, more than the {size_text(max_bytes)} a {what} may be")
        chunks, left = [], max_bytes + 1
        while left > 0:
            try:
                chunk = os.read(fd, min(left, 1 << 20))
            except OSError as e:
                raise error(f"{path}: cannot read the {what} ({e.strerror or e})") from None
            if not chunk:
                break
            chunks.append(chunk)
            left -= len(chunk)
        data = b"".join(chunks)
    finally:
        os.close(fd)
    if len(data) > max_bytes:
        raise error(f"{path}: holds more than the {size_text(max_bytes)} a {what} may be")
    return data


def read_text_checked(path: str | Path, what: str, max_bytes: int, error: type[Exception]) -> str:
    """The UTF-8 text of the user's file `path` (`-`: standard input), a
    UTF-8 byte-order mark dropped; raises `error` (a `jaxrail.errors.InputError`
    subclass: this module sits beside jaxrail.errors, below every layer) with
    one line naming the file for anything else (see the module's
    docstring). `what` names the file's kind in the messages ("scenario
    file", "CSV file")."""
    path = str(path)
    data = _read_bytes(path, what, int(max_bytes), error)
    for bom, name in _BOMS:
        if data.startswith(bom):
            raise error(f"{path}: is {name} text (byte-order mark {bom.hex(' ').upper()}); save it as UTF-8")
    if data.startswith(codecs.BOM_UTF8):
        data = data[len(codecs.BOM_UTF8) :]
    nul = data.find(b"\x00")
    if nul >= 0:
        raise error(f"{path}: not a text file (a NUL byte at offset {nul})")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise error(f"{path}: not UTF-8 text (byte 0x{data[e.start]:02X} at offset {e.start})") from None
