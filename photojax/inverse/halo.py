"""Refit of a frame with a residual-stress halo in every disk.

A disk cut or cast with residual stress carries, unloaded, the axisymmetric field of
:func:`photojax.forward.stress.residual_halo`, whose principal difference is
``sigma_r - sigma_theta = K p rho^p`` (``rho = r / R``), radial. Its phase components add to
the load's::

    (2 pi (sxx - syy) / f_sigma, 4 pi sxy / f_sigma)_halo = a rho^p (cos 2 psi, sin 2 psi),
    a = 2 pi K p / f_sigma

(``psi`` the polar angle of the pixel about the centre; ``a`` the halo's retardation at the
rim, rad). For a given exponent ``p`` the phase stays linear in the parameters: ``a`` is one
more column of the disk's phase basis, outside the balance (its row in the force basis is
zero, so the forces, bounds and balance are those of the point-load model). The refit is the
Levenberg-Marquardt fit of :mod:`photojax.inverse.width` on that augmented basis, started
from the frame's answer at ``a = 0``: ``a`` per disk, ``p`` per frame, the best of
:data:`HALO_P` on the :data:`SEARCH_DISKS` disks fitted worst (or ``solver.halo_p``). The same
refit without the column, on the same pixels and LM budget, gives the cost for the model
selection (:func:`select_halo`). Where the frame uses the illumination planes
(:mod:`photojax.inverse.illumination`), both refits carry them, started from the frame's.
"""
from __future__ import annotations

import math
import time
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from photojax.inverse import lsq
from photojax.inverse.result import FitResult, finalize
from photojax.inverse.selection import evidence
from photojax.inverse.width import (WidthProblem, basis_cache, chunk_bases, frame_fit, solve_at, solve_variants,
                                    width_problem)

__all__ = ["HALO_P", "HaloFit", "augment", "fit_halo", "halo_column", "select_halo"]

#: exponents searched when ``solver.halo_p = "fit"``
HALO_P = (2.0, 3.0, 5.0, 8.0, 12.0)
#: disks of the exponent search (the highest cost per pixel)
SEARCH_DISKS = 16
#: LM steps per disk and trial exponent during the search
SEARCH_STEPS = 6


def halo_column(pts, R, p):
    """(P, 2) phase components of a unit halo (``a = 1`` rad) at pixels ``pts`` (P, 2) px
    from the centre: ``rho^p ((x^2 - y^2) / r^2, 2 x y / r^2)``; 0 at the centre (no NaN,
    gradients included)."""
    x, y = pts[:, 0], pts[:, 1]
    r2 = x * x + y * y
    pos = r2 > 0
    safe = jnp.where(pos, r2, 1.0)
    rho_p = jnp.where(pos, jnp.exp(0.5 * p * jnp.log(safe / (R * R))), 0.0)
    return jnp.stack([rho_p * (x * x - y * y) / safe, rho_p * 2.0 * x * y / safe], -1)


@partial(jax.jit, static_argnames=("blur",))
def _columns(pts, R, p, *, blur: bool):
    """Per-disk halo columns (C, Pl, 2) and, with ``blur``, their x / y derivatives (the local
    blur model's), by forward-mode differentiation in the pixel coordinates."""

    def one(pp, r):
        f = lambda q: halo_column(q, r, p)
        h = f(pp)
        if not blur:
            return h, h, h
        ex = jnp.broadcast_to(jnp.array([1.0, 0.0], pp.dtype), pp.shape)
        return h, jax.jvp(f, (pp,), (ex,))[1], jax.jvp(f, (pp,), (ex[..., ::-1],))[1]

    return jax.vmap(one)(pts, R)


def augment(prob: WidthProblem) -> WidthProblem:
    """The problem with one more parameter per disk, the halo amplitude ``a`` (rad), after the
    force coordinates: a zero column of the force basis ``B``, free, starting at 0."""
    n, M = prob.plan.n, prob.B.shape[-1]
    B = np.concatenate([prob.B, np.zeros(prob.B.shape[:2] + (1,))], -1)
    free = np.concatenate([prob.free, np.ones((n, 1), bool)], -1)
    p0 = np.concatenate([prob.p0[:, :M], np.zeros((n, 1)), prob.p0[:, M:]], -1)
    return prob._replace(B=B, free=free, p0=p0)


def _bases(aug: WidthProblem, hw, p: float, settings):
    """``bases(pad)`` of :func:`~photojax.inverse.width.solve_at`: the load basis at the arc
    half-lengths ``hw`` (N, K) px (:func:`~photojax.inverse.width.chunk_bases` of the problem
    without the halo column: the same bases as the other refits', reused from the active
    :func:`~photojax.inverse.width.basis_cache`) with the halo column of exponent ``p`` last."""
    plan, plain = aug.plan, aug._replace(B=aug.B[..., :-1])

    def bases(pad):
        S = chunk_bases(plain, hw, pad, settings)
        dev = lambda v: lsq.to_device(np.asarray(v)[pad], plan.dtype)
        h = _columns(dev(aug.pts), dev(plan.R), jnp.asarray(p, plan.dtype), blur=plan.blur > 0)
        return tuple(jnp.concatenate([s, c[..., None]], -1) for s, c in zip(S, h))

    return bases


class HaloFit(NamedTuple):
    """A frame refitted with a halo per disk, and without it on the same pixels.

    Attributes:
      result: the halo refit's :class:`~photojax.inverse.result.FitResult`.
      p: the exponent; amplitude: (N,) ``a`` (rad at the rim); K: (N,) N/m.
      cost, cost0: (N,) costs with the halo and without (same pixels, same LM budget);
      npix: (N,) fitted pixels.
    """

    result: FitResult
    p: float
    amplitude: np.ndarray
    K: np.ndarray
    cost: np.ndarray
    cost0: np.ndarray
    npix: np.ndarray


def _search(aug: WidthProblem, hw, settings, score, illum: int = 0) -> float:
    """The frame's exponent: the lowest summed cost over :data:`HALO_P` of the
    :data:`SEARCH_DISKS` disks with data and the highest ``score`` (N,)."""
    ok = aug.w.sum(1) > 0
    idx = np.sort(np.argsort(-np.where(ok, score, -np.inf), kind="stable")[:min(SEARCH_DISKS, int(ok.sum()))])
    if len(idx) == 0:
        return HALO_P[0]
    with basis_cache():  # the load basis of the searched disks, computed once for every exponent
        costs = [solve_at(aug, hw, idx, SEARCH_STEPS, settings, illum, _bases(aug, hw, p, settings))["cost"].sum()
                 for p in HALO_P]
    return HALO_P[int(np.argmin(costs))]


def fit_halo(prob: WidthProblem, settings, f_sigma: float, hw=None, score=None, illum: int = 0) -> HaloFit:
    """Fit the frame's halo exponent (or take ``settings.halo_p``) and every disk's amplitude
    (``settings.max_steps`` LM steps from ``prob``'s start); ``f_sigma`` (N/m) converts the
    amplitudes to ``K``; ``hw`` (N, K): the contacts' arc half-lengths (px; None: point
    loads); ``score`` (N,): the disks searched for the exponent are those scoring highest
    (default: the most fitted pixels); ``illum``: illumination-plane parameters per disk,
    fitted with the halo (their start in ``prob``:
    :func:`~photojax.inverse.illumination.carry_planes`). The same refit without the halo
    gives ``cost0``."""
    from photojax.inverse.illumination import plane_values

    plan = prob.plan
    hw = np.zeros(plan.kmask.shape) if hw is None else np.asarray(hw, float)
    aug = augment(prob)
    score = prob.w.sum(1).astype(float) if score is None else np.asarray(score, float)
    p = _search(aug, hw, settings, score, illum) if settings.halo_p == "fit" else float(settings.halo_p)
    idx = np.arange(plan.n)
    # without the halo: its column held at 0, on the same bases (computed once)
    held = aug._replace(free=np.concatenate([prob.free, np.zeros((plan.n, 1), bool)], -1))
    rec, rec0 = solve_variants(aug, hw, idx, settings.max_steps, settings, (illum, illum),
                               _bases(aug, hw, p, settings), [aug, held])
    res = finalize(plan, prob.pix, frame_fit(aug, rec), prob.A)
    if illum:
        res = res._replace(illumination=plane_values(rec, aug.B.shape[-1], settings))
    a = rec["params"][:, prob.B.shape[-1]].astype(float)
    return HaloFit(res, p, a, a * float(f_sigma) / (2.0 * math.pi * p), rec["cost"].astype(float),
                   rec0["cost"].astype(float), prob.w.sum(1).astype(float))


def select_halo(image, scene, settings, current: FitResult, noise=None, hw=None):
    """The frame's fit with or without the halo term, and the evidence.

    ``delta_BIC = n ln(RSS_halo / RSS) + (N_d + 1) ln n`` (:func:`~photojax.inverse.selection.delta_bic`;
    ``N_d`` disks with data, each one amplitude, and the frame's exponent). ``solver.halo``:
    ``"auto"`` keeps the term when ``delta_BIC < -solver.halo_evidence`` and more than half
    the disks' own evidence favours it (:func:`~photojax.inverse.selection.disk_vote`: one
    disk stuck in a wrong minimum gains from any extra freedom), ``"on"`` always, ``"off"``
    never fits it.

    Args:
      image, scene, noise: as :func:`~photojax.inverse.selection.select_contact_width`.
      settings: :class:`~photojax.inverse.settings.SolveSettings` (``halo``, ``halo_p``,
        ``halo_evidence``).
      current: the frame's (independent) :class:`FitResult`, the start.
      hw: (N, K) arc half-lengths (px) where the contact-width term is used, else None.

    Returns:
      ``(result, evidence, halo)``: ``current`` itself unless the term is used; ``evidence``
      (for ``summary.json``): ``mode``, ``used``, ``p``, ``delta_bic``, ``disks_favouring``, ``rss_ratio``,
      ``K_median`` (N/m), ``n_pixels``, ``time_s``; ``halo``: where used, ``(K, p)`` to
      render the fit (:func:`photojax.forward.render.render`'s ``halo``), else None.
    """
    mode = settings.halo
    ev = {"mode": mode, "used": False}
    if mode == "off":
        return current, ev, None
    t0 = time.perf_counter()
    from photojax.inverse.illumination import carry_planes

    prob = width_problem(image, scene, settings, current, noise)
    illum = 0 if current.illumination is None else int(np.shape(current.illumination)[1])
    if illum:  # the planes the frame selected are refitted with the halo (and without, for cost0)
        prob = carry_planes(prob, current.illumination, settings)
    # the exponent is searched on the disks fitted worst (residual over noise)
    hf = fit_halo(prob, settings, float(scene[2].f_sigma), hw, np.nan_to_num(current.rms / current.noise), illum)
    ok = hf.npix > 0
    ev |= evidence(hf.cost, hf.cost0, hf.npix, int(ok.sum()) + 1, settings.halo_evidence, mode == "on", disk_extra=1)
    ev |= {"p": hf.p, "K_median": float(np.median(hf.K[ok])) if ok.any() else 0.0, "time_s": time.perf_counter() - t0}
    if not ev["used"]:
        return current, ev, None
    return hf.result, ev, (np.where(ok, hf.K, 0.0), hf.p)
