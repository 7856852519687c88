"""Shared test set-up: float64 everywhere (jaxrail enables it on import);
and, under `pytest -n N` (pyproject: --dist loadgroup), the tests that share
a module-scoped fixture (a compiled batch of launches or a fit, minutes) on
one worker, so that it is computed once, while the other tests spread over
the workers."""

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
