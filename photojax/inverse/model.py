"""The per-disk image model of the force fit and its residuals.

Inside a disk the image is ``I = I0 s2(phi) + background`` with ``s2 = sin^2(phi / 2)`` (dark
field; ``cos^2`` bright) and the photoelastic phase ``phi = 2 pi (sigma1 - sigma2) / f_sigma``.
The stress is linear in the contact forces, so each disk's two phase components
``(2 pi (sxx - syy) / f_sigma, 4 pi sxy / f_sigma)`` are a (P, 2, M) basis times the
parameters ``theta`` (M,) (:func:`phase_basis`): a residual costs one small matrix product
and a cosine. ``theta`` are the coordinates of the contact forces ``x = [fn, ft]`` in an
orthonormal basis of the disk's balanced forces, in units of the fringe force of the disk.

Optionally (``ModelSpec.illum``) the brightness is a plane over the disk,
``I = I0 (1 + gx x / R + gy y / R) s2(phi) + bg`` (``|g| < gmax``, :func:`plane_gradient`)
with ``(x, y)`` the pixel's offset from the disk centre (px), and with ``illum = 4`` the
background too, ``bg + bx x / R + by y / R``: the parameters grow to
``[theta (M), I0, bg, q (2)(, bx, by)]`` (see :mod:`photojax.inverse.illumination`).

A camera blur of width ``s`` is modelled either on pixel lists as the contrast loss of
locally plane fringes, ``cos(phi) exp(-s^2 |grad phi|^2 / 2)`` (exact for a phase linear over
the PSF), or on square crops blurred by :func:`photojax.forward.render.gaussian_blur`.
"""
from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from photojax.forward.optics import cos_sqrt, fast_cos
from photojax.forward.render import gaussian_blur

__all__ = ["ModelSpec", "blur_contrast", "fringe_s2", "grad_phase_sq", "illumination", "model_intensity",
           "phase_basis", "phase_basis_arc", "plane_gradient", "residual",
           "residual_fn", "vp_cost", "vp_cost_clip"]


class ModelSpec(NamedTuple):
    """What the model of a frame's disks includes (static: one compiled solver per spec).

    Attributes:
      dark: dark-field polariscope (else bright field).
      blur: camera blur sigma (px), 0 for none.
      side: square-crop side for the exact blur model (0: pixel lists, local blur model).
      censor: pixels at or above the clip level are fitted as clipped.
      bounds: penalty residuals for ``fn >= 0`` and ``|ft| <= mu fn``.
      mu: friction coefficient of the bounds.
      penalty: balance by penalty residuals (else exact, through the null-space basis).
      illum: illumination parameters after ``[theta, I0, bg]``: 0 (scalar brightness), 2
        (brightness plane, ``q`` of :func:`plane_gradient`) or 4 (and background plane
        ``bx, by``); needs
        ``args["xy"]`` (P, 2), the pixel offsets over R.
      gmax: the largest brightness gradient of the planes (:func:`plane_gradient`).
    """

    dark: bool
    blur: float
    side: int
    censor: bool
    bounds: bool = False
    mu: float = 0.85
    penalty: bool = False
    illum: int = 0
    gmax: float = 0.6


def phase_basis(points, R, beta, mask, B=None):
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


def phase_basis_arc(points, R, beta, mask, half_width, nodes, B=None):
    """:func:`phase_basis` for contacts spread over rim arcs of half-length ``half_width``
    ((K,) px, or a scalar), each the sum of the point loads of
    :func:`photojax.forward.stress.arc_geometry`: per unit fn, elements
    ``g_j = -w_j n_j / c`` at ``beta_j = beta + u_j a / R``; per unit ft,
    ``g_j = -w_j (t_j + t0) / (1 + c)`` (``c = sum_j w_j cos(u_j a / R)``). ``nodes``: ``(u, w)``
    of :func:`photojax.forward.stress.arc_nodes`. At ``a = 0`` it is :func:`phase_basis`.
    Returns (P, 2, M) (or (P, 2, 2K) with ``B=None``)."""
    dt = jnp.result_type(points, 1.0)
    u, wq = (jnp.asarray(v, dt) for v in nodes)
    a = jnp.where(mask, jnp.broadcast_to(half_width, beta.shape), 0.0)
    phi = (a / R)[:, None] * u  # (K, n)
    c = jnp.sum(wq * jnp.cos(phi), -1, keepdims=True)
    bj = beta[:, None] + phi
    cj, sj = jnp.cos(bj), jnp.sin(bj)
    c0, s0 = jnp.cos(beta)[:, None], jnp.sin(beta)[:, None]
    gnx, gny = -wq * cj / c, -wq * sj / c  # (K, n) per unit fn
    gtx, gty = -wq * (sj + s0) / (1.0 + c), wq * (cj + c0) / (1.0 + c)  # per unit ft
    dx = points[:, 0, None, None] - R * cj  # (P, K, n)
    dy = points[:, 1, None, None] - R * sj
    r2 = dx * dx + dy * dy
    ok = (r2 > (1e-6 * R) ** 2) & mask[None, :, None]
    g = jnp.where(ok, -jnp.pi * R / jnp.where(ok, r2, 1.0) ** 2, 0.0)
    D, E = g * (dx * dx - dy * dy), g * (2.0 * dx * dy)
    dn, dtn = dx * gnx + dy * gny, dx * gtx + dy * gty
    G = jnp.stack([jnp.concatenate([(dn * D).sum(-1), (dtn * D).sum(-1)], -1),
                   jnp.concatenate([(dn * E).sum(-1), (dtn * E).sum(-1)], -1)], 1)  # (P, 2, 2K)
    return G if B is None else G @ B


def fringe_s2(u, dark: bool, fast: bool = False, contrast=None):
    """``sin^2(phi / 2)`` (dark) / ``cos^2`` (bright) of ``phi = sqrt(u)``; ``contrast``
    multiplies ``cos(phi)`` (the local blur model's attenuation)."""
    # fast: plain polynomial cos of the root (no series branch; the caller needs no gradient)
    c = fast_cos(jnp.sqrt(jnp.maximum(u, 0.0))) if fast else cos_sqrt(u)
    if contrast is not None:
        c = c * contrast
    return 0.5 * (1.0 - c) if dark else 0.5 * (1.0 + c)


def grad_phase_sq(ph, phx, phy):
    """``|grad phi|^2`` (rad^2 / px^2) of ``phi = |ph|`` from the phase components ph (..., 2)
    and their x / y derivatives; 0 where ``ph = 0`` (no NaN: the numerator vanishes there
    quadratically)."""
    u = ph[..., 0] ** 2 + ph[..., 1] ** 2
    a = ph[..., 0] * phx[..., 0] + ph[..., 1] * phx[..., 1]
    b = ph[..., 0] * phy[..., 0] + ph[..., 1] * phy[..., 1]
    return (a * a + b * b) / (u + 1e-12)


def blur_contrast(g2, sigma):
    """Contrast left of ``cos(phi)`` by a Gaussian PSF of width ``sigma`` (px) for a locally
    linear phase: ``exp(-sigma^2 |grad phi|^2 / 2)``."""
    return jnp.exp(-0.5 * sigma * sigma * g2)


def plane_gradient(q, gmax):
    """The brightness gradient ``g = gmax q / sqrt(1 + |q|^2)`` (..., 2) of the plane parameters
    ``q`` (..., 2): ``|g| < gmax`` (with ``gmax < 1`` the brightness stays positive over the
    disk), ``g ~ gmax q`` near 0, smooth everywhere."""
    return gmax * q / jnp.sqrt(1.0 + jnp.sum(q * q, -1, keepdims=True))


def plane_parameters(g, gmax):
    """The inverse of :func:`plane_gradient`: ``q = g / sqrt(gmax^2 - |g|^2)`` (..., 2) for
    gradients ``g`` (..., 2) with ``|g| < gmax`` (NumPy; a start for a refit)."""
    g = np.asarray(g, float)
    return g / np.sqrt(np.maximum(gmax ** 2 - np.sum(g * g, -1, keepdims=True), 1e-12))


def illumination(spec: ModelSpec, params, args, M: int):
    """Brightness and background of one disk at its pixels: ``(I0, bg)``, scalars without the
    illumination term, else (P,) planes ``I0 (1 + gx x + gy y)`` and ``bg (+ bx x + by y)``
    over ``args["xy"]`` (P, 2) (offsets from the centre over R, so ``gx`` is the relative
    brightness change from the centre to the rim), ``(gx, gy)`` the :func:`plane_gradient`
    of ``params[M + 2:M + 4]`` with ``spec.gmax``."""
    I0, bg = params[M], params[M + 1]
    if spec.illum == 0:
        return I0, bg
    x, y = args["xy"][:, 0], args["xy"][:, 1]
    g = plane_gradient(params[M + 2:M + 4], spec.gmax)
    I0 = I0 * (1.0 + g[0] * x + g[1] * y)
    if spec.illum == 4:
        bg = bg + params[M + 4] * x + params[M + 5] * y
    return I0, bg


def model_intensity(spec: ModelSpec, params, args):
    """Model intensity at the residual pixels of one disk: ``I0 s2(phi) + bg`` with
    ``phi = |S theta|`` (``params = [theta (M), I0, bg]``, plus the illumination planes'
    ``spec.illum`` parameters (:func:`illumination`); ``args``: the disk's pixel data, see
    :func:`residual`), the camera blur as ``spec`` says, clipped where censored."""
    dark, blur, side, censor = spec.dark, spec.blur, spec.side, spec.censor
    S = args["S"]
    M = S.shape[-1]
    th = params[:M]
    I0, bg = illumination(spec, params, args, M)
    ph = S @ th
    u = ph[:, 0] ** 2 + ph[:, 1] ** 2
    if blur > 0 and side == 0:  # local plane-wave blur on a pixel list
        g2 = grad_phase_sq(ph, args["Sx"] @ th, args["Sy"] @ th)
        m = I0 * fringe_s2(u, dark, contrast=blur_contrast(g2, blur)) + bg
    else:
        m = I0 * fringe_s2(u, dark) + bg
    if blur > 0 and side > 0:
        m = jnp.where(args["inside"], m, bg)
        m = gaussian_blur(m.reshape(side, side), blur).reshape(-1)
    if censor:
        sat = args["sat"]
        m = jnp.where(args["y"] >= sat, jnp.minimum(m, sat), m)
    return m


def residual(spec: ModelSpec, params, args):
    """Residuals of one disk, ``fn(params, args) -> (r, valid)`` (the least-squares form):
    model minus image on the fitted pixels ``args["w"]``, then, as ``spec`` asks, the bound
    residuals ``pw relu(-fn)``, ``pw relu(|ft| - mu fn)`` and the balance residuals
    ``bw A x``, with ``x = B theta`` the contact forces in fringe units.

    ``args``: ``S`` (P, 2, M) phase basis, ``y`` (P,) image, ``w`` (P,) fitted pixels,
    ``B`` (2K, M) null-space basis, ``kmask`` (K,), ``pw``, ``bw`` weights, ``A`` (3, 2K)
    balance matrix, ``sat`` clip level, ``inside`` (P,) pixels inside the disk, ``Sx``,
    ``Sy`` (spatial derivatives of ``S``) for the local blur model, and ``xy`` (P, 2) pixel
    offsets over R for the illumination planes."""
    bounds, mu, penalty_balance = spec.bounds, spec.mu, spec.penalty
    y, w = args["y"], args["w"]
    r = jnp.where(w, model_intensity(spec, params, args) - y, 0.0)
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


def vp_cost(s2, y, w, I0f, bgf, fix_I0, fix_bg):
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


def vp_cost_clip(s2, y, w, I0lo, I0hi):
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


_FN_CACHE: dict = {}


def residual_fn(spec: ModelSpec):
    """One residual callable per model (a hashable partial: the compiled solver is cached)."""
    if spec not in _FN_CACHE:
        _FN_CACHE[spec] = partial(residual, spec)
    return _FN_CACHE[spec]
