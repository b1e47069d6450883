"""Figures: image overlays and force networks (matplotlib, Agg backend).

Pipeline figures (``photojax solve``): :func:`frame_overlay` draws observed | fitted |
force network side by side, the network on top of the photograph with line width
proportional to the contact force.
"""
from __future__ import annotations

import numpy as np


def _mpl():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def draw_force_network(ax, disks_df, contacts_df, *, image=None, max_width: float = 6.0, color="tab:red",
                       wall_color="tab:blue", show_disks: bool = True, walls=None):
    """Force chains on ``ax``: one segment per contact from centre to centre (walls: from the
    centre to the contact point), width ~ |F| (largest force = ``max_width`` points)."""
    from matplotlib.collections import LineCollection
    from matplotlib.patches import Circle, Rectangle

    if image is not None:
        ax.imshow(image, cmap="gray", interpolation="nearest")
    x = disks_df["x"].to_numpy(float)
    y = disks_df["y"].to_numpy(float)
    r = disks_df["r"].to_numpy(float)
    if show_disks:
        for xi, yi, ri in zip(x, y, r):
            ax.add_patch(Circle((xi, yi), ri, fill=False, lw=0.4, ec="0.6"))
    if walls is not None:
        x0, y0, x1, y1 = walls
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, lw=0.8, ec=wall_color, ls="--"))
    if contacts_df is None or len(contacts_df) == 0:
        return ax
    c = contacts_df
    if "id1" in c and "id2" in c:  # one segment per physical contact
        dd = c[c.id2 >= 0]
        key = np.minimum(dd.id1, dd.id2).astype(np.int64) * (len(x) + 1) + np.maximum(dd.id1, dd.id2)
        dd = dd.assign(_k=key.to_numpy()).groupby("_k", as_index=False).agg(
            id1=("id1", "first"), id2=("id2", "first"), f=("f", "mean"))
        ww = c[c.id2 < 0]
    f_all = np.concatenate([dd.f.to_numpy(float), ww.f.to_numpy(float)])
    fmax = np.nanmax(np.abs(f_all)) if f_all.size and np.isfinite(f_all).any() else 1.0
    fmax = fmax if fmax > 0 else 1.0
    i1, i2 = dd.id1.to_numpy(int), dd.id2.to_numpy(int)
    segs = np.stack([np.stack([x[i1], y[i1]], -1), np.stack([x[i2], y[i2]], -1)], 1)
    ax.add_collection(LineCollection(segs, linewidths=max_width * np.abs(dd.f.to_numpy(float)) / fmax,
                                     colors=color, capstyle="round"))
    if len(ww):
        i = ww.id1.to_numpy(int)
        b = ww.beta.to_numpy(float)
        segs = np.stack([np.stack([x[i], y[i]], -1), np.stack([x[i] + r[i] * np.cos(b), y[i] + r[i] * np.sin(b)], -1)], 1)
        ax.add_collection(LineCollection(segs, linewidths=max_width * np.abs(ww.f.to_numpy(float)) / fmax,
                                         colors=wall_color, capstyle="round"))
    return ax


def frame_overlay(observed, fitted, disks_df, contacts_df, path=None, *, title: str | None = None, walls=None,
                  dpi: int = 110, max_px: int = 1400):
    """Three panels: observed fringe image | fitted (rendered) image | force network drawn
    on the observed image. Saved to ``path`` (atomically) when given; returns the figure."""
    plt = _mpl()
    H, W = np.shape(observed)
    scale = min(1.0, max_px / max(H, W))
    fig_w = 3 * W * scale / dpi + 0.6
    fig, axes = plt.subplots(1, 3, figsize=(fig_w, H * scale / dpi + 0.6), dpi=dpi)
    lo, hi = np.nanpercentile(observed, [0.5, 99.5])
    for ax, im, t in ((axes[0], observed, "observed"), (axes[1], fitted, "fitted")):
        ax.imshow(im, cmap="gray", vmin=lo, vmax=hi, interpolation="nearest")
        ax.set_title(t, fontsize=8)
    axes[2].imshow(observed, cmap="gray", vmin=lo, vmax=hi, interpolation="nearest")
    draw_force_network(axes[2], disks_df, contacts_df, walls=walls)
    axes[2].set_title("force network (width ~ |F|)", fontsize=8)
    for ax in axes:
        ax.set_xlim(-0.5, W - 0.5)
        ax.set_ylim(H - 0.5, -0.5)
        ax.set_xticks([])
        ax.set_yticks([])
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    if path is not None:
        from .io import atomic_path

        with atomic_path(path) as tmp:
            fig.savefig(tmp, format="png")
        plt.close(fig)
    return fig
