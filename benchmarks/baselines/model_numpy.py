"""Plain NumPy / SciPy baseline of the armature-dynamics model (docs/model.md M1..M10).

An independent implementation of the equations in docs/model.md, read the way
docs/model_notes.md resolves docs/model.md's open choices. It does not import
jaxrail: it exists to cross-check it and to time it.

Parameters are one flat dict of SI floats (keys as in model_notes.md; the
circuit entries ``t_trigger, C, U0, L_k, R_k`` are NumPy arrays of length K).
The state is the flat vector of model_notes.md:

    [u_1..u_K, i_1..i_K, x, v_x, y, v_y, theta, omega, W_1, W_2]   (2K + 8)

Public API
----------
default_params() -> dict                   M9 defaults
example_params(no) -> dict                 the paper's examples No.01..11 (M10)
critical_velocity(p) -> float              M8 rail critical velocity [m/s]
initial_state(p) -> ndarray                M1 start
rhs(t, y, p, closed=None) -> ndarray       right-hand side dy/dt
solve_scipy(p, rtol=1e-6, atol=1e-9, dense_points=0) -> dict   RK45 run to the muzzle, summary
summarize(ts, ys, p) -> dict               summary quantities from accepted steps
"""

from __future__ import annotations

import copy

import numpy as np
from scipy.integrate import solve_ivp

# Offsets into the lateral/axial block of the state (after the 2K circuit entries).
IX, IVX, IY, IVY, ITH, IOM, IW1, IW2 = range(8)

HUMP_RAILS = ("none", "right", "left", "both")


# --------------------------------------------------------------------------
# Parameters (M9 defaults, M10 examples)
# --------------------------------------------------------------------------
def default_params() -> dict:
    """docs/model.md M9 reference launcher, SI units. Wear, taper and hump off (M10)."""
    K = 12
    ms = 1e-3
    return {
        # M2 power supply: K modules (arrays of length K)
        "t_trigger": np.array([0, 0, 0, 0, 0.5, 0.5, 0.9, 0.9, 1.3, 1.3, 1.7, 1.7]) * ms,  # [s]
        "C": np.full(K, 1.0e-3),  # [F]
        "U0": np.full(K, 11.0e3),  # [V]
        "L_k": np.full(K, 25e-6),  # [H]
        "R_k": np.full(K, 4e-3),  # [Ohm]
        # M2 / M6 / M8 launcher
        "L0": 0.3e-6,  # [H]
        "L_prime": 0.45e-6,  # [H/m]
        "R0": 0.5e-3,  # [Ohm]
        "R_prime": 0.1e-3,  # [Ohm/m]
        "d0": 25e-3,  # rail half spacing, friction lever arm [m]
        "L_b": 3.0,  # barrel length [m]
        # M3 / M4 / M6 armature
        "m": 60e-3,  # [kg]
        "J": 2.2e-5,  # [kg m^2]
        "a": 10e-3,  # half contact length [m]
        "eps": 3e-3,  # mass centre ahead of contact centre [m]
        "rho": 15e-3,  # pressure centre behind mass centre [m]
        "c": 23e-3,  # armature thickness [m]
        "kappa_P": 1.0e-7,  # rear reaction N_P = kappa_P i^2 [N/A^2]
        # M4 contact
        "k_f": 2e8,  # [N/m]
        "k_r": 2e6,  # [N/m] M9 (the arm's geometric value, docs/model_notes.md)
        "Delta_f": 0.0,  # [m]
        "Delta_r": 0.5e-3,  # [m]
        # M5 friction
        "mu_s": 0.25,
        "mu_d": 0.05,
        "lambda": 0.01,  # [s/m]
        # M7 wear
        "wear_enabled": False,
        "K_w": 5e-2,  # Archard coefficient [-]
        "H": 1.2e9,  # armature hardness [Pa]
        # M8 rail
        "E": 115e9,  # [Pa]
        "density": 8900.0,  # [kg/m^3]
        "k_e": 2.7e10,  # foundation modulus [N/m^2]
        "width": 20e-3,  # lateral thickness [m]
        "height": 56e-3,  # [m]
        # M8 taper and hump
        "Delta_d": 0.0,  # half-spacing shrinkage at the muzzle [m]
        "hump_rails": "none",
        "y_h": 1.48,  # [m]
        "tau": 0.03,  # [m]
        "A_h": 0.0,  # [m]
        # M1 start
        "x0": 0.0,  # [m]
        "theta0": 0.0,  # [rad]
        "v_x0": 0.0,  # [m/s]
        "omega0": 0.0,  # [rad/s]
        # model_notes 6: a launch not at the muzzle by t_max ends there
        "t_max": 10e-3,  # [s]
    }


def example_params(no: int) -> dict:
    """The paper's examples No.01..11 (docs/model.md M10); angles given in deg there."""
    p = default_params()
    deg, mm = np.pi / 180.0, 1e-3
    if no == 1:
        p.update(x0=0.0, theta0=0.1 * deg)
    elif no == 2:
        p.update(x0=0.1 * mm, theta0=0.0)
    elif no == 3:
        p.update(hump_rails="right", y_h=0.5, tau=0.3, A_h=0.2 * mm)
    elif 4 <= no <= 11:
        sx, st = {4: (1, 1), 5: (1, -1), 6: (-1, 1), 7: (-1, -1)}.get(no, (1, 1))
        p.update(wear_enabled=True, x0=sx * 0.1 * mm, theta0=st * 0.1 * deg)
        if no == 8:
            p.update(hump_rails="both", y_h=1.48, tau=0.03, A_h=1.0 * mm)
        elif no >= 9:
            p.update(Delta_d={9: 0.5, 10: 1.0, 11: 2.0}[no] * mm)
    else:
        raise ValueError(f"no example No.{no:02d} (1..11)")
    return p


def critical_velocity(p: dict) -> float:
    """M8: v_cr = (4 E I k_e / (rho_r A_r)^2)^(1/4), bending across the rail thickness."""
    A_r = p["width"] * p["height"]
    I_r = p["height"] * p["width"] ** 3 / 12.0
    return (4.0 * p["E"] * I_r * p["k_e"] / (p["density"] * A_r) ** 2) ** 0.25


def initial_state(p: dict) -> np.ndarray:
    """M1 start: u = U0, i = 0, y = v_y = 0, (x, theta, v_x, omega) as given, W = 0."""
    K = len(p["t_trigger"])
    y0 = np.zeros(2 * K + 8)
    y0[:K] = p["U0"]
    y0[2 * K + IX] = p["x0"]
    y0[2 * K + IVX] = p["v_x0"]
    y0[2 * K + ITH] = p["theta0"]
    y0[2 * K + IOM] = p["omega0"]
    return y0


# --------------------------------------------------------------------------
# Physics, one function per docs/model.md section
# --------------------------------------------------------------------------
def _module_rates(b, L_k, L_y, on):
    """M2 closed form: S = sum(b/L_k) / (1 + L(y) sum(1/L_k)), di_k = (b_k - L S)/L_k."""
    S = np.sum(np.where(on, b / L_k, 0.0)) / (1.0 + L_y * np.sum(np.where(on, 1.0 / L_k, 0.0)))
    return np.where(on, (b - L_y * S) / L_k, 0.0)


def circuit_rates(u, i_k, yy, v_y, p, closed):
    """M2 pulsed power: (du_k/dt, di_k/dt) with thyristor and crowbar (notes 1, 2)."""
    i = np.sum(i_k)
    L_y = p["L0"] + p["L_prime"] * yy
    R_y = p["R0"] + p["R_prime"] * yy
    b = np.maximum(u, 0.0) - p["R_k"] * i_k - (R_y + p["L_prime"] * v_y) * i
    di = _module_rates(b, p["L_k"], L_y, closed)
    # Thyristor: a module at (or below) zero current whose current would fall is
    # blocked; S is computed once more over the rest (model_notes 1).
    on = closed & ~((i_k <= 0.0) & (di < 0.0))
    di = _module_rates(b, p["L_k"], L_y, on)
    # Crowbar: the capacitor discharges only while u_k > 0 (model_notes 2).
    du = np.where(u > 0.0, -i_k / p["C"], 0.0)
    return du, di


def propulsion(i, p):
    """M3: propulsion T = L' i^2 / 2 and rear reaction N_P = kappa_P i^2."""
    return 0.5 * p["L_prime"] * i * i, p["kappa_P"] * i * i


def rail_inward(Y, side, p):
    """M8: inward displacement g_R (side 'right') or g_L ('left') at axial position Y."""
    if Y < 0.0:  # behind the breech (model_notes 5)
        return 0.0
    g = p["Delta_d"] * min(Y, p["L_b"]) / p["L_b"]  # tapered bore, both rails
    rails = p["hump_rails"]
    if rails == "both" or rails == side:
        if p["y_h"] <= Y <= p["y_h"] + p["tau"]:
            g += p["A_h"] * np.sin(np.pi * (Y - p["y_h"]) / p["tau"])
    return g


def contact_forces(x, yy, v_y, th, W1, W2, N_P, p):
    """M4: normal forces N_1..N_4 (front-right, front-left, rear-right, rear-left)."""
    eta_f = p["a"] - p["eps"]
    eta_r = -(p["a"] + p["eps"])
    at_rest = (yy <= 0.0) and (v_y <= 0.0)  # interferences before first motion (notes 4)
    D_f = p["Delta_f"] if at_rest else 0.0
    D_r = p["Delta_r"] if at_rest else 0.0
    s = np.sin(th)
    d1 = x - eta_f * s + rail_inward(yy + eta_f, "right", p) - W1 + D_f
    d2 = -x + eta_f * s + rail_inward(yy + eta_f, "left", p) - W2 + D_f
    d3 = x - eta_r * s + rail_inward(yy + eta_r, "right", p) + D_r
    d4 = -x + eta_r * s + rail_inward(yy + eta_r, "left", p) + D_r
    k_f, k_r = p["k_f"], p["k_r"]
    return np.array([max(k_f * d1, 0.0), max(k_f * d2, 0.0), max(k_r * d3 + N_P, 0.0), max(k_r * d4 + N_P, 0.0)])


def friction(N, v_y, T, p):
    """M5: friction D_n on each contact and their total (static while at rest, notes 3)."""
    sum_N = (N[0] + N[1]) + (N[2] + N[3])  # right/left pairs: exactly mirror-symmetric
    if v_y > 0.0:
        mu = p["mu_d"] + (p["mu_s"] - p["mu_d"]) * np.exp(-p["lambda"] * v_y)
        D = mu * N
        return D, (D[0] + D[1]) + (D[2] + D[3])
    F = min(T, p["mu_s"] * sum_N)  # stuck: static friction holds up to mu_s sum N
    D = F * N / sum_N if sum_N > 0.0 else np.zeros(4)
    return D, F


def rhs(t, y, p, closed=None):
    """dy/dt of the state [u, i, x, v_x, y, v_y, theta, omega, W_1, W_2] (M1..M8).

    closed: boolean mask of conducting-capable modules (thyristor fired); by
    default ``t >= t_trigger``. The solvers pass the mask of the current
    inter-trigger segment so that a trigger is a jump time, not a stage event.
    """
    K = len(p["t_trigger"])
    if closed is None:
        closed = t >= p["t_trigger"]
    u, i_k = y[:K], y[K : 2 * K]
    x, v_x, yy, v_y, th, om, W1, W2 = y[2 * K :]
    i = np.sum(i_k)

    du, di = circuit_rates(u, i_k, yy, v_y, p, closed)  # M2
    T, N_P = propulsion(i, p)  # M3
    N = contact_forces(x, yy, v_y, th, W1, W2, N_P, p)  # M4
    D, F = friction(N, v_y, T, p)  # M5

    # M6 equations of motion
    eta_f = p["a"] - p["eps"]
    eta_r = -(p["a"] + p["eps"])
    dv_x = ((N[1] + N[3]) - (N[0] + N[2])) / p["m"]
    dv_y = (T - F) / p["m"]
    if v_y <= 0.0:  # never backwards
        dv_y = max(dv_y, 0.0)
    dom = (
        eta_f * (N[0] - N[1])
        + eta_r * (N[2] - N[3])
        + p["d0"] * ((D[1] + D[3]) - (D[0] + D[2]))
        + T * p["rho"] * np.sin(th)
    ) / p["J"]

    # M7 Archard wear of the front contacts
    if p["wear_enabled"]:
        cw = p["K_w"] * abs(v_y) / (p["H"] * p["a"] * p["c"])
        dW1, dW2 = cw * N[0], cw * N[1]
    else:
        dW1 = dW2 = 0.0

    return np.concatenate([du, di, [v_x, dv_x, v_y, dv_y, om, dom, dW1, dW2]])


# --------------------------------------------------------------------------
# Summary of a run from its accepted steps
# --------------------------------------------------------------------------
def lean_integral(yy, xf, y_lo):
    """Trapezoid integral of x_f dy over y >= y_lo, the first crossing interpolated linearly."""
    total = 0.0
    for n in range(1, len(yy)):
        y_p, y_c = yy[n - 1], yy[n]
        if y_c <= y_lo:
            continue
        f_p, f_c = xf[n - 1], xf[n]
        if y_p < y_lo:
            f_p = f_p + (f_c - f_p) * (y_lo - y_p) / (y_c - y_p)
            y_p = y_lo
        total += 0.5 * (f_p + f_c) * (y_c - y_p)
    return total


def summarize(ts, ys, p, status="muzzle"):
    """Summary quantities from the accepted points ts (n,), ys (2K+8, n)."""
    K = len(p["t_trigger"])
    o = 2 * K
    i_tot = np.sum(ys[K:o], axis=0)
    x, th, yy, vy = ys[o + IX], ys[o + ITH], ys[o + IY], ys[o + IVY]
    eta_f = p["a"] - p["eps"]
    xf = x - eta_f * np.sin(th)  # lateral position of the armature front (M11)
    L_b = p["L_b"]
    v_cr = critical_velocity(p)
    j = np.flatnonzero(vy >= v_cr)
    if len(j) and j[0] > 0:
        j = j[0]
        y_vcr = yy[j - 1] + (yy[j] - yy[j - 1]) * (v_cr - vy[j - 1]) / (vy[j] - vy[j - 1])
    else:
        y_vcr = np.nan
    return {
        "status": status,
        "muzzle_velocity": float(vy[-1]),
        "exit_time": float(ts[-1]),
        "peak_current": float(np.max(i_tot)),
        "x_exit": float(x[-1]),
        "theta_exit": float(th[-1]),
        "wear_right": float(ys[o + IW1, -1]),
        "wear_left": float(ys[o + IW2, -1]),
        "max_abs_x": float(np.max(np.abs(x))),
        "max_abs_theta": float(np.max(np.abs(th))),
        "num_steps": int(len(ts) - 1),
        "lean_mean": float(lean_integral(yy, xf, 0.8 * L_b) / (0.2 * L_b)),
        "y_at_v_cr": float(y_vcr),
    }


# --------------------------------------------------------------------------
# SciPy reference solver
# --------------------------------------------------------------------------
def _pieces(p: dict, method: str, rtol: float, atol: float, extra_events=(), dense_output: bool = False):
    """`rhs` integrated by solve_ivp piece by piece between trigger times from
    the initial state, the set of fired modules fixed per piece (so the
    triggers are jump times), with the muzzle y = L_b as terminal event
    (events[0]) and `extra_events` after it. Yields (t_a, solution) of each
    piece; stops after the piece that reached the muzzle or failed."""
    iy = 2 * len(p["t_trigger"]) + IY
    t_max, L_b = p["t_max"], p["L_b"]

    def muzzle(t, y, *args):
        return y[iy] - L_b

    muzzle.terminal, muzzle.direction = True, 1.0
    breaks = np.unique(np.concatenate([[0.0], p["t_trigger"][p["t_trigger"] < t_max], [t_max]]))
    breaks = breaks[breaks >= 0.0]
    y0 = initial_state(p)
    for t_a, t_b in zip(breaks[:-1], breaks[1:]):
        closed = p["t_trigger"] <= t_a
        sol = solve_ivp(
            rhs,
            (t_a, t_b),
            y0,
            method=method,
            rtol=rtol,
            atol=atol,
            events=[muzzle, *extra_events],
            args=(p, closed),
            dense_output=dense_output,
        )
        yield t_a, sol
        if sol.status != 0:
            return
        y0 = sol.y[:, -1]


def solve_diagnostics(p: dict, positions, dt: float, rtol=1e-9, atol=1e-11):
    """What a launcher's diagnostics would record: `rhs` integrated by SciPy's
    DOP853 piecewise between trigger times (the fired modules fixed per piece,
    as in `solve_scipy`) to the muzzle event. Returns the current [A] every
    `dt` [s] from 0 to the exit, the arrival times [s] at `positions` [m]
    (events y = position; a probe at the muzzle is the muzzle event's time),
    the exit time [s], the front wear W_1, W_2 [m] and v_y [m/s] there."""
    K = len(p["t_trigger"])
    o = 2 * K
    iy = o + IY
    L_b = p["L_b"]
    positions = np.asarray(positions, dtype=float)
    at_muzzle = np.abs(positions - L_b) <= 1e-12 * L_b

    def probe(q):
        def ev(t, y, *args):
            return y[iy] - q

        ev.terminal, ev.direction = False, 1.0
        return ev

    probes = [probe(q) for q in positions[~at_muzzle]]
    pieces, inner, t_exit, z_exit = [], np.full(len(probes), np.nan), None, None
    for t_a, sol in _pieces(p, "DOP853", rtol, atol, probes, dense_output=True):
        if sol.status < 0:
            raise RuntimeError(sol.message)
        pieces.append((t_a, sol.t[-1], sol.sol))
        for k, te in enumerate(sol.t_events[1:]):
            if len(te) and np.isnan(inner[k]):
                inner[k] = te[0]
        if sol.status == 1:
            t_exit, z_exit = float(sol.t_events[0][0]), sol.y_events[0][0]
    if t_exit is None or np.any(np.isnan(inner)):
        raise RuntimeError("the independent launch did not reach the muzzle")
    arrivals = np.full(len(positions), t_exit)
    arrivals[~at_muzzle] = inner
    t = np.arange(0.0, t_exit, dt)
    current = np.empty_like(t)
    for t_a, t_e, f in pieces:
        m = (t >= t_a) & (t <= t_e)
        if m.any():
            current[m] = f(t[m])[K:o].sum(axis=0)
    wear = np.array([z_exit[o + IW1], z_exit[o + IW2]])
    return t, current, arrivals, t_exit, wear, float(z_exit[o + IVY])


def solve_scipy(
    p: dict, rtol: float = 1e-6, atol: float = 1e-9, return_trajectory: bool = False, dense_points: int = 0
):
    """Integrate with solve_ivp(RK45) piecewise between trigger times, to y = L_b.

    Each inter-trigger segment is a separate solve_ivp call with the set of
    fired modules fixed (so trigger times are honoured as jump times); the
    muzzle y = L_b is a terminal event. Returns summarize(...) of the accepted
    steps (plus "t", "y" arrays if return_trajectory).

    dense_points: also sample this many points inside each accepted step from
    RK45's own interpolant, so that the maxima (peak current, max |x|,
    max |theta|) and the lean trapezoid do not hang on where the steps fall
    (sampled at the steps alone, max |x| is low by ~1e-5 of itself at rtol
    1e-11). num_steps still counts the solver's steps.
    """
    p = copy.copy(p)
    for key in ("t_trigger", "C", "U0", "L_k", "R_k"):
        p[key] = np.asarray(p[key], dtype=float)
    y0 = initial_state(p)
    ts, ys = [np.array([0.0])], [y0[:, None]]
    status, nfev, n_steps = "t_max", 0, 0
    for _, sol in _pieces(p, "RK45", rtol, atol, dense_output=dense_points > 0):
        if sol.status < 0:
            status = "failed: " + sol.message
            break
        nfev += sol.nfev
        n_steps += len(sol.t) - 1
        if dense_points > 0:  # the interior points of each step, then its end
            frac = np.arange(1, dense_points + 2) / (dense_points + 1)
            t_seg = (sol.t[:-1, None] + np.diff(sol.t)[:, None] * frac).ravel()
            t_seg[-1] = sol.t[-1]
            ts.append(t_seg)
            ys.append(np.concatenate([sol.sol(t_seg[:-1]), sol.y[:, -1:]], axis=1))
        else:
            ts.append(sol.t[1:])
            ys.append(sol.y[:, 1:])
        if sol.status == 1:
            status = "muzzle"
    ts, ys = np.concatenate(ts), np.concatenate(ys, axis=1)
    out = summarize(ts, ys, p, status)
    out["num_steps"] = n_steps
    out["nfev"] = nfev
    if return_trajectory:
        out["t"], out["y"] = ts, ys
    return out
