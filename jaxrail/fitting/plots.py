"""Figures of a fit: data, fit and residuals of each diagnostic (current,
arrivals, front wear), and the corner plot of posterior draws."""

from __future__ import annotations

import numpy as np

from jaxrail.fitting.least_squares import FitResult
from jaxrail.fitting.problem import Problem


def plot_fit(problem: Problem, result: FitResult, path, title: str = "", intervals: dict | None = None):
    """Data, fit and residuals: current and its residuals against time, arrival
    times and their residuals against probe position, and (with a wear file)
    each corner's measured and fitted wear (M7) with its residual in sigmas.
    intervals: {name: [lo, hi]} (the 95% intervals) for the title."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jaxrail.io.figures import save_figure

    d, pred = problem.data, result.prediction
    t = np.asarray(d.t_current) * 1e3
    i_data, i_fit = np.asarray(d.current) / 1e3, np.asarray(pred.current) / 1e3
    pos, a_data, a_fit = np.asarray(d.positions), np.asarray(d.arrivals) * 1e3, np.asarray(pred.arrivals) * 1e3
    s_i, s_t = float(d.sigma_current) / 1e3, float(d.sigma_arrival) * 1e6
    wear = d.wear.shape[0] > 0
    ncol = 3 if wear else 2
    fig, axes = plt.subplots(
        2, ncol, figsize=(5.5 * ncol, 7), sharex="col", gridspec_kw={"height_ratios": [2, 1]}, squeeze=False
    )
    ax = axes[0, 0]
    ax.plot(t, i_data, ".", ms=2, color="0.6", label="data")
    ax.plot(t, i_fit, color="C3", lw=1.2, label="fit")
    ax.set_ylabel("current [kA]")
    ax.legend(loc="best")
    ax = axes[1, 0]
    ax.plot(t, i_data - i_fit, ".", ms=2, color="C3")
    ax.axhspan(-s_i, s_i, color="C3", alpha=0.15, label="+-1 sigma")
    ax.set_xlabel("time [ms]")
    ax.set_ylabel("data - fit [kA]")
    ax.legend(loc="best")
    ax = axes[0, 1]
    ax.plot(pos, a_data, "o", color="0.4", label="data")
    ax.plot(pos, a_fit, "-", color="C0", label="fit")
    ax.set_ylabel("arrival time [ms]")
    ax.legend(loc="best")
    ax = axes[1, 1]
    ax.errorbar(pos, (a_data - a_fit) * 1e3, yerr=s_t, fmt="o", color="C0", capsize=3)
    ax.axhline(0.0, color="0.5", lw=0.8)
    ax.set_xlabel("probe position [m]")
    ax.set_ylabel("data - fit [us]")
    if wear:
        from jaxrail.fitting.measurement import WEAR_CORNERS

        idx = list(d.wear_index)
        names = [WEAR_CORNERS[k].replace("_", " ") for k in idx]
        w_data, w_sig = np.asarray(d.wear) * 1e6, np.asarray(d.sigma_wear) * 1e6
        w_fit = np.asarray(pred.wear)[idx] * 1e6
        x = np.arange(len(idx))
        ax = axes[0, 2]
        ax.errorbar(x, w_data, yerr=w_sig, fmt="o", color="0.4", capsize=4, label="data +- 1 sigma")
        ax.plot(x, w_fit, "D", color="C2", label="fit")
        ax.set_ylabel("front wear at the muzzle [um]")
        ax.set_xlim(-0.5, len(idx) - 0.5)
        ax.legend(loc="best")
        ax = axes[1, 2]
        ax.bar(x, (w_data - w_fit) / w_sig, color="C2", width=0.4)
        ax.axhspan(-1, 1, color="C2", alpha=0.15)
        ax.set_xticks(x, names)
        ax.set_ylabel("(data - fit) / sigma")
    for ax in axes.flat:
        ax.grid(alpha=0.3)

    def show(n):
        if intervals and intervals.get(n) and None not in intervals[n]:
            lo, hi = intervals[n]
            return f"{n} = {result.estimates[n]:.4g} [{lo:.3g}, {hi:.3g}]"
        return f"{n} = {result.estimates[n]:.4g}"

    est = ", ".join(show(n) for n in result.names if n in ("K_w", "lambda"))
    fig.suptitle(f"{title}  {est}  (reduced chi2 {result.to_dict()['reduced_chi2']:.3f})".strip())
    fig.tight_layout()
    return save_figure(fig, path)


def plot_corner(posterior, path, truths: dict | None = None):
    """Corner plot of NUTS draws (`jaxrail.fitting.posterior.Posterior`): each
    parameter's histogram on the diagonal, pairs of draws below it (log axes
    for log parameters), divergent draws in red; truths {name: value} marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jaxrail.io.figures import save_figure

    names = posterior.names
    p = len(names)
    flat = posterior.values.reshape(-1, p)
    div = posterior.diverging.reshape(-1)
    logs = set(posterior.log_names)
    data = [np.log10(flat[:, k]) if n in logs else flat[:, k] for k, n in enumerate(names)]
    label = [f"log10 {n}" if n in logs else n for n in names]
    fig, axes = plt.subplots(p, p, figsize=(2.4 * p, 2.4 * p), squeeze=False)
    for i in range(p):
        for j in range(p):
            ax = axes[i, j]
            if j > i:
                ax.axis("off")
                continue
            if i == j:
                ax.hist(data[i], bins=30, color="C0", alpha=0.7)
            else:
                ax.plot(data[j][~div], data[i][~div], ".", ms=2, color="C0", alpha=0.4)
                ax.plot(data[j][div], data[i][div], ".", ms=3, color="C3")
            if truths and names[j] in truths:
                tj = truths[names[j]]
                ax.axvline(np.log10(tj) if names[j] in logs else tj, color="k", lw=0.8)
            if i == p - 1:
                ax.set_xlabel(label[j])
            if j == 0 and i > 0:
                ax.set_ylabel(label[i])
    fig.suptitle(
        f"NUTS: {posterior.values.shape[0]} chains x {posterior.values.shape[1]} draws, {int(div.sum())} divergences"
    )
    fig.tight_layout()
    return save_figure(fig, path)
