"""Shared test set-up: float64 everywhere (jaxrail enables it on import)."""

import jax

import jaxrail  # noqa: F401  (enables x64)

assert jax.config.jax_enable_x64
