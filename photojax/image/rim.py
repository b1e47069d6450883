"""Sub-pixel disk rims: radial profiles, falling-edge candidates, sub-pixel edges, circle
fits, the RANSAC consensus capture and :func:`refine_circles`.

Along rays from a disk's centre the radial profile of the disk image is sampled
(bilinear); rim points are falling edges (bright inside, dark outside) beyond which the
profile comes down to the background, so rays into a touching neighbour, a wall or off the
image give none, located where the profile crosses half-way between the level just inside
and the background. A consensus stage (RANSAC over circles through three rim candidates,
every falling edge within -35 % / +25 % of the radius being a candidate) takes the circle
the most rays support, so Hough centres ~0.3 r off converge and fringe edges inside a disk,
walls and neighbours do not pull the fit; robust least-squares fits on the rim edge nearest
the circle follow.
"""
from __future__ import annotations

import warnings
from typing import NamedTuple

import numpy as np

from photojax.image.pixels import image_levels, image_noise, sample_bilinear
from photojax.runtime import disk_blocks

__all__ = ["Circles", "Consensus", "RimFit", "RimPoints", "RimSpec", "circle3", "consensus_circles",
           "edge_candidates", "refine_circles"]


class Circles(NamedTuple):
    """Circles, (M,) arrays each (px)."""

    x: np.ndarray
    y: np.ndarray
    r: np.ndarray


class RimPoints(NamedTuple):
    """Candidate rim points of m disks on nr rays, K per ray: (m, nr, K) arrays."""

    px: np.ndarray  #: x, px
    py: np.ndarray  #: y, px
    ok: np.ndarray  #: bool: a candidate


class Consensus(NamedTuple):
    """The rim capture's circles, (m,) arrays: centre and radius (px), support (rays) and
    whether a consensus was found."""

    x: np.ndarray
    y: np.ndarray
    r: np.ndarray
    support: np.ndarray
    found: np.ndarray


class RimSpec(NamedTuple):
    """How :func:`refine_circles` samples and fits the rims."""

    n_rays: int | None = None  #: rays per disk (default: one per 2.5 px of the median rim, 48-180)
    width: float | None = None  #: half-width (px) of the fit band (default: max(5, 6 % r), last pass 5)
    passes: int = 2  #: robust least-squares passes
    capture: bool = True  #: run the RANSAC consensus capture first
    seed: int = 0  #: seed of the RANSAC draws
    fix_radius: bool = False  #: fit the centres only, radii kept (disks cut by the image border)


class _Rays(NamedTuple):
    """What every profile sampler of one image shares."""

    a: np.ndarray  #: (H, W) float32 disk image
    ct: np.ndarray  #: (nr,) cos of the ray angles
    st: np.ndarray  #: (nr,) sin of the ray angles
    bg: float  #: background level
    C: float  #: image contrast (foreground - background)
    d: int  #: samples either side of an edge
    step: float  #: sample spacing along a ray, px


def _fit_circles(px, py, w, x0, y0, r0, iters: int = 6, fix_r: bool = False):
    """Weighted geometric circle fits, vectorised over disks. px, py, w: (N, M);
    ``fix_r``: centres only (the radius column of the Jacobian is zero, so its step is)."""
    x, y, r = x0.copy(), y0.copy(), r0.copy()
    free = np.array([1.0, 1.0, 0.0 if fix_r else 1.0])
    for _ in range(iters):
        dx = px - x[:, None]
        dy = py - y[:, None]
        d = np.sqrt(dx * dx + dy * dy) + 1e-12
        res = d - r[:, None]
        J = np.stack([-dx / d, -dy / d, -np.ones_like(d)], -1) * free  # d res / d(x, y, r)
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
    """Result of :func:`refine_circles`, (M,) arrays: the circles (px) and their rim quality."""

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


def edge_candidates(ps, I_out, tau, d):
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


def circle3(p1, p2, p3):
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


def consensus_circles(points: RimPoints, start: Circles, rlo: float, rhi: float, tol, u, *,
                      sub: int = 16) -> Consensus:
    """RANSAC rim capture of m disks at once: for each disk, the circle through three of its
    candidate rim points that the most rays support (a candidate within ``tol`` px), radius
    in ``[rlo, rhi]`` and centre within 0.45 r0 of the start, over the triples drawn by the
    uniforms ``u`` (m, trials, 3) in [0, 1) (ties broken by the candidates' closeness, then by
    the first trial).

    Args:
      points: candidates (m, nr, K) px on nr rays.
      start: the starting circles ``x0, y0, r0`` (m,).
      rlo, rhi: admissible radii, px.
      tol: (m,) px, distance of a supporting candidate to the circle.
      u: (m, trials, 3) uniforms in [0, 1).
      sub: disks scored at a time ((sub, trials, P) temporaries).

    Each disk's points are compacted in ray order (``px[m][ok[m]]``), padded to the block's
    longest list. A disk with fewer than 6 points or 6 rays, or no admissible triple, is not
    found. ``tests/test_detect.py`` checks it against a per-disk loop.

    Returns:
      :class:`Consensus` ``x, y, r`` (m,), ``support`` (m,) int (rays), ``found`` (m,) bool.
    """
    PX, PY, ok = points
    x0, y0, r0 = start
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
        cen, rr = circle3(*q)  # (s, T, 2), (s, T)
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
    return Consensus(*out)


def _robust_circle_fit(px, py, ok, x, y, r, *, iters: int = 4, k: float = 2.5, floor: float = 0.35,
                       fix_r: bool = False):
    """Geometric circle fits with iterative outlier rejection (residual beyond ``k`` robust
    sigmas, MAD, or ``floor`` px), vectorised over disks. Returns ``x, y, r, res, inlier``."""
    w = ok.astype(float)
    for _ in range(iters):
        fit_ok = w.sum(1) >= 6
        xf, yf, rf, res = _fit_circles(np.where(ok, px, 0.0), np.where(ok, py, 0.0), w, x, y, r, fix_r=fix_r)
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


def _rim_edges(rays: _Rays, x, y, r, rho, w_out, tau):
    """Radial profiles around circles ``x, y, r`` (M,) on the rays at offsets ``rho`` from
    the rim: ``(raw, smoothed, background level (M,), falling-edge mask)``."""
    prof = _profiles(rays.a, x, y, r, rays.ct, rays.st, rho)
    ps = _smooth_profiles(prof)
    I_out = _outer_level(prof, rho, w_out, rays.bg, rays.C)
    return prof, ps, I_out, edge_candidates(ps, I_out, tau, rays.d)


def refine_circles(image, circles, *, radius_bounds=None, levels=None, noise: float | None = None,
                   spec: RimSpec = RimSpec(), workers: int | None = None) -> RimFit:
    """Sub-pixel refinement of circle candidates ``(M, 3)`` on a disk image (bright disks
    on a darker background).

    Rim points are falling edges along rays from the centre (:func:`edge_candidates`) at
    sub-pixel precision (:func:`_subpixel_edges`). ``spec.capture``: first, every falling edge
    within -35 % / +25 % of the radius is a candidate and the circle most rays support is
    found by RANSAC (:func:`consensus_circles`, radius within ``radius_bounds`` +- 10 %), so a
    start ~0.3 r off converges and fringes, walls and neighbours do not pull the fit. Then
    ``spec.passes`` robust least-squares fits on the edge nearest to the circle in bands of
    +-max(5 px, 6 % r) and +-5 px. Disks are refined in blocks on ``workers`` threads
    (default: the CPU count); each disk's answer depends on its own rim and ``spec.seed`` only.

    Args:
      image: (H, W) disk image.
      circles: (M, 3) starts ``x, y, r`` px.
      radius_bounds: ``(rmin, rmax)`` px the starting radii are clipped to (default: theirs).
      levels: ``(background, foreground)`` of the image (default :func:`image_levels`).
      noise: pixel noise sigma (default :func:`image_noise`).
      spec: rays, band width, passes, capture and seed (:class:`RimSpec`).
      workers: threads.

    Returns:
      :class:`RimFit` (M,) arrays.
    """
    # the block threads share the process's warning filters (catch_warnings is not
    # thread-safe): all-NaN rims (rays off the image) are expected, filtered once here
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return _refine_circles(image, circles, radius_bounds=radius_bounds, levels=levels, noise=noise,
                               spec=spec, workers=workers)


def _refine_circles(image, circles, *, radius_bounds, levels, noise, spec: RimSpec, workers) -> RimFit:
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
    nr = spec.n_rays or int(np.clip(2 * np.pi * np.median(r) / 2.5, 48, 180))
    th = np.linspace(0, 2 * np.pi, nr, endpoint=False)
    rays = _Rays(a, np.cos(th), np.sin(th), bg, C, 6, 0.5)  # d: 6 samples (3 px) either side of an edge
    tau = np.full(M, max(0.1 * C, 6.0 * noise))
    found = np.ones(M, bool)
    if spec.capture:
        found = _capture(rays, Circles(x, y, r), tau, rb, spec.seed, workers)
    x, y, r, res, inl, sane, top, I_out, n_inside = _fit_passes(rays, Circles(x, y, r), tau, spec, workers)
    inl &= (found & sane)[:, None]  # a capture without consensus or a last fit that jumped: no rim
    wgt = inl.astype(float)
    rms = np.sqrt(np.sum(wgt * res ** 2, 1) / np.maximum(wgt.sum(1), 1))
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        I_in = np.nanmedian(np.where(inl, top, np.nan), 1)
    contrast = np.nan_to_num((I_in - I_out) / C, nan=0.0)
    return RimFit(x, y, r, rms, wgt.sum(1).astype(int), n_inside, contrast)


def _capture(rays: _Rays, start: Circles, tau, rb, seed: int, workers) -> np.ndarray:
    """The consensus capture of :func:`refine_circles`: moves ``start``'s arrays (in place)
    to the circle most rays support where one is found; returns ``found`` (M,) bool."""
    x, y, r = start
    M = len(x)
    K = 4
    trials = 300
    u = np.random.default_rng(seed).random((M, trials, 3))  # RANSAC draws, per disk
    rmed = float(np.median(r))
    w_in, w_out = max(8.0, 0.35 * rmed), max(8.0, 0.25 * rmed)
    rho = np.arange(-w_in, w_out + 1e-9, rays.step)
    found = np.ones(M, bool)

    def capture_block(sl_):
        xs, ys, rs = x[sl_], y[sl_], r[sl_]
        prof, ps, I_out, cand = _rim_edges(rays, xs, ys, rs, rho, w_out, tau[sl_])
        # the K outermost candidates per ray
        S = len(rho)
        key = np.where(cand, -np.arange(S), 1)  # candidates sort first, outermost first
        kk = np.argsort(key, -1, kind="stable")[..., :K]
        okk = np.take_along_axis(cand, kk, -1)
        pos, oks, _ = _subpixel_edges(ps, prof, kk, rays.d, I_out)
        okk &= oks
        Rr = rs[:, None, None] + rho[0] + pos * rays.step  # (m, nr, K) radius along the ray
        PX = xs[:, None, None] + Rr * rays.ct[None, :, None]
        PY = ys[:, None, None] + Rr * rays.st[None, :, None]
        tol = np.maximum(1.5, 0.012 * rs)
        return consensus_circles(RimPoints(PX, PY, okk), Circles(xs, ys, rs), 0.9 * rb[0], 1.1 * rb[1], tol,
                                 u[sl_])

    blocks, run = disk_blocks(M, 64, workers, name="photojax-detect")
    for sl_, (xc, yc, rc, _, fc) in zip(blocks, run(capture_block, blocks)):
        found[sl_] = fc
        x[sl_], y[sl_], r[sl_] = np.where(fc, xc, x[sl_]), np.where(fc, yc, y[sl_]), np.where(fc, rc, r[sl_])
    return found


def _fit_passes(rays: _Rays, start: Circles, tau, spec: RimSpec, workers):
    """The robust least-squares passes of :func:`refine_circles` on the edge nearest each
    circle: ``x, y, r, res, inlier, sane, top, I_out, n_inside`` of the last pass."""
    x, y, r = start
    H, W = rays.a.shape
    M = len(x)
    passes = max(int(spec.passes), 1)
    blocks, run = disk_blocks(M, max(64, -(-M // 4)), workers, name="photojax-detect")
    for it in range(passes):
        if spec.width is not None:
            w_in = w_out = float(spec.width)
        else:
            w_in = w_out = max(5.0, 0.06 * float(np.median(r))) if it < passes - 1 else 5.0
        rho = np.arange(-w_in, w_out + 1e-9, rays.step)

        def fit_block(sl_):
            xb, yb, rb_ = x[sl_], y[sl_], r[sl_]
            prof, ps, I_out, cand = _rim_edges(rays, xb, yb, rb_, rho, w_out, tau[sl_])
            k = np.argmin(np.where(cand, np.abs(rho)[None, None, :], np.inf), -1)
            ok = cand.any(-1)
            pos, oks, top = _subpixel_edges(ps, prof, k[..., None], rays.d, I_out)
            pos, top = pos[..., 0], top[..., 0]
            ok &= oks[..., 0]
            rc = rho[0] + pos * rays.step
            ex = xb[:, None] + rb_[:, None] * rays.ct[None]
            ey = yb[:, None] + rb_[:, None] * rays.st[None]
            n_inside = ((ex >= 0) & (ex <= W - 1) & (ey >= 0) & (ey <= H - 1)).sum(1)
            R0 = rb_[:, None] + np.where(ok, rc, 0.0)
            px = xb[:, None] + R0 * rays.ct[None]
            py = yb[:, None] + R0 * rays.st[None]
            x1, y1, r1, res, inl = _robust_circle_fit(px, py, ok, xb, yb, rb_, fix_r=spec.fix_radius)
            shift = np.hypot(x1 - xb, y1 - yb) + np.abs(r1 - rb_)
            sane = (shift < np.maximum(6.0, 0.15 * rb_)) & (inl.sum(1) >= 6) & (r1 > 0)
            return (np.where(sane, x1, xb), np.where(sane, y1, yb), np.where(sane, r1, rb_), res, inl, sane,
                    top, I_out, n_inside)

        parts = run(fit_block, blocks)
        x, y, r, res, inl, sane, top, I_out, n_inside = (np.concatenate(v) for v in zip(*parts))
    return x, y, r, res, inl, sane, top, I_out, n_inside
