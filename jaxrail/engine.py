"""Ensemble engine: many launches at once (interface; naive implementation).

`run_batch(params, starts, ...)` takes a Params and a Start whose every leaf
has a leading batch axis of length n (see `broadcast_batch`) and returns the
per-launch Summary, batched. This first implementation is jit(vmap(simulate));
the performance work of issue 6 replaces its inside, not its signature.
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp

from jaxrail.params import Params, Start
from jaxrail.simulate import Summary, simulate


def broadcast_batch(tree, n: int):
    """Broadcast every array leaf of an unbatched `tree` (Params or Start) to a
    leading batch axis of length n; vary leaves afterwards with eqx.tree_at."""
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(jnp.asarray(x), (n, *jnp.shape(x))), tree)


@eqx.filter_jit
def run_batch(
    params: Params,
    starts: Start,
    *,
    solver: diffrax.AbstractSolver = diffrax.Tsit5(),
    rtol: float = 1e-6,
    atol: float = 1e-9,
    t_max: float = 10e-3,
    max_steps: int = 16384,
) -> Summary:
    """Per-launch summaries of a batch of launches (leading axis n on every leaf)."""

    def one(p, s):
        return simulate(p, s, solver=solver, rtol=rtol, atol=atol, t_max=t_max, max_steps=max_steps, n_save=401).summary

    return jax.vmap(one)(params, starts)
