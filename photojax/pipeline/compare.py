"""How good a frame's forces are: agreement with the photograph and between the two sides
of shared contacts, and the comparison with PeGS2's solved forces."""
from __future__ import annotations

import math

import numpy as np
import pandas as pd

from photojax.scene import WALL, Contacts, Disks, Forces, Optics

__all__ = ["UNLOADED_INNER", "contact_gap_correction", "disk_interior", "fit_correlation", "forces_correlation",
           "pegs_forces", "per_contact", "two_sided", "two_sided_stats", "unloaded_residual"]

#: fraction of R within which :func:`unloaded_residual` reads a disk (off the rim band)
UNLOADED_INNER = 0.85


def contact_gap_correction(ddf, ci, cj, *, max_frac: float = 0.05) -> float:
    """Radius correction (px) from the gaps of validated disk-disk contacts.

    Disks that carry a force touch, so the centre distance of a validated contact is
    ``r_i + r_j`` of the physical disks; the detected radius (half-way point of the blurred,
    dark rim in the disk image) is systematically smaller, leaving a gap between the rims.
    The point-load model puts each contact at the rim (``R (cos beta, sin beta)``), so that
    gap would place the two sides' loads ~gap/2 apart from the real contact point, where the
    near field (1/r) is steep. Returns half the median gap, clipped to ``[0, max_frac *
    median r]`` (overlaps, as in compressed simulations, leave the radii as detected)."""
    ci, cj = np.asarray(ci), np.asarray(cj)
    dd = cj >= 0
    if not dd.any():
        return 0.0
    x, y, r = (ddf[c].to_numpy(float) for c in ("x", "y", "r"))
    i, j = ci[dd], cj[dd]
    gap = np.hypot(x[i] - x[j], y[i] - y[j]) - r[i] - r[j]
    return float(np.clip(0.5 * np.median(gap), 0.0, max_frac * np.median(r)))


def per_contact(res, slots, ci, cj):
    """(2, 4, C): [side i, side j] x [fn, ft, se_fn, se_ft]."""
    C = len(cj)
    out = np.full((2, 4, C), np.nan)
    if C == 0:
        return out
    arrs = (res.fn, res.ft, res.stderr_fn, res.stderr_ft)
    for q, a in enumerate(arrs):
        a = np.asarray(a, float)
        out[0, q] = a[ci, slots[:, 0]]
        ok = cj >= 0
        out[1, q, ok] = a[cj[ok], slots[ok, 1]]
    return out


def two_sided_stats(a, b) -> dict:
    """Disagreement of two one-sided estimates ``a, b`` (C, 2) = (fn, ft) of the same C
    contacts, each in its own disk's contact frame (where Newton's third law makes them equal):

    * ``median``, ``p90``: of ``|F_a - F_b| / mean(|F_a|, |F_b|)``, the force vectors
      (magnitude and direction);
    * ``magnitude_median``, ``magnitude_p90``: of ``| |F_a| - |F_b| | / max(|F_a|, |F_b|)``,
      magnitudes only: the measure behind PeGS2's quoted 17-30 % on the Step09 sample
      (its solved forces give 25 / 17 / 30 / 23 % on frames 1-4);
    * ``n``: contacts with both estimates finite (a side without data, NaN, is left out)."""
    a = np.asarray(a, float).reshape(-1, 2)
    b = np.asarray(b, float).reshape(-1, 2)
    ok = np.all(np.isfinite(a), 1) & np.all(np.isfinite(b), 1)
    a, b = a[ok], b[ok]
    if len(a) == 0:
        nan = float("nan")
        return {"median": nan, "p90": nan, "magnitude_median": nan, "magnitude_p90": nan, "n": 0}
    fa, fb = np.linalg.norm(a, axis=1), np.linalg.norm(b, axis=1)
    d = np.linalg.norm(a - b, axis=1) / np.maximum(0.5 * (fa + fb), 1e-300)
    m = np.abs(fa - fb) / np.maximum(np.maximum(fa, fb), 1e-300)
    return {"median": float(np.median(d)), "p90": float(np.percentile(d, 90)),
            "magnitude_median": float(np.median(m)), "magnitude_p90": float(np.percentile(m, 90)), "n": int(len(a))}


def two_sided(res, slots, ci, cj):
    """:func:`two_sided_stats` of the shared contacts of the independent fit."""
    v = per_contact(res, slots, ci, cj)
    ok = cj >= 0
    return two_sided_stats(v[0, :2, ok], v[1, :2, ok])


def disk_interior(disks: Disks, shape):
    """Flat indices (int64, (n_px,)) into an image of ``shape`` of the pixels 1 px inside the
    disks' rims."""
    from photojax.forward.render import disk_pixels

    pix = disk_pixels(disks, tuple(shape), pad=-1.0)
    return pix.rows[pix.valid].astype(np.int64) * int(shape[1]) + pix.cols[pix.valid]


def fit_correlation(observed, fitted, disks: Disks, *, interior=None) -> float:
    """Pearson correlation of the observed and fitted images over the disks' pixels
    (``interior``: their flat indices from :func:`disk_interior`, if already known)."""
    idx = disk_interior(disks, np.shape(observed)) if interior is None else interior
    # gathered first (flat takes: several times faster than 2-D fancy indexing), no
    # full-frame float64 copies
    a = np.asarray(observed).ravel().take(idx).astype(float)
    b = np.asarray(fitted).ravel().take(idx).astype(float)
    if a.size < 3 or a.std() == 0 or b.std() == 0:
        return float("nan")
    return float(np.corrcoef(a, b)[0, 1])


def unloaded_residual(observed, fitted, disks: Disks, fit, inner: float = UNLOADED_INNER) -> dict:
    """What no load model explains: the residual of the disks the fit leaves unloaded.

    On a disk with no force (every contact's ``f`` 0, e.g. by the zero-force test of
    ``docs/status.md``) the residual ``observed - fitted`` within ``inner R`` of the centre is
    the image noise alone if the disk is stress-free and evenly transparent; frozen-in stress
    or uneven transmission raise it. Disks with fewer than half of that disc inside the image,
    and those without data, are left out.

    Args:
      observed, fitted: (H, W) the fringe image and the image rendered from the fit.
      disks: the fit's :class:`~photojax.scene.Disks` (centres and radii, px).
      fit: its :class:`~photojax.inverse.FitResult` (``forces.f`` (N, K), ``status``, ``noise`` (N,)).
      inner: the disc read, in units of R.

    Returns:
      ``{"ids": [...], "residual_std": [...], "over_noise": [...], "over_noise_median": x}``:
      the unloaded disks (0-based rows), their residual std (image units) and its ratio to their
      noise estimate, and the median ratio (None without such a disk): about 1 where the
      unloaded disks show only noise.
    """
    from photojax.status import Status

    f = np.nan_to_num(np.asarray(fit.forces.f, float))
    flat = np.all(f == 0.0, axis=1) & (np.asarray(fit.status) != Status.NO_DATA)
    obs, fim = np.asarray(observed), np.asarray(fitted)
    H, W = obs.shape
    cen, rad = np.asarray(disks.centers, float), np.asarray(disks.radii, float)
    ids, std = [], []
    for i in np.nonzero(flat)[0]:
        (x, y), r = cen[i], inner * rad[i]
        y0, y1 = max(int(y - r), 0), min(int(y + r) + 2, H)
        x0, x1 = max(int(x - r), 0), min(int(x + r) + 2, W)
        Y, X = np.ogrid[y0:y1, x0:x1]
        m = (X - x) ** 2 + (Y - y) ** 2 <= r * r
        if m.sum() < 0.5 * math.pi * r * r:
            continue
        ids.append(int(i))
        std.append(float(np.std(obs[y0:y1, x0:x1][m].astype(float) - fim[y0:y1, x0:x1][m])))
    noise = np.asarray(fit.noise, float)
    ratio = [s / noise[i] if noise[i] > 0 else float("nan") for s, i in zip(std, ids)]  # no noise read: NaN
    finite = [v for v in ratio if math.isfinite(v)]
    return {"ids": ids, "residual_std": std, "over_noise": ratio,
            "over_noise_median": float(np.median(finite)) if finite else None}


def forces_correlation(observed, disks: Disks, contacts: Contacts, forces: Forces, optics: Optics) -> float:
    """Correlation with ``observed`` of the image rendered from given forces through the
    forward model, with each disk's brightness and background fitted linearly (the most
    favourable I0 / background for those forces): a fair score for comparing force sets
    (e.g. photojax's against PeGS2's) on the same photograph."""
    from photojax.forward.render import disk_pixels, render

    H, W = np.shape(observed)
    unit = np.asarray(render((H, W), disks, contacts, forces, optics._replace(I0=1.0, background=0.0)))
    pix = disk_pixels(disks, (H, W), pad=-1.0)
    obs = np.asarray(observed, float)
    a_all, b_all = [], []
    for i in range(len(pix.rows)):
        v = pix.valid[i]
        r, c = pix.rows[i][v], pix.cols[i][v]
        s, y = unit[r, c], obs[r, c]
        A = np.stack([s, np.ones_like(s)], -1)
        sol, *_ = np.linalg.lstsq(A, y, rcond=None)
        a_all.append(A @ sol)
        b_all.append(y)
    a = np.concatenate(a_all)
    b = np.concatenate(b_all)
    return float(np.corrcoef(a, b)[0, 1]) if a.std() > 0 and b.std() > 0 else float("nan")


def pegs_forces(adjacency: pd.DataFrame, positions: pd.DataFrame, disks_df: pd.DataFrame, frame: int):
    """PeGS2 solved forces of one frame mapped onto detected disks: ``(Contacts, Forces,
    two_sided)``, ``two_sided`` the :func:`two_sided_stats` of the contacts PeGS2 fitted from
    both sides. ``adjacency``: :func:`photojax.image.io.read_adjacency` (0-based ids);
    ``positions``: tracked centres (``frame, id, x, y, r, edge``, 0-based) whose ids the
    adjacency refers to. Wall contacts point to the wall given by the disk's edge code."""
    from scipy.spatial import cKDTree

    from photojax.scene import pad_contacts

    pos = positions[positions.frame == frame].set_index("id")
    adj = adjacency[adjacency.frame == frame]
    tree = cKDTree(disks_df[["x", "y"]].to_numpy(float))
    _, near = tree.query(pos[["x", "y"]].to_numpy(float))
    idmap = dict(zip(pos.index.to_numpy(), near))
    n = len(disks_df)
    betas = [[] for _ in range(n)]
    partners = [[] for _ in range(n)]
    fl = [[] for _ in range(n)]
    wall_beta = {-1: np.pi, 1: 0.0, -2: -np.pi / 2, 2: np.pi / 2}
    X = disks_df[["x", "y"]].to_numpy(float)
    vals = {}
    for row in adj.itertuples():
        if row.id1 not in idmap:
            continue
        i = idmap[row.id1]
        if row.id2 >= 0:
            if row.id2 not in idmap:
                continue
            j = idmap[row.id2]
            b = math.atan2(X[j, 1] - X[i, 1], X[j, 0] - X[i, 0])
            vals[(int(row.id1), int(row.id2))] = (row.fn, row.ft)
        else:
            e = int(pos.loc[row.id1, "edge"])
            if e not in wall_beta:
                continue
            j, b = WALL, wall_beta[e]
        betas[i].append(b)
        partners[i].append(j)
        fl[i].append((math.hypot(row.fn, row.ft), math.atan2(row.ft, row.fn)))
    contacts, forces = pad_contacts(betas, partners, fl)
    pairs = [(a, vals[(q, p)]) for (p, q), a in vals.items() if (q, p) in vals and p < q]
    two = two_sided_stats([a for a, _ in pairs], [b for _, b in pairs])
    return contacts, forces, two
