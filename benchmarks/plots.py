"""Benchmark figures (matplotlib, Agg backend)."""
from __future__ import annotations

import numpy as np

from photojax.plot import pyplot


def speed_vs_error_plot(rows, path=None, *, pepe=None, title: str | None = None):
    """Speed against error of the force fit (benchmarks/speed_vs_error.py).

    Args:
      rows: list of dicts with ``label``, ``s_per_disk``, ``median_err``, ``p95_err``
        (fractions) for photojax settings; the Pareto front (in median error) is drawn.
      pepe: optional list of such dicts for pepe runs (drawn as crosses).
      path: save the figure there (PNG) when given.

    Returns:
      the matplotlib Figure.
    """
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.4), sharex=True)
    for ax, key, name in zip(axes, ("median_err", "p95_err"), ("median", "95th percentile")):
        t = np.array([r["s_per_disk"] for r in rows])
        e = np.array([max(r[key], 1e-6) for r in rows])
        ax.scatter(t, 100 * e, c="tab:blue", s=28, label="photojax settings", zorder=3)
        for r, ti, ei in zip(rows, t, e):
            ax.annotate(r["label"], (ti, 100 * ei), fontsize=6.5, xytext=(3, 3), textcoords="offset points")
        order = np.argsort(t)
        front, best = [], np.inf
        for i in order:
            if e[i] < best:
                front.append(i)
                best = e[i]
        ax.plot(t[front], 100 * e[front], "-", c="tab:blue", lw=1, alpha=0.6, label="Pareto front")
        if pepe:
            for r in pepe:
                ax.scatter([r["s_per_disk"]], [100 * max(r[key], 1e-6)], marker="x", s=60, c="tab:red", zorder=4)
                ax.annotate(r["label"], (r["s_per_disk"], 100 * max(r[key], 1e-6)), fontsize=7, color="tab:red",
                            xytext=(3, -9), textcoords="offset points")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("wall time per disk (s)")
        ax.set_ylabel(f"{name} |F| error (%)")
        ax.grid(True, which="both", alpha=0.25)
    axes[0].legend(fontsize=8, loc="upper right")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=130)
    return fig
