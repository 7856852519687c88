"""Shared test set-up: float64 everywhere (jaxrail enables it on import);
and, under `pytest -n N` (pyproject: --dist loadgroup), the tests that share
a module-scoped fixture (a compiled batch of launches or a fit, minutes) on
one worker, so that it is computed once, while the other tests spread over
the workers."""

import faulthandler
import os
import shutil
import tempfile
from pathlib import Path

import jax
import pytest

import jaxrail  # noqa: F401  (enables x64)

assert jax.config.jax_enable_x64


def pytest_collection_modifyitems(items):
    for item in items:
        info = getattr(item, "_fixtureinfo", None)
        defs = info.name2fixturedefs.values() if info is not None else ()
        if any(d and d[-1].scope == "module" for d in defs):
            item.add_marker(pytest.mark.xdist_group(item.module.__name__))


# A worker killed by a fatal signal (SIGSEGV, SIGABRT, ...) writes Python's
# fault dump to stderr, where the long list of extension modules after it
# leaves only the outermost frames at the end of a CI log. Under -n N each
# worker writes it to a file instead, and the controller prints its head
# (the signal and the innermost 40 frames of the thread that got it) in the
# run's summary. A run without -n keeps pytest's own dump to stderr.
_FAULTS = "JAXRAIL_TEST_FAULTS"
_fault_file = pytest.StashKey()  # a worker's open dump file, kept open for the session


def pytest_configure(config):
    if not hasattr(config, "workerinput"):  # the controller: a folder its workers inherit
        os.environ[_FAULTS] = tempfile.mkdtemp(prefix="jaxrail-faults-")


def pytest_sessionstart(session):
    if hasattr(session.config, "workerinput") and os.environ.get(_FAULTS):
        dump = open(Path(os.environ[_FAULTS]) / f"{session.config.workerinput['workerid']}-{os.getpid()}.txt", "w")
        session.config.stash[_fault_file] = dump
        faulthandler.enable(file=dump, all_threads=True)


def pytest_terminal_summary(terminalreporter, config):
    folder = os.environ.get(_FAULTS)
    if hasattr(config, "workerinput") or not folder or not Path(folder).is_dir():
        return
    for dump in sorted(Path(folder).glob("*.txt")):
        lines = dump.read_text(errors="replace").splitlines()
        if not lines:
            continue
        start = next((i for i, line in enumerate(lines) if line.startswith("Current thread")), len(lines))
        block = lines[start : start + 1]
        for line in lines[start + 1 : start + 41]:
            if not line.startswith("  "):
                break
            block.append(line)
        terminalreporter.section(f"fatal signal in worker {dump.stem}", sep="-", red=True)
        terminalreporter.write_line("\n".join([lines[0], *block]))


def pytest_unconfigure(config):
    if not hasattr(config, "workerinput") and os.environ.get(_FAULTS):
        shutil.rmtree(os.environ.pop(_FAULTS), ignore_errors=True)
