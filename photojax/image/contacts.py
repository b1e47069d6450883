"""Contacts: candidates from the disk geometry, validated by the photoelastic signal.

Candidates (the paper's supplement) are pairs whose centre distance is within
``(r1 + r2)(1 +- tol)`` (walls: rim within ``tol * r`` of a wall); each is validated by the
photoelastic signal ``G^2 = |grad I|^2`` averaged in a small patch just inside both rims.
The threshold comes from the image itself (the patch-mean G^2 of the background, i.e. the
noise floor, median + k sigma) and from the forward model (the patch G^2 that a contact of
the smallest force considered produces, rendered through :func:`photojax.forward.render.render`
for the disk's radius, blur and measured brightness); the same model calibration converts
the threshold into a detectable force and gives initial force guesses. After the force fit,
the pipeline drops contacts whose force is zero within its standard error
(:func:`significant_contacts`), except those the geometry says touch (:func:`touching`,
``contacts.keep_touching``): they are kept with the force fitted there, however small.
"""
from __future__ import annotations

import math
import warnings
from typing import NamedTuple

import numpy as np
import pandas as pd

from photojax.image.pixels import sample_bilinear
from photojax.image.settings import ContactSettings
from photojax.scene import WALL, Disks, Optics, pad_contacts

__all__ = ["Candidates", "ContactSignal", "build_contacts", "clear_g2_calibration", "contact_candidates",
           "disk_brightness", "g2_calibration", "g2_image", "initial_force_guess", "model_patch_g2",
           "noise_g2_stats", "patch_g2", "significant_contacts", "touching", "validate_candidates"]


def g2_image(image) -> np.ndarray:
    """``G^2 = |grad I|^2`` with central differences (PeGS's G^2 is the same up to a factor)."""
    a = np.asarray(image, np.float32)
    gx = np.zeros_like(a)
    gy = np.zeros_like(a)
    gx[:, 1:-1] = 0.5 * (a[:, 2:] - a[:, :-2])
    gy[1:-1, :] = 0.5 * (a[2:, :] - a[:-2, :])
    return gx * gx + gy * gy


class Candidates(NamedTuple):
    """Contact candidates: ``i`` (C,), ``j`` (C,) (``WALL`` for walls), ``beta_i`` (C,) the
    contact angle on disk ``i``, ``gap`` (C,) px (negative = overlap), ``wall`` (C,) int
    wall side (0 left, 1 top, 2 right, 3 bottom; -1 for disk pairs)."""

    i: np.ndarray
    j: np.ndarray
    beta: np.ndarray
    gap: np.ndarray
    wall: np.ndarray


def contact_candidates(x, y, r, *, tol: float = 0.1, walls=None, wall_tol: float | None = None) -> Candidates:
    """Pairs with ``(r1 + r2)(1 - tol) <= d <= (r1 + r2)(1 + tol)`` and disks whose rim is
    within ``wall_tol`` (default ``tol * r``) of a wall ``(xmin, ymin, xmax, ymax)``."""
    from scipy.spatial import cKDTree

    x, y, r = (np.asarray(v, float) for v in (x, y, r))
    c = np.stack([x, y], -1)
    I, J, B, G, S = [], [], [], [], []
    if len(x) > 1:
        pairs = np.array(sorted(cKDTree(c).query_pairs(2 * r.max() * (1 + tol))), int).reshape(-1, 2)
        if len(pairs):
            i, j = pairs.T
            d = np.linalg.norm(c[j] - c[i], axis=1)
            s = r[i] + r[j]
            ok = (d >= s * (1 - tol)) & (d <= s * (1 + tol))
            i, j, d, s = i[ok], j[ok], d[ok], s[ok]
            I.append(i), J.append(j), B.append(np.arctan2(y[j] - y[i], x[j] - x[i])), G.append(d - s)
            S.append(np.full(len(i), -1))
    if walls is not None and len(x):
        xmin, ymin, xmax, ymax = walls
        wt = tol * r if wall_tol is None else np.full(len(x), float(wall_tol))
        for side, (dist, beta) in enumerate(((x - r - xmin, np.pi), (y - r - ymin, -np.pi / 2),
                                             (xmax - x - r, 0.0), (ymax - y - r, np.pi / 2))):
            ok = np.abs(dist) <= wt
            k = np.flatnonzero(ok)
            I.append(k), J.append(np.full(len(k), WALL)), B.append(np.full(len(k), beta)), G.append(dist[k])
            S.append(np.full(len(k), side))
    if not I:
        z = np.zeros(0)
        return Candidates(z.astype(int), z.astype(int), z, z, z.astype(int))
    cat = lambda L, t: np.concatenate(L).astype(t) if L else np.zeros(0, t)
    return Candidates(cat(I, int), cat(J, int), cat(B, float), cat(G, float), cat(S, int))


def touching(cand: Candidates, dr: float = 0.0, touch_px: float = 1.0) -> np.ndarray:
    """Candidates the geometry says touch, (C,) bool: the rim gap, after growing every radius
    by the contact-gap correction ``dr`` (px), is at most ``touch_px``:
    ``gap - 2 dr <= touch_px`` for two disks, ``gap - dr <= touch_px`` for a wall."""
    gap = np.asarray(cand.gap, float) - np.where(np.asarray(cand.j) >= 0, 2.0, 1.0) * float(dr)
    return gap <= float(touch_px)


def patch_g2(g2, x, y, r, beta, *, depth: float = 0.2, radius: float = 0.12):
    """Mean G^2 in a circular patch of radius ``radius * r`` centred ``depth * r`` inside
    the rim at angle ``beta``: (C,) arrays in, (C,) out (NaN where the patch is outside the
    image)."""
    x, y, r, beta = (np.atleast_1d(v) for v in np.broadcast_arrays(*(np.asarray(v, float) for v in (x, y, r, beta))))
    n = 9
    o = np.linspace(-1, 1, n)
    ox, oy = np.meshgrid(o, o)
    inc = ox ** 2 + oy ** 2 <= 1
    ox, oy = ox[inc], oy[inc]
    px = x + (1 - depth) * r * np.cos(beta)
    py = y + (1 - depth) * r * np.sin(beta)
    sx = px[:, None] + radius * r[:, None] * ox[None]
    sy = py[:, None] + radius * r[:, None] * oy[None]
    v = sample_bilinear(g2, sx, sy)
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        frac = np.mean(np.isfinite(v), 1)
        m = np.nanmean(v, 1)
    return np.where(frac > 0.5, m, np.nan)


def model_patch_g2(radius_px, forces, optics: Optics, *, depth: float = 0.2, radius: float = 0.12,
                   I0: float = 1.0, background: float = 0.0) -> np.ndarray:
    """Forward-model calibration of :func:`patch_g2`: the patch G^2 next to one contact of a
    diametrally loaded disk of radius ``radius_px`` for each force in ``forces`` (N),
    rendered (with the optics' blur) by :func:`photojax.forward.render.render`.

    ``radius_px`` scalar -> (F,); (Q,) radii -> (Q, F), with ``forces`` (F,) or (Q, F). All
    disks are drawn on one canvas (one cell each, 6 px + the blur's reach apart), so one
    compiled render serves every radius; the canvas is bucketed (cell size to 8 px, rows to a
    power of two) so that frames with similar radii share it."""
    import jax.numpy as jnp

    from photojax.forward.render import render
    from photojax.scene import Forces

    rq = np.atleast_1d(np.asarray(radius_px, float))
    fs = np.atleast_1d(np.asarray(forces, float))
    fs = np.broadcast_to(fs, (len(rq), fs.shape[-1]))
    Q, F = fs.shape
    h = 8 * int(math.ceil((math.ceil(float(rq.max())) + 6 + math.ceil(4 * float(optics.blur_sigma_px))) / 8))
    c = 2 * h + 1
    rows = 1 << max(Q - 1, 0).bit_length()  # padded rows repeat the last radius
    rr = np.concatenate([rq, np.full(rows - Q, rq[-1])])
    ff = np.concatenate([fs, np.repeat(fs[-1:], rows - Q, 0)]).ravel()
    gy, gx = np.meshgrid(np.arange(rows), np.arange(F), indexing="ij")
    cen = np.stack([gx.ravel() * c + h, gy.ravel() * c + h], -1).astype(float)
    rad = np.repeat(rr, F)
    disks = Disks(cen, rad)
    cts, _ = pad_contacts([[0.0, np.pi]] * len(rad), [[WALL, WALL]] * len(rad))
    img = np.asarray(render((rows * c, F * c), disks, cts, Forces(np.stack([ff, ff], -1), np.zeros((len(rad), 2))),
                            optics._replace(I0=I0, background=background), supersample=2, dtype=jnp.float32))
    out = patch_g2(g2_image(img), cen[:, 0], cen[:, 1], rad, 0.0, depth=depth, radius=radius)
    out = out.reshape(rows, F)[:Q]
    return out[0] if np.ndim(radius_px) == 0 else out


class ContactSignal(NamedTuple):
    """Photoelastic validation of candidates (C,) arrays."""

    g2_i: np.ndarray  #: patch G^2 inside disk i
    g2_j: np.ndarray  #: patch G^2 inside disk j (NaN for walls)
    threshold_i: np.ndarray  #: G^2 threshold on disk i's side
    threshold_j: np.ndarray
    valid: np.ndarray  #: bool
    noise_g2: float  #: median patch-mean G^2 of the background (noise floor)
    f_threshold: float  #: median force (N) equivalent to the threshold (forward model)
    f_init: np.ndarray  #: initial force guess from the model calibration (N)


def noise_g2_stats(g2, mask_background, radius_px: float, radius: float = 0.12) -> tuple[float, float]:
    """Median and robust std of the patch-averaged G^2 over background pixels (no disks):
    the noise floor of :func:`patch_g2`, measured on the image itself."""
    import cv2

    g = np.asarray(g2, np.float32)
    m = np.asarray(mask_background, np.float32)
    k = max(int(round(radius * radius_px)), 1)
    ker = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * k + 1, 2 * k + 1)).astype(np.float32)
    ker /= ker.sum()
    num = cv2.filter2D(g * m, -1, ker)
    den = cv2.filter2D(m, -1, ker)
    full = den > 0.999
    if full.sum() < 50:
        vals = g[m > 0]
        if vals.size < 50:
            v = float(np.median(g))
            return v, v
        return float(np.median(vals)), float(np.std(vals) / max(np.sqrt(ker.size), 1))
    vals = (num / np.maximum(den, 1e-6))[full]
    med = float(np.median(vals))
    return med, float(1.4826 * np.median(np.abs(vals - med)))


def disk_brightness(fringe, disks_df: pd.DataFrame) -> np.ndarray:
    """Robust fringe brightness I0 per disk: 99th - 1st percentile of its pixels."""
    from photojax.forward.render import disk_pixels

    a = np.asarray(fringe, np.float32)
    d = Disks(disks_df[["x", "y"]].to_numpy(float), disks_df["r"].to_numpy(float))
    pix = disk_pixels(d, a.shape, pad=-2.0)
    v = np.where(pix.valid, a[np.clip(pix.rows, 0, a.shape[0] - 1), np.clip(pix.cols, 0, a.shape[1] - 1)], np.nan)
    with np.errstate(all="ignore"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            q = np.nanpercentile(v, [1, 99], axis=1)
    out = np.nan_to_num(q[1] - q[0], nan=float(np.nanmedian(q[1] - q[0])) if np.isfinite(q).any() else 1.0)
    return np.maximum(out, 1e-6)


def _image_g2_stats(fringe, disks_df: pd.DataFrame, rmed: float, background_mask, radius: float):
    """:func:`validate_candidates`'s image statistics: the G^2 image, the background mask (no
    disk within 3 px; given or drawn), the background's patch G^2 median and robust std (for
    patches of the median radius ``rmed``), and each disk's brightness."""
    g2 = g2_image(fringe)
    H, W = g2.shape
    x, y, r = (disks_df[k].to_numpy(float) for k in ("x", "y", "r"))
    if background_mask is None:
        import cv2

        cover = np.zeros((H, W), np.uint8)
        for xi, yi, ri in zip(x, y, r):
            cv2.circle(cover, (int(round(xi * 16)), int(round(yi * 16))), int(round((ri + 3) * 16)), 1, -1, shift=4)
        background_mask = cover == 0
    nmed, nstd = noise_g2_stats(g2, background_mask, rmed, radius)
    I0 = disk_brightness(fringe, disks_df) if len(r) else np.zeros(0)
    return g2, background_mask, nmed, nstd, I0


def validate_candidates(fringe, disks_df: pd.DataFrame, cand: Candidates, optics: Optics,
                        settings: ContactSettings = ContactSettings(), *, background_mask=None, depth: float = 0.2,
                        radius: float = 0.12) -> ContactSignal:
    """Validate contact candidates by the photoelastic signal just inside both rims.

    The G^2 threshold of a patch on a disk is the larger of
    (a) the image's noise floor, ``median + settings.k_sigma * std`` of the patch-mean G^2
        measured on background pixels, and
    (b) the forward model's patch G^2 for the smallest force considered,
        ``settings.min_force_fringes`` fringe forces, rendered for that disk's radius, the
        optics' blur and the disk's measured brightness ``I0`` (G^2 scales as I0^2).
    Both disks must pass (a wall contact: its disk); a patch outside the image defers to
    the other side / geometry. Initial forces: the model curve ``patch G^2(f)`` inverted
    at the observed G^2.

    Args:
      fringe: (H, W) fringe image.
      disks_df: disks ``x, y, r`` (N rows, px).
      cand: the candidates (C,) (:func:`contact_candidates`).
      optics: the optics of the forward model.
      settings: ``k_sigma`` and ``min_force_fringes`` (:class:`ContactSettings`).
      background_mask: (H, W) bool, background pixels (default: no disk within 3 px).
      depth, radius: the patch, centred ``depth * r`` inside the rim, radius ``radius * r``.

    Returns:
      :class:`ContactSignal`.
    """
    from photojax.forward.stress import fringe_force

    x, y, r = (disks_df[k].to_numpy(float) for k in ("x", "y", "r"))
    C = len(cand.i)
    n = len(x)
    rvs = np.unique(np.round(r))
    rmed = float(np.median(r)) if n else 30.0
    # the forward-model calibration (a render: compiled on a fresh process's first frame) runs
    # on a thread while the image statistics below are measured
    from photojax import runtime

    with runtime.worker("g2cal") as ex:
        cal = ex.submit(g2_calibration, rvs, optics, depth=depth, radius=radius)
        g2, background_mask, nmed, nstd, I0 = _image_g2_stats(fringe, disks_df, rmed, background_mask, radius)
        cal = cal.result()
    noise_thr = nmed + settings.k_sigma * max(nstd, 1e-12)
    # model threshold per disk
    thr_model = np.zeros(n)
    for rv, (fs, gs) in zip(rvs, cal):  # one render
        sel = np.round(r) == rv
        f_min = settings.min_force_fringes * fringe_force(rv, optics.f_sigma, optics.m_per_px)
        thr_model[sel] = np.interp(f_min, fs, np.maximum.accumulate(gs)) * I0[sel] ** 2
    thr_disk = np.maximum(noise_thr, thr_model)
    jj = np.maximum(cand.j, 0)
    if C:
        gi = patch_g2(g2, x[cand.i], y[cand.i], r[cand.i], cand.beta, depth=depth, radius=radius)
        gj = np.where(cand.j >= 0, patch_g2(g2, x[jj], y[jj], r[jj], cand.beta + np.pi, depth=depth, radius=radius),
                      np.nan)
        ti = thr_disk[cand.i]
        tj = np.where(cand.j >= 0, thr_disk[jj], np.nan)
    else:
        gi = gj = ti = tj = np.zeros(0)
    ok_i = np.where(np.isfinite(gi), gi > ti, True)  # patch outside the image: the other side decides
    ok_j = np.where(np.isfinite(gj), gj > tj, True)
    valid = ok_i & ok_j
    with np.errstate(all="ignore"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            gmean = np.nanmean(np.stack([gi / np.maximum(I0[cand.i], 1e-6) ** 2,
                                         gj / np.maximum(I0[jj], 1e-6) ** 2]), 0) if C else np.zeros(0)
    f_init = initial_force_guess(gmean, r[cand.i] if C else np.zeros(0), optics, depth=depth, radius=radius)
    f_thr = initial_force_guess(np.array([np.median(thr_disk / np.maximum(I0, 1e-6) ** 2)]) if n else np.zeros(1),
                                np.array([rmed]), optics, depth=depth, radius=radius)
    return ContactSignal(gi, gj, ti, tj, valid, nmed, float(f_thr[0]), f_init)

_G2_CAL = {}

def clear_g2_calibration() -> None:
    """Empty the cache of :func:`g2_calibration` (the next call renders again)."""
    _G2_CAL.clear()

def g2_calibration(radius_px, optics: Optics, *, I0: float = 1.0, depth: float = 0.2, radius: float = 0.12,
                   n: int = 12):
    """Forward-model curve ``f -> patch G^2`` (cached) from 0.02 to 3 fringe forces, for the
    radius rounded to 1 px: ``(forces (n,) N, patch G^2 (n,))``. For an array of radii, a list
    of those pairs; every radius not yet cached is rendered in one call (:func:`model_patch_g2`)."""
    from photojax.forward.stress import fringe_force

    key = lambda rv: (round(float(rv), 0), float(optics.f_sigma), float(optics.m_per_px),
                      float(optics.blur_sigma_px), optics.polariscope, round(float(I0), 2), depth, radius)
    todo = sorted({key(rv)[0] for rv in np.atleast_1d(radius_px) if key(rv) not in _G2_CAL})
    if todo:
        u = np.geomspace(0.02, 3.0, n)  # fringe forces
        fs = np.array([u * fringe_force(rv, optics.f_sigma, optics.m_per_px) for rv in todo])  # (Q, n) N
        gs = model_patch_g2(np.array(todo), fs, optics, depth=depth, radius=radius, I0=I0)
        for rv, f, g in zip(todo, fs, gs):
            _G2_CAL[key(rv)] = (f, g)
    if np.ndim(radius_px) == 0:
        return _G2_CAL[key(radius_px)]
    return [_G2_CAL[key(rv)] for rv in np.asarray(radius_px).ravel()]


def initial_force_guess(g2, radius_px, optics: Optics, *, I0: float | None = None, depth: float = 0.2,
                        radius: float = 0.12) -> np.ndarray:
    """Invert the forward-model calibration ``patch G^2(f)`` (monotone part) at observed G^2."""
    g2 = np.asarray(g2, float)
    rr = np.asarray(radius_px, float)
    out = np.zeros(g2.shape)
    if g2.size == 0:
        return out
    I0 = 1.0 if I0 is None else float(I0)
    rvs = np.unique(np.round(rr))
    for rv, (fs, gs) in zip(rvs, g2_calibration(rvs, optics, I0=I0, depth=depth, radius=radius)):
        sel = np.round(rr) == rv
        gm = np.maximum.accumulate(gs)
        out[sel] = np.interp(np.nan_to_num(g2[sel], nan=gm[0]), gm, fs)
    return out


def significant_contacts(f, stderr, *, z: float = 3.0, f_floor: float = 0.0) -> np.ndarray:
    """Model-based check after a fit: True where the force is distinguishable from zero
    (``f > z * stderr`` and ``f > f_floor``)."""
    f = np.asarray(f, float)
    s = np.asarray(stderr, float)
    return (f > z * np.nan_to_num(s, nan=np.inf)) & (f > f_floor)


def build_contacts(n: int, i, j, beta, *, K: int | None = None, dtype=np.float64):
    """Per-disk padded :class:`Contacts` from a contact list; returns ``(Contacts, slots)``
    where ``slots`` (C, 2) gives each contact's (row, column) in disk i and in disk j
    (-1 for walls)."""
    betas = [[] for _ in range(n)]
    partners = [[] for _ in range(n)]
    slots = np.full((len(i), 2), -1, int)
    for c, (a, b, be) in enumerate(zip(i, j, beta)):
        slots[c, 0] = len(betas[a])
        betas[a].append(be)
        partners[a].append(b)
        if b >= 0:
            slots[c, 1] = len(betas[b])
            betas[b].append(be + np.pi if be <= 0 else be - np.pi)
            partners[b].append(a)
    contacts, _ = pad_contacts(betas, partners, K=K, dtype=dtype)
    return contacts, slots
