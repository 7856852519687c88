"""Figures of a launch (matplotlib, no screen needed)."""

from __future__ import annotations

import io
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from jaxrail.errors import OutputError, excerpt  # noqa: E402
from jaxrail.io.files import atomic_path, output_failed  # noqa: E402
from jaxrail.solve.results import Solution  # noqa: E402


def figure_formats() -> list[str]:
    """The file formats matplotlib's Agg canvas writes (png, pdf, svg, ...)."""
    import shutil

    from matplotlib.backends.backend_agg import FigureCanvasAgg

    formats = set(FigureCanvasAgg.get_supported_filetypes())
    if shutil.which(matplotlib.rcParams["pgf.texsystem"]) is None:
        formats.discard("pgf")  # LaTeX output needs a TeX installation
    return sorted(formats)


def figure_path(path: str | Path, option: str = "--plot", *, force: bool = False) -> Path:
    """The file a figure asked for as `path` is written to, checked before
    any computing: its suffix names the format (one of `figure_formats`;
    none: PNG, and ".png" is added, so the path reported is the file
    written), and the destination is checked by `files.check_output`."""
    from jaxrail.errors import InputError
    from jaxrail.io.files import check_output

    text = str(path)
    if not text.strip():
        raise InputError(f"{option}: empty file name")
    path = Path(text)
    fmt = path.suffix.lstrip(".").lower()
    if not fmt:
        path = path.with_name(path.name + ".png")
    elif fmt not in figure_formats():
        raise InputError(
            f"{option} {text}: matplotlib cannot write the format {fmt!r} (the file's suffix); "
            f"use one of {', '.join(figure_formats())}"
        )
    return check_output(path, option, force=force)


def save_figure(fig, path: str | Path, dpi: int = 110, colors: int | None = None) -> Path:
    """Write a figure to `path` atomically (its folder made if need be) and
    close it. The format is the path's suffix (matplotlib's; none: PNG);
    `colors` makes a PNG a palette image of that many colours (small files
    for the docs)."""
    path = Path(path)
    try:
        with atomic_path(path) as tmp:
            try:
                if colors is None:
                    fig.savefig(tmp, dpi=dpi, format=path.suffix.lstrip(".").lower() or "png")
                else:
                    from PIL import Image

                    buf = io.BytesIO()
                    fig.savefig(buf, dpi=dpi, format="png")
                    buf.seek(0)
                    with Image.open(buf) as im:
                        im.convert("RGB").quantize(colors=colors).save(tmp, format="PNG", optimize=True)
            except (OSError, OutputError):
                raise
            except Exception as e:  # noqa: BLE001 - a writer that fails otherwise (a missing codec, TeX)
                raise output_failed(path, f"{type(e).__name__}: {excerpt(str(e), 120)[1:-1]}") from None
    finally:
        plt.close(fig)
    return path


def plot_launch(solution: Solution, path: str | Path, title: str = "") -> Path:
    """Current; axial position and speed; lateral position x; rotation theta;
    all against time [ms]."""
    t = np.asarray(solution.ts) * 1e3
    s = solution.states
    fig, axes = plt.subplots(2, 2, figsize=(10, 7), sharex=True)
    ax = axes[0, 0]
    ax.plot(t, np.asarray(s.current) / 1e3, color="C3")
    ax.set_ylabel("current i [kA]")
    ax = axes[0, 1]
    ax.plot(t, np.asarray(s.y), color="C0", label="y [m]")
    ax.set_ylabel("axial position y [m]", color="C0")
    ax2 = ax.twinx()
    ax2.plot(t, np.asarray(s.v_y) / 1e3, color="C1")
    ax2.set_ylabel("axial speed v_y [km/s]", color="C1")
    axes[1, 0].plot(t, np.asarray(s.x) * 1e3, color="C2")
    axes[1, 0].set_ylabel("lateral position x [mm]")
    axes[1, 1].plot(t, np.degrees(np.asarray(s.theta)), color="C4")
    axes[1, 1].set_ylabel("rotation theta [deg]")
    for ax in axes[1]:
        ax.set_xlabel("time [ms]")
    for ax in axes.flat:
        ax.grid(alpha=0.3)
    summ = solution.summary
    if summ.reached:
        outcome = f"muzzle {float(summ.muzzle_velocity):.0f} m/s at {float(summ.exit_time) * 1e3:.3f} ms"
    else:
        from jaxrail.solve.results import ResultCode

        outcome = f"did NOT reach the muzzle ({ResultCode(int(summ.result)).label})"
    fig.suptitle(f"{title}  {outcome}, peak {float(summ.peak_current) / 1e3:.0f} kA".strip())
    fig.tight_layout()
    return save_figure(fig, path)
