"""Figures: image overlays and force networks (matplotlib, Agg backend).

Pipeline figures (``photojax solve``): :func:`frame_overlay` draws observed | fitted |
residual | force network side by side, the network on top of the photograph with line width
proportional to the contact force.
"""
from __future__ import annotations

import numpy as np


def pyplot():
    """``matplotlib.pyplot`` on the Agg backend (unless a backend is already in use)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path, dpi=None, *, tight: bool = True, compress_level: int = 6):
    """Lay out (``tight``: ``tight_layout``, which draws the figure once more), write ``fig``
    to ``path`` atomically (PNG, zlib ``compress_level`` 0-9) and close it; returns the path."""
    from photojax.files import atomic_path

    if tight:
        fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi, pil_kwargs={"compress_level": int(compress_level)})
    pyplot().close(fig)
    return path


def draw_force_network(ax, disks_df, contacts_df, *, image=None, max_width: float = 6.0, color="tab:red",
                       wall_color="tab:blue", show_disks: bool = True, walls=None):
    """Force chains on ``ax``: one segment per contact from centre to centre (walls: from the
    centre to the contact point), width ~ |F| (largest force = ``max_width`` points)."""
    from matplotlib.collections import EllipseCollection, LineCollection
    from matplotlib.patches import Rectangle

    if image is not None:
        ax.imshow(image, cmap="gray", interpolation="nearest")
    x = disks_df["x"].to_numpy(float)
    y = disks_df["y"].to_numpy(float)
    r = disks_df["r"].to_numpy(float)
    if show_disks:
        # one collection of circles in data units (a Circle patch per disk costs ~0.1 ms each
        # to create; per-patch add_patch updates the data limits 1000s of times)
        ax.add_collection(EllipseCollection(2 * r, 2 * r, np.zeros_like(r), units="xy", offsets=np.stack([x, y], -1),
                                            offset_transform=ax.transData, facecolors="none", edgecolors="0.6",
                                            linewidths=0.4))
    if walls is not None and np.all(np.isfinite(walls)):
        x0, y0, x1, y1 = walls
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, lw=0.8, ec=wall_color, ls="--"))
    elif walls is not None:  # sides without a wall (+-inf): the others only
        x0, y0, x1, y1 = walls
        for v, along in ((x0, "x"), (x1, "x"), (y0, "y"), (y1, "y")):
            if np.isfinite(v):
                (ax.axvline if along == "x" else ax.axhline)(v, lw=0.8, color=wall_color, ls="--")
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


def _residual_limit(residual) -> float:
    """Symmetric colour limit of a residual panel: its 99th percentile of |r| (1 if empty)."""
    r = np.abs(np.asarray(residual, float))
    r = r[np.isfinite(r)]
    v = float(np.percentile(r, 99)) if r.size else 0.0
    return v if v > 0 else 1.0


def frame_overlay(observed, fitted, disks_df, contacts_df, path=None, *, title: str | None = None, walls=None,
                  dpi: int = 110, max_px: int = 1400):
    """Four panels: observed fringe image | fitted (rendered) image | residual (observed -
    fitted, blue negative, red positive, limits +-99th percentile of |residual|) | force
    network drawn on the observed image. Saved to ``path`` (atomically) when given; returns
    the figure."""
    plt = pyplot()
    H, W = np.shape(observed)
    scale = min(1.0, max_px / max(H, W))
    fig, axes = plt.subplots(1, 4, figsize=(4 * W * scale / dpi + 0.8, H * scale / dpi + 0.6), dpi=dpi)
    # the panels are drawn at most max_px wide: resample the images once (area average) and
    # keep pixel coordinates through the extent, instead of letting matplotlib resample
    # full-size arrays several times
    ext = (-0.5, W - 0.5, H - 0.5, -0.5)
    residual = np.asarray(observed, np.float32) - np.asarray(fitted, np.float32)
    if scale < 1.0:
        import cv2

        size = (max(1, int(round(W * scale))), max(1, int(round(H * scale))))
        small = lambda a: cv2.resize(np.nan_to_num(np.asarray(a, np.float32)), size, interpolation=cv2.INTER_AREA)
        observed, fitted, residual = small(observed), small(fitted), small(residual)
    lo, hi = np.nanpercentile(observed, [0.5, 99.5])
    rl = _residual_limit(residual)
    panels = ((observed, "observed", "gray", lo, hi), (fitted, "fitted", "gray", lo, hi),
              (residual, f"residual (observed - fitted, +-{rl:.3g})", "RdBu_r", -rl, rl),
              (observed, "force network (width ~ |F|)", "gray", lo, hi))
    for ax, (im, t, cmap, a, b) in zip(axes, panels):
        ax.imshow(im, cmap=cmap, vmin=a, vmax=b, interpolation="nearest", extent=ext)
        ax.set_title(t, fontsize=8)
    draw_force_network(axes[3], disks_df, contacts_df, walls=walls)
    for ax in axes:
        ax.set_xlim(-0.5, W - 0.5)
        ax.set_ylim(H - 0.5, -0.5)
        ax.set_xticks([])
        ax.set_yticks([])
    if title:
        fig.suptitle(title, fontsize=9)
    fig.subplots_adjust(left=0.005, right=0.995, bottom=0.005, top=0.9 if title else 0.95, wspace=0.02)
    if path is not None:
        # fast zlib level: encoding a paper-scale overlay at the default level took 1.2 s
        save_figure(fig, path, tight=False, compress_level=1)
    else:
        fig.tight_layout()
    return fig


# --------------------------------------------------------------------------- jamming


def _fit_params(summary: dict, key: str) -> dict:
    """The fitted parameters of ``summary[key]`` ({} when absent)."""
    return summary.get(key, {}).get("params", {})


def jamming_power_laws_figure(d, summary: dict, path):
    """The paper's Fig. 2: Z - Zc and P against phi - phi_c (log-log), with (stars) and
    without (diamonds) rattlers, the fitted power laws drawn; ``d``: the converged states
    above phi_c. Writes ``path``; returns it."""
    plt = pyplot()
    x = d.dphi.to_numpy()
    xs = np.geomspace(max(x.min(), 1e-7), x.max(), 100) if len(x) else np.geomspace(1e-5, 1e-1, 100)
    fig, ax = plt.subplots(2, 1, figsize=(5, 7), sharex=True)
    for key, col, mk, lab in (("Z_with_rattlers", "Z", "*", "with rattlers"), ("Z_without_rattlers", "Z_nr", "D", "without rattlers")):
        p = _fit_params(summary, key)
        if p:
            ax[0].loglog(x, d[col] - p["Zc"], mk, ms=4, alpha=0.7, label=f"{lab}: Zc={p['Zc']:.3f}, beta={p['beta']:.3f}")
            ax[0].loglog(xs, p["a"] * xs ** p["beta"], "--" if col == "Z" else "-", color="k", lw=1)
    ax[0].set_ylabel("Z - Zc")
    ax[0].legend(fontsize=7)
    p = _fit_params(summary, "P")
    ax[1].loglog(x, d.P, "o", ms=3, label="P (virial)")
    if "P_cauchy" in d:
        ax[1].loglog(x, d.P_cauchy_disk, "x", ms=3, label="P (Cauchy, disk mean)")
    if p:
        ax[1].loglog(xs, p["b"] * xs ** p["psi"], "k-", lw=1, label=f"psi = {p['psi']:.3f}")
        ax[1].loglog(xs, p["b"] * xs * (xs[-1] ** (p["psi"] - 1)), "k:", lw=1, label="linear")
    ax[1].set_xlabel("phi - phi_c")
    ax[1].set_ylabel("P")
    ax[1].legend(fontsize=7)
    return save_figure(fig, path, dpi=120)


def jamming_observables_figure(dd, path):
    """The paper's Fig. 3: mean overlap, P (virial, Cauchy, walls) and Z against phi - phi_c;
    ``dd``: the converged states. Writes ``path``; returns it."""
    plt = pyplot()
    fig, ax = plt.subplots(3, 1, figsize=(5, 8), sharex=True)
    ax[0].plot(dd.dphi, dd.overlap, "o", ms=3)
    ax[0].set_ylabel("overlap per particle / <R>")
    ax[1].plot(dd.dphi, dd.P, "o", ms=3, label="virial")
    if "P_cauchy" in dd:
        ax[1].plot(dd.dphi, dd.P_cauchy, "s", ms=3, mfc="none", label="Cauchy (Voronoi)")
    if "P_wall" in dd and np.isfinite(dd.P_wall).any():
        ax[1].plot(dd.dphi, dd.P_wall, "^", ms=3, label="walls")
    ax[1].set_ylabel("P")
    ax[1].legend(fontsize=7)
    ax[2].plot(dd.dphi, dd.Z, "*", ms=4, label="Z (rattlers included)")
    ax[2].plot(dd.dphi, dd.Z_nr, "D", ms=3, label="Z (no rattlers)")
    ax[2].set_ylabel("Z")
    ax[2].set_xlabel("phi - phi_c")
    ax[2].legend(fontsize=7)
    return save_figure(fig, path, dpi=120)


def _henkes_chakraborty_panel(ax, d, summary: dict):
    """P against Z (no rattlers) with the Henkes-Chakraborty fit and its bound P = 1.5 Pc."""
    ax.plot(d.Z_nr, d.P, "o", ms=3, label="data")
    p = _fit_params(summary, "henkes_chakraborty")
    if p:
        from photojax.analysis import henkes_chakraborty

        zz = np.linspace(d.Z_nr.min(), d.Z_nr.max(), 200)
        ok = summary["henkes_chakraborty"].get("ok")
        ax.plot(zz, henkes_chakraborty(zz, p["Pc"], p["Zc"], p["C"]), "k-" if ok else "k:",
                label=f"H-C: Pc={p['Pc']:.2e}, Zc={p['Zc']:.2f}, C={p['C']:.2f}"
                      + ("" if ok else f" (FAILED: {summary['henkes_chakraborty'].get('message', '')})"))
        if ok:
            ax.axhline(1.5 * p["Pc"], color="gray", ls=":", label="bound P = 1.5 Pc ((P-Pc)/Pc <= 1/2)")
        if len(d):
            ax.set_ylim(0, 1.15 * max(float(d.P.max()), 1.5 * p["Pc"] if ok else 0.0))
    ax.set_xlabel("Z (no rattlers)")
    ax.set_ylabel("P")
    ax.legend(fontsize=7)


def jamming_pz_rattlers_figure(d, dd, summary: dict, path):
    """The paper's Fig. 4: P against Z (no rattlers) with the Henkes-Chakraborty fit (``d``:
    the converged states above phi_c), and the rattler fraction with its exponential fit
    (``dd``: all converged states). Writes ``path``; returns it."""
    plt = pyplot()
    fig, ax = plt.subplots(1, 2, figsize=(9, 4))
    _henkes_chakraborty_panel(ax[0], d, summary)
    ax[1].semilogy(dd.dphi, dd.rattler_fraction, "o", ms=3)
    p = _fit_params(summary, "rattler_decay")
    if p:
        xx = np.linspace(0, dd.dphi.max(), 100)
        ax[1].semilogy(xx, p["A"] * np.exp(-xx / p["xi"]) + p.get("c", 0.0), "k-", label=f"xi = {p['xi']:.3g}")
        ax[1].legend(fontsize=7)
    ax[1].set_xlabel("phi - phi_c")
    ax[1].set_ylabel("rattler fraction")
    return save_figure(fig, path, dpi=120)


def jamming_figures(df, summary: dict, out_dir, *, prefix: str = "jamming", dphi_max: float = 0.1) -> list:
    """The paper's Fig. 2-4 from a sweep table (:func:`photojax.jamming.observables_table`)
    and its :func:`photojax.jamming.fit_summary`; returns the written PNG paths.

    * ``<prefix>_fig2.png``: :func:`jamming_power_laws_figure`, on the converged states with
      ``0 < phi - phi_c <= dphi_max``;
    * ``<prefix>_fig3.png``: :func:`jamming_observables_figure`;
    * ``<prefix>_fig4.png``: :func:`jamming_pz_rattlers_figure`.
    """
    from pathlib import Path

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    d = df[df.converged & (df.dphi > 0) & (df.dphi <= dphi_max)]
    dd = df[df.converged]
    return [jamming_power_laws_figure(d, summary, out / f"{prefix}_fig2.png"),
            jamming_observables_figure(dd, out / f"{prefix}_fig3.png"),
            jamming_pz_rattlers_figure(d, dd, summary, out / f"{prefix}_fig4.png")]


def time_series(frames_df, path):
    """The run's time series: Z, P, number of contacts and mean contact force against the
    frame number (one panel each), written to ``path`` (PNG); returns the path.

    Args:
      frames_df: the run's ``frames`` table (:class:`photojax.series.tables.RunTables`):
        frame, Z, P (N/m), n_contacts, mean_force (N).
      path: the PNG file (written atomically).
    """
    plt = pyplot()
    df = frames_df.sort_values("frame", kind="stable")
    panels = [("Z", "Z (contacts per disk)"), ("P", "P (N/m)"), ("n_contacts", "contacts"),
              ("mean_force", "mean force (N)")]
    fig, axes = plt.subplots(len(panels), 1, figsize=(7, 7), sharex=True)
    for ax, (col, label) in zip(axes, panels):
        ax.plot(df["frame"].to_numpy(), df[col].to_numpy(float), ".-", lw=1, ms=4)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("frame")
    return save_figure(fig, path, dpi=100)
