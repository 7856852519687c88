"""The Pareto figure of a taper design (`jaxrail.studies.taper`): mean muzzle
velocity against risk along the gradient path, beside a brute-force sweep of
Delta_d."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def pareto_figure(result, path: str | Path, title: str = "") -> Path:
    import matplotlib.pyplot as plt

    from jaxrail.io.figures import save_figure

    fig, ax = plt.subplots(figsize=(7.5, 4.8), constrained_layout=True)
    sweep = result.sweep
    if sweep:
        v = np.array([p["muzzle_velocity"] for p in sweep])
        r = np.array([p["risk"] for p in sweep])
        ax.plot(v, r, "o-", color="0.4", label="sweep of Delta_d (shape 0)")
        for p in sweep:
            ax.annotate(f"{p['Delta_d'] * 1e3:g} mm", (p["muzzle_velocity"], p["risk"]), fontsize=7,
                        textcoords="offset points", xytext=(3, 3))  # fmt: skip
    v = np.array([p["muzzle_velocity"] for p in result.path])
    r = np.array([p["risk"] for p in result.path])
    ax.plot(v, r, "-", color="C0", lw=0.8)
    sc = ax.scatter(v, r, c=np.arange(len(v)), cmap="viridis", s=18, zorder=3, label="gradient path (Adam iterates)")
    fig.colorbar(sc, ax=ax, label="iteration")
    ax.axvline(result.budget["min_muzzle_velocity"], color="C3", ls="--", lw=1, label="muzzle-velocity budget")
    d = result.design
    chosen = next((p for p in result.path if p["Delta_d"] == d["Delta_d"] and p["shape"] == d["shape"]), None)
    if chosen is not None:
        ax.plot(chosen["muzzle_velocity"], chosen["risk"], "*", ms=14, color="C3",
                label=f"chosen: Delta_d {d['Delta_d'] * 1e3:.3f} mm, shape {d['shape']:+.2f}")  # fmt: skip
    ax.set_xlabel("mean muzzle velocity [m/s]")
    ax.set_ylabel("risk")
    ax.set_yscale("symlog", linthresh=max(float(np.min(r[r > 0])) if np.any(r > 0) else 1e-12, 1e-300))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title(title)
    return save_figure(fig, path)
