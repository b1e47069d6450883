"""Force inversion: fit the contact forces of every disk of a frame at once.

Model (per disk, see REFERENCE.md section 1): the image inside a disk is
``I = I0 * sin^2(phi / 2) + background`` (dark field; ``cos^2`` bright field) with the
photoelastic phase ``phi = 2 pi (sigma1 - sigma2) / f_sigma`` of the Flamant sum. The
stress is *linear* in the contact forces, so for each disk we precompute, once, the two
phase components ``(2 pi (sxx - syy) / f_sigma, 4 pi sxy / f_sigma)`` per unit parameter
at every pixel (a (P, 2, M) basis). A residual evaluation is then one small matrix product
plus a cosine, and the exact Jacobian (``jacfwd``) costs ~M such products.

Parameters (per disk): ``theta`` (M,), the coordinates of ``x = [fn_1..fn_K, ft_1..ft_K]``
in an orthonormal basis ``B`` (2K, M) of the null space of the disk's 3 x 2K balance
matrix (:func:`photojax.scene.nullspace_basis`), in units of
``F1 = synthetic.fringe_force(R, f_sigma, m_per_px)`` (one fringe at the centre of a
Brazilian disk), so ``x = F1 B theta`` balances exactly; plus ``I0`` and ``background``.

Pixels used: the disk's in-image pixels, minus a rim band, minus an exclusion patch around
every contact (the point-load model is invalid there), optionally subsampled. Saturated
pixels (``>= saturation``) are modelled as clipped (censored residual ``min(model, s) - s``).
With ``optics.blur_sigma_px > 0`` the default (``blur_model="local"``) treats the fringes as
locally plane waves: a Gaussian PSF of width s turns ``cos(phi)`` into
``cos(phi) exp(-s^2 |grad phi|^2 / 2)`` (exact for a phase linear over the PSF), with
``grad phi`` from the analytic spatial derivative of the phase basis, so blurred images are
fitted on the same compact pixel lists as sharp ones. ``blur_model="exact"`` models each
disk on a square crop blurred with :func:`photojax.forward.render.gaussian_blur` (slower; used by the
Newton's-third-law mode).

Initial guess (all vectorised over disks): the image's mean ``G^2 = |grad I|^2`` (central differences, noise floor
removed, normalised by a robust ``I0`` estimate) matched to the forward model's own
``G^2`` of the disk's contact geometry at trial magnitudes (computed analytically from the
phase basis with the same central-difference response), split among contacts by the local
``G^2`` near each contact; then Gauss-Seidel sweeps over the contacts, each contact's
magnitude and direction chosen on a grid against its near-field pixels with the other
contacts' fields included; projected on the null space. Multi-start: for each disk the cost
(``I0``/``background`` eliminated linearly, variable projection) is evaluated on a grid of
scale factors for several splits in one vectorised pass, and Levenberg-Marquardt
(:func:`photojax.inverse.lsq.least_squares`) starts from the best few; the lowest cost wins. Every
disk is an independent problem: its answer does not depend on the rest of the batch.

Batching: disks are fitted in chunks of ``batch_size``. In independent mode they are sorted
by contact count and each chunk carries only the contact slots its disks need (active ones
first, an even count; padding a slot costs basis columns and null-space dimensions); contact
classes merge while that costs at most 10 % more chunk work, since each class is one more
set of compiled kernels (:func:`_contact_classes`). The LM
runs in rounds of 8 steps; problems still iterating are regrouped into full batches of the
same shape, so a batch no longer waits for its slowest disk. The compiled kernels of every
chunk shape are traced and compiled ahead in a worker thread as soon as the frame's shapes are
known (``PHOTOJAX_PRECOMPILE=0``: on first use); the guess stage's, before the pixel lists are
built, from the few largest disks (:func:`_early_bucket`; lists and checkerboard fits). A chunk
whose LM is still compiling waits while the next chunks' guess stages run. The host-side pixel
work (pixel lists, masks, noise and brightness estimates, compaction) runs per block of
``_HOST_BLOCK`` disks on threads, cache-sized and bit-identical to one whole-frame pass.

Newton's third law mode (``newton3=True``): every disk-disk contact carries one Cartesian
force shared (equal and opposite) by both disks, walls are one-sided, and the whole frame
is fitted jointly by a blocked Levenberg-Marquardt (per-disk Jacobian blocks assembled into
the frame's normal matrix); balance is exact through a frame-level null space (scipy) when
the frame has at most ``newton3_exact_max`` force unknowns, else enforced by penalty
residuals. It starts from the independent fit.
"""
from __future__ import annotations

import math
import warnings
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from photojax.inverse import lsq as _fit
from photojax.inverse.lsq import Status
from photojax.forward.optics import cos_sqrt, fast_cos
from photojax.forward.stress import fringe_force
from photojax.inverse.settings import SolveSettings
from photojax.forward.render import crop_side, disk_pixels, gaussian_blur
from photojax import runtime
from photojax.runtime import disk_blocks
from photojax.scene import Contacts, Disks, Forces, Optics, balance_matrix, from_fnft, nullspace_basis
from photojax.scene import validate_contacts, validate_disks, validate_optics

#: contact classes merge while the chunk work grows by at most this fraction (see _contact_classes)
_CLASS_MERGE_TOLERANCE = 0.1
#: disks per block of the host-side pixel work (cache-sized (n_b, P) temporaries)
_HOST_BLOCK = 128

__all__ = ["FitResult", "fit_forces", "condition_on_zero", "contact_table", "fringe_scale"]


class FitResult(NamedTuple):
    """Result of :func:`fit_forces` (host numpy arrays; N disks, K contacts).

    Attributes:
      forces: :class:`Forces` (N, K) magnitude (N) and alpha (rad); 0 on masked contacts.
      fn, ft: (N, K) normal and tangential force, N.
      stderr_fn, stderr_ft: (N, K) one-sigma uncertainties, N (from the parameter covariance).
      status: (N,) int, :class:`photojax.inverse.lsq.Status` (``FAILED`` = rms far above the noise).
      rms: (N,) root-mean-square intensity residual over the pixels used.
      noise: (N,) noise estimate from the image (or the user's ``noise``).
      I0, background: (N,) fitted (or fixed) brightness and background.
      iterations: (N,) LM iterations of the winning start.
      cost: (N,) ``1/2 sum r^2`` (penalty residuals included).
      n_pixels: (N,) number of pixels in each disk's residual.
      balance: (N, 3) net force (N, N) and torque / R (N) of the fitted forces.
      pairs: (Q, 4) int ``(i, k, j, l)``: each shared disk-disk contact once (i < j) in
        ``newton3`` mode, empty otherwise.
      mode: ``"independent"`` or ``"newton3-exact"`` / ``"newton3-penalty"``.
      cov_x: (N, 2K, 2K) covariance of each disk's ``x = [fn, ft]`` (N^2); in Newton's-third-
        law mode the per-disk block of the frame covariance.
    """

    forces: Forces
    fn: np.ndarray
    ft: np.ndarray
    stderr_fn: np.ndarray
    stderr_ft: np.ndarray
    status: np.ndarray
    rms: np.ndarray
    noise: np.ndarray
    I0: np.ndarray
    background: np.ndarray
    iterations: np.ndarray
    cost: np.ndarray
    n_pixels: np.ndarray
    balance: np.ndarray
    pairs: np.ndarray
    mode: str
    cov_x: np.ndarray | None = None


def fringe_scale(radius_px, optics: Optics):
    """Force unit of the fit per disk (N): one fringe at the centre of a diametrally loaded
    disk, :func:`photojax.forward.stress.fringe_force`."""
    return fringe_force(radius_px, optics.f_sigma, optics.m_per_px)


# --------------------------------------------------------------------------- device kernels


def _phase_basis(points, R, beta, mask, B=None):
    """(P, 2, M) phase components per unit theta (theta in fringe-force units); with
    ``B=None`` the (P, 2, 2K) components per unit (fn, ft).

    For a force F (N) at contact k the Flamant field gives (2-D, N/m)
    ``sigma = -(2 / pi) (d . F) d d^T / (|d|^4 m)``; with ``f = theta F1`` and
    ``F1 / (f_sigma m) = pi R / 4`` the phase components ``2 pi (sxx - syy) / f_sigma`` and
    ``4 pi sxy / f_sigma`` are ``-pi R (d . c) (dx^2 - dy^2, 2 dx dy) / |d|^4`` for a unit
    direction c.
    """
    cb, sb = jnp.cos(beta), jnp.sin(beta)
    pk = R * jnp.stack([cb, sb], -1)  # (K,2)
    d = points[:, None, :] - pk[None]  # (P,K,2)
    dx, dy = d[..., 0], d[..., 1]
    r2 = dx * dx + dy * dy
    ok = (r2 > (1e-6 * R) ** 2) & mask[None, :]
    inv_r4 = jnp.where(ok, 1.0 / jnp.where(ok, r2, 1.0) ** 2, 0.0)
    # unit fn: c = -n = -(cb, sb); unit ft: c = -t = -(sb, -cb)
    dcn = -(dx * cb + dy * sb)
    dct = -(dx * sb - dy * cb)
    g = -jnp.pi * R * inv_r4
    D = dx * dx - dy * dy
    E = 2.0 * dx * dy
    G = jnp.stack([jnp.concatenate([g * dcn * D, g * dct * D], -1),
                   jnp.concatenate([g * dcn * E, g * dct * E], -1)], 1)  # (P,2,2K)
    return G if B is None else G @ B  # (P,2,M)


def _s2(u, dark: bool, fast: bool = False, contrast=None):
    """``sin^2(phi / 2)`` (dark) / ``cos^2`` (bright) of ``phi = sqrt(u)``; ``contrast``
    multiplies ``cos(phi)`` (the local blur model's attenuation)."""
    # fast: plain polynomial cos of the root (no series branch; the caller needs no gradient)
    c = fast_cos(jnp.sqrt(jnp.maximum(u, 0.0))) if fast else cos_sqrt(u)
    if contrast is not None:
        c = c * contrast
    return 0.5 * (1.0 - c) if dark else 0.5 * (1.0 + c)


def _grad_phase_sq(ph, phx, phy):
    """``|grad phi|^2`` (rad^2 / px^2) of ``phi = |ph|`` from the phase components ph (..., 2)
    and their x / y derivatives; 0 where ``ph = 0`` (no NaN: the numerator vanishes there
    quadratically)."""
    u = ph[..., 0] ** 2 + ph[..., 1] ** 2
    a = ph[..., 0] * phx[..., 0] + ph[..., 1] * phx[..., 1]
    b = ph[..., 0] * phy[..., 0] + ph[..., 1] * phy[..., 1]
    return (a * a + b * b) / (u + 1e-12)


def _blur_contrast(g2, sigma):
    """Contrast left of ``cos(phi)`` by a Gaussian PSF of width ``sigma`` (px) for a locally
    linear phase: ``exp(-sigma^2 |grad phi|^2 / 2)``."""
    return jnp.exp(-0.5 * sigma * sigma * g2)


def _model(cfg, params, args):
    """Model intensity at the residual pixels of one disk."""
    dark, blur, side, censor = cfg[0], cfg[1], cfg[2], cfg[3]
    S = args["S"]
    M = S.shape[-1]
    th, I0, bg = params[:M], params[M], params[M + 1]
    ph = S @ th
    u = ph[:, 0] ** 2 + ph[:, 1] ** 2
    if blur > 0 and side == 0:  # local plane-wave blur on a pixel list
        g2 = _grad_phase_sq(ph, args["Sx"] @ th, args["Sy"] @ th)
        m = I0 * _s2(u, dark, contrast=_blur_contrast(g2, blur)) + bg
    else:
        m = I0 * _s2(u, dark) + bg
    if blur > 0 and side > 0:
        m = jnp.where(args["inside"], m, bg)
        m = gaussian_blur(m.reshape(side, side), blur).reshape(-1)
    if censor:
        sat = args["sat"]
        m = jnp.where(args["y"] >= sat, jnp.minimum(m, sat), m)
    return m


def _residual(cfg, params, args):
    dark, blur, side, censor, bounds, mu, penalty_balance = cfg
    y, w = args["y"], args["w"]
    r = jnp.where(w, _model(cfg[:4], params, args) - y, 0.0)
    out, valid = [r], [w]
    if bounds or penalty_balance:
        M = args["S"].shape[-1]
        x = args["B"] @ params[:M]
        K = x.shape[0] // 2
        fn, ft = x[:K], x[K:]
        km = args["kmask"]
        pw = args["pw"]
        if bounds:
            out += [pw * jnp.where(km, jax.nn.relu(-fn), 0.0),
                    pw * jnp.where(km, jax.nn.relu(jnp.abs(ft) - mu * fn), 0.0)]
            valid += [km, km]
        if penalty_balance:
            out.append(args["bw"] * (args["A"] @ x))
            valid.append(jnp.ones((3,), bool))
    if len(out) == 1:
        return r, w
    return jnp.concatenate(out), jnp.concatenate(valid)


def _vp_cost(s2, y, w, I0f, bgf, fix_I0, fix_bg):
    """Cost with I0 / background eliminated by linear least squares (variable projection).

    s2 (C, P); returns cost (C,), I0 (C,), bg (C,)."""
    wf = w.astype(s2.dtype)
    n = jnp.maximum(wf.sum(), 1.0)
    if fix_I0 and fix_bg:
        I0 = jnp.full(s2.shape[:1], I0f)
        bg = jnp.full(s2.shape[:1], bgf)
    elif fix_I0:
        I0 = jnp.full(s2.shape[:1], I0f)
        bg = ((y - I0[:, None] * s2) * wf).sum(-1) / n
    elif fix_bg:
        bg = jnp.full(s2.shape[:1], bgf)
        I0 = ((y - bgf) * s2 * wf).sum(-1) / jnp.maximum((s2 * s2 * wf).sum(-1), 1e-12)
    else:
        ms = (s2 * wf).sum(-1) / n
        my = (y * wf).sum() / n
        cov = (((s2 - ms[:, None]) * (y - my)) * wf).sum(-1)
        var = (((s2 - ms[:, None]) ** 2) * wf).sum(-1)
        I0 = cov / jnp.maximum(var, 1e-12)
        bg = my - I0 * ms
    r = (I0[:, None] * s2 + bg[:, None] - y) * wf
    return 0.5 * (r * r).sum(-1), I0, bg


def _vp_cost_clip(s2, y, w, I0lo, I0hi):
    """Variable projection with I0 restricted to [I0lo, I0hi] (no flat 'fits')."""
    wf = w.astype(s2.dtype)
    n = jnp.maximum(wf.sum(), 1.0)
    ms = (s2 * wf).sum(-1) / n
    my = (y * wf).sum() / n
    cov = (((s2 - ms[..., None]) * (y - my)) * wf).sum(-1)
    var = (((s2 - ms[..., None]) ** 2) * wf).sum(-1)
    I0 = jnp.clip(cov / jnp.maximum(var, 1e-12), I0lo, I0hi)
    bg = my - I0 * ms
    r = (I0[..., None] * s2 + bg[..., None] - y) * wf
    return 0.5 * (r * r).sum(-1), I0, bg


@partial(jax.jit, static_argnames=("dark", "blur", "side", "n_scales", "span", "n_starts", "fix_I0", "fix_bg",
                                   "want_full", "g2_stride"), compiler_options=runtime.JIT_OPTIONS_GUESS)
def _starts(pts, R, beta, kmask, B, free, y, w, gmask, inside, g2d, I0est, excl, I0f, bgf, init_th, has_init,
            near_idx, near_ok, n_sweeps, *, dark, blur, side, n_scales, span, n_starts, fix_I0, fix_bg, want_full,
            g2_stride=2):
    """Phase basis, initial guesses and multi-start selection for a chunk of disks.

    ``has_init`` (C,) bool: the disk's ``init_th`` is a start (else ignored); ``n_sweeps``
    (traced int): coarse contact sweeps. Both are traced, so first fits, rescues and warm
    refits share one compiled function per shape. ``g2_stride``: stride of the G^2 calibration
    through the pixel list (1 when the list is already a checkerboard: a stride there can
    alias with the lattice)."""
    K = beta.shape[-1]
    M = B.shape[-1]
    dt = pts.dtype
    trial = jnp.asarray(np.geomspace(0.03, 40.0, 32), dt)  # fringe units
    fgrid = jnp.asarray(np.geomspace(0.1, 4.0, 36), dt)  # x the disk's G^2 mean force
    agrid = jnp.asarray(np.linspace(-0.8, 0.8, 9), dt)

    def one(a):
        pts, R, beta, km, B, free, y, w, gm, ins, g2d, I0e, ex, i0f, bgf, th_init, hi, nidx, nok = a
        G = _phase_basis(pts, R, beta, km)  # (P,2,2K) full basis
        S = G @ B  # (P,2,M)
        nk = jnp.maximum(km.sum(), 1)
        I0lo, I0hi = (i0f, i0f) if fix_I0 else (0.6 * I0e, 1.6 * I0e + 1e-6)
        # ---- (2) G^2 splits calibrated by the forward model's own G^2
        tx = jnp.zeros_like(pts).at[:, 0].set(1.0)
        ty = jnp.zeros_like(pts).at[:, 1].set(1.0)
        st_ = g2_stride  # fixed strides: a disk's answer must not depend on the batch's pixel padding
        local_blur = blur > 0 and side == 0
        # spatial derivatives of the basis: on the strided pixels for the G^2 calibration, at
        # every pixel when the local blur model needs them
        src = slice(None) if local_blur else slice(None, None, st_)
        Sx_f = jax.jvp(lambda p: _phase_basis(p, R, beta, km, B), (pts[src],), (tx[src],))[1]
        Sy_f = jax.jvp(lambda p: _phase_basis(p, R, beta, km, B), (pts[src],), (ty[src],))[1]
        Sx, Sy = (Sx_f[::st_], Sy_f[::st_]) if local_blur else (Sx_f, Sy_f)
        pk = R * jnp.stack([jnp.cos(beta), jnp.sin(beta)], -1)
        dist = jnp.sqrt(jnp.sum((pts[:, None, :] - pk[None]) ** 2, -1))  # (P,K)
        near = gm[:, None] & (dist < 0.45 * R) & (dist > ex) & km[None, :]
        cnt = near.sum(0)
        loc = jnp.where(cnt > 0, (g2d[:, None] * near).sum(0) / jnp.maximum(cnt, 1), jnp.nan)
        locmean = jnp.nanmean(jnp.where(km, loc, jnp.nan))
        locmean = jnp.where(jnp.isfinite(locmean), locmean, 1.0)
        loc = jnp.where(km & jnp.isfinite(loc), jnp.maximum(loc, 0.0), locmean)
        loc = jnp.maximum(loc, 1e-3 * jnp.maximum(locmean, 1e-12))
        splits = jnp.stack([jnp.sqrt(loc), jnp.ones_like(loc)])  # (Ps,K)
        splits = jnp.where(km[None], splits, 0.0)
        splits = splits / jnp.maximum(splits.sum(-1, keepdims=True) / nk, 1e-30)
        xs = jnp.concatenate([splits, jnp.zeros_like(splits)], -1)  # (Ps,2K)
        thp = xs @ B  # (Ps,M)  (B orthonormal)
        xp = thp @ B.T
        fmean = jnp.sum(jnp.hypot(xp[:, :K], xp[:, K:]) * km[None], -1) / nk
        thp = thp / jnp.maximum(fmean, 1e-12)[:, None]
        # G^2 calibration on a strided pixel subset
        av = S[::st_] @ thp.T  # (P',2,Ps)
        ax = Sx @ thp.T
        ay = Sy @ thp.T
        amag = jnp.sqrt(jnp.sum(av * av, 1) + 1e-30)  # (P,Ps)
        dax = jnp.sum(av * ax, 1) / amag
        day = jnp.sum(av * ay, 1) / amag
        gmf = gm[::st_].astype(dt)
        ng = jnp.maximum(gmf.sum(), 1.0)

        def g2m(s):  # central-difference response of sin^2(s a / 2) (what the image's G^2 measures)
            # sin^2 t = (1 - cos 2t) / 2 with the vectorised polynomial cos (9x faster on CPU)
            sin2 = lambda t: 0.5 * (1.0 - fast_cos(2.0 * t))
            v = 0.25 * sin2(s * amag) * (sin2(s * dax) + sin2(s * day))
            return (v * gmf[:, None]).sum(0) / ng  # (Ps,)

        G2 = jax.vmap(g2m)(trial)  # (T,Ps)
        target = (g2d[::st_] * gmf).sum() / ng / jnp.maximum(I0e, 1e-6) ** 2
        above = G2 >= target
        idx = jnp.where(above.any(0), jnp.argmax(above, 0), jnp.argmax(G2, 0))
        lo = jnp.clip(idx - 1, 0, trial.shape[0] - 1)
        ar = jnp.arange(G2.shape[1])
        g_lo, g_hi = G2[lo, ar], G2[idx, ar]
        tl, th_ = jnp.log(trial[lo]), jnp.log(trial[idx])
        frac = jnp.clip((target - g_lo) / jnp.maximum(g_hi - g_lo, 1e-30), 0.0, 1.0)
        sg = jnp.where(idx == 0, trial[0], jnp.exp(tl + frac * (th_ - tl)))
        # ---- (3) contact-by-contact refinement (Gauss-Seidel over contacts): for contact k a
        # magnitude x direction grid on its near-field pixels, the other contacts' fields
        # included, starting from the G^2 guess; the result is projected on the null space
        Gnear = G[nidx]  # (K,Pn,2,2K)
        yk = y[nidx]  # (K,Pn)
        fine_f = jnp.asarray(np.geomspace(0.85, 1.18, 7), dt)
        fine_a = jnp.asarray(np.linspace(-0.12, 0.12, 5), dt)
        kmm = jnp.concatenate([km, km])

        def sweep_k(k, x, fine):
            xo = x.at[k].set(0.0).at[K + k].set(0.0)
            Gk = Gnear[k]  # (Pn,2,2K)
            base = Gk @ xo  # (Pn,2)
            gn = jnp.take(Gk, k, axis=2)
            gt = jnp.take(Gk, K + k, axis=2)
            if fine:  # fine sweep around the current value
                f0 = jnp.maximum(jnp.hypot(x[k], x[K + k]), 0.02 * sg[0])
                a0 = jnp.arctan2(x[K + k], jnp.maximum(x[k], 1e-30))
                fg, ag = f0 * fine_f[:, None], a0 + fine_a[None, :]
            else:  # magnitudes within a factor of the G^2 estimate (no aliased giants)
                fg, ag = sg[0] * fgrid[:, None], agrid[None, :]
            fg, ag = jnp.broadcast_arrays(fg, ag)
            cf, sf = (fg * jnp.cos(ag)).reshape(-1), (fg * jnp.sin(ag)).reshape(-1)
            ph = base[None] + cf[:, None, None] * gn[None] + sf[:, None, None] * gt[None]  # (C,Pn,2)
            s2l = _s2(ph[..., 0] ** 2 + ph[..., 1] ** 2, dark, True)
            cl, _, _ = _vp_cost_clip(s2l, yk[k], nok[k], I0lo, I0hi)
            cl = jnp.where(jnp.isfinite(cl), cl, jnp.inf)
            j = jnp.argmin(cl)
            upd = km[k] & nok[k].any()
            x = x.at[k].set(jnp.where(upd, cf[j], x[k]))
            return x.at[K + k].set(jnp.where(upd, sf[j], x[K + k]))

        # only active contacts are swept (in slot order): padded slots would cost a full grid each
        act = jnp.argsort(~km, stable=True)
        nact = km.sum()

        def sweeps(x):
            x = jax.lax.fori_loop(0, n_sweeps * nact, lambda i, x: sweep_k(act[i % jnp.maximum(nact, 1)], x, False), x)
            x = jax.lax.fori_loop(0, nact, lambda j, x: sweep_k(act[j], x, True), x)
            return jnp.where(kmm, x, 0.0)

        zk = jnp.zeros((K,), dt)
        x_st = [jnp.concatenate([sg[0] * splits[0], zk]), jnp.concatenate([0.6 * sg[1] * splits[1], zk])]
        x_st[1] = jnp.where(hi, th_init @ B.T, x_st[1])
        xl = jax.vmap(sweeps)(jnp.stack(x_st))  # (2,2K)
        th_loc = xl @ B  # (2,M) projected on the balanced subspace
        f_loc, a_loc = jnp.hypot(xl[0, :K], xl[0, K:]), jnp.arctan2(xl[0, K:], xl[0, :K])
        # ---- candidates: scale factors around each guess
        fac_g = jnp.asarray(np.geomspace(1.0 / span, span, n_scales), dt)
        fac_l = jnp.asarray(np.geomspace(1.0 / 1.3, 1.3, 2 * (n_scales // 4) + 1), dt)
        cands = [(sg[:, None, None] * fac_g[None, :, None] * thp[:, None, :]).reshape(-1, M),
                 (fac_l[None, :, None] * th_loc[:, None, :]).reshape(-1, M)]
        cands.append(fac_l[:, None] * th_init[None])  # never picked without an init (below)
        cand = jnp.concatenate(cands, 0)  # (C,M)
        cst = 1 if side > 0 else 2  # candidate costs on a fixed pixel subset
        ph = jnp.einsum("pcm,nm->npc", S[::cst], cand)
        if local_blur:
            g2c = _grad_phase_sq(ph, jnp.einsum("pcm,nm->npc", Sx_f[::cst], cand),
                                 jnp.einsum("pcm,nm->npc", Sy_f[::cst], cand))
            s2 = _s2(ph[..., 0] ** 2 + ph[..., 1] ** 2, dark, True, contrast=_blur_contrast(g2c, blur))
        else:
            s2 = _s2(ph[..., 0] ** 2 + ph[..., 1] ** 2, dark, True)  # (C,P')
        yc, wc = y[::cst], w[::cst]
        if blur > 0 and side > 0:
            # model = I0 * blur(s2 * inside) + bg (the blur of a constant is the constant)
            s2b = jnp.where(ins[None], s2, 0.0)
            s2 = gaussian_blur(s2b.reshape(-1, side, side), blur).reshape(s2.shape[0], -1)
        if fix_bg:
            cost, I0c, bgc = _vp_cost(s2, yc, wc, i0f, bgf, fix_I0, True)
        else:
            cost, I0c, bgc = _vp_cost_clip(s2, yc, wc, I0lo, I0hi)
        cost = jnp.where(jnp.isfinite(cost), cost, jnp.inf)
        # the init's candidates count only for disks that have one
        cost = cost.at[-fac_l.shape[0]:].set(jnp.where(hi, cost[-fac_l.shape[0]:], jnp.inf))
        order = jnp.argsort(cost)[:n_starts]
        p0 = jnp.concatenate([cand[order], I0c[order, None], bgc[order, None]], -1)
        p0 = jnp.where(jnp.isfinite(p0), p0, 0.0)
        p0 = p0.at[:, :M].multiply(free[None].astype(dt))
        info = jnp.concatenate([sg, target[None], f_loc, a_loc])
        out = (S, p0, info, G) if want_full else (S, p0, info)
        return out + ((Sx_f, Sy_f) if local_blur else ())

    return jax.lax.map(one, (pts, R, beta, kmask, B, free, y, w, gmask, inside, g2d, I0est, excl, I0f, bgf, init_th,
                             has_init, near_idx, near_ok), batch_size=8)


@partial(jax.jit, static_argnames=("ns",))
def _lm_inputs(args, p0, pm, gi, *, ns):
    """The LM's inputs for one chunk, on the device: the pixel lists (``S``, ``Sx``, ``Sy``,
    ``y``, ``inside``; (C, P, ...)) gathered to ``gi`` (C, Pl) (None: all pixels), and every
    problem repeated once per start (C -> C ns rows). ``p0`` (C, ns, M + 2), ``pm`` (C, M + 2)."""
    if gi is not None:
        take = lambda v: jnp.take_along_axis(v, gi.reshape(gi.shape + (1,) * (v.ndim - 2)), axis=1)
        args = {k: take(v) if k in ("S", "Sx", "Sy", "y", "inside") else v for k, v in args.items()}
    rep = lambda a: jnp.repeat(a, ns, axis=0)
    return jax.tree.map(rep, args), p0.reshape(-1, p0.shape[-1]), rep(pm)


_FN_CACHE: dict = {}


def _residual_fn(cfg):
    """One residual callable per configuration (keeps the compiled solver cached)."""
    if cfg not in _FN_CACHE:
        _FN_CACHE[cfg] = partial(_residual, cfg)
    return _FN_CACHE[cfg]


# --------------------------------------------------------------------------- host helpers


def _validate_image(image):
    a = np.asarray(image)
    if a.dtype == bool or not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
        raise ValueError(f"image must be a real numeric (H, W) array, got dtype {a.dtype}")
    if a.ndim == 3 and a.shape[-1] == 1:
        a = a[..., 0]
    if a.ndim != 2:
        raise ValueError(f"image must be a single-channel (H, W) array, got shape {a.shape}; "
                         "pass the photoelastic channel (e.g. green - 0.5 red)")
    if a.shape[0] < 3 or a.shape[1] < 3:
        raise ValueError(f"image is too small: {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError("image contains non-finite values (NaN or inf); fix or mask them first")
    return a


def _quad_residual_kernel():
    o = np.array([-1.0, 0.0, 1.0])
    yy, xx = np.meshgrid(o, o, indexing="ij")
    x, y = xx.ravel(), yy.ravel()
    X = np.stack([np.ones(9), x, y, x * x, y * y, x * y], -1)
    Hm = X @ np.linalg.pinv(X)
    k = (np.eye(9) - Hm)[4]
    return (k / np.sqrt(np.sum(k * k))).reshape(3, 3)


def _noise_map(img):
    """Per-pixel residual of a local 3x3 quadratic fit, normalised so its std is sigma for
    white noise (smooth fringes up to second order do not leak in)."""
    from scipy.ndimage import correlate

    return correlate(img, _quad_residual_kernel(), mode="nearest")


def _g2_map(img):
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


def _masked_quantiles(v, m, qs):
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


def _near_contacts(C, t, pkx, pky, kmask, thr2, within=None):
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


def _sq(a):
    """Squared distance thresholds: ``d <= a  <=>  d^2 <= _sq(a)`` for d >= 0 (-1 where a < 0)."""
    return np.where(a >= 0, np.square(a), -1.0)


def _pixel_geometry(rows, cols, C, R, rim, excl, pkx, pky, kmask, shape, blur):
    """The fit's per-pixel geometry on pixel lists ``rows, cols`` (N, P) of disks ``C, R``:
    ``(inimg, px, py, r2, near_ex, near_ex1, use)``, with ``use`` = in the image, within
    ``R - rim`` of the centre, ``2 sigma`` of blur inside the border and farther than ``excl``
    from every active contact (``near_ex``; ``near_ex1``: ``excl + 1``). Per disk, so a subset
    of disks gives exactly its rows of the full frame's arrays."""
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
    near_ex, near_ex1 = _near_contacts(C, tmpl, pkx, pky, kmask, [_sq(excl), _sq(excl + 1.0)], within=R - rim)
    use = inimg & (r2 <= _sq(R - rim)[:, None])
    if blur > 0:
        bm = int(math.ceil(2 * blur))
        use &= (rows >= bm) & (rows < H - bm) & (cols >= bm) & (cols < W - bm)
    use &= ~near_ex
    return inimg, px, py, r2, near_ex, near_ex1, use


def _early_bucket(C, R, rim, excl, pkx, pky, kmask, shape, blur, q: int, batch: int = 64, max_disks: int = 512):
    """The pixel bucket ``_bucket(max_i count(use_i [& checkerboard]))`` of a frame, from a few
    disks: the others are bounded by the lattice points within ``rho = R - rim``, at most
    ``pi (rho + h)^2 / a`` (cells of area a = 1 / 2 and circumradius h = 0.71 / 1 for q = 1 / 2
    tile the plane). Disks are counted exactly, ``batch`` at a time, largest bound first, until
    the bucket is settled; None when ``max_disks`` counted disks do not settle it."""
    rho = np.maximum(np.asarray(R, float) - rim, 0.0)
    h, a = (0.7072, 1.0) if q == 1 else (1.0, 2.0)
    U = np.where(np.asarray(R, float) - rim >= 0, np.floor(np.pi * (rho + h) ** 2 / a) + 1, 0).astype(np.int64)
    order = np.argsort(-U, kind="stable")
    best = 0
    settled = lambda rest: rest <= best or _bucket(max(rest, 1)) == _bucket(max(best, 1))
    for s0 in range(0, len(order), batch):
        if settled(int(U[order[s0]])):  # no disk left can reach another bucket
            break
        if s0 >= max_disks:
            return None
        sel = order[s0:s0 + batch]
        ps = disk_pixels(Disks(C[sel], R[sel]), shape, layout="list")
        rows, cols = ps.rows, ps.cols  # int32 (PixelSet)
        use = _pixel_geometry(rows, cols, C[sel], R[sel], rim, excl[sel], pkx[sel], pky[sel], kmask[sel], shape,
                              blur)[-1]
        best = max(best, int((use & _subsample_mask(rows, cols, q)).sum(1).max()))
    return _bucket(max(best, 1))


def _bucket(n: int) -> int:
    """Round a size up to a few steps per octave (fewer distinct compiled shapes)."""
    if n <= 64:
        return 64
    b = 2 ** int(math.floor(math.log2(n)))
    for f in (1.0, 1.25, 1.5, 1.75, 2.0):
        if n <= int(b * f):
            return int(b * f)
    return 2 * b


def _subsample_mask(rows, cols, q: int):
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


# --------------------------------------------------------------------------- main API


def _contact_classes(kmask, bs: int, mdim, tolerance: float = 0.1):
    """Contact slots per disk's chunk class, (N,) even ints in [2, K].

    In independent mode disks are fitted in chunks of ``bs`` of one class each, with only
    the slots the class needs (the basis costs P K M, the LM P M^2). Each class is one more
    set of compiled kernels (~4 s to compile on a 2-core CPU), so a class smaller than one
    chunk joins the next larger one, and further classes merge (smallest first) while the
    frame's chunk work, ``sum over chunks of (8 + M)`` (measured: a 128-disk chunk takes
    ~0.43 s + 0.05 s per parameter M on this CPU), stays within ``1 + tolerance`` of the
    unmerged layout's. ``mdim(Kc)``: parameters M of a class."""
    K = kmask.shape[1]
    kcls = np.minimum(K, np.maximum(2, 2 * ((kmask.sum(1) + 1) // 2)))
    for kc in np.unique(kcls)[:-1]:
        if (kcls == kc).sum() < bs:
            kcls[kcls == kc] = np.min(kcls[kcls > kc])
    work = lambda kc: sum(-(-int((kc == c).sum()) // bs) * (8 + mdim(int(c))) for c in np.unique(kc))
    base = work(kcls)
    while len(np.unique(kcls)) > 1:
        c0, c1 = np.unique(kcls)[:2]
        trial = np.where(kcls == c0, c1, kcls)
        if work(trial) > (1.0 + tolerance) * base:
            break
        kcls = trial
    return kcls


def fit_forces(image, disks: Disks, contacts: Contacts, optics: Optics, settings: SolveSettings | None = None, *,
               init: Forces | None = None, noise: float | None = None, I0=None, background=None) -> FitResult:
    """Fit the contact forces of every disk in ``image``.

    Args:
      image: (H, W) photoelastic intensity (float or integer; with ``settings.dtype = "auto"``
        the fit runs in the image's float dtype, else in JAX's default float).
      disks, contacts: geometry (px) and contacts padded to K (``partner``: disk index,
        ``WALL`` or ``NONE``).
      optics: ``f_sigma``, ``m_per_px``, polariscope and ``blur_sigma_px`` are used;
        ``I0`` / ``background`` are the starting (or fixed) values.
      settings: :class:`SolveSettings` (default: its defaults, the ``"fast"`` preset).
      init: optional starting Forces (N, K); projected onto the balanced subspace and used
        as the first start (the multi-start grid is still searched).
      noise: image noise sigma (default: estimated per disk from the image).
      I0, background: optional per-disk (N,) starting (or fixed) brightness and background
        (default: the optics' values).

    Returns:
      :class:`FitResult`.
    """
    s = SolveSettings() if settings is None else settings
    if not isinstance(s, SolveSettings):
        raise TypeError(f"settings must be a SolveSettings, got {type(s).__name__}")
    fit_I0, fit_background, rim_px, subsample = s.fit_I0, s.fit_background, s.rim_px, s.subsample
    exclusion_px = None if s.exclusion_px == "auto" else s.exclusion_px
    saturation = "auto" if s.saturation == "auto" else (None if s.saturation == "none" else s.saturation)
    balance, balance_weight, bounds, mu, bound_weight = s.balance, s.balance_weight, s.bounds, s.mu, s.bound_weight
    n_sweeps, rescue, n_scales, span, n_starts = s.n_sweeps, s.rescue, s.n_scales, s.span, s.n_starts
    max_steps, engine, max_fringe_density, stage1_steps = s.max_steps, s.engine, s.max_fringe_density, s.stage1_steps
    tol = None if s.tol == "auto" else s.tol
    fail_factor, batch_size, newton3 = s.fail_factor, s.batch_size, s.newton3
    newton3_exact_max, newton3_steps, blur_model = s.newton3_exact_max, s.newton3_steps, s.blur_model
    dtype = None if s.dtype == "auto" else s.dtype
    img = _validate_image(image)
    validate_disks(disks)
    n = int(np.asarray(disks.radii).shape[0])
    validate_contacts(contacts, n)
    validate_optics(optics)
    if balance not in ("exact", "penalty"):
        raise ValueError(f"balance must be 'exact' or 'penalty', got {balance!r}")
    if int(subsample) < 1:
        raise ValueError(f"subsample must be an integer >= 1, got {subsample}")
    if blur_model not in ("auto", "local", "exact"):
        raise ValueError(f"blur_model must be 'auto', 'local' or 'exact', got {blur_model!r}")
    if newton3 and blur_model == "local" and float(optics.blur_sigma_px) > 0:
        raise ValueError("newton3=True models blur exactly: use blur_model='auto' or 'exact'")
    if n_starts < 1 or n_scales < 1 or span < 1:
        raise ValueError("n_starts and n_scales must be >= 1 and span >= 1")
    if isinstance(saturation, str) and saturation != "auto":
        raise ValueError(f"saturation must be a number, 'auto' or None, got {saturation!r}")
    jax_float = jax.dtypes.canonicalize_dtype(np.float64)  # JAX's default float (no array created)
    if dtype is None:
        dtype = img.dtype if img.dtype in (np.float32, np.float64) and (
            img.dtype == np.float32 or jax_float == jnp.float64) else jax_float
    dtype = jnp.dtype(dtype)
    if tol is None:
        tol = 1e-8 if dtype == jnp.float64 else 1e-5
    beta = np.asarray(contacts.beta, float)
    kmask = np.asarray(contacts.mask, bool)
    partner = np.asarray(contacts.partner)
    K = beta.shape[1]
    if init is not None:
        if np.asarray(init.f).shape != beta.shape or np.asarray(init.alpha).shape != beta.shape:
            raise ValueError(f"init forces must have shape {beta.shape}")
        if not (np.all(np.isfinite(init.f)) and np.all(np.isfinite(init.alpha))):
            raise ValueError("init forces contain non-finite values")
    if newton3:
        _check_partners(partner, kmask, n)
    H, W = img.shape
    imgf = img.astype(np.float64)
    R = np.asarray(disks.radii, float)
    C = np.asarray(disks.centers, float)
    F1 = fringe_scale(R, optics)
    blur = float(optics.blur_sigma_px)
    dark = optics.polariscope == "dark"
    excl = np.broadcast_to(np.maximum(3.0, 0.12 * R) if exclusion_px is None else np.asarray(exclusion_px, float),
                           (n,)).astype(float)
    if blur > 0:
        excl = excl + 2.0 * blur
    # the local model's bias grows with blur / radius (measured median |F| bias 0.24 % at
    # sigma = R / 50, 0.6 % at R / 25): "auto" takes it up to sigma = R / 40
    exact_blur = blur > 0 and (blur_model == "exact" or (blur_model == "auto" and (
        newton3 or blur > float(np.median(np.asarray(disks.radii, float))) / 40.0)))
    # blur mixes the outside into the rim band: 2 sigma when modelled on crops, 3 sigma (0.1 %
    # leakage) for the local model, which does not model the rim
    rim = float(rim_px) + ((2.0 if exact_blur else 3.0) * blur if blur > 0 else 0.0)
    I0_opt = np.broadcast_to(np.asarray(optics.I0 if I0 is None else I0, float), (n,))
    bg_opt = np.broadcast_to(np.asarray(optics.background if background is None else background, float), (n,))

    # the local blur model holds where the PSF halves the fringe contrast at most:
    # exp(-s^2 |grad phi|^2 / 2) >= 1/2  <=>  fringe density <= sqrt(2 ln 2) / (2 pi s)
    rho_max = float(max_fringe_density)
    if blur > 0 and not exact_blur:
        rho_max = min(rho_max, math.sqrt(2.0 * math.log(2.0)) / (2.0 * math.pi * blur))
    # ---- chunks: in independent mode the disks are sorted by active contacts and each chunk
    # carries only the contact slots its disks need (active ones first, an even count): the
    # basis costs P K M and the LM P M^2, so padded slots are not free
    bs = int(min(batch_size, max(8, 2 ** int(math.ceil(math.log2(max(n, 1)))))))
    grouped = not newton3
    # LM rounds of s1 steps: a batch iterates until its slowest problem stops, so the few
    # that need more continue together in later rounds
    s1 = min(int(max_steps), 8)
    mdim = lambda Kc: max(2 * Kc - 3, 1) if balance == "exact" else 2 * Kc  # parameters M of Kc slots
    kcls = _contact_classes(kmask, bs, mdim, _CLASS_MERGE_TOLERANCE)
    # checkerboard fits (subsample 2): the G^2 and near-field statistics on the device use the
    # fit's lattice too, which halves the pixel list, while each contact's near-field ring (see
    # near_idx below) keeps >= 96 of its pixels (the noise and brightness estimates below use
    # every pixel)
    Rm = float(np.median(R)) if n else 0.0
    ring_in = max(float(np.median(excl)) if n else 0.0, 0.2 * Rm)  # the typical near-field ring
    lattice = int(subsample) == 2 and 0.25 * math.pi * ((ring_in + 0.3 * Rm) ** 2 - ring_in ** 2) >= 96
    pkx = R[:, None] * np.cos(beta)
    pky = R[:, None] * np.sin(beta)
    margin = int(math.ceil(3 * blur)) if exact_blur else 0
    # crops (exact blur): side of the square crop of disk_pixels(layout="crop"); lists: 0
    side = crop_side(float(R.max()) if n else 1.0, 0.0, margin) if exact_blur else 0
    # ---- compile ahead: the guess-stage and LM kernels of every chunk shape are traced and
    # compiled in a worker thread as soon as the shapes are known, overlapping the host work
    # below and the execution of the earlier chunks (a cold frame compiles several seconds of
    # kernels; XLA compiles with the GIL released)
    skw = dict(dark=dark, blur=blur, side=side, n_scales=int(n_scales), span=float(span), n_starts=int(n_starts),
               fix_I0=not fit_I0, fix_bg=not fit_background, want_full=bool(newton3), g2_stride=1 if lattice else 2)
    ns = int(n_starts)
    n_near = 96  # near-field pixels per contact (guess stage)
    f_av = lambda *sh: jax.ShapeDtypeStruct(sh, dtype)
    b_av = lambda *sh: jax.ShapeDtypeStruct(sh, jnp.bool_)
    i_av = lambda *sh: jax.ShapeDtypeStruct(sh, jax.dtypes.canonicalize_dtype(np.int64))  # int32 unless x64
    to_dev = lambda a: _fit.to_device(a, dtype)  # converted on the host: no device kernel
    chunk_class = lambda pad: int(kcls[pad].max()) if grouped else K  # contact slots of a chunk

    def starts_avals(Kc, P):
        """Shapes of ``_starts``'s arguments for a chunk of contact class Kc (see prep_chunk)."""
        Mc = mdim(Kc)
        return (f_av(bs, P, 2), f_av(bs), f_av(bs, Kc), b_av(bs, Kc), f_av(bs, 2 * Kc, Mc), b_av(bs, Mc),
                f_av(bs, P), b_av(bs, P), b_av(bs, P), b_av(bs, P), f_av(bs, P), f_av(bs), f_av(bs), f_av(bs),
                f_av(bs), f_av(bs, Mc), b_av(bs), i_av(bs, Kc, n_near), b_av(bs, Kc, n_near),
                jax.ShapeDtypeStruct((), jnp.int32))

    def lm_avals(Kc, nb, Pl, Pw):
        """Shapes of a chunk's LM arguments (nb problems; Pl pixels, Pw for ``w``) for contact
        class Kc (see the chunk loop)."""
        Mc = mdim(Kc)
        args = {"S": f_av(nb, Pl, 2, Mc), "y": f_av(nb, Pl), "w": b_av(nb, Pw), "B": f_av(nb, 2 * Kc, Mc),
                "kmask": b_av(nb, Kc), "pw": f_av(nb), "bw": f_av(nb), "A": f_av(nb, 3, 2 * Kc), "sat": f_av(nb),
                "inside": b_av(nb, Pl)}
        if side == 0 and blur > 0:
            args |= {"Sx": f_av(nb, Pl, 2, Mc), "Sy": f_av(nb, Pl, 2, Mc)}
        return args

    ahead: dict = {}
    pool = None
    classes = ()
    if runtime.PRECOMPILE and stage1_steps == 0 and n:
        order0 = np.argsort(kcls, kind="stable") if grouped else np.arange(n)  # run_pass's first-pass order
        classes = tuple(dict.fromkeys(chunk_class(order0[c:c + bs]) for c in range(0, n, bs)))
        # a compile in flight also holds up any new small kernel of the main thread (none is
        # left in the chunk loop)
        pool = runtime.compile_pool()

    def submit_starts(Kc, P):
        """Compile the guess stage of class Kc for pixel bucket P ahead (once per shape)."""
        av = starts_avals(Kc, P)
        if ("starts", Kc) not in ahead or ahead[("starts", Kc)][1] != av:
            ahead[("starts", Kc)] = (pool.submit(lambda a=av: _starts.lower(*a, **skw).compile()), av)

    if pool is not None and side == 0 and (int(subsample) == 1 or lattice):
        # the guess stage's shapes follow from the geometry alone here (kept pixels = use
        # [& checkerboard]): its compile starts before the pixel lists are built
        P_early = _early_bucket(C, R, rim, excl, pkx, pky, kmask, (H, W), blur, int(subsample))
        if P_early is not None:
            for Kc in classes:
                submit_starts(Kc, P_early)

    # ---- pixel sets, the fit's per-pixel data and the per-disk statistics, built per block of
    # disks (each block's (n_b, P) temporaries stay in cache; blocks run on threads, as NumPy
    # releases the GIL in its array loops) in three phases separated by the frame-wide values
    # they need (saturation level, pixel bucket); every operation is per disk, so the arrays are
    # those of one whole-frame pass
    rmax = float(R.max()) if n else 1.0
    blocks, run_blocks = disk_blocks(n, _HOST_BLOCK, name="photojax-pixels")
    bl, counts = [], np.ones((1, 2), int)
    sat = None if saturation is None or isinstance(saturation, str) else float(saturation)
    censor = False
    if blocks:
        with runtime.worker("maps") as ex:
            # the frame's G^2 and noise maps, while the first phase runs
            fut = {"g2": ex.submit(_g2_map, imgf), "nz": ex.submit(_noise_map, imgf) if noise is None else None}

            def pixel_block(sl):
                """Phase 1: pixel lists, geometry, values; the block's saturation statistics."""
                d = Disks(C[sl], R[sl])
                pix = disk_pixels(d, (H, W), layout="crop", margin=margin, rmax=rmax) if exact_blur else \
                    disk_pixels(d, (H, W), layout="list", rmax=rmax)
                rows, cols = pix.rows, pix.cols  # int32 (PixelSet): no copies of the (N, P) lists
                rc, cc = np.clip(rows, 0, H - 1), np.clip(cols, 0, W - 1)
                _, px, py, r2, _, near_ex1, use = _pixel_geometry(rows, cols, C[sl], R[sl], rim, excl[sl], pkx[sl],
                                                                  pky[sl], kmask[sl], (H, W), blur)
                yv = imgf[rc, cc]
                vals = yv[use]
                top = float(vals.max()) if vals.size else -np.inf
                b = dict(rows=rows, cols=cols, rc=rc, cc=cc, px=px, py=py, r2=r2, near_ex1=near_ex1, use=use, yv=yv)
                return b, (top, int(np.sum(vals >= top)) if vals.size else 0, int(vals.size))

            bl, st = zip(*run_blocks(pixel_block, blocks))
            bl = list(bl)
            tops = np.array([t[0] for t in st])
            # saturation: the frame's top value, when more than 0.1 % of the disks' pixels sit there
            if isinstance(saturation, str):
                size = sum(t[2] for t in st)
                top = float(tops.max()) if size else 0.0
                at_top = sum(t[1] for t in st if t[0] == top)
                sat = top if size and at_top > max(10, 1e-3 * size) else None
            censor = sat is not None and bool(np.any(tops >= sat))

            def mask_block(i):
                """Phase 2: fitted / G^2 pixel masks, noise, brightness and G^2 per disk."""
                b, sl = bl[i], blocks[i]
                sub = _subsample_mask(b["rows"], b["cols"], int(subsample))
                use = b["use"]
                b["inside"] = b["r2"] < (R[sl] * R[sl])[:, None]
                b["w_fit"] = use & sub
                # G^2 / noise pixels: interior, away from contacts, not saturated
                gmask = use & (b["r2"] <= _sq(R[sl] - rim - 1.5)[:, None]) & ~b["near_ex1"]
                if censor:
                    gmask &= b["yv"] < sat
                b["gmask"] = gm_lat = gmask & sub if lattice else gmask  # (the lattice: see above)
                b["keep"] = b["w_fit"] | gm_lat
                rc, cc = b["rc"], b["cc"]
                g2 = fut["g2"].result()[rc, cc]
                if noise is None:
                    sg = 1.4826 * _masked_quantiles(np.abs(fut["nz"].result()[rc, cc]), gmask, [0.5])[0]
                else:
                    sg = np.full(len(rc), float(noise))
                b["g2c"] = g2 - sg[:, None] ** 2  # remove the noise floor of central differences
                b["sig"] = sg
                b["lo"], b["hi"] = _masked_quantiles(b["yv"], gmask, [0.01, 0.99])
                return int(b["keep"].sum(1).max()), int(b["w_fit"].sum(1).max())

            counts = np.array(run_blocks(mask_block, range(len(blocks))))
    sig, lo, hi = (np.concatenate([b[k] for b in bl]) if n else np.zeros(0) for k in ("sig", "lo", "hi"))
    if side == 0:
        P = _bucket(max(int(counts[:, 0].max()), 1))
    else:
        P = bl[0]["px"].shape[1] if n else 1
    cfg = (dark, blur, side, censor, bool(bounds), float(mu), balance == "penalty")
    fn = _residual_fn(cfg)
    # one LM pixel length per frame (the fitted pixels before the adaptive exclusion bound it)
    Pl_frame = min(_bucket(int(counts[:, 1].max())), P)
    if pool is not None:
        Pl = Pl_frame if side == 0 else P
        gi_av = i_av(bs, Pl) if side == 0 else None
        for Kc in classes:
            submit_starts(Kc, P)  # nothing new when the early bucket was right
            Mc = mdim(Kc)
            av = (lm_avals(Kc, bs, P, Pl), f_av(bs, ns, Mc + 2), b_av(bs, Mc + 2), gi_av)
            ahead[("inputs", Kc)] = (pool.submit(lambda a=av: _lm_inputs.lower(*a, ns=ns).compile()), av)
            av = (f_av(bs * ns, Mc + 2), lm_avals(Kc, bs * ns, Pl, Pl), b_av(bs * ns, Mc + 2))
            ahead[("lm", Kc)] = (pool.submit(_fit.precompile, fn, av[0], av[1], param_mask=av[2], engine=engine,
                                             max_steps=s1, tol=tol), av)

    def wait(key, actual):
        """Before a kernel's first call: wait for its compilation ahead and check the shapes."""
        fut, av = ahead.pop(key, (None, None))
        if fut is None:
            return
        try:
            fut.result()
        except Exception as e:  # the call itself compiles then (and raises if it must)
            warnings.warn(f"photojax: compiling {key} ahead failed ({e!r}); compiling on first use")
        shapes = lambda t: [(tuple(a.shape), jnp.dtype(a.dtype)) for a in jax.tree.leaves(t)]
        if shapes(av) != shapes(actual):
            warnings.warn(f"photojax: kernel {key} was compiled ahead for other shapes (a photojax bug; "
                          "it costs one more compilation, the results are unaffected)")

    I0est = np.maximum(hi - lo - 2 * sig, 1e-3 * max(np.abs(imgf).max(), 1e-12))
    if not fit_I0:
        I0est = I0_opt.copy()

    # per-contact near-field pixel lists (local Flamant match): up to Pn pixels per contact
    Pn = n_near
    inner = np.maximum(excl, 0.2 * R)
    names = ("px", "py", "yv", "g2c", "w_fit", "gmask", "inside")
    fields = {k: np.empty((n, P), np.float64 if k in ("px", "py", "yv", "g2c") else bool) for k in names}
    near_idx = np.zeros((n, K, Pn), np.int64)
    near_ok = np.zeros((n, K, Pn), bool)

    def compact_block(i):
        """Phase 3: (list layout) the pixels used, compacted to the bucket P; the near field."""
        b, sl = bl[i], blocks[i]
        if side == 0:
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
        else:
            for k in names:
                fields[k][sl] = b[k]
        bl[i] = None  # the block's full-template arrays are done with
        px, py, gmask = fields["px"][sl], fields["py"][sl], fields["gmask"][sl]
        Rb, inb = R[sl], inner[sl]
        for k in range(K):
            dk2 = np.square(px - pkx[sl, k:k + 1]) + np.square(py - pky[sl, k:k + 1])
            cand = gmask & (dk2 > _sq(inb)[:, None]) & (dk2 < _sq(inb + 0.3 * Rb)[:, None]) & kmask[sl, k:k + 1]
            cnt = cand.sum(1)
            order = np.argsort(~cand, axis=1, kind="stable")
            # evenly strided choice among the candidates
            pick = (np.arange(Pn)[None, :] * np.maximum(cnt, 1)[:, None] / Pn).astype(np.int64)
            pick = np.minimum(pick, np.maximum(cnt - 1, 0)[:, None])
            near_idx[sl, k] = np.take_along_axis(order, pick, 1)
            near_ok[sl, k] = (cnt > 0)[:, None] & ((np.arange(Pn)[None, :] < cnt[:, None]) | (cnt[:, None] >= Pn))

    run_blocks(compact_block, range(len(blocks)))
    px, py, yv, g2c, w_fit, gmask, inside = (fields[k] for k in names)

    # ---- null space
    def basis(beta, kmask):
        if balance == "exact":
            return nullspace_basis(beta, kmask)
        free = np.concatenate([kmask, kmask], -1)
        return np.broadcast_to(np.eye(2 * beta.shape[1]), free.shape + free.shape[-1:]) * free[:, None, :], free

    Bm, free = basis(beta, kmask)
    M = Bm.shape[-1]
    x_init = np.zeros((n, 2 * K))  # balanced-or-not start in fringe units, projected per chunk
    if init is not None:
        fi = np.asarray(init.f, float)
        ai = np.asarray(init.alpha, float)
        x0 = np.concatenate([fi * np.cos(ai), fi * np.sin(ai)], -1) / F1[:, None]
        x_init = np.where(np.concatenate([kmask, kmask], -1), x0, 0.0)
    A = balance_matrix(beta, kmask)
    npix = w_fit.sum(1).astype(float)

    G_keep = np.zeros((n, P, 2, 2 * K)) if newton3 else None
    res_x = np.zeros((n, 2 * K))
    res_covx = np.zeros((n, 2 * K, 2 * K))
    res_I0 = np.zeros(n)
    res_bg = np.zeros(n)
    res_cost = np.zeros(n)
    res_status = np.zeros(n, np.int64)
    res_it = np.zeros(n, np.int64)

    def prep_chunk(pad, x0n, use_init):
        """Host inputs of one chunk: its contact slots, basis and the guess stage's arguments."""
        Kc = chunk_class(pad)
        if grouped:
            perm = np.argsort(~kmask[pad], axis=1, kind="stable")[:, :Kc]
            beta_c, km_c = np.take_along_axis(beta[pad], perm, 1), np.take_along_axis(kmask[pad], perm, 1)
            B_c, free_c = basis(beta_c, km_c)
            A_c = balance_matrix(beta_c, km_c)
            nidx_c = np.take_along_axis(near_idx[pad], perm[:, :, None], 1)
            nok_c = np.take_along_axis(near_ok[pad], perm[:, :, None], 1)
        else:
            perm = np.broadcast_to(np.arange(K), (bs, K))
            beta_c, km_c, B_c, free_c, A_c = beta[pad], kmask[pad], Bm[pad], free[pad], A[pad]
            nidx_c, nok_c = near_idx[pad], near_ok[pad]
        perm2 = np.concatenate([perm, perm + K], 1)  # chunk x slots -> frame x slots
        th0 = np.einsum("nkm,nk->nm", B_c, np.take_along_axis(x0n[pad], perm2, 1))
        cut = lambda a: np.asarray(a)[pad]
        J = _fit.to_device
        Jd = to_dev
        pts = Jd(np.stack([cut(px), cut(py)], -1))
        sargs = (pts, Jd(R[pad]), Jd(beta_c), J(km_c), Jd(B_c), J(free_c), Jd(cut(yv)), J(cut(w_fit)),
                 J(cut(gmask)), J(cut(inside)), Jd(cut(g2c)), Jd(I0est[pad]), Jd(excl[pad]),
                 Jd(I0_opt[pad]), Jd(bg_opt[pad]), Jd(th0), J(np.full(bs, bool(use_init))), J(nidx_c),
                 J(nok_c), J(np.int32(n_sweeps)))
        return Kc, perm2, beta_c, km_c, B_c, free_c, A_c, sargs

    def ready(key):
        """The kernel needs no waiting: compiled ahead (or not compiled ahead at all)."""
        return key not in ahead or ahead[key][0].done()

    done, pending, deferred, pads = [], [], [], []

    def run_pass(sel, x0n, use_init):
        if grouped:
            sel = sel[np.argsort(kcls[sel], kind="stable")]
        nsel = len(sel)
        for lst in (done, pending, deferred, pads):
            lst.clear()
        for c in range(max(1, int(math.ceil(nsel / bs)))):
            idx = sel[c * bs:(c + 1) * bs]
            if len(idx):
                pads.append((idx, np.concatenate([idx, np.full(bs - len(idx), idx[-1])])))
        for idx, pad in pads:
            Kc, perm2, beta_c, km_c, B_c, free_c, A_c, sargs = prep_chunk(pad, x0n, use_init)
            Mc = B_c.shape[-1]
            cut = lambda a: np.asarray(a)[pad]
            px_c, py_c = cut(px), cut(py)
            w_c = cut(w_fit)
            wait(("starts", Kc), sargs)
            outs = _starts(*sargs, **skw)
            S, p0 = outs[:2]
            # adaptive exclusion: drop pixels where the best start's Flamant fringe density
            # exceeds max_fringe_density (aliased fringes make the landscape rough there):
            # dN/dr = theta R / (2 r^2) per px  ->  r_k >= sqrt(theta_k R / (2 rho))
            thb = np.asarray(p0)[:, 0, :Mc]
            x0 = np.einsum("nkm,nm->nk", B_c, thb)
            fk = np.hypot(x0[:, :Kc], x0[:, Kc:])
            Rp = R[pad, None]
            rk = np.minimum(np.sqrt(np.maximum(fk, 0.0) * Rp / (2.0 * rho_max)), 0.45 * Rp)
            wv = w_c.copy()
            pkx_c, pky_c = Rp * np.cos(beta_c), Rp * np.sin(beta_c)
            for k in range(Kc):
                dk = np.hypot(px_c - pkx_c[:, k:k + 1], py_c - pky_c[:, k:k + 1])
                wv &= ~((dk < rk[:, k:k + 1]) & km_c[:, k:k + 1])
            if newton3:
                G_keep[idx] = np.asarray(outs[3])[:len(idx)]
            npx = np.maximum(wv.sum(1), 1.0)
            sw = np.sqrt(npx)
            gi = None
            if side == 0:
                # the LM sees only the fitted pixels (subsampled, outside the adaptive
                # exclusion), compacted to a bucketed length: its cost scales with them
                sel_px = np.argsort(~wv, axis=1, kind="stable")[:, :Pl_frame]
                wv = np.take_along_axis(wv, sel_px, 1)
                gi = _fit.to_device(sel_px)
            args = {"S": S, "y": sargs[6], "w": _fit.to_device(wv), "B": to_dev(B_c), "kmask": _fit.to_device(km_c),
                    "pw": to_dev(bound_weight * sw), "bw": to_dev(balance_weight * sw), "A": to_dev(A_c),
                    "sat": to_dev(np.full(bs, sat if censor else np.inf)), "inside": sargs[9]}
            if side == 0 and blur > 0:  # local blur model: spatial derivatives of the basis
                args |= dict(zip(("Sx", "Sy"), outs[-2:]))  # _starts appends them last
            pm = np.concatenate([free_c, np.full((bs, 1), fit_I0), np.full((bs, 1), fit_background)], -1)
            deferred.append((idx, pad, Kc, Mc, B_c, perm2, npx, args, p0, pm, gi))
            # while this class's LM is still compiling, go on with the next chunks' guess stage
            # (at most 4 chunks: each holds its phase bases, ~0.1 GB for 128 disks)
            nxt = pads[len(done) + len(deferred)][1] if len(done) + len(deferred) < len(pads) else None
            can_defer = lambda: (nxt is not None and len(deferred) < 4 and not ready(("lm", deferred[0][2]))
                                 and ready(("starts", chunk_class(nxt))))
            while deferred and not can_defer():
                run_lm(*deferred.pop(0))
        finish_pass()

    def run_lm(idx, pad, Kc, Mc, B_c, perm2, npx, args, p0, pm, gi):
        wait(("inputs", Kc), (args, p0, pm, gi))
        args, p0f, pmf = _lm_inputs(args, p0, _fit.to_device(pm), gi, ns=ns)
        if fit_I0 and stage1_steps > 0:
            # stage 1: brightness held at the image's estimate so that a poor start cannot
            # collapse into a flat, fringe-free model (I0 -> 0); stage 2 frees it
            p0f = p0f.at[:, Mc].set(jnp.repeat(to_dev(I0est[pad]), ns))
            pm1 = pm.copy()
            pm1[:, Mc] = False
            o1 = _fit.least_squares(fn, p0f, args, param_mask=_fit.to_device(np.repeat(pm1, ns, axis=0)),
                                    engine=engine, max_steps=int(stage1_steps), tol=tol, covariance=False)
            p0f = o1.params
        wait(("lm", Kc), (p0f, args, pmf))
        out = _fit.least_squares(fn, p0f, args, param_mask=pmf, engine=engine, max_steps=s1, tol=tol)
        rec = {k: np.array(getattr(out, k)) for k in ("params", "cost", "status", "iterations", "covariance")}
        rows = np.nonzero((rec["status"] == Status.MAX_STEPS) & (np.arange(bs * ns) < len(idx) * ns))[0]
        if len(rows) and max_steps > s1:
            # host copies of the rows (device gathers would compile one kernel per row count)
            pending.append((len(done), rows, jax.tree.map(lambda a: np.asarray(a)[rows], (args, pmf))))
        done.append((idx, B_c, perm2, Mc, npx, rec))

    def finish_pass():
        while deferred:
            run_lm(*deferred.pop(0))
        # stragglers: the rows still iterating after s1 steps continue, regrouped into full
        # batches of the same shape (same compiled solver), s1 steps a round
        left = max_steps - s1
        while pending and left > 0:
            again = []
            for Mc in sorted({int(p[2][0]["S"].shape[-1]) for p in pending}):
                grp = [p for p in pending if p[2][0]["S"].shape[-1] == Mc]
                src = np.concatenate([np.stack([np.full(len(p[1]), p[0]), p[1]], 1) for p in grp])
                data = jax.tree.map(lambda *a: np.concatenate(a), *[p[2] for p in grp])
                p0s = np.concatenate([done[c][5]["params"][r] for c, r in ((p[0], p[1]) for p in grp)])
                B_rows = bs * ns
                for b0 in range(0, len(src), B_rows):
                    sl = np.arange(b0, min(b0 + B_rows, len(src)))
                    padr = np.concatenate([sl, np.full(B_rows - len(sl), sl[-1])])
                    a_b, pm_b = jax.tree.map(lambda a: _fit.to_device(a[padr]), data)
                    o = _fit.least_squares(fn, _fit.to_device(p0s[padr]), a_b, param_mask=pm_b, engine=engine,
                                           max_steps=s1, tol=tol)
                    o = {k: np.array(getattr(o, k))[:len(sl)] for k in
                         ("params", "cost", "status", "iterations", "covariance")}
                    for q, (c, r) in enumerate(src[sl]):
                        rec = done[c][5]
                        for k in ("params", "cost", "status", "covariance"):
                            rec[k][r] = o[k][q]
                        rec["iterations"][r] += o["iterations"][q]
                    more = np.nonzero(o["status"] == Status.MAX_STEPS)[0]
                    if len(more):
                        for c in np.unique(src[sl][more, 0]):
                            qs = more[src[sl][more, 0] == c]
                            again.append((int(c), src[sl][qs, 1], jax.tree.map(lambda a: a[sl[qs]], data)))
            pending[:] = again
            left -= s1
        for idx, B_c, perm2, Mc, npx, rec in done:
            cost = rec["cost"].astype(float).reshape(bs, ns)
            st = rec["status"].reshape(bs, ns)
            cost_sel = np.where(np.isfinite(cost) & (st != Status.DIVERGED), cost, np.inf)
            best = np.argmin(cost_sel, 1)
            take = lambda a: a.reshape((bs, ns) + a.shape[1:])[np.arange(bs), best]
            m = len(idx)
            newc = take(rec["cost"])[:m]
            better = ~(newc >= res_cost[idx])  # first pass: res_cost = inf
            ii = idx[better]
            prm = take(rec["params"]).astype(float)[:m][better]
            cov = take(rec["covariance"]).astype(float)[:m][better][:, :Mc, :Mc]
            Bb, p2 = B_c[:m][better], perm2[:m][better]
            xb = np.zeros((len(ii), 2 * K))
            np.put_along_axis(xb, p2, np.einsum("nkm,nm->nk", Bb, prm[:, :Mc]), 1)
            cb = np.zeros((len(ii), 2 * K, 2 * K))
            cb[np.arange(len(ii))[:, None, None], p2[:, :, None], p2[:, None, :]] = np.einsum(
                "nkm,nml,njl->nkj", Bb, cov, Bb)
            res_x[ii], res_covx[ii] = xb, cb
            res_I0[ii], res_bg[ii] = prm[:, Mc], prm[:, Mc + 1]
            res_cost[ii] = newc[better]
            res_status[ii] = take(rec["status"])[:m][better]
            res_it[ii] = take(rec["iterations"])[:m][better]
            npix[ii] = npx[:m][better]

    res_cost[:] = np.inf
    try:
        run_pass(np.arange(n), x_init, init is not None)
        for _ in range(int(rescue)):
            rms_ = np.sqrt(np.maximum(2.0 * res_cost, 0.0) / np.maximum(npix, 1))
            bad = np.nonzero(~(rms_ <= fail_factor * np.maximum(sig, 1e-12)) & (kmask.sum(1) >= 2))[0]
            if len(bad) == 0:
                break
            run_pass(bad, res_x, True)  # the first pass's chunk size: no new compiled shape
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)

    x = res_x * F1[:, None]
    covx = res_covx * (F1 ** 2)[:, None, None]
    fnv, ftv = x[:, :K], x[:, K:]
    I0f, bgf = res_I0, res_bg
    mode = "independent"
    pairs = np.zeros((0, 4), np.int64)
    if newton3:
        fnv, ftv, I0f, bgf, res_cost, res_status, res_it, covx, pairs, mode = _newton3(
            G_keep, n, K, M, Bm, F1, beta, kmask, partner, yv, w_fit, inside, fnv, ftv, I0f, bgf, res_status,
            cfg, fit_I0, fit_background, sat if censor else np.inf, newton3_exact_max, newton3_steps, dtype,
            npix, res_it)
    kk = np.concatenate([kmask, kmask], -1)
    covx = np.nan_to_num(np.where(kk[:, :, None] & kk[:, None, :], covx, 0.0), nan=np.inf)
    se = np.sqrt(np.maximum(np.diagonal(covx, axis1=1, axis2=2), 0.0))
    # zero-contact (K <= 1 active) disks have no free force parameter
    nact = kmask.sum(1)
    fnv = np.where(kmask, fnv, 0.0)
    ftv = np.where(kmask, ftv, 0.0)
    se_fn = np.where(kmask, se[:, :K], 0.0)
    se_ft = np.where(kmask, se[:, K:], 0.0)
    # data residual rms over the fitted pixels (penalties excluded)
    rms = np.sqrt(np.maximum(2.0 * res_cost, 0.0) / np.maximum(npix, 1))
    status = res_status.copy()
    bad = ~(np.all(np.isfinite(fnv), 1) & np.all(np.isfinite(ftv), 1) & np.isfinite(rms))
    fnv, ftv = np.nan_to_num(fnv), np.nan_to_num(ftv)
    se_fn, se_ft = np.nan_to_num(se_fn, nan=np.inf), np.nan_to_num(se_ft, nan=np.inf)
    status[bad] = Status.DIVERGED
    rms = np.nan_to_num(rms, nan=np.inf)
    failed = (rms > fail_factor * np.maximum(sig, 1e-12)) & (status != Status.DIVERGED)
    status[failed] = Status.FAILED
    status[npix == 0] = np.where(nact[npix == 0] <= 1, Status.CONVERGED, Status.FAILED)
    forces = from_fnft(fnv, ftv)  # NumPy in, NumPy out: no device kernels
    forces = Forces(forces.f, np.where(kmask, forces.alpha, 0.0))
    bal = np.einsum("nij,nj->ni", A, np.concatenate([fnv, ftv], -1))
    return FitResult(forces, fnv, ftv, se_fn, se_ft, status, rms, sig, np.nan_to_num(I0f), np.nan_to_num(bgf),
                     res_it, res_cost, npix, bal, pairs, mode, covx)


def condition_on_zero(result: FitResult, contacts: Contacts, drop) -> FitResult:
    """Impose zero force on the contacts ``drop`` (N, K) bool of an independent fit without
    refitting.

    The fit's Gaussian (Laplace) posterior of each disk's ``x = [fn, ft]`` is conditioned on
    ``x_D = 0``:  ``x' = x - S[:, D] S[D, D]^+ x_D``,  ``S' = S - S[:, D] S[D, D]^+ S[D, :]``
    (``S = cov_x``). To first order this is the least-squares optimum with those contacts
    removed, and it is balanced on the remaining ones (the balanced subspace with
    ``x_D = 0`` is the new one). Meant for contacts whose force is indistinguishable from
    zero, so the step stays within their standard errors; ``cost``, ``rms``, ``status``,
    ``I0`` and ``background`` are those of the fit. The layout (N, K) is kept, with the
    dropped slots zeroed (their ``contacts.mask`` must be cleared by the caller).
    """
    drop = np.asarray(drop, bool) & np.asarray(contacts.mask, bool)
    K = drop.shape[1]
    x = np.concatenate([result.fn, result.ft], -1).astype(float)
    S = np.asarray(result.cov_x, float).copy()
    for i in np.nonzero(drop.any(1))[0]:
        D = np.concatenate([np.nonzero(drop[i])[0], K + np.nonzero(drop[i])[0]])
        if np.all(np.isfinite(S[i])):
            G = S[i][:, D] @ np.linalg.pinv(S[i][np.ix_(D, D)], rcond=1e-10)
            x[i] = x[i] - G @ x[i, D]
            S[i] = S[i] - G @ S[i][D, :]
        x[i, D] = 0.0
        S[i][D, :] = S[i][:, D] = 0.0
    keep = np.asarray(contacts.mask, bool) & ~drop
    fn, ft = np.where(keep, x[:, :K], 0.0), np.where(keep, x[:, K:], 0.0)
    se = np.sqrt(np.maximum(np.diagonal(S, axis1=1, axis2=2), 0.0))
    forces = from_fnft(fn, ft)
    A = balance_matrix(np.asarray(contacts.beta, float), keep)
    return result._replace(forces=Forces(np.asarray(forces.f), np.where(keep, np.asarray(forces.alpha), 0.0)),
                           fn=fn, ft=ft, stderr_fn=np.where(keep, se[:, :K], 0.0),
                           stderr_ft=np.where(keep, se[:, K:], 0.0), cov_x=S,
                           balance=np.einsum("nij,nj->ni", A, np.concatenate([fn, ft], -1)))


# --------------------------------------------------------------------------- Newton's third law


def _check_partners(partner, kmask, n):
    """Every disk-disk contact must be listed on both sides with matching partners."""
    for i, k in zip(*np.nonzero(kmask & (partner >= 0))):
        j = int(partner[i, k])
        if j >= n or j == i:
            raise ValueError(f"Contacts.partner[{i}, {k}] = {j} is not a valid other disk index")
        if not np.any(kmask[j] & (partner[j] == i)):
            raise ValueError(f"disk {i} lists disk {j} as a partner but disk {j} does not list disk {i}; "
                             "list every disk-disk contact on both sides (newton3=True)")


def _pair_contacts(partner, kmask, beta):
    """Match both sides of each disk-disk contact: list of (i, k, j, l), i < j."""
    pairs = []
    used = set()
    for i, k in zip(*np.nonzero(kmask & (partner >= 0))):
        j = int(partner[i, k])
        if j < i or (i, k) in used:
            continue
        cand = [l for l in np.nonzero(kmask[j] & (partner[j] == i))[0] if (j, l) not in used]
        if not cand:
            continue
        # several contacts between the same two disks: closest to beta_i + pi
        l = min(cand, key=lambda l: abs(np.angle(np.exp(1j * (beta[j, l] - beta[i, k] - np.pi)))))
        used.add((i, k))
        used.add((j, l))
        pairs.append((int(i), int(k), j, int(l)))
    return np.asarray(pairs, np.int64).reshape(-1, 4)


@partial(jax.jit, static_argnames=("cfg",), compiler_options=runtime.JIT_OPTIONS)
def _n3_blocks(params, S, y, w, inside, sat, cfg):
    """Per-disk residual, J^T J and J^T r w.r.t. (x [2K, fringe units], I0, bg)."""

    def one(p, S, y, w, ins, s):
        args = {"S": S, "y": y, "w": w, "inside": ins, "sat": s}
        f = lambda q: jnp.where(w, _model(cfg, q, args) - y, 0.0)
        r = f(p)
        Jm = jax.jacfwd(f)(p)
        return 0.5 * jnp.sum(r * r), Jm.T @ Jm, Jm.T @ r

    return jax.vmap(one)(params, S, y, w, inside, sat)


@partial(jax.jit, static_argnames=("cfg",), compiler_options=runtime.JIT_OPTIONS)
def _n3_cost(params, S, y, w, inside, sat, cfg):
    def one(p, S, y, w, ins, s):
        args = {"S": S, "y": y, "w": w, "inside": ins, "sat": s}
        r = jnp.where(w, _model(cfg, p, args) - y, 0.0)
        return 0.5 * jnp.sum(r * r)

    return jax.vmap(one)(params, S, y, w, inside, sat)


def _newton3(G_keep, n, K, M, Bm, F1, beta, kmask, partner, yv, w_fit, inside, fn0, ft0, I00, bg0, st0, cfg,
             fit_I0, fit_bg, sat, exact_max, steps, dtype, npix, it0):
    import scipy.linalg

    pairs = _pair_contacts(partner, kmask, beta)
    # per-disk phase basis in full x = [fn, ft] coordinates (fringe units of each disk);
    # balance is imposed at frame level
    Sx = _fit.to_device(G_keep, dtype)
    # unknowns z: for each pair a Cartesian force (Fx, Fy) on disk i (N); for each other
    # active contact (walls, unmatched) its (fn, ft) (N)
    nb, tb = np.stack([np.cos(beta), np.sin(beta)], -1), np.stack([np.sin(beta), -np.cos(beta)], -1)
    Lrows = []  # list of (i, row, col, value)
    z0 = []
    nz = 0
    paired = np.zeros_like(kmask)
    for (i, k, j, l) in pairs:
        # F_i = (Fx, Fy); fn_i = -F_i . n_i, ft_i = -F_i . t_i ; F_j = -F_i
        for comp in range(2):
            col = nz + comp
            Lrows += [(i, k, col, -nb[i, k, comp]), (i, K + k, col, -tb[i, k, comp]),
                      (j, l, col, nb[j, l, comp]), (j, K + l, col, tb[j, l, comp])]
        Fi = -(fn0[i, k] * nb[i, k] + ft0[i, k] * tb[i, k])
        Fj = -(fn0[j, l] * nb[j, l] + ft0[j, l] * tb[j, l])
        wi = 1.0 if st0[i] == Status.CONVERGED else 0.1
        wj = 1.0 if st0[j] == Status.CONVERGED else 0.1
        z0 += list((wi * Fi - wj * Fj) / (wi + wj))
        nz += 2
        paired[i, k] = paired[j, l] = True
    for i, k in zip(*np.nonzero(kmask & ~paired)):
        Lrows += [(i, k, nz, 1.0), (i, K + k, nz + 1, 1.0)]
        z0 += [fn0[i, k], ft0[i, k]]
        nz += 2
    Lmat = np.zeros((n, 2 * K, nz))
    for (i, r, c, v) in Lrows:
        Lmat[i, r, c] += v / F1[i]  # x in fringe units of disk i
    z0 = np.asarray(z0, float)
    Fs = np.full(nz, np.median(F1) if n else 1.0)  # scale unknowns to O(1)
    Lmat = Lmat * Fs[None, None, :]
    u0 = z0 / Fs
    A = balance_matrix(beta, kmask)  # (n,3,2K)
    Cb = np.einsum("nij,njz->niz", A, Lmat).reshape(3 * n, nz)
    exact = nz <= exact_max
    if exact:
        Nb = scipy.linalg.null_space(Cb, rcond=1e-10) if nz else np.zeros((0, 0))
        mode = "newton3-exact"
    else:
        Nb = np.eye(nz)
        mode = "newton3-penalty"
    q = Nb.shape[1]
    # full parameter vector v = [eta (q), I0 (n), bg (n)]; z = Nb eta
    eta = Nb.T @ u0
    I0, bg = I00.copy(), bg0.copy()
    LN = np.einsum("nkz,zq->nkq", Lmat, Nb)  # (n,2K,q)
    cfg4 = cfg[:4]
    dev = lambda a: _fit.to_device(a, dtype)
    Sd, yd, wd, ind = Sx, dev(yv), _fit.to_device(w_fit), _fit.to_device(inside)
    satd = dev(np.full(n, sat))
    sw_bal = 1.0 * np.sqrt(np.maximum(npix, 1.0))

    def params_of(eta, I0, bg):
        x = np.einsum("nkq,q->nk", LN, eta)
        return np.concatenate([x, I0[:, None], bg[:, None]], -1)

    def total(eta, I0, bg):
        c = np.asarray(_n3_cost(dev(params_of(eta, I0, bg)), Sd, yd, wd, ind, satd, cfg4), float)
        if not exact:
            rb = np.einsum("nij,nj->ni", A, np.einsum("nkq,q->nk", LN, eta)) * sw_bal[:, None]
            c = c + 0.5 * np.sum(rb * rb, 1)
        return c

    lam = 1e-3
    cost_d = total(eta, I0, bg)
    c = cost_d.sum()
    it = 0
    status = Status.MAX_STEPS
    for it in range(1, steps + 1):
        cd, JTJ, JTr = _n3_blocks(dev(params_of(eta, I0, bg)), Sd, yd, wd, ind, satd, cfg4)
        JTJ, JTr = np.asarray(JTJ, float), np.asarray(JTr, float)
        # assemble in v = [eta, I0, bg]: d p_i / d v = [LN_i, e_I0_i, e_bg_i]
        Hee = np.einsum("nkq,nkl,nlr->qr", LN, JTJ[:, :2 * K, :2 * K], LN)
        ge = np.einsum("nkq,nk->q", LN, JTr[:, :2 * K])
        HeI = np.einsum("nkq,nk->qn", LN, JTJ[:, :2 * K, 2 * K])
        Heb = np.einsum("nkq,nk->qn", LN, JTJ[:, :2 * K, 2 * K + 1])
        if not exact:
            Ab = np.einsum("nij,njq->niq", A, LN) * sw_bal[:, None, None]
            rb = np.einsum("niq,q->ni", Ab, eta)
            Hee = Hee + np.einsum("niq,nir->qr", Ab, Ab)
            ge = ge + np.einsum("niq,ni->q", Ab, rb)
        HII, Hbb, HIb = JTJ[:, 2 * K, 2 * K], JTJ[:, 2 * K + 1, 2 * K + 1], JTJ[:, 2 * K, 2 * K + 1]
        Hm = np.zeros((q + 2 * n, q + 2 * n))
        Hm[:q, :q] = Hee
        Hm[:q, q:q + n] = HeI
        Hm[:q, q + n:] = Heb
        Hm[q:q + n, :q] = HeI.T
        Hm[q + n:, :q] = Heb.T
        ii = np.arange(n)
        Hm[q + ii, q + ii] = HII
        Hm[q + n + ii, q + n + ii] = Hbb
        Hm[q + ii, q + n + ii] = HIb
        Hm[q + n + ii, q + ii] = HIb
        g = np.concatenate([ge, JTr[:, 2 * K], JTr[:, 2 * K + 1]])
        act = np.concatenate([np.ones(q, bool), np.full(n, fit_I0), np.full(n, fit_bg)])
        d = np.maximum(np.diag(Hm), 1e-12 * max(np.diag(Hm).max(), 1e-300))
        improved = False
        for _ in range(12):
            Aa = Hm + lam * np.diag(d)
            Aa[~act, :] = 0.0
            Aa[:, ~act] = 0.0
            Aa[~act, ~act] = 1.0
            with warnings.catch_warnings():  # ill-conditioned at small damping: the LM rejects bad steps
                warnings.simplefilter("ignore", scipy.linalg.LinAlgWarning)
                step = -scipy.linalg.solve(Aa, np.where(act, g, 0.0), assume_a="sym")
            en, In, bn = eta + step[:q], I0 + step[q:q + n], bg + step[q + n:]
            cn_d = total(en, In, bn)
            cn = cn_d.sum()
            if np.isfinite(cn) and cn < c:
                dec = c - cn
                eta, I0, bg, cost_d = en, In, bn, cn_d
                lam = max(lam / 3.0, 1e-9)
                improved = True
                break
            lam *= 4.0
        if not improved:
            status = Status.CONVERGED
            break
        if dec <= 1e-9 * c:
            c = cn
            status = Status.CONVERGED
            break
        c = cn
    # covariance of eta from the frame's normal matrix, scaled by the residual variance
    cd, JTJ, JTr = _n3_blocks(dev(params_of(eta, I0, bg)), Sd, yd, wd, ind, satd, cfg4)
    JTJ = np.asarray(JTJ, float)
    Hee = np.einsum("nkq,nkl,nlr->qr", LN, JTJ[:, :2 * K, :2 * K], LN)
    dof = max(int(npix.sum()) - q - 2 * n, 1)
    s2 = 2.0 * cost_d.sum() / dof
    cov_eta = np.linalg.pinv(Hee, rcond=1e-12) * s2
    xfr = np.einsum("nkq,q->nk", LN, eta)  # fringe units of each disk
    covx = np.einsum("nkq,qr,nlr->nkl", LN, cov_eta, LN) * (F1 ** 2)[:, None, None]
    x = xfr * F1[:, None]
    st = np.full(n, status, np.int64)
    st = np.where(st0 == Status.DIVERGED, Status.MAX_STEPS, st)
    return (x[:, :K], x[:, K:], I0, bg, cost_d, st, np.full(n, it, np.int64) + it0, covx, pairs, mode)


def contact_table(result: FitResult, contacts: Contacts):
    """One row per physical contact (pandas DataFrame).

    Columns ``id1, k1, id2, k2, fn, ft, f, alpha, stderr_fn, stderr_ft`` as seen from
    ``id1`` (the lower index for shared contacts). In ``newton3`` mode a shared contact
    appears once; in independent mode each side's fit is its own row (``id2`` = partner).
    """
    import pandas as pd

    mask = np.asarray(contacts.mask, bool)
    partner = np.asarray(contacts.partner)
    rows = []
    shared = set()
    for i, k, j, l in result.pairs:
        shared.add((int(j), int(l)))
    for i, k in zip(*np.nonzero(mask)):
        if (int(i), int(k)) in shared:
            continue
        j = int(partner[i, k])
        k2 = -1
        for p in result.pairs:
            if p[0] == i and p[1] == k:
                k2 = int(p[3])
        rows.append(dict(id1=int(i), k1=int(k), id2=j, k2=k2, fn=result.fn[i, k], ft=result.ft[i, k],
                         f=result.forces.f[i, k], alpha=result.forces.alpha[i, k],
                         stderr_fn=result.stderr_fn[i, k], stderr_ft=result.stderr_ft[i, k]))
    return pd.DataFrame(rows)
