"""Ensemble engine: many launches on a fixed number of solver lanes.

`run_batch(params, starts, ...)` takes a Params and a Start whose every leaf
has a leading batch axis of length n (see `broadcast_batch`) and returns a
`BatchResult`: the per-launch `Summary` (as `simulate` gives it) and the
per-launch gouging onset of docs/model.md M11 (`jaxrail.physics.gouging.Onset`).

How it works (docs/performance.md). `jit(vmap(diffeqsolve))` runs every
launch in lockstep until the slowest is done, so launches that finish early
idle, and vmap turns the solver's stage buffer into transposes and copies.
Here one `lax.while_loop` advances `lanes` launches at once, one solver step
per iteration, with diffrax's own pieces:

- the solver's `step` (Tsit5 by default) on all lanes as one ODE whose state
  is the (m, lanes) array of flat states and whose time is a (1, lanes) row,
  one time per lane. Every per-lane array keeps the lanes on its last axis,
  so that each state component is a contiguous row and a sum over the power
  modules (M2) adds rows (docs/performance.md: a Tsit5 step costs 1.66
  instead of 2.2 us per lane);
- per lane, the step-size control of `simulate` (`simulate.step_controller`:
  diffrax's PID controller with the trigger times as jump times, M2, and a
  step boundary at each crowbar and at each predicted contact switch, whose
  times, `step_control.switch_times`, are evaluated for all lanes at once),
  started as `diffeqsolve` starts it, so with XLA's vector field a launch
  takes exactly the steps of
  `vmap(diffeqsolve)` (batched, XLA rounds the vector field as here; a
  launch solved alone can part from it at round-off, within solver error);
- the muzzle y = L_b (M6) located inside the final step on the solver's dense
  interpolant by the Newton root find `simulate` uses;
- on the CPU backend, by default, the vector field and the per-step running
  quantities below evaluated by compiled lane kernels (`jaxrail._accel.kernels`:
  their jaxprs written out as one C++ loop over the lanes, an XLA FFI call),
  1.4x the throughput of XLA's own evaluation, which XLA-CPU splits into
  ~20 kernels that each recompute the intermediates they share; and the
  whole Tsit5 step (`_tsit5_step`, its six evaluations and stage sums) as
  one more such kernel in place of diffrax's stage loop. The two
  agree to round-off (XLA contracts some products and sums into fused
  multiply-adds), so with fused=False a launch takes exactly
  `vmap(diffeqsolve)`'s steps and with the kernels it agrees within solver
  error (tests/solve/test_engine.py).

A lane that finishes writes its launch's results to that launch's slot and is
refilled with the next launch of the batch. At every accepted step a lane
updates its running quantities (peak current, max |x|, max |theta|, each the
extremum over the step of the cubic Hermite interpolant of the step's end
values and rates) and the gouging monitor (M11), so all of them are at solver
resolution. A launch's numbers depend only on its own inputs, not on the lane
count, the chunking or the other launches.
"""

from __future__ import annotations

import dataclasses
import functools
import warnings
from typing import Any

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree
from jaxtyping import Array, Int

from jaxrail._accel import kernels
from jaxrail.physics import gouging
from jaxrail.physics.dynamics import vector_field
from jaxrail.physics.params import Params, Start
from jaxrail.physics.state import index, initial_state
from jaxrail.solve import step_control
from jaxrail.solve.launch import muzzle_event
from jaxrail.solve.results import ResultCode, Summary
from jaxrail.solve.step_control import step_controller

DEFAULT_LANES = 128  # launches advanced together; see docs/performance.md
GROUP = 4  # lanes that may exit or be refilled in one iteration (more wait one step)
LANE_ALIGN = 8  # lanes come in whole blocks of this many
NEWTON_QUINTIC = 3  # Newton steps from an extremum of the cubic Hermite to one of the quintic
DIFFEQSOLVE_DT0 = 0.01  # [s] the first step diffeqsolve tries with dt0=None and a PIDController


def broadcast_batch(tree, n: int):
    """Broadcast every array leaf of an unbatched `tree` (Params or Start) to a
    leading batch axis of length n; vary leaves afterwards with eqx.tree_at."""
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(jnp.asarray(x), (n, *jnp.shape(x))), tree)


class BatchResult(eqx.Module):
    """Per-launch results of `run_batch`, every leaf with leading axis n.

    summary: the `Summary` of each launch (its maxima are over the accepted
    solver steps); gouging: the M11 onset of each launch
    (`jaxrail.physics.gouging.Onset`); num_accepted, num_rejected: accepted and
    rejected solver steps (summary.num_steps is their sum, as diffrax counts).
    """

    summary: Summary
    gouging: gouging.Onset
    num_accepted: Int[Array, " n"]
    num_rejected: Int[Array, " n"]


def _lane_term() -> diffrax.ODETerm:
    """The vector field of one launch (M1-M9)."""
    return diffrax.ODETerm(vector_field)


def _per_lane(fn):
    """vmap over lanes, the last axis of every leaf in and out."""
    return jax.vmap(fn, in_axes=-1, out_axes=-1)


def _row_vector_field(t, z, params):
    """The vector field of one lane whose time is a 1-vector t [s] (a lane's
    column of the engine's (1, lanes) time row)."""
    return vector_field(t[0], z, params)


def _tsit5_step(t0, t1, z0, f0, params):
    """One Tsit5 step of one lane from z0 at t0 [s] to t1 with the rate f0 at
    its start, as `diffrax.Tsit5().step` computes it (its tableau, its stage
    times, k_i = f_i dt): the end state, the error estimate, the rate at the
    end (the FSAL stage) and the seven stage increments k_i (the dense
    interpolant's). The stage sums run left to right, where diffrax
    contracts a tableau row with its stage buffer: the same to round-off.
    The engine compiles it as one lane kernel (`_kernel`), so that a step
    is one kernel instead of diffrax's stage loop (~9 small XLA kernels a
    stage, docs/performance.md)."""
    tableau = diffrax.Tsit5.tableau
    t0, t1 = t0[0], t1[0]
    dt = t1 - t0
    ks = [f0 * dt]
    for c, row in zip(tableau.c, tableau.a_lower, strict=True):
        increment = row[0] * ks[0]
        for a, k in zip(row[1:], ks[1:], strict=True):
            increment = increment + a * k
        zi = z0 + increment
        fi = vector_field(t1 if c == 1 else t0 + c * dt, zi, params)
        ks.append(fi * dt)
    error = tableau.b_error[0] * ks[0]
    for b, k in zip(tableau.b_error[1:], ks[1:], strict=True):
        error = error + b * k
    return zi, error, fi, tuple(ks)  # Tsit5's last stage is its solution (ssal)


_warned_unavailable = False
# set once a kernel could not be built and XLA's evaluation stood in for it
# (an ensemble that recorded the kernels as used refuses to go on then)
kernels_fell_back = False


def _kernel(fn, args):
    """The compiled lane kernel of one lane's function fn (`kernels.lane_kernel`)
    for the lanes-last arguments args, or None where it cannot be built
    (with a warning, once)."""
    global _warned_unavailable, kernels_fell_back
    one_lane = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape[:-1], x.dtype), args)
    try:
        return kernels.lane_kernel(fn, *one_lane)
    except kernels.KernelUnavailable as e:
        kernels_fell_back = True
        if not _warned_unavailable:
            warnings.warn(f"jaxrail: the engine runs on XLA's kernels only ({e})", stacklevel=3)
            _warned_unavailable = True
        return None


def _lanewise(fn, fused: bool):
    """One lane's function fn over lanes-last arguments: vmapped, or with
    `fused` a compiled kernel (`_kernel`) built for the shapes of the
    arguments it is called with; where that kernel cannot be built,
    vmapped."""
    vmapped = _per_lane(fn)
    if not fused:
        return vmapped

    def call(*args):
        return (_kernel(fn, args) or vmapped)(*args)

    return call


def _rms_norm(x):
    """Root mean square of the flat vector x, summed left to right in a fixed
    order. The controller's default (optimistix.rms_norm) is a reduction whose
    summation order XLA may choose differently for different lane counts,
    which would make a launch's steps depend, in the last bit, on how many
    launches run beside it."""
    if x.ndim != 1:  # (a reshape under vmap would move the lanes axis first: a transpose)
        x = jnp.ravel(x)
    total = x[0] * x[0]
    for j in range(1, x.shape[0]):
        total = total + x[j] * x[j]
    return jnp.sqrt(total / x.shape[0])


def _controller(rtol, atol, params: Params, switch_times=None, contact_steps=True):
    """`simulate.step_controller` with an error norm of fixed summation order
    (switch_times: `step_control.switch_times` of the step, computed for all
    lanes at once)."""
    return step_controller(rtol, atol, params, norm=_rms_norm, switch_times=switch_times, contact_steps=contact_steps)


class Lane(eqx.Module):
    """One solver lane's state: the launch it runs and where its solve is.
    Batched in the engine's loop with the lanes on the last axis of every leaf.

    slot: the launch's index in the batch (n when idle); params: its
    parameters; tprev, tnext: the step to try next [s]; z: flat state (M1);
    sound: finite start and rate (else the launch fails at once);
    first_step, fsal: the solver's FSAL state; controller_state, made_jump:
    the step-size controller's; num_accepted, num_rejected: step counts;
    peak_current [A], max_abs_x [m], max_abs_theta [rad]: running maxima;
    monitor: the gouging monitor (M11).
    """

    slot: Array
    params: Params
    tprev: Array
    tnext: Array
    z: Array
    sound: Array
    first_step: Array
    fsal: Array
    controller_state: Any
    made_jump: Array
    num_accepted: Array
    num_rejected: Array
    peak_current: Array
    max_abs_x: Array
    max_abs_theta: Array
    monitor: gouging.Monitor


def _start_lane(slot, params: Params, start: Start, *, solver, rtol, atol, t_max, thresholds):
    """A fresh `Lane` for one launch (unbatched), started as diffeqsolve starts."""
    term = _lane_term()
    z0 = initial_state(params, start)
    controller = _controller(rtol, atol, params)
    # diffeqsolve hands the controller its term wrapped (for the direction of
    # integration), so PIDController's initial-step heuristic falls back to
    # dt0 = 0.01 s (diffrax 0.7); starting the same way makes every launch
    # take exactly `simulate`'s steps (tests/solve/test_engine.py checks it).
    tnext, controller_state = controller.init(
        term, 0.0, t_max, z0, jnp.asarray(DIFFEQSOLVE_DT0), params, solver.func, solver.error_order(term)
    )
    tnext = jnp.minimum(tnext, t_max)
    dz0 = vector_field(0.0, z0, params)
    k = params.circuit.n_modules
    return Lane(
        slot=jnp.asarray(slot, jnp.int32),
        params=params,
        tprev=jnp.asarray(0.0),
        tnext=jnp.asarray(tnext, jnp.float64),
        z=z0,
        sound=jnp.all(jnp.isfinite(z0)) & jnp.all(jnp.isfinite(dz0)),
        first_step=jnp.asarray(True),
        fsal=jnp.zeros_like(z0),
        controller_state=controller_state,
        made_jump=jnp.asarray(False),
        num_accepted=jnp.asarray(0, jnp.int32),
        num_rejected=jnp.asarray(0, jnp.int32),
        peak_current=jnp.sum(z0[k : 2 * k]),
        max_abs_x=jnp.abs(z0[index(k, "x")]),
        max_abs_theta=jnp.abs(z0[index(k, "theta")]),
        monitor=gouging.monitor_init(0.0, z0, dz0, params, thresholds),
    )


def _clip_to_end(tprev, tnext, t1, t1_clip_floor, keep_step):
    """As diffrax's integrate loop: round tnext to t1 within 100 ulp."""
    clip = tnext > t1_clip_floor
    tclip = jnp.where(keep_step, t1, tprev + 0.5 * (t1 - tprev))
    return jnp.where(clip, tclip, tnext)


def _adapt(tprev, tnext, z0, z1, y_error, params, controller_state, times, *, rtol, atol, t_max, t1_clip_floor, order):
    """One lane's step-size decision, as diffeqsolve's loop makes it (times:
    the step's `step_control.switch_times`)."""
    y_error = jnp.where(jnp.isnan(y_error), jnp.inf, y_error)
    controller = _controller(rtol, atol, params, times, contact_steps=times is not None)
    keep, tprev1, tnext1, made_jump, controller_state, result = controller.adapt_step_size(
        tprev, tnext, z0, z1, params, y_error, order, controller_state
    )
    tprev1 = jnp.minimum(tprev1, t_max)
    tnext1 = _clip_to_end(tprev1, tnext1, t_max, t1_clip_floor, keep)
    iy = index(params.circuit.n_modules, "y")
    L_b = params.launcher.L_b
    # M6 muzzle: the event function y - L_b changes sign over an accepted step
    crossed = keep & (jnp.sign(z1[iy] - L_b) != jnp.sign(z0[iy] - L_b))
    return keep, tprev1, tnext1, made_jump, controller_state, result == diffrax.RESULTS.successful, crossed


def _newton(fn, lower, upper, *, rtol: float, atol: float, max_steps: int = 256):
    """Root of a scalar fn on [lower, upper] from `upper`: the iteration, clipping
    and Cauchy termination of `optx.Newton(rtol, atol)` with optimistix's
    default step budget (what diffeqsolve runs to locate an event), written
    out so that it traces inside `shard_map`. Returns (root, converged)."""
    eps = jnp.finfo(jnp.result_type(upper)).eps  # lineax's rcond for a 1x1 solve

    def converged(y, f, diff):
        return (jnp.abs(diff) / (atol + rtol * jnp.abs(y)) < 1.0) & (jnp.abs(f) / atol < 1.0)

    def cond(carry):
        y, f, diff, step = carry
        return ~converged(y, f, diff) & (step < max_steps)

    def body(carry):
        y, _, _, step = carry
        fx, jac = jax.jvp(fn, (y,), (jnp.ones_like(y),))
        jac = jnp.where(jnp.abs(jac) > eps * jnp.abs(jac), jac, jnp.inf)
        new_y = jnp.clip(jnp.clip(y - fx / jac, min=lower), max=upper)
        return new_y, fx, y - new_y, step + 1

    inf = jnp.full_like(upper, jnp.inf)
    y, f, diff, _ = jax.lax.while_loop(cond, body, (upper, inf, inf, jnp.asarray(0)))
    return y, converged(y, f, diff)


def _exit_point(solver, params: Params, crossed, t0, t1, y0, y1, k):
    """Muzzle time and state inside the step [t0, t1] (M6): the Newton root of
    `simulate.muzzle_event`'s function on the solver's dense interpolant,
    started at t1 and kept within the step, as diffeqsolve locates it; and
    the rate there. A lane that did not cross solves t1 - t = 0 instead (one
    Newton step), as diffeqsolve does."""
    interp = solver.interpolation_cls(t0=t0, t1=t1, y0=y0, y1=y1, k=k)
    event = muzzle_event(params)

    def fn(t):
        return jnp.where(crossed, event.cond_fn(t=t, y=interp.evaluate(t), args=params), t1 - t)

    newton = event.root_finder
    t_exit, found = _newton(fn, t0, t1, rtol=newton.rtol, atol=newton.atol)
    z_exit = interp.evaluate(t_exit)
    return t_exit, z_exit, vector_field(t_exit, z_exit, params), found


def _hermite_extrema(q0, q1, m0, m1, h, c0=None, c1=None):
    """Max and min over [0, h] of the cubic Hermite interpolant of values q0,
    q1 and rates m0, m1 at the ends of a step of length h; with the second
    derivatives c0, c1 at the ends too, of the quintic Hermite interpolant
    (each extremum of the cubic refined by Newton steps on the quintic:
    for an oscillation the cubic's error, ~(omega h)^4 / 384 of its
    amplitude, is 2e-5 at the steps of a contact oscillation, docs/performance.md)."""
    a, b, d = h * m0, h * m1, q1 - q0
    c2, c3 = 3.0 * d - 2.0 * a - b, a + b - 2.0 * d  # p(s) = q0 + a s + c2 s^2 + c3 s^3

    def p(s):
        return q0 + s * (a + s * (c2 + s * c3))

    if c0 is not None:
        # p5(s) = q0 + a s + e s^2 / 2 + k3 s^3 + k4 s^4 + k5 s^5 with p5''(0) = e, p5''(1) = f
        e, f = h * h * c0, h * h * c1
        D, E, F = d - a - 0.5 * e, b - a - e, f - e
        k3, k4, k5 = 10.0 * D - 4.0 * E + 0.5 * F, -15.0 * D + 7.0 * E - F, 6.0 * D - 3.0 * E + 0.5 * F

        def p(s):  # noqa: F811
            return q0 + s * (a + s * (0.5 * e + s * (k3 + s * (k4 + s * k5))))

        def dp(s):
            return a + s * (e + s * (3.0 * k3 + s * (4.0 * k4 + s * 5.0 * k5)))

        def ddp(s):
            return e + s * (6.0 * k3 + s * (12.0 * k4 + s * 20.0 * k5))

    # p'(s) = a + 2 c2 s + 3 c3 s^2 = 0, roots by the stable quadratic formula
    A, B, C = 3.0 * c3, 2.0 * c2, a
    disc = B * B - 4.0 * A * C
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    qq = -0.5 * (B + jnp.where(B >= 0.0, sq, -sq))
    safe = lambda x: jnp.where(x == 0.0, 1.0, x)  # noqa: E731
    r1 = jnp.where(A != 0.0, qq / safe(A), jnp.where(B != 0.0, -C / safe(B), 0.0))
    r2 = C / safe(qq)  # a root where qq != 0 (a select to 0 here stops gcc vectorising the kernel)
    vals = [q0, q1]
    for r, exists in ((r1, True), (r2, qq != 0.0)):
        inside = exists & (disc >= 0.0) & (r > 0.0) & (r < 1.0)
        s_ = jnp.clip(r, 0.0, 1.0)
        for _ in range(NEWTON_QUINTIC if c0 is not None else 0):
            s_ = jnp.clip(s_ - dp(s_) / safe(ddp(s_)), 0.0, 1.0)
        vals.append(jnp.where(inside, p(s_), q0))
    vals = jnp.stack(vals)
    return jnp.max(vals), jnp.min(vals)


def _running(keep, tprev, tnext, z, k0, t_pt, z_pt, dz_pt, maxima, monitor, params: Params, thresholds):
    """One lane's running maxima (peak current, max |x|, max |theta|) and
    gouging monitor (M11) after the step from (tprev, z) to the accepted
    point (t_pt, z_pt, rate dz_pt); unchanged where not keep. k0 is the
    solver's first stage of the step [tprev, tnext], so k0 / (tnext - tprev)
    is the rate at its start (after a jump: the new one)."""
    k = params.circuit.n_modules
    m0_z = k0 / (tnext - tprev)
    h = t_pt - tprev

    def extrema(take, take_rate=None):
        if take_rate is None:
            return _hermite_extrema(take(z), take(z_pt), take(m0_z), take(dz_pt), h)
        # a position whose rate is a state: its second derivative at both ends too
        return _hermite_extrema(take(z), take(z_pt), take(m0_z), take(dz_pt), h, take_rate(m0_z), take_rate(dz_pt))

    i_hi, _ = extrema(lambda v: jnp.sum(v[k : 2 * k]))
    x_hi, x_lo = extrema(lambda v: v[index(k, "x")], lambda v: v[index(k, "v_x")])
    th_hi, th_lo = extrema(lambda v: v[index(k, "theta")], lambda v: v[index(k, "omega")])
    new_maxima = (i_hi, jnp.maximum(x_hi, -x_lo), jnp.maximum(th_hi, -th_lo))
    new_monitor = gouging.monitor_update(monitor, t_pt, z_pt, dz_pt, params, thresholds)
    maxima = tuple(jnp.where(keep, jnp.maximum(new, old), old) for new, old in zip(new_maxima, maxima, strict=True))
    return maxima, jax.tree_util.tree_map(lambda new, old: jnp.where(keep, new, old), new_monitor, monitor)


def _summarise(lane: Lane, code, t1, z1) -> tuple[Summary, gouging.Onset]:
    summary = Summary.from_final(
        lane.params,
        t1,
        z1,
        peak_current=lane.peak_current,
        max_abs_x=lane.max_abs_x,
        max_abs_theta=lane.max_abs_theta,
        num_steps=lane.num_accepted + lane.num_rejected,
        result=code,
    )
    return summary, gouging.onset(lane.monitor)


class _Packing:
    """Rows of one float64 array for a batched pytree (ravel_pytree per row):
    the batch's inputs and the outputs are one (n, F) array each, so that
    reading a launch's inputs or writing its results is one gather or scatter
    instead of one per leaf. Every leaf (float64, int32, bool) is
    exactly representable, so packing changes no bit."""

    def __init__(self, example):
        flat, self._unravel = ravel_pytree(example)
        self.width = flat.shape[0]

    def pack(self, batched):
        return jax.vmap(lambda tree: ravel_pytree(tree)[0])(batched)

    def unpack(self, rows):
        return jax.vmap(self._unravel)(rows)


def _first(mask, k: int):
    """Indices of the first k True entries of mask (padded with 0) and which
    of them are real."""
    at = jnp.nonzero(mask, size=k, fill_value=0)[0]
    return at, jnp.arange(k) < jnp.sum(mask)


def _where_lanes(mask, a, b):
    """Per-lane select between two pytrees with lanes last."""
    return jax.tree_util.tree_map(lambda x, y: jnp.where(mask, x, y), a, b)


def _solve(
    params: Params,
    starts: Start,
    *,
    solver: diffrax.AbstractSolver,
    rtol: float,
    atol: float,
    t_max: float,
    max_steps: int,
    lanes: int,
    thresholds: gouging.Thresholds,
    fused: bool,
    contact_steps: bool = True,
) -> BatchResult:
    """The engine's loop over a batch (traced inside `run_batch`)."""
    n = jax.tree_util.tree_leaves(starts)[0].shape[0]
    # a whole number of SIMD blocks: XLA's loops run a remainder of lanes
    # through scalar code, whose last bits may differ from the vector code's
    n_lanes = -(-max(1, min(int(lanes), n)) // LANE_ALIGN) * LANE_ALIGN
    t_max = jnp.asarray(t_max, dtype=jnp.float64)
    t1_clip_floor = t_max
    for _ in range(100):  # diffeqsolve's t1 - 100 ulp
        t1_clip_floor = jnp.nextafter(t1_clip_floor, -jnp.inf)
    order = solver.error_order(_lane_term())
    opts = dict(solver=solver, rtol=rtol, atol=atol, t_max=t_max, thresholds=thresholds)

    take = lambda tree, i: jax.tree_util.tree_map(lambda x: x[i], tree)  # noqa: E731
    lane_at = lambda tree, i: jax.tree_util.tree_map(lambda x: x[..., i], tree)  # noqa: E731
    # all lanes at once: t (1, lanes) [s], z (m, lanes), params with lanes last
    wide_vf = _lanewise(_row_vector_field, fused)
    wide_term = diffrax.ODETerm(wide_vf)
    inputs = _Packing(take((params, starts), 0))
    batch_rows = inputs.pack((params, starts))  # (n, P): one gather per refill
    start_lanes = jax.vmap(lambda s, p, st: _start_lane(s, p, st, **opts), out_axes=-1)

    def start_rows(slot, rows):
        return start_lanes(slot, *inputs.unpack(rows))

    # every launch starts through the same GROUP-wide refill below, so none
    # depends on whether it was among the first; the lanes begin idle
    # (slot n) on copies of launch 0's start
    lanes0 = start_rows(jnp.full(n_lanes, n, jnp.int32), jnp.broadcast_to(batch_rows[0], (n_lanes, inputs.width)))

    fsal_solver = (
        jax.eval_shape(lambda: solver.init(wide_term, lanes0.tprev[None], lanes0.tnext[None], lanes0.z, lanes0.params))
        is not None
    )
    summary_struct, onset_struct = jax.eval_shape(
        lambda: _summarise(lane_at(lanes0, 0), jnp.int32(0), jnp.float64(0), lanes0.z[:, 0])
    )
    result_struct = (summary_struct, onset_struct, jnp.int32(0), jnp.int32(0))
    results = _Packing(jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), result_struct))
    out0 = jnp.zeros((n, results.width))
    adapt = _per_lane(
        lambda *a: _adapt(*a, rtol=rtol, atol=atol, t_max=t_max, t1_clip_floor=t1_clip_floor, order=order)
    )
    exit_point = _per_lane(lambda *a: _exit_point(solver, *a))
    running = _lanewise(_running, fused)
    switch_times = _lanewise(step_control.switch_times, fused)
    lanes_thresholds = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (*jnp.shape(x), n_lanes)), thresholds)
    summarise = jax.vmap(_summarise, in_axes=-1)  # results come out lanes first, a row each

    # with the kernels, a Tsit5 step is one kernel (`_tsit5_step`); without
    # them (or where it cannot be built) diffrax's step
    fused_step = None
    if fused and type(solver) is diffrax.Tsit5:
        step_args = (lanes0.tprev[None], lanes0.tnext[None], lanes0.z, lanes0.z, lanes0.params)
        fused_step = _kernel(lambda *a: _tsit5_step(*a)[:3], step_args)

    def step(lane):
        """The solver's step on all lanes: (z1, y_error, dense, solver_state,
        result), dense with the first stage's increment k0 beside the
        interpolant's arguments."""
        t0, t1 = lane.tprev[None], lane.tnext[None]
        if fused_step is None:
            state = (lane.first_step, lane.fsal) if fsal_solver else None
            z1, y_error, dense, state, ok = solver.step(wide_term, t0, t1, lane.z, lane.params, state, lane.made_jump)
            return z1, y_error, dict(dense, k0=dense["k"][0]), state, ok
        # as diffrax's FSAL step: the first stage evaluated for every lane where any lane needs it
        f0 = jax.lax.cond(
            jnp.any(lane.first_step | lane.made_jump),
            lambda: wide_vf(t0, lane.z, lane.params),
            lambda: lane.fsal,
        )
        z1, y_error, f1 = fused_step(t0, t1, lane.z, f0, lane.params)
        # the stages are not kept: the running quantities need only the first,
        # the muzzle's interpolant (a few lanes, rarely) evaluates them again
        dense = dict(y0=lane.z, y1=z1, k0=f0 * (t1 - t0), f0=f0)
        return z1, y_error, dense, (False, f1), diffrax.RESULTS.successful

    def body(carry):
        lane, out, next_slot = carry
        params_ = lane.params
        z1, y_error, dense, solver_state, solver_result = step(lane)
        # the predicted contact switches (M4, M5) from either end of the step, for the controller
        times = switch_times(lane.tprev, lane.tnext, lane.z, z1, params_) if contact_steps else None
        keep, tprev, tnext, made_jump, controller_state, ok, crossed = adapt(
            lane.tprev, lane.tnext, lane.z, z1, y_error, params_, lane.controller_state, times
        )
        ok = ok & (solver_result == diffrax.RESULTS.successful)
        crossed = crossed & (lane.slot < n)  # idle lanes neither exit nor take an exit slot
        # the rate at the step's end: the solver's FSAL stage (Tsit5, Dopri5) or one more evaluation
        fsal = solver_state[1] if fsal_solver else wide_vf(lane.tnext[None], z1, params_)

        # The muzzle inside the step of the (at most GROUP) lanes that crossed,
        # gathered so that the root find runs on a few lanes only; a lane
        # beyond GROUP in the same iteration discards its step and redoes it,
        # bit for bit, in the next iteration.
        def locate_exits():
            at, valid = _first(crossed, GROUP)
            g = lambda x: x[..., at]  # noqa: E731
            exit_args = (
                lane_at(params_, at),
                valid,
                g(lane.tprev),
                g(lane.tnext),
                g(dense["y0"]),
                g(dense["y1"]),
            )
            if fused_step is None:
                stages = g(dense["k"])
            else:  # XLA's evaluation of the fused step's stages: the same to round-off
                params_at, _, t0_at, t1_at, z0_at, _ = exit_args
                ks = _per_lane(_tsit5_step)(t0_at[None], t1_at[None], z0_at, g(dense["f0"]), params_at)[3]
                stages = jnp.stack(ks)
            # the barriers keep XLA from fusing the gathers into the root find,
            # so that it compiles to the same code whatever the lane count
            exit_args = jax.lax.optimization_barrier((*exit_args, stages))
            ext = jax.lax.optimization_barrier(exit_point(*exit_args))
            put_at = jnp.where(valid, at, n_lanes)
            handled = jnp.zeros_like(crossed).at[put_at].set(True, mode="drop")
            points = tuple(
                base.at[..., put_at].set(e, mode="drop")
                for base, e in zip((lane.tnext, z1, fsal), ext[:3], strict=True)
            )
            found = jnp.ones_like(crossed).at[put_at].set(ext[3], mode="drop")
            return handled, points, found

        # most iterations see no lane cross: then the accepted point is the step's end
        handled, (t_pt, z_pt, dz_pt), found = jax.lax.cond(
            jnp.any(crossed), locate_exits, lambda: (crossed, (lane.tnext, z1, fsal), jnp.ones_like(crossed))
        )
        redo = crossed & ~handled
        crossed = crossed & handled
        keep = keep & ~redo

        maxima = (lane.peak_current, lane.max_abs_x, lane.max_abs_theta)
        (peak_current, max_abs_x, max_abs_theta), monitor = running(
            keep,
            lane.tprev,
            lane.tnext,
            lane.z,
            dense["k0"],
            t_pt,
            z_pt,
            dz_pt,
            maxima,
            lane.monitor,
            params_,
            lanes_thresholds,
        )
        keep_ = lambda new, old: _where_lanes(keep, new, old)  # noqa: E731
        same = lambda new, old: _where_lanes(redo, old, new)  # noqa: E731
        new = dataclasses.replace(
            lane,
            tprev=same(tprev, lane.tprev),
            tnext=same(tnext, lane.tnext),
            z=keep_(z1, lane.z),
            first_step=keep_(jnp.zeros_like(keep), lane.first_step),
            fsal=keep_(fsal, lane.fsal),
            controller_state=same(controller_state, lane.controller_state),
            made_jump=keep_(made_jump, lane.made_jump),
            num_accepted=lane.num_accepted + keep.astype(jnp.int32),
            num_rejected=lane.num_rejected + (~keep & ~redo).astype(jnp.int32),
            peak_current=peak_current,
            max_abs_x=max_abs_x,
            max_abs_theta=max_abs_theta,
            monitor=monitor,
        )

        # outcome of each lane
        finite = jnp.all(jnp.isfinite(new.z), axis=0) & (jnp.all(jnp.isfinite(dz_pt), axis=0) | ~keep)
        failed = (~ok | ~finite | ~lane.sound | (crossed & ~found)) & ~redo
        num_steps = new.num_accepted + new.num_rejected
        code = jnp.where(
            failed,
            ResultCode.FAILED,
            jnp.where(crossed, ResultCode.MUZZLE, jnp.where(tprev >= t_max, ResultCode.NO_EXIT, ResultCode.MAX_STEPS)),
        ).astype(jnp.int32)
        ended = (tprev >= t_max) | (num_steps >= max_steps)
        done = (failed | crossed | (ended & ~redo)) & (lane.slot < n)
        t_end = jnp.where(crossed, t_pt, tprev)
        z_end = _where_lanes(crossed, z_pt, new.z)

        # finished launches write their slot (idle and running lanes write
        # nowhere); most iterations finish none, so this runs only when one does
        def write(out):
            summary, onset = summarise(new, code, t_end, z_end)
            where = jnp.where(done, lane.slot, n)
            rows = results.pack((summary, onset, new.num_accepted, new.num_rejected))
            return out.at[where].set(rows, mode="drop")

        out = jax.lax.cond(jnp.any(done), write, lambda out: out, out)

        # refill up to GROUP idle lanes with the next launches of the batch
        new = dataclasses.replace(new, slot=jnp.where(done, n, lane.slot))
        idle_lanes = new.slot >= n

        def refill(carry):
            new, next_slot = carry
            at, idle = _first(idle_lanes, GROUP)
            fill = idle & (next_slot + jnp.cumsum(idle) - 1 < n)
            new_slot = jnp.where(fill, next_slot + jnp.cumsum(idle) - 1, n).astype(jnp.int32)
            fresh = start_rows(new_slot, batch_rows[jnp.where(fill, new_slot, 0)])
            put = jnp.where(fill, at, n_lanes)
            new = jax.tree_util.tree_map(lambda x, f: x.at[..., put].set(f, mode="drop"), new, fresh)
            return new, (next_slot + jnp.sum(fill)).astype(jnp.int32)

        new, next_slot = jax.lax.cond(
            jnp.any(idle_lanes) & (next_slot < n), refill, lambda carry: carry, (new, next_slot)
        )
        return new, out, next_slot

    # the loop goes on while a lane runs or a launch waits
    def cond(carry):
        return jnp.any(carry[0].slot < n) | (carry[2] < n)

    _, out, _ = jax.lax.while_loop(cond, body, (lanes0, out0, jnp.int32(0)))
    summary, onset, num_accepted, num_rejected = results.unpack(out)
    return BatchResult(summary=summary, gouging=onset, num_accepted=num_accepted, num_rejected=num_rejected)


def _pad(tree, n_to: int):
    """Pad the batch axis to n_to by repeating the last launch."""

    def pad(x):
        extra = n_to - x.shape[0]
        return x if extra == 0 else jnp.concatenate([x, jnp.repeat(x[-1:], extra, axis=0)])

    return jax.tree_util.tree_map(pad, tree)


def _n_devices(devices: int | None, n: int) -> int:
    local = len(jax.local_devices())
    d = local if devices is None else max(1, min(int(devices), local))
    return max(1, min(d, n))


def kernels_by_default() -> bool:
    """Whether `run_batch(fused=None)` uses the compiled lane kernels: only on
    JAX's CPU backend, for which they are built (an XLA FFI call for the host);
    on a GPU or another accelerator the engine runs on XLA's evaluation."""
    return jax.default_backend() == "cpu"


KERNEL_MODES = ("auto", "on", "off")


@functools.lru_cache(maxsize=1)
def kernels_unavailable() -> str | None:
    """Why the compiled lane kernels cannot be used in this process (no C++
    compiler, an unwritable JAXRAIL_KERNEL_DIR, not JAX's CPU backend), or
    None when they can: a one-lane kernel is built and loaded to find out
    (cached in JAXRAIL_KERNEL_DIR after the first time)."""
    if jax.default_backend() != "cpu":
        return f"they are built for JAX's CPU backend, and this process runs on {jax.default_backend()!r}"
    try:
        probe = kernels.lane_kernel(lambda x: 2.0 * x + 1.0, jax.ShapeDtypeStruct((), jnp.float64))
        jax.block_until_ready(probe(jnp.zeros(2)))
    except kernels.KernelUnavailable as e:
        return str(e)
    return None


def resolve_kernels(mode: str | bool | None = "auto") -> bool:
    """Whether a run uses the compiled lane kernels, for `--kernels`: "auto"
    (or None) uses them on JAX's CPU backend where they can be built
    (`kernels_unavailable`), "on" (or True) requires them (InputError, one
    line, where they cannot be used), "off" (or False) runs XLA's
    evaluation. The two agree to round-off, not bit for bit, so an ensemble
    records the answer in its fingerprint."""
    from jaxrail.errors import InputError

    if mode is None or mode is True or mode is False:
        mode = {None: "auto", True: "on", False: "off"}[mode]
    if mode not in KERNEL_MODES:
        raise InputError(f"--kernels must be one of {', '.join(KERNEL_MODES)}, got {mode!r}")
    if mode == "off":
        return False
    why = kernels_unavailable()
    if why is not None and mode == "on":
        raise InputError(f"--kernels on: the compiled lane kernels cannot be used: {why.splitlines()[0]}")
    return why is None


def run_batch(
    params: Params,
    starts: Start,
    *,
    solver: diffrax.AbstractSolver = diffrax.Tsit5(),
    rtol: float = 1e-6,
    atol: float = 1e-9,
    t_max: float = 10e-3,
    max_steps: int = 16384,
    lanes: int = DEFAULT_LANES,
    thresholds: gouging.Thresholds | None = None,
    devices: int | None = None,
    fused: bool | None = None,
    contact_steps: bool = True,
) -> BatchResult:
    """Per-launch results of a batch of launches (leading axis n on every leaf).

    params, starts: batched Params and Start (`broadcast_batch`); solver: an
    explicit diffrax Runge-Kutta solver; rtol, atol, t_max [s], max_steps: as
    `simulate` (max_steps counts the accepted and rejected steps of a launch);
    lanes: launches advanced at once on each device (it changes no result,
    only the speed); thresholds: the gouging criterion (M11; None: its defaults); devices: how
    many local devices share the batch (None: all; on CPU,
    `jaxrail.use_cpu_cores()` first makes one device per core);
    fused: the vector field and the per-step running quantities as
    compiled kernels (`jaxrail._accel.kernels`, 1.4x the throughput,
    docs/performance.md), else XLA's evaluation; the two agree to
    round-off, so a launch's results agree within solver error; None (the
    default): the kernels on JAX's CPU backend only (`kernels_by_default`),
    XLA's evaluation on a GPU; contact_steps: `step_control.step_controller`'s
    (False for solves that are differentiated). Returns a
    BatchResult. A launch that fails is flagged by its summary.result (a
    `ResultCode`) and does not affect the others; no result depends on
    lanes, devices or how a study is cut into batches.
    """
    fused = kernels_by_default() if fused is None else bool(fused)
    return _run_batch(
        params,
        starts,
        solver=solver,
        rtol=rtol,
        atol=atol,
        t_max=t_max,
        max_steps=max_steps,
        lanes=lanes,
        thresholds=thresholds,
        devices=devices,
        fused=fused,
        contact_steps=contact_steps,
    )


@eqx.filter_jit
def _run_batch(
    params, starts, *, solver, rtol, atol, t_max, max_steps, lanes, thresholds, devices, fused, contact_steps
):
    """`run_batch` with `fused` resolved (traced and compiled once per shape and options)."""
    n = jax.tree_util.tree_leaves(starts)[0].shape[0]
    thresholds = gouging.Thresholds() if thresholds is None else thresholds
    d = _n_devices(devices, n)
    solve = functools.partial(
        _solve,
        solver=solver,
        rtol=rtol,
        atol=atol,
        t_max=t_max,
        max_steps=max_steps,
        lanes=lanes,
        thresholds=thresholds,
        fused=fused,
        contact_steps=contact_steps,
    )
    if d == 1:
        return solve(params, starts)
    n_to = -(-n // d) * d
    mesh = jax.sharding.Mesh(np.array(jax.local_devices()[:d]), ("batch",))
    spec = jax.sharding.PartitionSpec("batch")
    sharded = jax.shard_map(solve, mesh=mesh, in_specs=(spec, spec), out_specs=spec, check_vma=False)
    out = sharded(_pad(params, n_to), _pad(starts, n_to))
    return jax.tree_util.tree_map(lambda x: x[:n], out)
