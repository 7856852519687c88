"""The shared file mechanisms of jaxrail.io.files (issue 14): destinations
checked before computing, atomic writes whose failures name the user's path,
stale temporaries, the run lock."""

import os
import subprocess
import sys
import textwrap

import pytest

from jaxrail.errors import InputError, OutputError
from jaxrail.io.files import atomic_path, check_output, clean_stale_temporaries, exclusive_lock, write_text


def test_check_output_refuses_bad_destinations(tmp_path):
    (tmp_path / "f").write_text("x")
    (tmp_path / "file_not_dir").write_text("x")
    for path, words in [
        ("", "empty file name"),
        (tmp_path, "is a directory"),
        ("/dev/null", "not a regular file"),
        (tmp_path / "f", "exists; pass --force"),
        (tmp_path / "file_not_dir" / "x.nc", "(?i)not a directory"),
        ("/proc/x.nc", "cannot write in /proc"),
    ]:
        with pytest.raises(InputError, match=words):
            check_output(path, "--out")
    assert check_output(tmp_path / "f", "--out", force=True) == tmp_path / "f"
    assert check_output(tmp_path / "new" / "deeper" / "x.nc", "--out") == tmp_path / "new" / "deeper" / "x.nc"
    assert not (tmp_path / "new").exists() and not list(tmp_path.glob(".*"))  # the probe leaves nothing


def test_a_failed_write_names_the_file_and_leaves_no_temporary(tmp_path):
    """A file-size limit (EFBIG, as a full disk's ENOSPC) during the write:
    OutputError naming the final path, the old file intact."""
    target = tmp_path / "r.txt"
    target.write_text("old")
    script = textwrap.dedent(
        f"""
        import resource, sys
        resource.setrlimit(resource.RLIMIT_FSIZE, (4096, 4096))
        from jaxrail.io.files import write_text
        from jaxrail.errors import OutputError
        try:
            write_text({str(target)!r}, "x" * 100_000)
        except OutputError as e:
            print(e)
            sys.exit(3)
        """
    )
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert r.returncode == 3, r.stderr
    assert r.stdout.startswith(f"could not write {target}: File too large") and ".tmp" not in r.stdout
    assert target.read_text() == "old" and not list(tmp_path.glob(".*.tmp"))


def test_atomic_path_turns_os_errors_into_output_errors(tmp_path):
    with pytest.raises(OutputError, match=f"could not write {tmp_path / 'x'}: No space left on device"):
        with atomic_path(tmp_path / "x"):
            raise OSError(28, "No space left on device")
    assert not list(tmp_path.iterdir())


def test_stale_temporaries_of_one_file_only(tmp_path):
    mine = [tmp_path / ".r.nc.abcd1234.tmp", tmp_path / ".r.nc.zz.tmp"]
    others = [tmp_path / ".r.nc2.abcd.tmp", tmp_path / "r.nc", tmp_path / ".other.abc.tmp"]
    for p in mine + others:
        p.write_text("x")
    assert sorted(clean_stale_temporaries(tmp_path / "r.nc")) == sorted(mine)
    assert all(p.exists() for p in others)


def test_the_lock_refuses_a_second_holder_and_is_removed(tmp_path):
    out = tmp_path / "r.nc"
    with exclusive_lock(out, "run") as lock:
        assert lock.read_text().strip() == str(os.getpid())
        with pytest.raises(InputError, match=f"another run is writing it .lock {lock}, held by process {os.getpid()}"):
            with exclusive_lock(out, "run"):
                pass
        write_text(out, "result")
    assert not lock.exists()
    with exclusive_lock(out, "run"):  # free again
        pass
