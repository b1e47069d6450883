"""Initial guesses and multi-start selection of the force fit (one compiled kernel per chunk).

For each disk, vectorised over a chunk:

1. the image's mean ``G^2 = |grad I|^2`` (central differences, noise floor removed,
   normalised by a robust ``I0``) is matched to the forward model's own ``G^2`` of the disk's
   contact geometry at trial magnitudes, computed analytically from the phase basis with the
   same central-difference response (:func:`_g2_scale`), for two splits of the load among the
   contacts (by the local ``G^2`` near each contact, and even);
2. Gauss-Seidel sweeps over the contacts refine each contact's magnitude and direction on a
   grid against its near-field pixels, the other contacts' fields included, then project on
   the balanced subspace (:func:`_refine`);
3. the cost (``I0`` / background eliminated linearly: variable projection) of scale factors
   around every guess is evaluated in one pass and the best ``n_starts`` become the
   Levenberg-Marquardt starts (:func:`_select`).

Every disk is an independent problem: its answer does not depend on the rest of the chunk.
"""
from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from photojax import runtime
from photojax.forward.optics import fast_cos
from photojax.forward.render import gaussian_blur
from photojax.inverse.model import blur_contrast, fringe_s2, grad_phase_sq, phase_basis, vp_cost, vp_cost_clip

__all__ = ["GuessData", "GuessSpec", "starts"]


class GuessSpec(NamedTuple):
    """Static configuration of the guess stage (one compiled kernel per value).

    Attributes:
      dark, blur, side: the model (see :class:`photojax.inverse.model.ModelSpec`).
      n_scales, span: multi-start grid of ``n_scales`` factors in ``[1/span, span]``.
      n_starts: starts kept per disk.
      fix_I0, fix_bg: brightness / background held at their given values.
      want_full: also return the full (P, 2, 2K) basis (Newton's-third-law mode).
      g2_stride: stride of the G^2 calibration through the pixel list (1 when the list is a
        checkerboard already: a stride there can alias with the lattice).
      warm: warm start: no guess search; the starts are the given ``init_th`` and scalings of
        it (:func:`_warm_select`).
      grid: magnitudes and directions of the coarse contact-refinement grid
        (:func:`_refine`); denser grids resolve the narrower basins of high loads.
    """

    dark: bool
    blur: float
    side: int
    n_scales: int
    span: float
    n_starts: int
    fix_I0: bool
    fix_bg: bool
    want_full: bool
    g2_stride: int = 2
    warm: bool = False
    grid: tuple = (36, 9)


class GuessData(NamedTuple):
    """A chunk's inputs to :func:`starts` (leading axis: disks; P pixels, K contact slots,
    M parameters, Pn near-field pixels per contact).

    Attributes:
      pts: (C, P, 2) pixel coordinates relative to the centre, px.
      R: (C,) radius, px.
      beta, kmask: (C, K) contact angles and active slots.
      B, free: (C, 2K, M) null-space basis and (C, M) its real columns.
      y, w, gmask, inside: (C, P) image values, fitted pixels, G^2/noise pixels, pixels
        inside the disk.
      g2d: (C, P) the image's G^2 with the noise floor removed.
      I0est, excl, I0f, bgf: (C,) brightness estimate, exclusion radius (px), fixed I0 and
        background values.
      init_th, has_init: (C, M) a start in basis coordinates and (C,) whether it counts.
      near_idx, near_ok: (C, K, Pn) near-field pixel indices per contact and their validity.
    """

    pts: jnp.ndarray
    R: jnp.ndarray
    beta: jnp.ndarray
    kmask: jnp.ndarray
    B: jnp.ndarray
    free: jnp.ndarray
    y: jnp.ndarray
    w: jnp.ndarray
    gmask: jnp.ndarray
    inside: jnp.ndarray
    g2d: jnp.ndarray
    I0est: jnp.ndarray
    excl: jnp.ndarray
    I0f: jnp.ndarray
    bgf: jnp.ndarray
    init_th: jnp.ndarray
    has_init: jnp.ndarray
    near_idx: jnp.ndarray
    near_ok: jnp.ndarray


@partial(jax.jit, static_argnames=("spec",), compiler_options=runtime.JIT_OPTIONS_GUESS)
def starts(data: GuessData, n_sweeps, *, spec: GuessSpec):
    """Phase basis, initial guesses and multi-start selection for a chunk of disks.

    ``n_sweeps`` (traced int): coarse contact sweeps; traced like ``has_init``, so first fits,
    rescues and warm refits share one compiled function per shape.

    Returns, per disk: ``S`` (P, 2, M) phase basis, ``p0`` (n_starts, M + 2) starts
    ``[theta, I0, bg]``, ``info`` (2 + 1 + 2K,) the G^2 scales, the G^2 target and the refined
    magnitudes and directions (zeros with ``spec.warm``); then the full basis ``G``
    (``want_full``) and the basis' x / y derivatives (local blur model).
    """
    return jax.lax.map(partial(_disk_starts, n_sweeps=n_sweeps, spec=spec), data, batch_size=8)


def _disk_starts(d: GuessData, n_sweeps, spec: GuessSpec):
    """:func:`starts` for one disk."""
    G = phase_basis(d.pts, d.R, d.beta, d.kmask)  # (P,2,2K) full basis
    S = G @ d.B  # (P,2,M)
    I0lo, I0hi = (d.I0f, d.I0f) if spec.fix_I0 else (0.6 * d.I0est, 1.6 * d.I0est + 1e-6)
    K = d.beta.shape[-1]
    # a warm start needs the basis' derivatives only for the local blur model
    Sx_f, Sy_f, Sx, Sy = (None,) * 4 if spec.warm and not _local_blur(spec) else _basis_derivatives(d, spec)
    if spec.warm:
        p0 = _warm_select(d, (S, Sx_f, Sy_f), (I0lo, I0hi), spec)
        info = jnp.zeros((3 + 2 * K,), d.pts.dtype)
    else:
        splits = _splits(d)
        thp, sg, target = _g2_scale(d, S, Sx, Sy, splits, spec)
        xl = _refine(d, G, sg, splits, (I0lo, I0hi), n_sweeps, spec)
        p0 = _select(d, (S, Sx_f, Sy_f), (sg, thp, xl), (I0lo, I0hi), spec)
        f_loc, a_loc = jnp.hypot(xl[0, :K], xl[0, K:]), jnp.arctan2(xl[0, K:], xl[0, :K])
        info = jnp.concatenate([sg, target[None], f_loc, a_loc])
    out = (S, p0, info, G) if spec.want_full else (S, p0, info)
    return out + ((Sx_f, Sy_f) if _local_blur(spec) else ())


def _local_blur(spec) -> bool:
    return spec.blur > 0 and spec.side == 0


def _basis_derivatives(d: GuessData, spec: GuessSpec):
    """Spatial derivatives of the basis: on the strided pixels for the G^2 calibration, at
    every pixel when the local blur model needs them. Returns ``(Sx_f, Sy_f, Sx, Sy)``."""
    tx = jnp.zeros_like(d.pts).at[:, 0].set(1.0)
    ty = jnp.zeros_like(d.pts).at[:, 1].set(1.0)
    st_ = spec.g2_stride  # fixed strides: a disk's answer must not depend on the batch's pixel padding
    local = _local_blur(spec)
    src = slice(None) if local else slice(None, None, st_)
    basis = lambda p: phase_basis(p, d.R, d.beta, d.kmask, d.B)
    Sx_f = jax.jvp(basis, (d.pts[src],), (tx[src],))[1]
    Sy_f = jax.jvp(basis, (d.pts[src],), (ty[src],))[1]
    Sx, Sy = (Sx_f[::st_], Sy_f[::st_]) if local else (Sx_f, Sy_f)
    return Sx_f, Sy_f, Sx, Sy


def _splits(d: GuessData):
    """Two splits of the load among the contacts, (2, K) with mean 1 over active contacts:
    by the square root of the mean G^2 near each contact, and even."""
    km = d.kmask
    nk = jnp.maximum(km.sum(), 1)
    pk = d.R * jnp.stack([jnp.cos(d.beta), jnp.sin(d.beta)], -1)
    dist = jnp.sqrt(jnp.sum((d.pts[:, None, :] - pk[None]) ** 2, -1))  # (P,K)
    near = d.gmask[:, None] & (dist < 0.45 * d.R) & (dist > d.excl) & km[None, :]
    cnt = near.sum(0)
    loc = jnp.where(cnt > 0, (d.g2d[:, None] * near).sum(0) / jnp.maximum(cnt, 1), jnp.nan)
    locmean = jnp.nanmean(jnp.where(km, loc, jnp.nan))
    locmean = jnp.where(jnp.isfinite(locmean), locmean, 1.0)
    loc = jnp.where(km & jnp.isfinite(loc), jnp.maximum(loc, 0.0), locmean)
    loc = jnp.maximum(loc, 1e-3 * jnp.maximum(locmean, 1e-12))
    splits = jnp.stack([jnp.sqrt(loc), jnp.ones_like(loc)])  # (Ps,K)
    splits = jnp.where(km[None], splits, 0.0)
    return splits / jnp.maximum(splits.sum(-1, keepdims=True) / nk, 1e-30)


def _g2_scale(d: GuessData, S, Sx, Sy, splits, spec: GuessSpec):
    """The magnitude of each split whose model G^2 (the central-difference response of
    ``sin^2(s a / 2)``, what the image's G^2 measures) matches the image's, interpolated in
    log scale over 32 trial magnitudes. Returns the splits in basis coordinates ``thp``
    (Ps, M) (unit mean force), their scales ``sg`` (Ps,) and the G^2 target."""
    K = d.beta.shape[-1]
    km = d.kmask
    nk = jnp.maximum(km.sum(), 1)
    dt = d.pts.dtype
    st_ = spec.g2_stride
    trial = jnp.asarray(np.geomspace(0.03, 40.0, 32), dt)  # fringe units
    xs = jnp.concatenate([splits, jnp.zeros_like(splits)], -1)  # (Ps,2K)
    thp = xs @ d.B  # (Ps,M)  (B orthonormal)
    xp = thp @ d.B.T
    fmean = jnp.sum(jnp.hypot(xp[:, :K], xp[:, K:]) * km[None], -1) / nk
    thp = thp / jnp.maximum(fmean, 1e-12)[:, None]
    av = S[::st_] @ thp.T  # (P',2,Ps)
    ax = Sx @ thp.T
    ay = Sy @ thp.T
    amag = jnp.sqrt(jnp.sum(av * av, 1) + 1e-30)  # (P,Ps)
    dax = jnp.sum(av * ax, 1) / amag
    day = jnp.sum(av * ay, 1) / amag
    gmf = d.gmask[::st_].astype(dt)
    ng = jnp.maximum(gmf.sum(), 1.0)

    def g2m(s):
        # sin^2 t = (1 - cos 2t) / 2 with the vectorised polynomial cos (9x faster on CPU)
        sin2 = lambda t: 0.5 * (1.0 - fast_cos(2.0 * t))
        v = 0.25 * sin2(s * amag) * (sin2(s * dax) + sin2(s * day))
        return (v * gmf[:, None]).sum(0) / ng  # (Ps,)

    G2 = jax.vmap(g2m)(trial)  # (T,Ps)
    target = (d.g2d[::st_] * gmf).sum() / ng / jnp.maximum(d.I0est, 1e-6) ** 2
    above = G2 >= target
    idx = jnp.where(above.any(0), jnp.argmax(above, 0), jnp.argmax(G2, 0))
    lo = jnp.clip(idx - 1, 0, trial.shape[0] - 1)
    ar = jnp.arange(G2.shape[1])
    g_lo, g_hi = G2[lo, ar], G2[idx, ar]
    tl, th_ = jnp.log(trial[lo]), jnp.log(trial[idx])
    frac = jnp.clip((target - g_lo) / jnp.maximum(g_hi - g_lo, 1e-30), 0.0, 1.0)
    sg = jnp.where(idx == 0, trial[0], jnp.exp(tl + frac * (th_ - tl)))
    return thp, sg, target


def _refine(d: GuessData, G, sg, splits, I0_range, n_sweeps, spec: GuessSpec):
    """Contact-by-contact refinement (Gauss-Seidel over the active contacts, in slot order):
    for contact k a magnitude x direction grid on its near-field pixels, the other contacts'
    fields included, from the two G^2 starts (the second replaced by the init where there is
    one); ``n_sweeps`` coarse sweeps on the ``spec.grid`` grid (magnitudes log-spaced over
    ``[0.1, 4]`` times the G^2 scale, directions over +-0.8 rad), then one fine sweep. Returns the two refined
    ``x = [fn, ft]`` (2, 2K) (fringe units)."""
    K = d.beta.shape[-1]
    km = d.kmask
    dt = d.pts.dtype
    Gnear = G[d.near_idx]  # (K,Pn,2,2K)
    yk = d.y[d.near_idx]  # (K,Pn)
    n_mag, n_dir = spec.grid
    grids = (jnp.asarray(np.geomspace(0.1, 4.0, n_mag), dt), jnp.asarray(np.linspace(-0.8, 0.8, n_dir), dt),
             jnp.asarray(np.geomspace(0.85, 1.18, 7), dt), jnp.asarray(np.linspace(-0.12, 0.12, 5), dt))
    kmm = jnp.concatenate([km, km])
    sweep = partial(_sweep_contact, d=d, near=(Gnear, yk), sg0=sg[0], grids=grids, I0_range=I0_range, dark=spec.dark)
    # only active contacts are swept (in slot order): padded slots would cost a full grid each
    act = jnp.argsort(~km, stable=True)
    nact = km.sum()

    def sweeps(x):
        x = jax.lax.fori_loop(0, n_sweeps * nact, lambda i, x: sweep(act[i % jnp.maximum(nact, 1)], x, False), x)
        x = jax.lax.fori_loop(0, nact, lambda j, x: sweep(act[j], x, True), x)
        return jnp.where(kmm, x, 0.0)

    zk = jnp.zeros((K,), dt)
    x_st = [jnp.concatenate([sg[0] * splits[0], zk]), jnp.concatenate([0.6 * sg[1] * splits[1], zk])]
    x_st[1] = jnp.where(d.has_init, d.init_th @ d.B.T, x_st[1])
    return jax.vmap(sweeps)(jnp.stack(x_st))  # (2,2K)


def _sweep_contact(k, x, fine, *, d, near, sg0, grids, I0_range, dark):
    """One contact's grid step of :func:`_refine`: the best (magnitude, direction) of contact
    ``k`` on its near-field pixels, the others fixed; coarse grid around the G^2 magnitude
    ``sg0`` (no aliased giants), or fine grid around the current value."""
    K = d.beta.shape[-1]
    Gnear, yk = near
    fgrid, agrid, fine_f, fine_a = grids
    xo = x.at[k].set(0.0).at[K + k].set(0.0)
    Gk = Gnear[k]  # (Pn,2,2K)
    base = Gk @ xo  # (Pn,2)
    gn = jnp.take(Gk, k, axis=2)
    gt = jnp.take(Gk, K + k, axis=2)
    if fine:  # fine sweep around the current value
        f0 = jnp.maximum(jnp.hypot(x[k], x[K + k]), 0.02 * sg0)
        a0 = jnp.arctan2(x[K + k], jnp.maximum(x[k], 1e-30))
        fg, ag = f0 * fine_f[:, None], a0 + fine_a[None, :]
    else:  # magnitudes within a factor of the G^2 estimate
        fg, ag = sg0 * fgrid[:, None], agrid[None, :]
    fg, ag = jnp.broadcast_arrays(fg, ag)
    cf, sf = (fg * jnp.cos(ag)).reshape(-1), (fg * jnp.sin(ag)).reshape(-1)
    ph = base[None] + cf[:, None, None] * gn[None] + sf[:, None, None] * gt[None]  # (C,Pn,2)
    s2l = fringe_s2(ph[..., 0] ** 2 + ph[..., 1] ** 2, dark, True)
    cl, _, _ = vp_cost_clip(s2l, yk[k], d.near_ok[k], *I0_range)
    cl = jnp.where(jnp.isfinite(cl), cl, jnp.inf)
    j = jnp.argmin(cl)
    upd = d.kmask[k] & d.near_ok[k].any()
    x = x.at[k].set(jnp.where(upd, cf[j], x[k]))
    return x.at[K + k].set(jnp.where(upd, sf[j], x[K + k]))


def _select(d: GuessData, bases, guesses, I0_range, spec: GuessSpec):
    """Multi-start selection: scale factors around the G^2 guesses and the refined ones (and
    the init, for disks that have one), scored on a fixed pixel subset with ``I0`` /
    background eliminated linearly; the ``n_starts`` cheapest become ``[theta, I0, bg]``."""
    S, Sx_f, Sy_f = bases
    sg, thp, xl = guesses
    M = d.B.shape[-1]
    dt = d.pts.dtype
    th_loc = xl @ d.B  # (2,M) projected on the balanced subspace
    fac_g = jnp.asarray(np.geomspace(1.0 / spec.span, spec.span, spec.n_scales), dt)
    fac_l = jnp.asarray(np.geomspace(1.0 / 1.3, 1.3, 2 * (spec.n_scales // 4) + 1), dt)
    cands = [(sg[:, None, None] * fac_g[None, :, None] * thp[:, None, :]).reshape(-1, M),
             (fac_l[None, :, None] * th_loc[:, None, :]).reshape(-1, M),
             fac_l[:, None] * d.init_th[None]]  # never picked without an init (below)
    cand = jnp.concatenate(cands, 0)  # (C,M)
    cost, I0c, bgc = _candidate_costs(d, (S, Sx_f, Sy_f), cand, I0_range, spec)
    cost = jnp.where(jnp.isfinite(cost), cost, jnp.inf)
    # the init's candidates count only for disks that have one
    cost = cost.at[-fac_l.shape[0]:].set(jnp.where(d.has_init, cost[-fac_l.shape[0]:], jnp.inf))
    order = jnp.argsort(cost)[:spec.n_starts]
    p0 = jnp.concatenate([cand[order], I0c[order, None], bgc[order, None]], -1)
    p0 = jnp.where(jnp.isfinite(p0), p0, 0.0)
    return p0.at[:, :M].multiply(d.free[None].astype(dt))


def _warm_select(d: GuessData, bases, I0_range, spec: GuessSpec):
    """Warm starts: the given start ``init_th`` and, for ``n_starts > 1``, scalings of it by
    up to +-15 %, the ``n_starts`` cheapest (scored as in :func:`_select`) as
    ``[theta, I0, bg]``; no grid search."""
    M = d.B.shape[-1]
    dt = d.pts.dtype
    nf = 2 * spec.n_starts - 1  # odd: the start itself (factor 1) is one of them
    fac = jnp.asarray(np.geomspace(1.0 / 1.15, 1.15, nf) if nf > 1 else np.ones(1), dt)
    cand = fac[:, None] * d.init_th[None]
    cost, I0c, bgc = _candidate_costs(d, bases, cand, I0_range, spec)
    order = jnp.argsort(jnp.where(jnp.isfinite(cost), cost, jnp.inf))[:spec.n_starts]
    p0 = jnp.concatenate([cand[order], I0c[order, None], bgc[order, None]], -1)
    p0 = jnp.where(jnp.isfinite(p0), p0, 0.0)
    return p0.at[:, :M].multiply(d.free[None].astype(dt))


def _candidate_costs(d: GuessData, bases, cand, I0_range, spec: GuessSpec):
    """Variable-projection cost, I0 and background of every candidate (C, M)."""
    S, Sx_f, Sy_f = bases
    cst = 1 if spec.side > 0 else 2  # candidate costs on a fixed pixel subset
    ph = jnp.einsum("pcm,nm->npc", S[::cst], cand)
    if _local_blur(spec):
        g2c = grad_phase_sq(ph, jnp.einsum("pcm,nm->npc", Sx_f[::cst], cand),
                            jnp.einsum("pcm,nm->npc", Sy_f[::cst], cand))
        s2 = fringe_s2(ph[..., 0] ** 2 + ph[..., 1] ** 2, spec.dark, True, contrast=blur_contrast(g2c, spec.blur))
    else:
        s2 = fringe_s2(ph[..., 0] ** 2 + ph[..., 1] ** 2, spec.dark, True)  # (C,P')
    yc, wc = d.y[::cst], d.w[::cst]
    if spec.blur > 0 and spec.side > 0:
        # model = I0 * blur(s2 * inside) + bg (the blur of a constant is the constant)
        s2b = jnp.where(d.inside[None], s2, 0.0)
        s2 = gaussian_blur(s2b.reshape(-1, spec.side, spec.side), spec.blur).reshape(s2.shape[0], -1)
    if spec.fix_bg:
        return vp_cost(s2, yc, wc, d.I0f, d.bgf, spec.fix_I0, True)
    return vp_cost_clip(s2, yc, wc, *I0_range)
