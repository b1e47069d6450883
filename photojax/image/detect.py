"""Image -> disks and contacts.

Disks: OpenCV Hough circles (one pass per size class, on a downscaled copy) refined to
sub-pixel precision by fitting a circle to the rim (:func:`refine_circles`). Along rays
from the centre the radial profile of the disk image is sampled (bilinear); rim points are
falling edges (bright inside, dark outside) beyond which the profile comes down to the
background, so rays into a touching neighbour, a wall or off the image give none, located
where the profile crosses half-way between the level just inside and the background. A
consensus stage (RANSAC over circles through three rim candidates, every falling edge
within -35 % / +25 % of the radius being a candidate) takes the circle the most rays
support, so Hough centres ~0.3 r off converge and fringe edges inside a disk, walls and
neighbours do not pull the fit; robust least-squares fits on the rim edge nearest the
circle follow. Duplicates / overlapping detections are resolved by the rim-fit score; disks
cut by the image border are kept and get PeGS edge codes (-1/+1 left/right, -2/+2
top/bottom).

Contacts (the paper's supplement): candidates are pairs whose centre distance is within
``(r1 + r2)(1 +- tol)`` (walls: rim within ``tol * r`` of a wall); each is validated by the
photoelastic signal ``G^2 = |grad I|^2`` averaged in a small patch just inside both rims.
The threshold comes from the image itself (the patch-mean G^2 of the background, i.e. the
noise floor, median + k sigma) and from the forward model (the patch G^2 that a contact of
the smallest force considered produces, rendered through :func:`photojax.forward.render.render` for
the disk's radius, blur and measured brightness); the same model calibration converts the
threshold into a detectable force and gives initial force guesses.
After the force fit, the
pipeline drops contacts whose force is zero within its standard error
(:func:`significant_contacts`).
"""
from __future__ import annotations

import math
import warnings
from typing import NamedTuple, Sequence

import numpy as np
import pandas as pd

from photojax.runtime import disk_blocks
from photojax.scene import WALL, Disks, Optics, pad_contacts

EDGE_LEFT, EDGE_RIGHT, EDGE_TOP, EDGE_BOTTOM = -1, 1, -2, 2


# --------------------------------------------------------------------------- helpers


def to_uint8(image, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    a = np.asarray(image, np.float32)
    if lo is None or hi is None:
        lo, hi = np.percentile(a, [0.5, 99.5])
    return np.clip((a - lo) / max(hi - lo, 1e-12) * 255.0, 0, 255).astype(np.uint8)


def sample_bilinear(image, x, y) -> np.ndarray:
    """Bilinear samples of image at (x, y) (any equal shapes), NaN outside the image."""
    import cv2

    a = np.ascontiguousarray(image, np.float32)
    shp = np.shape(x)
    mx = np.asarray(x, np.float32).reshape(-1, 1)
    my = np.asarray(y, np.float32).reshape(-1, 1)
    out = np.empty(mx.shape, np.float32)
    step = 1 << 20  # cv2.remap needs rows < 2^15 per call when 2-D; chunk a (M, 1) map
    for s in range(0, mx.shape[0], step):
        m1 = mx[s:s + step].reshape(-1, 1)
        m2 = my[s:s + step].reshape(-1, 1)
        n = m1.shape[0]
        w = 1024
        h = -(-n // w)
        pad = h * w - n
        M1 = np.pad(m1[:, 0], (0, pad)).reshape(h, w)
        M2 = np.pad(m2[:, 0], (0, pad)).reshape(h, w)
        v = cv2.remap(a, M1, M2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=float("nan"))
        out[s:s + step, 0] = v.reshape(-1)[:n]
    H, W = a.shape
    out = out.reshape(shp)
    xx = np.asarray(x).reshape(shp)
    yy = np.asarray(y).reshape(shp)
    bad = (xx < 0) | (xx > W - 1) | (yy < 0) | (yy > H - 1)
    out[bad] = np.nan
    return out


def image_levels(image) -> tuple[float, float]:
    """(background, foreground) levels of a disk image: the means of the two Otsu classes."""
    import cv2

    a = np.asarray(image, np.float32)
    lo, hi = np.percentile(a, [0.5, 99.5])
    u8 = to_uint8(a, lo, hi)
    t, _ = cv2.threshold(u8, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    thr = lo + (t + 0.5) / 255.0 * (hi - lo)
    dark = a[a <= thr]
    bright = a[a > thr]
    return float(np.median(dark)) if dark.size else float(lo), float(np.median(bright)) if bright.size else float(hi)


def image_noise(image) -> float:
    """Robust pixel-noise sigma: MAD of horizontal neighbour differences / sqrt(2)."""
    a = np.asarray(image, np.float32)
    d = (a[:, 1:] - a[:, :-1]).ravel()
    return float(1.4826 * np.median(np.abs(d - np.median(d))) / np.sqrt(2.0))


# --------------------------------------------------------------------------- Hough


def hough_circles(image, radius_range: tuple[float, float], *, scale: float | None = None, sensitivity: float = 10.0,
                  min_dist: float | None = None, method: str = "std", levels=None) -> np.ndarray:
    """Hough circle candidates ``(M, 3)`` = ``x, y, r`` (px, full resolution) for radii in
    ``radius_range``. The image is padded (so disks cut by the border can be found) and
    downscaled so that the smallest radius is ~16 px (speed)."""
    import cv2

    rmin, rmax = float(radius_range[0]), float(radius_range[1])
    if not (0 < rmin <= rmax):
        raise ValueError(f"radius range must satisfy 0 < rmin <= rmax, got {radius_range}")
    s = scale if scale is not None else min(1.0, 16.0 / rmin)
    bg, fg = levels if levels is not None else image_levels(image)
    u8 = to_uint8(image, bg - 0.1 * (fg - bg), fg + 0.3 * (fg - bg))
    pad = int(math.ceil(rmax * 0.6)) + 2
    u8 = cv2.copyMakeBorder(u8, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=int(to_uint8(
        np.array([bg]), bg - 0.1 * (fg - bg), fg + 0.3 * (fg - bg))[0]))
    if s != 1.0:
        u8 = cv2.resize(u8, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
    md = (min_dist if min_dist is not None else 1.4 * rmin) * s
    lo_r = max(int(math.floor(rmin * s * 0.93)), 3)
    hi_r = int(math.ceil(rmax * s * 1.07)) + 1
    if method == "alt":
        c = cv2.HoughCircles(cv2.GaussianBlur(u8, (0, 0), 1.0), cv2.HOUGH_GRADIENT_ALT, dp=1.5, minDist=md,
                             param1=120, param2=sensitivity, minRadius=lo_r, maxRadius=hi_r)
    else:
        c = cv2.HoughCircles(cv2.GaussianBlur(u8, (0, 0), 1.5), cv2.HOUGH_GRADIENT, dp=1.0, minDist=md,
                             param1=100, param2=max(10.0, sensitivity), minRadius=lo_r, maxRadius=hi_r)
    if c is None:
        return np.zeros((0, 3))
    c = np.asarray(c, float).reshape(-1, 3) / s
    c[:, :2] -= pad
    return c


# --------------------------------------------------------------------------- sub-pixel rim fit


def _fit_circles(px, py, w, x0, y0, r0, iters: int = 6):
    """Weighted geometric circle fits, vectorised over disks. px, py, w: (N, M)."""
    x, y, r = x0.copy(), y0.copy(), r0.copy()
    for _ in range(iters):
        dx = px - x[:, None]
        dy = py - y[:, None]
        d = np.sqrt(dx * dx + dy * dy) + 1e-12
        res = d - r[:, None]
        J = np.stack([-dx / d, -dy / d, -np.ones_like(d)], -1)  # d res / d(x, y, r)
        Jw = J * w[..., None]
        A = np.einsum("nmi,nmj->nij", Jw, J) + 1e-9 * np.eye(3)
        b = np.einsum("nmi,nm->ni", Jw, res)
        step = -np.linalg.solve(A, b[..., None])[..., 0]
        step = np.where(np.isfinite(step), step, 0.0)
        x, y, r = x + step[:, 0], y + step[:, 1], r + step[:, 2]
    dx = px - x[:, None]
    dy = py - y[:, None]
    res = np.sqrt(dx * dx + dy * dy) - r[:, None]
    return x, y, r, res


class RimFit(NamedTuple):
    x: np.ndarray
    y: np.ndarray
    r: np.ndarray
    rms: np.ndarray  #: rms rim residual, px
    n_valid: np.ndarray  #: rays used
    n_inside: np.ndarray  #: rays whose rim lies inside the image
    contrast: np.ndarray  #: (rim - outside) level / image contrast


def _smooth_profiles(prof):
    """1-2-1 smoothing (twice) along the last axis; NaN (outside the image) propagates."""
    ps = prof.copy()
    for _ in range(2):
        ps[..., 1:-1] = 0.25 * ps[..., :-2] + 0.5 * ps[..., 1:-1] + 0.25 * ps[..., 2:]
    return ps


def _edge_candidates(ps, I_out, tau, d):
    """Falling edges (bright inside, dark outside) of smoothed radial profiles ``ps``
    (M, R, S): local maxima of the outward drop whose drop over +-``d`` samples exceeds
    ``tau`` (M,) and beyond which the profile comes down to (close to) the background
    ``I_out`` (M,) within ``d + 8`` samples -- a rim, not the contact with a touching
    neighbour or a wall. Returns the (M, R, S) mask."""
    S = ps.shape[-1]
    g = np.full_like(ps, np.nan)
    g[..., 1:-1] = ps[..., :-2] - ps[..., 2:]  # > 0 on falling edges
    inner = np.full_like(ps, np.nan)
    outer = np.full_like(ps, np.nan)
    inner[..., d:] = ps[..., :-d]
    outer[..., :-d] = ps[..., d:]
    peak = np.zeros(ps.shape, bool)
    peak[..., 1:-1] = (g[..., 1:-1] >= g[..., :-2]) & (g[..., 1:-1] > g[..., 2:])
    from scipy.ndimage import minimum_filter1d

    # over the forward windows [s + 1, s + L]: the lowest sample (missing ones never count)
    # and whether the first d + 2 are all present (running minima: 3x faster than reducing
    # sliding-window views)
    L = d + 8
    pad = np.concatenate([np.where(np.isnan(ps), np.inf, ps), np.full(ps.shape[:-1] + (L + 1,), np.inf)], -1)
    low = minimum_filter1d(pad, L, axis=-1, mode="nearest")[..., 1 + L // 2:1 + L // 2 + S]
    nfin = minimum_filter1d(np.isfinite(pad).astype(np.uint8), d + 2, axis=-1,
                            mode="nearest")[..., 1 + (d + 2) // 2:1 + (d + 2) // 2 + S] == 1
    with np.errstate(all="ignore"):
        reach = low < I_out[:, None, None] + 0.3 * (inner - I_out[:, None, None])
        return peak & (inner - outer > tau[:, None, None]) & reach & nfin & np.isfinite(inner)


def _subpixel_edges(ps, raw, k, d, I_out):
    """Sub-pixel positions (in samples) of the edges at indices ``k`` (M, R, K) of profiles
    ``raw`` (M, R, S) (``ps`` smoothed): where the raw profile crosses half-way between the
    smoothed level ``d`` samples inside the edge (the rim's own level: a dark or bright
    fringe further in does not move the point) and the disk's background level ``I_out``
    (M,) (a neighbour's blur just outside does not either), two iterations. Returns
    ``pos, ok, top`` (top: the brighter smoothed level ``d`` or ``2 d`` samples inside)."""
    S = ps.shape[-1]
    raw = np.nan_to_num(raw, nan=0.0)
    pos = k.astype(float)
    ok = np.ones(k.shape, bool)
    sl = np.arange(2 * d + 1)
    for _ in range(2):
        pi = np.clip(np.round(pos).astype(int), d, S - 1 - d)
        lv = 0.5 * (np.take_along_axis(ps, pi - d, -1) + I_out.reshape((-1,) + (1,) * (ps.ndim - 1)))
        lo = pi - d
        idx = np.clip(lo[..., None] + sl, 0, S - 1)  # (..., K, 2d+1)
        seg = np.take_along_axis(raw[..., None, :], idx, -1)
        above = seg >= lv[..., None]
        cross = above[..., :-1] & ~above[..., 1:]
        cm = np.where(cross, np.abs(sl[:-1] + 0.5 - d), np.inf)
        c = np.argmin(cm, -1)
        okc = np.isfinite(np.min(cm, -1))
        p0 = np.take_along_axis(seg, c[..., None], -1)[..., 0]
        p1 = np.take_along_axis(seg, (c + 1)[..., None], -1)[..., 0]
        frac = np.clip((p0 - lv) / np.where(p0 - p1 != 0, p0 - p1, 1.0), 0, 1)
        pos = np.where(okc, lo + c + frac, pos)
        ok &= okc & np.isfinite(lv)
    pi = np.round(pos).astype(int)
    top = np.fmax(np.take_along_axis(ps, np.clip(pi - d, 0, S - 1), -1),
                  np.take_along_axis(ps, np.clip(pi - 2 * d, 0, S - 1), -1))
    return pos, ok, top


def _circle3(p1, p2, p3):
    """Circles through three points (..., 2) each: centres (..., 2) and radii (...)."""
    ax, ay = p1[..., 0], p1[..., 1]
    bx, by = p2[..., 0], p2[..., 1]
    cx, cy = p3[..., 0], p3[..., 1]
    den = 2.0 * (ax * (by - cy) + bx * (cy - ay) + cx * (ay - by))
    with np.errstate(all="ignore"):
        a2, b2, c2 = ax * ax + ay * ay, bx * bx + by * by, cx * cx + cy * cy
        ux = (a2 * (by - cy) + b2 * (cy - ay) + c2 * (ay - by)) / den
        uy = (a2 * (cx - bx) + b2 * (ax - cx) + c2 * (bx - ax)) / den
        rr = np.hypot(ax - ux, ay - uy)
    return np.stack([ux, uy], -1), rr


def _consensus_circles(PX, PY, ok, x0, y0, r0, rlo, rhi, tol, u, *, sub: int = 16):
    """RANSAC rim capture of m disks at once: for each disk, the circle through three of its
    candidate rim points that the most rays support (a candidate within ``tol`` px), radius
    in ``[rlo, rhi]`` and centre within 0.45 r0 of the start, over the triples drawn by the
    uniforms ``u`` (m, trials, 3) in [0, 1) (ties broken by the candidates' closeness, then by
    the first trial). Candidates ``PX, PY`` (m, nr, K) px on nr rays (``ok``: a candidate), starts
    ``x0, y0, r0`` (m,), ``tol`` (m,) px. Each disk's points are compacted in ray order
    (``PX[m][ok[m]]``), padded to the block's longest list; ``sub`` disks are scored at a
    time ((sub, trials, P) temporaries). A disk with fewer than 6 points or 6 rays, or no
    admissible triple, is not found. Returns ``x, y, r`` (m,), ``support`` (m,) int (rays)
    and ``found`` (m,) bool. ``tests/test_detect.py`` checks it against a per-disk loop."""
    m, nr, K = PX.shape
    out = (np.zeros(m), np.zeros(m), np.zeros(m), np.zeros(m, np.int64), np.zeros(m, bool))
    flat = ok.reshape(m, -1)
    Pn = flat.sum(1)
    elig = (Pn >= 6) & (ok.any(-1).sum(1) >= 6)
    for b0 in range(0, m, sub):
        sl = slice(b0, min(b0 + sub, m))
        P = max(int(Pn[sl].max()), 1)
        order = np.argsort(~flat[sl], axis=1, kind="stable")[:, :P]  # the points, in ray order
        px = np.take_along_axis(PX[sl].reshape(-1, nr * K), order, 1)
        py = np.take_along_axis(PY[sl].reshape(-1, nr * K), order, 1)
        ray = order // K
        valid = np.arange(P)[None] < Pn[sl, None]
        n_ = np.maximum(Pn[sl], 1)[:, None, None]
        idx = np.minimum((u[sl] * n_).astype(np.int64), n_ - 1)  # (s, T, 3)
        g = lambda v, j: np.take_along_axis(v, idx[..., j], 1)
        q = [np.stack([g(px, j), g(py, j)], -1) for j in range(3)]
        cen, rr = _circle3(*q)  # (s, T, 2), (s, T)
        r3 = [g(ray, j) for j in range(3)]
        distinct = (r3[0] != r3[1]) & (r3[1] != r3[2]) & (r3[0] != r3[2])
        with np.errstate(all="ignore"):
            good = distinct & np.isfinite(rr) & (rr >= rlo) & (rr <= rhi) & \
                (np.hypot(cen[..., 0] - x0[sl, None], cen[..., 1] - y0[sl, None]) <= 0.45 * r0[sl, None])
            dx, dy = px[:, None] - cen[..., :1], py[:, None] - cen[..., 1:]
            res = np.abs(np.sqrt(dx * dx + dy * dy) - rr[..., None])  # (np.hypot: ~10x slower)
        tl = tol[sl, None, None]
        hit = (res < tl) & valid[:, None]  # (s, T, P)
        # rays supporting a trial: a hit that no earlier candidate of its ray (contiguous,
        # at most K of them) has hit already
        first = hit.copy()
        for k in range(1, min(K, P)):
            same = np.zeros(ray.shape, bool)
            same[:, k:] = ray[:, k:] == ray[:, :-k]
            first[..., k:] &= ~(hit[..., :-k] & same[:, None, k:])
        sup = first.sum(-1)
        score = sup + 1e-3 * np.sum(np.where(hit, tl - res, 0.0), -1) / np.maximum(tl[..., 0], 1e-9)
        bt = np.argmax(np.where(good, score, -np.inf), 1)
        at = lambda v: np.take_along_axis(v, bt[:, None], 1)[:, 0]
        out[0][sl], out[1][sl], out[2][sl] = at(cen[..., 0]), at(cen[..., 1]), at(rr)
        out[3][sl] = at(sup)
        out[4][sl] = elig[sl] & good.any(1)
    return out


def _robust_circle_fit(px, py, ok, x, y, r, *, iters: int = 4, k: float = 2.5, floor: float = 0.35):
    """Geometric circle fits with iterative outlier rejection (residual beyond ``k`` robust
    sigmas, MAD, or ``floor`` px), vectorised over disks. Returns ``x, y, r, res, inlier``."""
    w = ok.astype(float)
    for _ in range(iters):
        fit_ok = w.sum(1) >= 6
        xf, yf, rf, res = _fit_circles(np.where(ok, px, 0.0), np.where(ok, py, 0.0), w, x, y, r)
        x, y, r = np.where(fit_ok, xf, x), np.where(fit_ok, yf, y), np.where(fit_ok, rf, r)
        a = np.where(ok, np.abs(res), np.nan)
        with np.errstate(all="ignore"):  # all-NaN rows: warnings filtered by the caller
            s = 1.4826 * np.nanmedian(a, 1)
        s = np.nan_to_num(s, nan=floor)
        w = (ok & (np.abs(res) < np.maximum(k * s, floor)[:, None])).astype(float)
    dx = px - x[:, None]
    dy = py - y[:, None]
    res = np.sqrt(dx * dx + dy * dy) - r[:, None]
    return x, y, r, res, w > 0


def _profiles(a, x, y, r, ct, st, rho):
    R = r[:, None, None] + rho[None, None, :]
    return sample_bilinear(a, x[:, None, None] + R * ct[None, :, None], y[:, None, None] + R * st[None, :, None])


def _row_nanpercentile(v, q):
    """``np.nanpercentile(v, q, axis=1)`` of a 2-D array, the same numbers: rows without
    NaN in one vectorised call (NumPy's nanpercentile loops over rows in Python), the
    others row by row."""
    out = np.empty(v.shape[0], v.dtype if v.dtype.kind == "f" else np.float64)
    nan = np.isnan(v).any(1)
    if (~nan).any():
        out[~nan] = np.percentile(v[~nan], q, axis=1)
    if nan.any():
        with np.errstate(all="ignore"):  # all-NaN rows: warnings filtered by the caller
            out[nan] = np.nanpercentile(v[nan], q, axis=1)
    return out


def _outer_level(prof, rho, w_out, bg, C):
    """Background level next to each disk: 10th percentile of the profiles' outer part."""
    M = prof.shape[0]
    q = _row_nanpercentile(prof[..., rho > 0.5 * w_out].reshape(M, -1), 10)
    return np.where(np.isfinite(q), np.minimum(q, bg + 0.5 * C), bg)


def _rim_edges(a, x, y, r, ct, st, rho, w_out, bg, C, tau, d):
    """Radial profiles around circles ``x, y, r`` (M,) on rays ``ct, st`` at offsets ``rho``
    from the rim: ``(raw, smoothed, background level (M,), falling-edge mask)``."""
    prof = _profiles(a, x, y, r, ct, st, rho)
    ps = _smooth_profiles(prof)
    I_out = _outer_level(prof, rho, w_out, bg, C)
    return prof, ps, I_out, _edge_candidates(ps, I_out, tau, d)


def refine_circles(image, circles, *, n_rays: int | None = None, width: float | None = None, levels=None,
                   passes: int = 2, radius_bounds=None, capture: bool = True, noise: float | None = None,
                   seed: int = 0, workers: int | None = None) -> RimFit:
    """Sub-pixel refinement of circle candidates ``(M, 3)`` on a disk image (bright disks
    on a darker background).

    Rim points are falling edges along rays from the centre (:func:`_edge_candidates`) at
    sub-pixel precision (:func:`_subpixel_edges`). ``capture``: first, every falling edge
    within -35 % / +25 % of the radius is a candidate and the circle most rays support is
    found by RANSAC (:func:`_consensus_circles`, radius within ``radius_bounds`` +- 10 %), so a
    start ~0.3 r off converges and fringes, walls and neighbours do not pull the fit. Then
    ``passes`` robust least-squares fits on the edge nearest to the circle in bands of
    +-max(5 px, 6 % r) and +-5 px. Disks are refined in blocks on ``workers`` threads
    (default: the CPU count); each disk's answer depends on its own rim and ``seed`` only.
    """
    # the block threads share the process's warning filters (catch_warnings is not
    # thread-safe): all-NaN rims (rays off the image) are expected, filtered once here
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return _refine_circles(image, circles, n_rays=n_rays, width=width, levels=levels, passes=passes,
                               radius_bounds=radius_bounds, capture=capture, noise=noise, seed=seed,
                               workers=workers)


def _refine_circles(image, circles, *, n_rays, width, levels, passes, radius_bounds, capture, noise, seed,
                    workers) -> RimFit:
    """:func:`refine_circles` (its arguments), with RuntimeWarnings filtered by the caller."""
    a = np.asarray(image, np.float32)
    c = np.asarray(circles, float).reshape(-1, 3)
    M = len(c)
    if M == 0:
        z = np.zeros(0)
        return RimFit(z, z, z, z, z.astype(int), z.astype(int), z)
    bg, fg = levels if levels is not None else image_levels(a)
    C = max(fg - bg, 1e-12)
    noise = image_noise(a) if noise is None else float(noise)
    x, y, r = c[:, 0].copy(), c[:, 1].copy(), c[:, 2].copy()
    if radius_bounds is not None:
        r = np.clip(r, *radius_bounds)
    rb = radius_bounds if radius_bounds is not None else (float(r.min()), float(r.max()))
    nr = n_rays or int(np.clip(2 * np.pi * np.median(r) / 2.5, 48, 180))
    th = np.linspace(0, 2 * np.pi, nr, endpoint=False)
    ct, st = np.cos(th), np.sin(th)
    H, W = a.shape
    step = 0.5
    d = 6  # samples (3 px) either side of an edge
    tau = np.full(M, max(0.1 * C, 6.0 * noise))
    found = np.ones(M, bool)
    if capture:
        K = 4
        trials = 300
        u = np.random.default_rng(seed).random((M, trials, 3))  # RANSAC draws, per disk
        rmed = float(np.median(r))
        w_in, w_out = max(8.0, 0.35 * rmed), max(8.0, 0.25 * rmed)
        rho = np.arange(-w_in, w_out + 1e-9, step)

        def capture_block(sl_):
            xs, ys, rs = x[sl_], y[sl_], r[sl_]
            prof, ps, I_out, cand = _rim_edges(a, xs, ys, rs, ct, st, rho, w_out, bg, C, tau[sl_], d)
            # the K outermost candidates per ray
            S = len(rho)
            key = np.where(cand, -np.arange(S), 1)  # candidates sort first, outermost first
            kk = np.argsort(key, -1, kind="stable")[..., :K]
            okk = np.take_along_axis(cand, kk, -1)
            pos, oks, _ = _subpixel_edges(ps, prof, kk, d, I_out)
            okk &= oks
            Rr = rs[:, None, None] + rho[0] + pos * step  # (m, nr, K) radius along the ray
            PX = xs[:, None, None] + Rr * ct[None, :, None]
            PY = ys[:, None, None] + Rr * st[None, :, None]
            tol = np.maximum(1.5, 0.012 * rs)
            return _consensus_circles(PX, PY, okk, xs, ys, rs, 0.9 * rb[0], 1.1 * rb[1], tol, u[sl_])

        blocks, run = disk_blocks(M, 64, workers, name="photojax-detect")
        for sl_, (xc, yc, rc, _, fc) in zip(blocks, run(capture_block, blocks)):
            found[sl_] = fc
            x[sl_], y[sl_], r[sl_] = np.where(fc, xc, x[sl_]), np.where(fc, yc, y[sl_]), np.where(fc, rc, r[sl_])
    passes = max(int(passes), 1)
    blocks, run = disk_blocks(M, max(64, -(-M // 4)), workers, name="photojax-detect")
    for it in range(passes):
        if width is not None:
            w_in = w_out = float(width)
        else:
            w_in = w_out = max(5.0, 0.06 * float(np.median(r))) if it < passes - 1 else 5.0
        rho = np.arange(-w_in, w_out + 1e-9, step)

        def fit_block(sl_):
            xb, yb, rb_ = x[sl_], y[sl_], r[sl_]
            prof, ps, I_out, cand = _rim_edges(a, xb, yb, rb_, ct, st, rho, w_out, bg, C, tau[sl_], d)
            k = np.argmin(np.where(cand, np.abs(rho)[None, None, :], np.inf), -1)
            ok = cand.any(-1)
            pos, oks, top = _subpixel_edges(ps, prof, k[..., None], d, I_out)
            pos, top = pos[..., 0], top[..., 0]
            ok &= oks[..., 0]
            rc = rho[0] + pos * step
            ex = xb[:, None] + rb_[:, None] * ct[None]
            ey = yb[:, None] + rb_[:, None] * st[None]
            n_inside = ((ex >= 0) & (ex <= W - 1) & (ey >= 0) & (ey <= H - 1)).sum(1)
            R0 = rb_[:, None] + np.where(ok, rc, 0.0)
            px = xb[:, None] + R0 * ct[None]
            py = yb[:, None] + R0 * st[None]
            x1, y1, r1, res, inl = _robust_circle_fit(px, py, ok, xb, yb, rb_)
            shift = np.hypot(x1 - xb, y1 - yb) + np.abs(r1 - rb_)
            sane = (shift < np.maximum(6.0, 0.15 * rb_)) & (inl.sum(1) >= 6) & (r1 > 0)
            return (np.where(sane, x1, xb), np.where(sane, y1, yb), np.where(sane, r1, rb_), res, inl, sane,
                    top, I_out, n_inside)

        parts = run(fit_block, blocks)
        x, y, r, res, inl, sane, top, I_out, n_inside = (np.concatenate(v) for v in zip(*parts))
    inl &= (found & sane)[:, None]  # a capture without consensus or a last fit that jumped: no rim
    wgt = inl.astype(float)
    rms = np.sqrt(np.sum(wgt * res ** 2, 1) / np.maximum(wgt.sum(1), 1))
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        I_in = np.nanmedian(np.where(inl, top, np.nan), 1)
    contrast = np.nan_to_num((I_in - I_out) / C, nan=0.0)
    return RimFit(x, y, r, rms, wgt.sum(1).astype(int), n_inside, contrast)


# --------------------------------------------------------------------------- disks


def edge_codes(x, y, r, bounds, tol: float = 1.0) -> np.ndarray:
    """PeGS edge codes: -1/+1 left/right, -2/+2 top/bottom for disks within ``tol`` px of
    (or cut by) the bounds ``(xmin, ymin, xmax, ymax)``; the largest penetration wins."""
    x, y, r = (np.asarray(v, float) for v in (x, y, r))
    xmin, ymin, xmax, ymax = bounds
    pen = np.stack([xmin - (x - r), (x + r) - xmax, ymin - (y - r), (y + r) - ymax], -1)
    codes = np.array([EDGE_LEFT, EDGE_RIGHT, EDGE_TOP, EDGE_BOTTOM])
    if pen.size == 0:
        return np.zeros(0, int)
    k = np.argmax(pen, 1)
    return np.where(pen.max(1) > -tol, codes[k], 0).astype(int)


def resolve_overlaps(x, y, r, score, max_overlap: float = 0.15) -> np.ndarray:
    """Indices kept after removing duplicates: of two circles overlapping by more than
    ``max_overlap`` of the smaller diameter, the one with the lower score goes."""
    from scipy.spatial import cKDTree

    n = len(x)
    if n == 0:
        return np.zeros(0, int)
    c = np.stack([x, y], -1)
    order = np.argsort(-np.asarray(score), kind="stable")
    tree = cKDTree(c)
    keep = np.ones(n, bool)
    rmax = float(np.max(r))
    for i in order:
        if not keep[i]:
            continue
        for j in tree.query_ball_point(c[i], r[i] + rmax):
            if j == i or not keep[j]:
                continue
            d = np.hypot(*(c[i] - c[j]))
            ov = r[i] + r[j] - d
            if ov > max_overlap * 2 * min(r[i], r[j]):
                keep[j] = False
    return np.flatnonzero(keep)


def find_disks(disk_image, radius_ranges: Sequence[Sequence[float]], *, sensitivity: float = 10.0,
               method: str = "std",
               bounds=None, edge_tol: float = 2.0, min_valid_fraction: float = 0.25, max_overlap: float = 0.15,
               refine: bool = True, second_pass: bool = True, hough_px: float = 24.0,
               min_contrast: float = 0.2, levels=None) -> pd.DataFrame:
    """Detect disks: Hough per size class, sub-pixel rim fit, duplicates resolved.

    Args:
      disk_image: (H, W) float, bright disks on a darker background.
      radius_ranges: list of ``(rmin, rmax)`` px, one per size class (bidisperse: two).
      bounds: ``(xmin, ymin, xmax, ymax)`` for edge codes (default the image frame).
      hough_px: the Hough transform runs on a copy downscaled so that the smallest radius
        is about this many pixels (speed); larger is slower and finds more.
      min_contrast: a disk's rim-outside level difference must exceed this fraction of
        the image's contrast (and 8 noise sigmas). Where one channel carries the disks and
        the fringes the bright fringes set the image's contrast and the rim of a dark,
        unloaded disk is ~0.25 of it (the PeGS hopper image).
      levels: ``(background, foreground)`` of the image if already known
        (:func:`image_levels`).
    Returns:
      DataFrame ``x, y, r, edge, rim_rms, rim_rays, score`` sorted by (y, x), index = id.
    """
    a = np.asarray(disk_image, np.float32)
    if a.ndim != 2:
        raise ValueError(f"disk image must be 2-D (one channel), got shape {a.shape}")
    if a.size == 0:
        raise ValueError("disk image is empty")
    ranges = [tuple(map(float, rr)) for rr in radius_ranges]
    if not ranges:
        raise ValueError("radius_ranges must hold at least one (rmin, rmax) pair")
    levels = image_levels(a) if levels is None else tuple(map(float, levels))
    noise = image_noise(a)
    min_contrast = max(min_contrast, 8.0 * noise / max(levels[1] - levels[0], 1e-12))
    cand = []
    for rr in ranges:
        c = hough_circles(a, rr, sensitivity=sensitivity, method=method, scale=min(1.0, hough_px / rr[0]),
                          levels=levels)
        c[:, 2] = np.clip(c[:, 2], rr[0], rr[1])  # a radius at the Hough's search bound is no estimate
        cand.append(c)
    cand = np.concatenate(cand) if cand else np.zeros((0, 3))
    H, W = a.shape
    rb = (min(rr[0] for rr in ranges), max(rr[1] for rr in ranges))
    if len(cand) == 0:
        return _empty_disks()
    if refine:
        fit = refine_circles(a, cand, levels=levels, radius_bounds=rb, noise=noise)
        x, y, r = fit.x, fit.y, fit.r
        frac = fit.n_valid / np.maximum(fit.n_inside, 1)
        lo = min(rr[0] for rr in ranges) * 0.85
        hi = max(rr[1] for rr in ranges) * 1.15
        good = (frac >= min_valid_fraction) & (fit.contrast > min_contrast) & (r >= lo) & (r <= hi)
        score = frac * fit.contrast / (1.0 + fit.rms)
        rms, rays = fit.rms, fit.n_valid
    else:
        x, y, r = cand.T
        good = np.ones(len(x), bool)
        score = np.ones(len(x))
        rms, rays = np.zeros(len(x)), np.zeros(len(x), int)
    # centre inside the image (disks may be cut by the border)
    good &= (x >= -0.5 * r) & (x <= W - 1 + 0.5 * r) & (y >= -0.5 * r) & (y <= H - 1 + 0.5 * r)
    idx = np.flatnonzero(good)
    keep = idx[resolve_overlaps(x[idx], y[idx], r[idx], score[idx], max_overlap)]
    if refine and second_pass:
        # disks Hough missed: uncovered foreground blobs, seeded at their distance-transform maxima
        seeds = _uncovered_seeds(a, levels, x[keep], y[keep], r[keep], lo, hi)
        if len(seeds):
            f2 = refine_circles(a, seeds, levels=levels, radius_bounds=rb, noise=noise)
            frac2 = f2.n_valid / np.maximum(f2.n_inside, 1)
            good2 = (frac2 >= min_valid_fraction) & (f2.contrast > min_contrast) & (f2.r >= lo) & (f2.r <= hi)
            good2 &= (f2.x >= -0.5 * f2.r) & (f2.x <= W - 1 + 0.5 * f2.r) & (f2.y >= -0.5 * f2.r) & (f2.y <= H - 1 + 0.5 * f2.r)
            x = np.concatenate([x[keep], f2.x[good2]])
            y = np.concatenate([y[keep], f2.y[good2]])
            r = np.concatenate([r[keep], f2.r[good2]])
            score = np.concatenate([score[keep] + 1.0, (frac2 * f2.contrast / (1.0 + f2.rms))[good2]])
            rms = np.concatenate([rms[keep], f2.rms[good2]])
            rays = np.concatenate([rays[keep], f2.n_valid[good2]])
            keep = resolve_overlaps(x, y, r, score, max_overlap)
    b = bounds if bounds is not None else (0.0, 0.0, W - 1.0, H - 1.0)
    df = pd.DataFrame({"x": x[keep], "y": y[keep], "r": r[keep]})
    df["edge"] = edge_codes(df.x, df.y, df.r, b, edge_tol)
    df["rim_rms"] = rms[keep]
    df["rim_rays"] = rays[keep]
    df["score"] = score[keep]
    return sort_disks(df)


def _uncovered_seeds(a, levels, x, y, r, rmin, rmax):
    """Circle seeds (M, 3) for bright blobs not covered by the disks found so far."""
    import cv2

    bg, fg = levels
    fgm = (a > 0.5 * (bg + fg)).astype(np.uint8)
    cover = np.zeros_like(fgm)
    for xi, yi, ri in zip(x, y, r):
        cv2.circle(cover, (int(round(xi * 16)), int(round(yi * 16))), int(round((ri + 1.5) * 16)), 1, -1,
                   lineType=cv2.LINE_8, shift=4)
    rest = fgm & (1 - cover)
    rest = cv2.morphologyEx(rest, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5)))
    rest = cv2.copyMakeBorder(rest, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=1)  # border-cut disks
    dt = cv2.distanceTransform(rest, cv2.DIST_L2, 5)[1:-1, 1:-1]
    n, lab, stats, _ = cv2.connectedComponentsWithStats(rest[1:-1, 1:-1], connectivity=8)
    out = []
    for k in range(1, n):
        if stats[k, cv2.CC_STAT_AREA] < 0.25 * np.pi * rmin ** 2:
            continue
        m = lab == k
        d = np.where(m, dt, 0)
        while True:  # several disks in one blob: peel off one DT maximum at a time
            iy, ix = np.unravel_index(np.argmax(d), d.shape)
            v = float(d[iy, ix])
            if v < 0.6 * rmin:
                break
            rr = float(np.clip(v + 1.0, rmin, rmax))
            out.append((ix, iy, rr))
            yy, xx = np.ogrid[:d.shape[0], :d.shape[1]]
            d[(xx - ix) ** 2 + (yy - iy) ** 2 <= (1.2 * rr) ** 2] = 0
    return np.asarray(out, float).reshape(-1, 3)


def _empty_disks():
    return pd.DataFrame({k: pd.Series(dtype=t) for k, t in
                         (("x", float), ("y", float), ("r", float), ("edge", int), ("rim_rms", float),
                          ("rim_rays", int), ("score", float))})


def sort_disks(df: pd.DataFrame) -> pd.DataFrame:
    """Stable reading order (rows of disks top to bottom, then left to right)."""
    if df.empty:
        return df.reset_index(drop=True)
    band = np.floor(df["y"].to_numpy() / max(float(df["r"].median()), 1.0))
    order = np.lexsort((df["x"].to_numpy(), band))
    return df.iloc[order].reset_index(drop=True)


def user_disks(centers: pd.DataFrame, disk_image=None, *, refine: bool = False, bounds=None, shape=None,
               edge_tol: float = 2.0) -> pd.DataFrame:
    """Disks from a user table ``x, y, r`` (0-based px), optionally refined on the image."""
    df = centers[["x", "y", "r"]].astype(float).reset_index(drop=True)
    if refine and disk_image is not None and len(df):
        fit = refine_circles(disk_image, df.to_numpy())
        ok = fit.n_valid >= 6
        df.loc[ok, "x"], df.loc[ok, "y"], df.loc[ok, "r"] = fit.x[ok], fit.y[ok], fit.r[ok]
    if bounds is None and shape is not None:
        bounds = (0.0, 0.0, shape[1] - 1.0, shape[0] - 1.0)
    df["edge"] = edge_codes(df.x, df.y, df.r, bounds, edge_tol) if bounds is not None else \
        (centers["edge"].astype(int).to_numpy() if "edge" in centers else 0)
    return df


def walls_from_disks(df: pd.DataFrame, margin: float = 0.0) -> tuple[float, float, float, float]:
    """Wall rectangle from the disk cloud's extent ``(min(x - r), min(y - r), max(x + r), max(y + r))``."""
    x, y, r = df.x.to_numpy(), df.y.to_numpy(), df.r.to_numpy()
    return (float((x - r).min() - margin), float((y - r).min() - margin), float((x + r).max() + margin),
            float((y + r).max() + margin))


# --------------------------------------------------------------------------- contacts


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
    import warnings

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
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            q = np.nanpercentile(v, [1, 99], axis=1)
    out = np.nan_to_num(q[1] - q[0], nan=float(np.nanmedian(q[1] - q[0])) if np.isfinite(q).any() else 1.0)
    return np.maximum(out, 1e-6)


def _image_g2_stats(fringe, disks_df: pd.DataFrame, rmed: float, background_mask, radius: float):
    """:func:`validate_contacts`'s image statistics: the G^2 image, the background mask (no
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


def validate_contacts(fringe, disks_df: pd.DataFrame, cand: Candidates, optics: Optics, *, background_mask=None,
                      k_sigma: float = 5.0, min_force_fringes: float = 0.01, depth: float = 0.2,
                      radius: float = 0.12) -> ContactSignal:
    """Validate contact candidates by the photoelastic signal just inside both rims.

    The G^2 threshold of a patch on a disk is the larger of
    (a) the image's noise floor, ``median + k_sigma * std`` of the patch-mean G^2 measured
        on background pixels, and
    (b) the forward model's patch G^2 for the smallest force considered,
        ``min_force_fringes`` fringe forces, rendered for that disk's radius, the optics'
        blur and the disk's measured brightness ``I0`` (G^2 scales as I0^2).
    Both disks must pass (a wall contact: its disk); a patch outside the image defers to
    the other side / geometry. Initial forces: the model curve ``patch G^2(f)`` inverted
    at the observed G^2.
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
    noise_thr = nmed + k_sigma * max(nstd, 1e-12)
    # model threshold per disk
    thr_model = np.zeros(n)
    for rv, (fs, gs) in zip(rvs, cal):  # one render
        sel = np.round(r) == rv
        f_min = min_force_fringes * fringe_force(rv, optics.f_sigma, optics.m_per_px)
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
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            gmean = np.nanmean(np.stack([gi / np.maximum(I0[cand.i], 1e-6) ** 2,
                                         gj / np.maximum(I0[jj], 1e-6) ** 2]), 0) if C else np.zeros(0)
    f_init = initial_force_guess(gmean, r[cand.i] if C else np.zeros(0), optics, depth=depth, radius=radius)
    f_thr = initial_force_guess(np.array([np.median(thr_disk / np.maximum(I0, 1e-6) ** 2)]) if n else np.zeros(1),
                                np.array([rmed]), optics, depth=depth, radius=radius)
    return ContactSignal(gi, gj, ti, tj, valid, nmed, float(f_thr[0]), f_init)


_G2_CAL = {}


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
