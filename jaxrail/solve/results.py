"""What a launch comes to: result codes, the per-launch `Summary`, the
`Solution` of `simulate`, and the leaning side (docs/model.md M11).

One `Summary` serves `simulate` and the ensemble engine alike: both build it
with `summarise` from the final state and the running maxima.
"""

from __future__ import annotations

import enum
import math

import diffrax
import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from jaxrail.physics.dynamics import LEAN_START_FRACTION, vector_field
from jaxrail.physics.params import Params
from jaxrail.physics.state import State, index

LEAN_THRESHOLD = 1e-6  # |mean front position| below this is "none" [m] (M11)

# What only a launch that reached the muzzle has: its state at the exit and
# the mean over the last 20% of the barrel (M11). A launch that did not reach
# it (any result but MUZZLE) has NaN there (`lean_side`: LEAN_NOT_REACHED),
# None in `Summary.to_dict` (JSON null, "-" in the command line's tables).
# What stays meaningful is what it did over the part it ran: peak_current,
# max_abs_x, max_abs_theta, num_steps (and in the ensemble engine the M11
# gouging monitor: an onset before the failure did happen).
AT_MUZZLE = (
    "muzzle_velocity",
    "exit_time",
    "x_exit",
    "theta_exit",
    "wear_right",
    "wear_left",
    "lean_mean",
    "lean_side",
)
LEAN_NOT_REACHED = -128  # lean_side of a launch that did not reach the muzzle (the int8 fill value in files)


class ResultCode(enum.IntEnum):
    """Outcome of a launch (an int32 inside jit, an int8 flag in files)."""

    MUZZLE = 0  #: reached the muzzle: a complete launch
    NO_EXIT = 1  #: did not reach the muzzle by t_max
    MAX_STEPS = 2  #: the solver ran out of steps
    FAILED = 3  #: non-finite state or another solver failure

    @property
    def label(self) -> str:
        """The code's name in files and JSON: "muzzle", "no_exit", ..."""
        return self.name.lower()

    @property
    def meaning(self) -> str:
        """What the code says happened, for messages."""
        return {
            ResultCode.MUZZLE: "reached the muzzle",
            ResultCode.NO_EXIT: "did not reach the muzzle by solver.t_max",
            ResultCode.MAX_STEPS: "ran out of solver steps (solver.max_steps) before the muzzle",
            ResultCode.FAILED: "failed (a non-finite state or rate) before the muzzle",
        }[self]


LEAN_NAMES = {1: "right", -1: "left", 0: "none"}


class Summary(eqx.Module):
    """What a launch comes to (SI units). Batched when simulate is vmapped.

    muzzle_velocity [m/s], exit_time [s], peak_current [A], x_exit [m],
    theta_exit [rad], wear_right / wear_left: W_1, W_2 at exit [m],
    max_abs_x [m], max_abs_theta [rad], lean_mean: mean front position over the
    last 20% of the barrel [m], lean_side: +1 right, -1 left, 0 none,
    num_steps: solver steps (accepted and rejected), result: a ResultCode.
    A launch whose result is not MUZZLE has NaN in the fields of
    `AT_MUZZLE` (lean_side: `LEAN_NOT_REACHED`); its peak_current and maxima
    are over the part it ran.
    """

    muzzle_velocity: Float[Array, "*batch"]
    exit_time: Float[Array, "*batch"]
    peak_current: Float[Array, "*batch"]
    x_exit: Float[Array, "*batch"]
    theta_exit: Float[Array, "*batch"]
    wear_right: Float[Array, "*batch"]
    wear_left: Float[Array, "*batch"]
    max_abs_x: Float[Array, "*batch"]
    max_abs_theta: Float[Array, "*batch"]
    lean_mean: Float[Array, "*batch"]
    lean_side: Int[Array, "*batch"]
    num_steps: Int[Array, "*batch"]
    result: Int[Array, "*batch"]

    @classmethod
    def from_final(cls, params: Params, t1, z1, *, peak_current, max_abs_x, max_abs_theta, num_steps, result):
        """The Summary of a launch from its exit time t1 [s] and final flat
        state z1 (M1), with the running maxima and counts its solver kept:
        the one place `simulate` and the ensemble engine build it."""
        k = params.circuit.n_modules
        reached = jnp.asarray(result) == ResultCode.MUZZLE
        at = lambda name: z1[index(k, name)]  # noqa: E731
        if_reached = lambda v: jnp.where(reached, v, jnp.nan)  # noqa: E731
        lean_mean = at("lean") / ((1.0 - LEAN_START_FRACTION) * params.launcher.L_b)
        return cls(
            muzzle_velocity=if_reached(at("v_y")),
            exit_time=if_reached(t1),
            peak_current=peak_current,
            x_exit=if_reached(at("x")),
            theta_exit=if_reached(at("theta")),
            wear_right=if_reached(at("W_1")),
            wear_left=if_reached(at("W_2")),
            max_abs_x=max_abs_x,
            max_abs_theta=max_abs_theta,
            lean_mean=if_reached(lean_mean),
            lean_side=jnp.where(reached, lean_side(lean_mean), LEAN_NOT_REACHED).astype(jnp.int32),
            num_steps=num_steps,
            result=result,
        )

    def to_dict(self) -> dict:
        """A JSON-ready dict of one launch's summary (the `--json` keys):
        None for what the launch did not reach (`AT_MUZZLE`) and for any
        non-finite number, never NaN."""
        d = {name: getattr(self, name).item() for name in self.__dataclass_fields__}
        for name, value in d.items():
            if isinstance(value, float) and not math.isfinite(value):
                d[name] = None
        d["lean_side"] = LEAN_NAMES.get(int(d["lean_side"]))
        d["result"] = ResultCode(int(d["result"])).label
        d["num_steps"] = int(d["num_steps"])
        return d

    @property
    def reached(self) -> bool:
        """Whether this (unbatched) launch reached the muzzle."""
        return int(self.result) == ResultCode.MUZZLE


class Solution(eqx.Module):
    """A launch: times ts [s] (n_save,), the State at each, and the Summary."""

    ts: Float[Array, "*batch n"]
    states: State
    summary: Summary


def lean_side(lean_mean) -> Array:
    """+1 right, -1 left, 0 below 1 um (M11)."""
    return jnp.where(jnp.abs(lean_mean) < LEAN_THRESHOLD, 0, jnp.sign(lean_mean)).astype(jnp.int32)


def result_code(result: diffrax.RESULTS, z1: Array, params: Params | None = None) -> Array:
    """The ResultCode of a solve; with `params`, a vector field that is not
    finite at the final state (NaN parameters, say) is FAILED too."""
    finite = jnp.all(jnp.isfinite(z1))
    if params is not None:
        finite = finite & jnp.all(jnp.isfinite(vector_field(0.0, z1, params)))
    code = jnp.where(
        result == diffrax.RESULTS.event_occurred,
        ResultCode.MUZZLE,
        jnp.where(
            result == diffrax.RESULTS.successful,
            ResultCode.NO_EXIT,
            jnp.where(result == diffrax.RESULTS.max_steps_reached, ResultCode.MAX_STEPS, ResultCode.FAILED),
        ),
    )
    return jnp.where(finite, code, ResultCode.FAILED).astype(jnp.int32)
