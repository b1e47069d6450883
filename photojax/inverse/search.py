"""Per-contact coordinate search of a disk's balanced forces around a fit (the retry rounds).

A disk left in a wrong minimum at many fringes usually has one to three contacts off by a
factor in magnitude or a few tenths of a radian in direction, the others right; the basin of
the right answer is about +-5 % per force wide, too narrow for Levenberg-Marquardt to reach
from there. The search visits the active contacts in turn (Gauss-Seidel) and, for contact
``k`` with the others held, scores a magnitude x direction grid of its force
``f_k (cos a_k, sin a_k)``: magnitudes ``g f_k`` and ``g f_mean`` for ``g`` log-spaced over
``[1/4, 4]`` (``f_mean``: the mean active force, so a contact fitted at zero can come back),
directions ``a_k + delta`` over ``+-0.8`` rad. Each candidate ``x = [fn, ft]`` (2K,) is
projected on the disk's balanced subspace, ``x <- B B^T x`` (``B`` (2K, M) orthonormal null
space of the balance matrix), and scored on the disk's fitted pixels by the image model's
cost with ``I0`` and background eliminated linearly (variable projection, ``I0`` within
``[0.6, 1.6]`` of the disk's brightness estimate). The camera blur enters through the local
model's contrast loss (pixel lists; none on square crops). The best candidate of each step is
kept (the current ``x`` is one of them, so the cost never rises). The caller refits warm from
the result and keeps it only where the fit's cost is lower.
"""
from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from photojax.inverse.model import blur_contrast, fringe_s2, grad_phase_sq, phase_basis, vp_cost_clip
from photojax.scene import nullspace_basis

__all__ = ["beam_disks", "contact_beam", "contact_search", "search_disks"]

#: the search grid: magnitude factors (log-spaced over [1/SPAN, SPAN], per reference
#: magnitude), directions (over +-ARANGE rad)
N_MAG, SPAN, N_DIR, ARANGE = 25, 4.0, 17, 0.8


def _costs(S, dS, X, B, data, spec):
    """Variable-projection cost (C,) of the candidates ``X`` (C, 2K) (fringe units);
    ``S`` (P, 2, M) phase basis, ``dS`` its x / y derivatives (local blur) or None."""
    y, w, lo, hi = data
    dark, blur = spec
    th = X @ B
    ph = jnp.einsum("pcm,nm->npc", S, th)
    contrast = None
    if dS is not None:
        g2 = grad_phase_sq(ph, jnp.einsum("pcm,nm->npc", dS[0], th), jnp.einsum("pcm,nm->npc", dS[1], th))
        contrast = blur_contrast(g2, blur)
    s2 = fringe_s2(ph[..., 0] ** 2 + ph[..., 1] ** 2, dark, True, contrast=contrast)
    c = vp_cost_clip(s2, y, w, lo, hi)[0]
    return jnp.where(jnp.isfinite(c), c, jnp.inf)


def _basis(pts, R, beta, kmask, B, blur: float):
    """The phase basis ``S`` (P, 2, M) and, with a blur, its x / y derivatives (else None)."""
    S = phase_basis(pts, R, beta, kmask, B)
    if not blur > 0:
        return S, None
    basis = lambda p: phase_basis(p, R, beta, kmask, B)
    return S, [jax.jvp(basis, (pts,), (jnp.zeros_like(pts).at[:, i].set(1.0),))[1] for i in (0, 1)]


def _contact_grid(x, k, fmean):
    """The candidates (C, 2K) of contact ``k``'s grid, the other contacts at ``x``: magnitudes
    ``SPAN``-wide around the contact's own and around the disk's mean ``fmean``, directions
    within ``ARANGE`` of its own (fringe units)."""
    K = x.shape[0] // 2
    fac = jnp.asarray(np.geomspace(1.0 / SPAN, SPAN, N_MAG), x.dtype)
    dal = jnp.asarray(np.linspace(-ARANGE, ARANGE, N_DIR), x.dtype)
    f0 = jnp.maximum(jnp.hypot(x[k], x[K + k]), 0.05 * fmean)
    a0 = jnp.arctan2(x[K + k], x[k])
    fg, ag = jnp.broadcast_arrays(jnp.concatenate([f0 * fac, fmean * fac])[:, None], a0 + dal[None, :])
    cf, sf = (fg * jnp.cos(ag)).reshape(-1), (fg * jnp.sin(ag)).reshape(-1)
    return jnp.broadcast_to(x, (cf.shape[0], 2 * K)).at[:, k].set(cf).at[:, K + k].set(sf)


@partial(jax.jit, static_argnames=("dark", "blur", "n_sweeps"))
def contact_search(pts, R, beta, kmask, B, data, x0, *, dark: bool, blur: float, n_sweeps: int):
    """The coordinate search of one disk (module docstring): ``n_sweeps`` sweeps over its
    active contacts. ``pts`` (P, 2) pixel offsets from the centre (px), ``R`` px, ``beta``
    / ``kmask`` (K,), ``B`` (2K, M) orthonormal balanced basis (zero columns allowed),
    ``data = (y, w, I0lo, I0hi)`` (pixel values (P,), fitted pixels (P,) bool, brightness
    range), ``x0`` (2K,) the start in fringe units. Returns ``(x (2K,), cost (2,))``: the
    answer and the costs of the projected start and of the answer."""
    K = beta.shape[0]
    S, dS = _basis(pts, R, beta, kmask, B, blur)
    cost = partial(_costs, S, dS, B=B, data=data, spec=(dark, blur))
    Pb = B @ B.T
    x = x0 @ Pb
    fmean = jnp.sum(jnp.hypot(x[:K], x[K:]) * kmask) / jnp.maximum(kmask.sum(), 1)
    act = jnp.argsort(~kmask, stable=True)  # active slots first
    nact = kmask.sum()

    def step(i, x):
        X = jnp.concatenate([x[None], _contact_grid(x, act[i % jnp.maximum(nact, 1)], fmean) @ Pb])
        return X[jnp.argmin(cost(X))]

    x1 = jax.lax.fori_loop(0, n_sweeps * nact, step, x)
    return x1, cost(jnp.stack([x, x1]))


@partial(jax.jit, static_argnames=("dark", "blur", "top"))
def contact_beam(pts, R, beta, kmask, B, data, x0, *, dark: bool, blur: float, top: int):
    """The ``top`` best candidates of each contact's grid (:func:`contact_search`'s step, the
    other contacts at ``x0``), projected on the balanced subspace: ``(X (K top, 2K), ok (K
    top,))`` (fringe units; ``ok`` False on padded slots). Arguments as :func:`contact_search`."""
    K = beta.shape[0]
    S, dS = _basis(pts, R, beta, kmask, B, blur)
    Pb = B @ B.T
    x = x0 @ Pb
    fmean = jnp.sum(jnp.hypot(x[:K], x[K:]) * kmask) / jnp.maximum(kmask.sum(), 1)

    def one(k):
        X = _contact_grid(x, k, fmean) @ Pb
        c = _costs(S, dS, X, B, data, (dark, blur))
        return X[jnp.argsort(c)[:top]]

    X = jax.lax.map(one, jnp.arange(K)).reshape(K * top, 2 * K)
    return X, jnp.repeat(kmask, top)


def beam_disks(plan, pix, x0, sel, top: int):
    """:func:`contact_beam` of the disks ``sel`` (m,) from ``x0`` (m, 2K) (fringe units):
    ``(X (q, 2K), owner (q,))``, the candidates of the active contacts and the position in
    ``sel`` of the disk each belongs to."""
    blur = float(plan.blur) if plan.side == 0 else 0.0
    out, own = [], []
    for j, i in enumerate(np.asarray(sel)):
        B, free = nullspace_basis(plan.beta[i:i + 1], plan.kmask[i:i + 1])
        pts = np.stack([pix.px[i], pix.py[i]], -1).astype(float)
        data = (pix.yv[i], pix.w_fit[i], 0.6 * pix.I0est[i], 1.6 * pix.I0est[i] + 1e-6)
        X, ok = contact_beam(pts, float(plan.R[i]), plan.beta[i], plan.kmask[i], B[0] * free[0][None], data,
                             np.asarray(x0[j], float), dark=bool(plan.dark), blur=blur, top=int(top))
        X = np.asarray(X)[np.asarray(ok)]
        out.append(X)
        own.append(np.full(len(X), j))
    return np.concatenate(out), np.concatenate(own)


def search_disks(plan, pix, x0, sel, n_sweeps: int) -> np.ndarray:
    """:func:`contact_search` of the disks ``sel`` (m,) of a frame (its ``plan`` and pixel
    lists ``pix``) from ``x0`` (m, 2K) (fringe units). Returns the answers (m, 2K) (fringe
    units)."""
    blur = float(plan.blur) if plan.side == 0 else 0.0
    out = np.array(x0, float)
    for j, i in enumerate(np.asarray(sel)):
        B, free = nullspace_basis(plan.beta[i:i + 1], plan.kmask[i:i + 1])
        pts = np.stack([pix.px[i], pix.py[i]], -1).astype(float)
        data = (pix.yv[i], pix.w_fit[i], 0.6 * pix.I0est[i], 1.6 * pix.I0est[i] + 1e-6)
        x, _ = contact_search(pts, float(plan.R[i]), plan.beta[i], plan.kmask[i], B[0] * free[0][None], data,
                              out[j], dark=bool(plan.dark), blur=blur, n_sweeps=int(n_sweeps))
        out[j] = np.asarray(x)
    return out
