"""Plots of a characterisation, saved as PNG: what a user checks after ``nanoalign characterize``.

- ``characterization_histograms.png``: per axis and voltage, the histogram of the measured
  displacement per pulse with the fitted normal (like the paper's Fig. 7). The bins are one
  encoder count wide and centred on whole counts, because that is all the scale can tell apart;
  (several whole counts per bin for the wide rows); the curve is the fitted moving step Normal(μ, σ) widened by the quantisation (σ² + q²/6) and
  scaled by the moving fraction, so stalls show as the excess in the 0 bin.
- ``characterization_voltage.png``: displacement per pulse against drive voltage, per axis:
  the mean with the 95 % range μ ± 1.96σ as a band, and optional reference rows (the paper's
  Table 1) as markers.

Uses matplotlib's Agg canvas directly (no pyplot, no global backend switch), so it runs on a
headless machine and never opens a window.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from daemon.control.characterize import Z95, CharacterizationResult

__all__ = ["plot_histograms", "plot_displacement_vs_voltage", "plot_characterization"]


def _figure(width_in: float, height_in: float):  # noqa: ANN202 - matplotlib types are optional
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def plot_histograms(result: CharacterizationResult, path: str | Path) -> Path:
    """Histogram + normal fit per (axis, voltage); rows are axes, columns voltages. Returns path."""
    axes_names = result.axes
    ncols = max(len(result.stats[a]) for a in axes_names)
    fig = _figure(2.6 * ncols, 2.4 * len(axes_names))
    grid = fig.subplots(len(axes_names), ncols, squeeze=False)
    q = result.um_per_count
    for i, axis in enumerate(axes_names):
        rows = result.stats[axis]
        for j in range(ncols):
            ax = grid[i][j]
            if j >= len(rows):
                ax.set_visible(False)
                continue
            r = rows[j]
            d_um = result.displacements_um(axis, r.voltage)
            lo, hi = d_um.min(), d_um.max()
            # Whole counts per bin (never split a count), at most ~30 bins.
            per_bin = max(1, math.ceil((hi - lo) / q / 30.0))
            n_bins = math.ceil((math.ceil(hi / q) - math.floor(lo / q) + 1) / per_bin)
            edges = (math.floor(lo / q) - 0.5 + per_bin * np.arange(n_bins + 1)) * q
            ax.hist(d_um, bins=edges, color="0.7", edgecolor="0.4", linewidth=0.4)
            sd_meas = math.sqrt(r.sd_um**2 + q * q / 6.0)
            if sd_meas > 0:
                t = np.linspace(edges[0], edges[-1], 300)
                pdf = np.exp(-0.5 * ((t - r.mean_um) / sd_meas) ** 2) / (sd_meas * math.sqrt(2 * math.pi))
                ax.plot(t, pdf * r.n * (1.0 - r.stall_fraction) * q * per_bin, color="C3", linewidth=1.2)
            ax.set_title(f"{axis} {r.voltage:+.2f} V", fontsize=9)
            ax.text(
                0.02,
                0.97,
                f"n={r.n}\nμ={r.mean_um:+.3f} µm\nσ={r.sd_um:.3f} µm\nstall={r.stall_fraction:.2f}",
                transform=ax.transAxes,
                fontsize=7,
                va="top",
            )
            ax.tick_params(labelsize=7)
            if i == len(axes_names) - 1:
                ax.set_xlabel("displacement per pulse (µm)", fontsize=8)
            if j == 0:
                ax.set_ylabel("pulses", fontsize=8)
    fig.suptitle("Displacement per 30 ms pulse: histogram and normal fit", fontsize=10)
    path = Path(path)
    fig.savefig(path, format="png")
    return path


def plot_displacement_vs_voltage(
    result: CharacterizationResult,
    path: str | Path,
    reference: Mapping[str, Mapping[float, tuple[float, float]]] | None = None,
    reference_label: str = "Table 1",
) -> Path:
    """Mean displacement per pulse vs. voltage with the 95 % band, per axis. Returns path.

    Args:
        reference: optional per axis {voltage: (mean_um, sd_um)} drawn as markers with their
            own 95 % error bars (e.g. ``daemon.paper.TABLE1``).
    """
    axes_names = result.axes
    fig = _figure(5.0 * len(axes_names), 3.8)
    grid = fig.subplots(1, len(axes_names), squeeze=False)[0]
    for ax, axis in zip(grid, axes_names):
        rows = result.stats[axis]
        for side in (-1, 1):
            sel = [r for r in rows if np.sign(r.voltage) == side]
            if not sel:
                continue
            v = np.array([r.voltage for r in sel])
            m = np.array([r.mean_um for r in sel])
            s = np.array([r.sd_um for r in sel])
            ax.fill_between(v, m - Z95 * s, m + Z95 * s, color="C0", alpha=0.25, linewidth=0,
                            label="95 % range (μ ± 1.96σ)" if side == 1 else None)
            ax.plot(v, m, "o-", color="C0", markersize=4, label="measured mean" if side == 1 else None)
        if reference and axis in reference:
            ref = sorted(reference[axis].items())
            rv = np.array([x[0] for x in ref])
            rm = np.array([x[1][0] for x in ref])
            rs = np.array([x[1][1] for x in ref])
            ax.errorbar(rv + 0.015, rm, yerr=Z95 * rs, fmt="s", color="C3", markersize=3, capsize=2,
                        linewidth=0.8, label=f"{reference_label} (95 %)")
        ax.axhline(0.0, color="0.5", linewidth=0.5)
        ax.set_title(f"axis {axis}", fontsize=10)
        ax.set_xlabel("drive voltage (V, paper units)")
        ax.set_ylabel("displacement per pulse (µm)")
        ax.legend(fontsize=7, loc="upper left")
    path = Path(path)
    fig.savefig(path, format="png")
    return path


def plot_characterization(
    result: CharacterizationResult,
    plots_dir: str | Path,
    reference: Mapping[str, Mapping[float, tuple[float, float]]] | None = None,
) -> tuple[Path, Path]:
    """Write both plots into ``plots_dir`` (created if missing); return their paths.

    ``reference`` defaults to the paper's Table 1.
    """
    if reference is None:
        from daemon.paper import TABLE1

        reference = TABLE1
    out = Path(plots_dir)
    out.mkdir(parents=True, exist_ok=True)
    return (
        plot_histograms(result, out / "characterization_histograms.png"),
        plot_displacement_vs_voltage(result, out / "characterization_voltage.png", reference),
    )
