"""Host-side pixel work of the force fit: every disk's pixel list, masks and statistics.

All disks share one template of integer pixel offsets around their rounded centres
(:func:`photojax.forward.render.disk_pixels`). For each disk the fit keeps the pixels inside
the image, within ``R - rim`` of the centre and outside an exclusion patch around every
contact; G^2 / noise statistics use the interior pixels away from contacts and saturation.
The work runs per block of disks on threads (:func:`photojax.runtime.disk_blocks`; NumPy
releases the GIL), in three phases separated by the frame-wide values they need (the
saturation level, the pixel bucket); every operation is per disk, so the arrays equal those
of one whole-frame pass.
"""
from __future__ import annotations

import math
from typing import Callable, NamedTuple

import numpy as np

from photojax import runtime
from photojax.forward.render import disk_pixels
from photojax.inverse.noise import (HALF_NORMAL_Q, NOISE_QUANTILE, NoiseModel, background_noise, block_counts,
                                    block_maps, disk_noise, dithered, noise_map)
from photojax.scene import Disks

__all__ = ["FramePixels", "PixelGeometry", "bucket", "build_pixels", "early_bucket", "g2_map", "masked_quantiles",
           "near_contacts", "pixel_geometry", "sq", "subsample_mask"]

#: disks per block of the host-side pixel work (cache-sized (n_b, P) temporaries)
HOST_BLOCK = 128

class FramePixels(NamedTuple):
    """The fit's per-pixel data of every disk (N disks, P pixels, K slots, Pn near-field
    pixels per contact; host arrays).

    Attributes:
      px, py: (N, P) pixel coordinates relative to the centre (px).
      yv: (N, P) image values; g2c: (N, P) G^2 with the noise floor removed.
      w_fit, gmask, inside: (N, P) fitted pixels, G^2 / noise pixels, pixels inside the disk.
      near_idx, near_ok: (N, K, Pn) each contact's near-field pixels (guess stage).
      sig, lo, hi: (N,) noise sigma and the 1st / 99th percentiles of the disk's values.
      I0est: (N,) brightness estimate.
      P, Pl: pixel bucket of the lists and of the LM's fitted pixels.
      sat, censor: clip level (or None) and whether any disk reaches it.
    """

    px: np.ndarray
    py: np.ndarray
    yv: np.ndarray
    g2c: np.ndarray
    w_fit: np.ndarray
    gmask: np.ndarray
    inside: np.ndarray
    near_idx: np.ndarray
    near_ok: np.ndarray
    sig: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    I0est: np.ndarray
    P: int
    Pl: int
    sat: float | None
    censor: bool


def g2_map(img):
    """|grad I|^2 by central differences (half-differences to the edge value at the border)."""
    if min(img.shape) < 3:
        p = np.pad(img, 1, mode="edge")
        gx, gy = 0.5 * (p[1:-1, 2:] - p[1:-1, :-2]), 0.5 * (p[2:, 1:-1] - p[:-2, 1:-1])
        return gx * gx + gy * gy
    gx = np.empty_like(img)
    np.subtract(img[:, 2:], img[:, :-2], out=gx[:, 1:-1])
    gx[:, 1:-1] *= 0.5
    gx[:, 0], gx[:, -1] = 0.5 * (img[:, 1] - img[:, 0]), 0.5 * (img[:, -1] - img[:, -2])
    gy = np.empty_like(img)
    np.subtract(img[2:], img[:-2], out=gy[1:-1])
    gy[1:-1] *= 0.5
    gy[0], gy[-1] = 0.5 * (img[1] - img[0]), 0.5 * (img[-1] - img[-2])
    np.multiply(gx, gx, out=gx)
    np.multiply(gy, gy, out=gy)
    gx += gy
    return gx


def masked_quantiles(v, m, qs):
    """Per-row quantiles (numpy's linear rule) of ``v`` where ``m``, 0 for empty rows; one
    vectorised sort instead of nanpercentile's per-row loop. Returns a list, one (N,) per q."""
    if v.shape[1] == 0:
        return [np.zeros(v.shape[0]) for _ in qs]
    a = np.where(m, v, np.inf)
    a.sort(axis=1)
    k1 = np.maximum(m.sum(1) - 1, 0)
    rows = np.arange(a.shape[0])
    out = []
    for q in qs:
        pos = k1 * float(q)
        lo = np.floor(pos).astype(np.int64)
        hi = np.minimum(lo + 1, k1)
        with np.errstate(invalid="ignore"):  # empty rows (inf - inf) are replaced below
            val = a[rows, lo] + (pos - lo) * (a[rows, hi] - a[rows, lo])
        out.append(np.where(m.any(1), val, 0.0))
    return out


def near_contacts(C, t, pkx, pky, kmask, thr2, within=None):
    """Pixels within given distances of their disk's active contact points.

    Every disk's pixel list is one template ``t`` (P, 2) of integer offsets (dx, dy) placed at
    its rounded centre (:func:`photojax.forward.render.disk_pixels`), so each contact's neighbourhood is
    a small patch of template slots: the squared distances ``(x - pkx)^2 + (y - pky)^2`` (with
    ``x = col - c_x`` as the solver computes it) are evaluated there only.

    Args:
      C: (N, 2) disk centres (x, y), px.
      t: (P, 2) int template offsets.
      pkx, pky, kmask: (N, K) contact points relative to the centres, active slots.
      thr2: list of (N,) squared distances (negative: none).
      within: optional (N,) radius: only pixels within it of the disk centre are evaluated
        (the others stay False).

    Returns:
      list of (N, P) bool: ``near[j][i, p]`` when an active contact of disk i lies within
      ``sqrt(thr2[j][i])`` of pixel p (``d^2 <= thr2[j][i]``).
    """
    n, P = C.shape[0], t.shape[0]
    out = [np.zeros((n, P), bool) for _ in thr2]
    ii, kk = np.nonzero(kmask)
    top = max((float(np.max(th)) for th in thr2 if np.size(th)), default=-1.0)
    if n == 0 or len(ii) == 0 or top < 0:
        return out
    tx, ty = t[:, 0].astype(np.int64), t[:, 1].astype(np.int64)
    h = int(max(np.abs(tx).max(), np.abs(ty).max()))
    grid = np.full((2 * h + 1) ** 2, -1, np.int64)  # offset -> template slot
    grid[(ty + h) * (2 * h + 1) + tx + h] = np.arange(P)
    ci = np.rint(C).astype(np.int64)
    # each contact's patch: the offsets within sqrt(top) + 1 px of its rounded position
    q = int(math.ceil(math.sqrt(top))) + 1
    o = np.arange(-q, q + 1)
    oy, ox = [a.ravel() for a in np.meshgrid(o, o, indexing="ij")]
    disc = ox * ox + oy * oy <= (q + 0.5) ** 2
    ox, oy = ox[disc], oy[disc]
    cx, cy = pkx[ii, kk], pky[ii, kk]
    gx = np.rint(cx + C[ii, 0] - ci[ii, 0]).astype(np.int64)[:, None] + ox[None, :]  # (m, s) offsets
    gy = np.rint(cy + C[ii, 1] - ci[ii, 1]).astype(np.int64)[:, None] + oy[None, :]
    ok = (np.abs(gx) <= h) & (np.abs(gy) <= h)
    if within is not None:  # |pixel - centre| <= within  =>  |offset| <= within + 0.71
        ok &= gx * gx + gy * gy <= np.square(np.maximum(np.asarray(within, float)[ii], 0.0) + 0.75)[:, None]
    slot = grid[np.where(ok, (gy + h) * (2 * h + 1) + gx + h, 0)]
    slot[~ok] = -1
    m_, s_ = np.nonzero(slot >= 0)
    i_, pp = ii[m_], slot[m_, s_]
    # the pixel coordinates exactly as the (N, P) lists hold them: float(col) - c
    d = (ci[i_, 0] + tx[pp]).astype(float) - C[i_, 0] - cx[m_]
    d *= d
    u = (ci[i_, 1] + ty[pp]).astype(float) - C[i_, 1] - cy[m_]
    u *= u
    d += u
    flat = i_ * P + pp
    for mask, th in zip(out, thr2):
        mask.ravel()[flat[d <= np.asarray(th)[i_]]] = True
    return out


def sq(a):
    """Squared distance thresholds: ``d <= a  <=>  d^2 <= _sq(a)`` for d >= 0 (-1 where a < 0)."""
    return np.where(a >= 0, np.square(a), -1.0)


class PixelGeometry(NamedTuple):
    """What decides a disk's fitted pixels (N disks, K slots; a
    :class:`~photojax.inverse.plan.FramePlan` has these fields too).

    Attributes:
      C, R: (N, 2) centres and (N,) radii, px.
      rim: rim band excluded, px; excl: (N,) exclusion radius around contacts, px.
      pkx, pky, kmask: (N, K) contact points relative to the centres (px), active slots.
      shape: image (H, W); blur: camera blur sigma, px.
    """

    C: np.ndarray
    R: np.ndarray
    rim: float
    excl: np.ndarray
    pkx: np.ndarray
    pky: np.ndarray
    kmask: np.ndarray
    shape: tuple
    blur: float


def _subset(g, sl) -> PixelGeometry:
    return PixelGeometry(g.C[sl], g.R[sl], g.rim, g.excl[sl], g.pkx[sl], g.pky[sl], g.kmask[sl], g.shape, g.blur)


def pixel_geometry(rows, cols, g: PixelGeometry):
    """The fit's per-pixel geometry on pixel lists ``rows, cols`` (N, P) of the disks of ``g``:
    ``(inimg, px, py, r2, near_ex, near_ex1, use)``, with ``use`` = in the image, within
    ``R - rim`` of the centre, ``2 sigma`` of blur inside the border and farther than ``excl``
    from every active contact (``near_ex``; ``near_ex1``: ``excl + 1``). Per disk, so a subset
    of disks gives exactly its rows of the full frame's arrays."""
    C, R, rim, excl, pkx, pky, kmask, shape, blur = g
    H, W = shape
    inimg = (rows >= 0) & (rows < H) & (cols >= 0) & (cols < W)
    px = cols - C[:, None, 0]
    py = rows - C[:, None, 1]
    # squared distances throughout (hypot on the (N, P) lists cost ~1.5 s a 1200-disk frame)
    r2 = px * px
    r2 += py * py
    n = len(R)
    ci0 = np.rint(C[:1]).astype(np.int64)  # disk_pixels places one template at the rounded centres
    tmpl = np.stack([cols[0] - ci0[0, 0], rows[0] - ci0[0, 1]], -1) if n else np.zeros((px.shape[1], 2), np.int64)
    near_ex, near_ex1 = near_contacts(C, tmpl, pkx, pky, kmask, [sq(excl), sq(excl + 1.0)], within=R - rim)
    use = inimg & (r2 <= sq(R - rim)[:, None])
    if blur > 0:
        bm = int(math.ceil(2 * blur))
        use &= (rows >= bm) & (rows < H - bm) & (cols >= bm) & (cols < W - bm)
    use &= ~near_ex
    return inimg, px, py, r2, near_ex, near_ex1, use


def early_bucket(g: PixelGeometry, q: int, batch: int = 64, max_disks: int = 512):
    """The pixel bucket ``_bucket(max_i count(use_i [& checkerboard]))`` of a frame, from a few
    disks: the others are bounded by the lattice points within ``rho = R - rim``, at most
    ``pi (rho + h)^2 / a`` (cells of area a = 1 / 2 and circumradius h = 0.71 / 1 for q = 1 / 2
    tile the plane). Disks are counted exactly, ``batch`` at a time, largest bound first, until
    the bucket is settled; None when ``max_disks`` counted disks do not settle it."""
    R, rim = g.R, g.rim
    rho = np.maximum(np.asarray(R, float) - rim, 0.0)
    h, a = (0.7072, 1.0) if q == 1 else (1.0, 2.0)
    U = np.where(np.asarray(R, float) - rim >= 0, np.floor(np.pi * (rho + h) ** 2 / a) + 1, 0).astype(np.int64)
    order = np.argsort(-U, kind="stable")
    best = 0
    settled = lambda rest: rest <= best or bucket(max(rest, 1)) == bucket(max(best, 1))
    for s0 in range(0, len(order), batch):
        if settled(int(U[order[s0]])):  # no disk left can reach another bucket
            break
        if s0 >= max_disks:
            return None
        sel = order[s0:s0 + batch]
        ps = disk_pixels(Disks(g.C[sel], R[sel]), g.shape, layout="list")
        rows, cols = ps.rows, ps.cols  # int32 (PixelSet)
        use = pixel_geometry(rows, cols, _subset(g, sel))[-1]
        best = max(best, int((use & subsample_mask(rows, cols, q)).sum(1).max()))
    return bucket(max(best, 1))


def bucket(n: int) -> int:
    """Round a size up to a few steps per octave (fewer distinct compiled shapes)."""
    if n <= 64:
        return 64
    b = 2 ** int(math.floor(math.log2(n)))
    for f in (1.0, 1.25, 1.5, 1.75, 2.0):
        if n <= int(b * f):
            return int(b * f)
    return 2 * b


def subsample_mask(rows, cols, q: int):
    if q <= 1:
        return np.ones(rows.shape, bool)
    if q == 2:  # (rows + cols) even, by the low bits (the same for negative indices)
        return ((rows ^ cols) & 1) == 0
    if q == 4:
        return ((rows | cols) & 1) == 0
    k = int(math.ceil(math.sqrt(q)))
    while math.gcd(k, q) != 1:
        k += 1
    return (rows + k * cols) % q == 0


def _block_pixels(plan, imgf, sl):
    """Phase 1 of a block: pixel lists, geometry, values; the block's saturation statistics
    ``(top value, count at the top, pixels used)``."""
    H, W = plan.shape
    C, R = plan.C, plan.R
    d = Disks(C[sl], R[sl])
    rmax = float(R.max()) if plan.n else 1.0
    pix = disk_pixels(d, (H, W), layout="crop", margin=plan.margin, rmax=rmax) if plan.exact_blur else \
        disk_pixels(d, (H, W), layout="list", rmax=rmax)
    rows, cols = pix.rows, pix.cols  # int32 (PixelSet): no copies of the (N, P) lists
    rc, cc = np.clip(rows, 0, H - 1), np.clip(cols, 0, W - 1)
    _, px, py, r2, _, near_ex1, use = pixel_geometry(rows, cols, _subset(plan, sl))
    yv = imgf[rc, cc]
    vals = yv[use]
    top = float(vals.max()) if vals.size else -np.inf
    b = dict(rows=rows, cols=cols, rc=rc, cc=cc, px=px, py=py, r2=r2, near_ex1=near_ex1, use=use, yv=yv)
    return b, (top, int(np.sum(vals >= top)) if vals.size else 0, int(vals.size))


def _saturation(saturation, stats):
    """The clip level: a number, None ('none'), or for 'auto' the frame's top value when more
    than 0.1 % of the disks' pixels sit there. Returns ``(sat, censor)``."""
    tops = np.array([t[0] for t in stats])
    if saturation == "auto":
        size = sum(t[2] for t in stats)
        top = float(tops.max()) if size else 0.0
        at_top = sum(t[1] for t in stats if t[0] == top)
        sat = top if size and at_top > max(10, 1e-3 * size) else None
    else:
        sat = None if saturation == "none" else float(saturation)
    return sat, sat is not None and bool(np.any(tops >= sat))


def _block_masks(plan, b, sl, maps, noise, sat):
    """Phase 2 of a block: fitted / G^2 pixel masks, the disks' noise statistics
    (:func:`_block_noise`), brightness and G^2 per disk. Returns the block's largest kept and
    fitted pixel counts."""
    R, rim = plan.R, plan.rim
    sub = subsample_mask(b["rows"], b["cols"], int(plan.settings.subsample))
    use = b["use"]
    b["inside"] = b["r2"] < (R[sl] * R[sl])[:, None]
    b["w_fit"] = use & sub
    # G^2 / noise pixels: interior, away from contacts, not saturated
    gmask = use & (b["r2"] <= sq(R[sl] - rim - 1.5)[:, None]) & ~b["near_ex1"]
    if sat is not None:
        gmask &= b["yv"] < sat
    b["gmask"] = gm_lat = gmask & sub if plan.lattice else gmask
    b["keep"] = b["w_fit"] | gm_lat
    g2 = maps["g2"].result()[b["rc"], b["cc"]]
    b["lo"], level, b["hi"] = masked_quantiles(b["yv"], gmask, [0.01, 0.5, 0.99])
    if isinstance(noise, NoiseModel):
        sg = _block_noise(plan, b, gmask, g2, maps, noise, level)
    else:
        sg = np.full(len(b["rc"]), float(noise))
    b["g2c"] = g2 - sg[:, None] ** 2  # remove the noise floor of central differences
    b["sig"] = sg
    return int(b["keep"].sum(1).max()), int(b["w_fit"].sum(1).max())


def _block_noise(plan, b, gmask, g2, maps, model, level):
    """A block's noise statistics for :func:`~photojax.inverse.noise.disk_noise` (``white``,
    ``level``, ``g2med``, ``jex`` in ``b``); returns the white sigma of the G^2 floor: the
    disk's estimate at most the background's, at least the quantisation step."""
    rc, cc = b["rc"], b["cc"]
    q = masked_quantiles(np.abs(maps["nz"].result()[rc, cc]), gmask, [NOISE_QUANTILE])[0] / HALF_NORMAL_Q
    b["white"] = white = np.sqrt(np.maximum(q * q - model.step ** 2, 0.0))  # the dither removed
    b["level"] = level
    b["g2med"] = masked_quantiles(g2, gmask, [0.5])[0]
    if model.jpeg:
        edge, mid = maps["blk"].result()
        n_e = np.maximum((block_counts(b["rows"], b["cols"], plan.shape, 7) * gmask).sum(1), 1)
        n_m = np.maximum((block_counts(b["rows"], b["cols"], plan.shape, 3) * gmask).sum(1), 1)
        b["jex"] = (np.where(gmask, edge[rc, cc], 0).sum(1) / n_e - np.where(gmask, mid[rc, cc], 0).sum(1) / n_m)
    bg = maps["bg"].result()
    sg = np.minimum(white, bg[1]) if bg is not None else white
    return np.maximum(sg, model.step)


_FIELDS = ("px", "py", "yv", "g2c", "w_fit", "gmask", "inside")


def _block_compact(plan, b, sl, fields, P):
    """Phase 3 of a block: (list layout) the pixels used, compacted to the bucket P."""
    if plan.side:
        for k in _FIELDS:
            fields[k][sl] = b[k]
        return
    keep = b["keep"]
    order = np.argsort(~keep, axis=1, kind="stable")[:, :P]
    if order.shape[1] < P:
        order = np.concatenate([order, np.repeat(order[:, -1:], P - order.shape[1], 1)], 1)
    tk = lambda a: np.take_along_axis(a, order, 1)
    # duplicated padding slots must not count
    slot_ok = np.ones(order.shape, bool)
    if order.shape[1] > keep.shape[1]:
        slot_ok[:, keep.shape[1]:] = False
    for k in ("px", "py", "yv", "g2c", "inside"):
        fields[k][sl] = tk(b[k])
    fields["w_fit"][sl] = tk(b["w_fit"]) & slot_ok
    fields["gmask"][sl] = tk(b["gmask"]) & slot_ok


def _block_near_field(plan, fields, sl, near_idx, near_ok):
    """Each contact's near-field pixels (a ring just outside its exclusion patch): up to Pn
    G^2 pixels per contact, evenly strided among the candidates."""
    Pn = near_idx.shape[-1]
    px, py, gmask = fields["px"][sl], fields["py"][sl], fields["gmask"][sl]
    Rb = plan.R[sl]
    inb = np.maximum(plan.excl, 0.2 * plan.R)[sl]
    for k in range(plan.K):
        dk2 = np.square(px - plan.pkx[sl, k:k + 1]) + np.square(py - plan.pky[sl, k:k + 1])
        cand = gmask & (dk2 > sq(inb)[:, None]) & (dk2 < sq(inb + 0.3 * Rb)[:, None]) & plan.kmask[sl, k:k + 1]
        cnt = cand.sum(1)
        order = np.argsort(~cand, axis=1, kind="stable")
        pick = (np.arange(Pn)[None, :] * np.maximum(cnt, 1)[:, None] / Pn).astype(np.int64)
        pick = np.minimum(pick, np.maximum(cnt - 1, 0)[:, None])
        near_idx[sl, k] = np.take_along_axis(order, pick, 1)
        near_ok[sl, k] = (cnt > 0)[:, None] & ((np.arange(Pn)[None, :] < cnt[:, None]) | (cnt[:, None] >= Pn))


def build_pixels(plan, imgf, noise=None, n_near: int = 96, on_sizes: Callable | None = None) -> FramePixels:
    """The frame's :class:`FramePixels` (``imgf``: the image, float64). ``noise``: a known
    sigma, or the file's :class:`~photojax.inverse.noise.NoiseModel` (None: a float image's),
    from which each disk's sigma is estimated (:func:`~photojax.inverse.noise.disk_noise`).
    ``on_sizes(P, Pl, censor)`` is called as soon as the pixel buckets are known, before the
    compaction (to start compiling)."""
    n, K = plan.n, plan.K
    model = NoiseModel() if noise is None else noise
    estimate = isinstance(model, NoiseModel)
    blocks, run_blocks = runtime.disk_blocks(n, HOST_BLOCK, name="photojax-pixels")
    bl, counts, sat, censor, bg = [], np.ones((1, 2), int), None, False, None
    if blocks:
        with runtime.worker("maps") as ex:  # the frame's G^2 and noise maps, while phase 1 runs
            maps = {"g2": ex.submit(g2_map, imgf)}
            if estimate:
                margin = 3.0 + 2.0 * plan.blur
                maps["nz"] = ex.submit(lambda: noise_map(dithered(imgf, model.step)))
                maps["bg"] = ex.submit(lambda: background_noise(imgf, maps["nz"].result(), plan.C, plan.R, margin,
                                                                 model.step))
                if model.jpeg:
                    maps["blk"] = ex.submit(block_maps, imgf)
            bl, stats = zip(*run_blocks(lambda sl: _block_pixels(plan, imgf, sl), blocks))
            bl = list(bl)
            sat, censor = _saturation(plan.settings.saturation, stats)
            clip = sat if censor else None
            counts = np.array(run_blocks(lambda i: _block_masks(plan, bl[i], blocks[i], maps, model, clip),
                                         range(len(blocks))))
            bg = maps["bg"].result() if estimate else None
    cat = lambda k: np.concatenate([b[k] for b in bl]) if n else np.zeros(0)
    lo, hi = cat("lo"), cat("hi")
    sig = disk_noise(cat("white"), cat("level"), cat("g2med"), cat("jex") if model.jpeg else None, model,
                     bg)[0] if estimate and n else cat("sig")
    P = bucket(max(int(counts[:, 0].max()), 1)) if plan.side == 0 else (bl[0]["px"].shape[1] if n else 1)
    # one LM pixel length per frame (the fitted pixels before the adaptive exclusion bound it)
    Pl = min(bucket(int(counts[:, 1].max())), P)
    if on_sizes is not None:
        on_sizes(P, Pl, censor)
    fields = {k: np.empty((n, P), np.float64 if k in ("px", "py", "yv", "g2c") else bool) for k in _FIELDS}
    near_idx, near_ok = np.zeros((n, K, n_near), np.int64), np.zeros((n, K, n_near), bool)

    def compact(i):
        _block_compact(plan, bl[i], blocks[i], fields, P)
        bl[i] = None  # the block's full-template arrays are done with
        _block_near_field(plan, fields, blocks[i], near_idx, near_ok)

    run_blocks(compact, range(len(blocks)))
    I0est = np.maximum(hi - lo - 2 * sig, 1e-3 * max(np.abs(imgf).max(), 1e-12))
    if not plan.settings.fit_I0:
        I0est = plan.I0_opt.copy()
    return FramePixels(*(fields[k] for k in _FIELDS), near_idx, near_ok, sig, lo, hi, I0est, P, Pl, sat, censor)
