"""Model selection of a frame's contact terms: finite contact width only where the scene needs it.

The point-load model and the finite-width one (:mod:`photojax.inverse.width`, one extra
parameter per frame, the half-width ``h``) are fitted to the same pixels with the same LM
budget. With Gaussian residuals of unknown variance the Bayesian information criterion of a
model with residual sum of squares ``RSS`` over ``n`` pixels and ``k`` parameters is
``n ln(RSS / n) + k ln n``, so

    delta_BIC = n ln(RSS_width / RSS_point) + ln n

(``k`` grows by one: the forces, brightness and background are fitted in both). The term is
kept (``contact_width = "auto"``) when ``delta_BIC < -width_evidence`` and more than half the
disks' own residuals favour it (:func:`disk_vote`; the frame's half-width is not a parameter
of any one disk, so each disk's evidence is ``n_i ln(RSS_i / RSS0_i) < -width_evidence``):
a fit stuck in a wrong minimum gains from any extra freedom, and a few such disks must not
switch a term on for the frame. ``"on"`` keeps it always and ``"off"`` never fits it. The
unknown-variance form is used because on photographs the residual is dominated by model
error, not by the image noise. The illumination planes (:mod:`photojax.inverse.illumination`)
and the residual-stress halo (:mod:`photojax.inverse.halo`) are selected the same way
(:func:`evidence`), with their parameters per disk.
"""
from __future__ import annotations

import math
import time

import numpy as np

from photojax.forward.stress import ArcLoad
from photojax.inverse.result import FitResult

__all__ = ["MAJORITY", "delta_bic", "disk_vote", "evidence", "select_contact_width"]

#: fraction of the disks whose own evidence must favour a term (:func:`disk_vote`)
MAJORITY = 0.5


def delta_bic(cost, cost0, npix, extra: int = 1) -> float:
    """``n ln(RSS / RSS0) + extra ln n`` over the disks with data (``cost = RSS / 2`` per disk,
    (N,) arrays; ``npix`` (N,) fitted pixels). 0 when no pixel was fitted."""
    ok = (np.asarray(npix) > 0) & np.isfinite(cost) & np.isfinite(cost0)
    n = float(np.sum(np.asarray(npix)[ok]))
    rss, rss0 = float(np.sum(np.asarray(cost)[ok])), float(np.sum(np.asarray(cost0)[ok]))
    if n <= 0 or rss0 <= 0 or rss <= 0:
        return 0.0
    return n * math.log(rss / rss0) + extra * math.log(n)


def disk_vote(cost, cost0, npix, threshold: float, extra: int = 1) -> float:
    """The fraction of the disks with data whose own ``delta_BIC`` (:func:`delta_bic` over the
    disk alone, ``extra`` parameters) is below ``-threshold``: a term a frame needs lowers
    most disks' residual, not only that of the few fits stuck in a wrong minimum, which any
    extra freedom relieves."""
    c, c0, n = (np.asarray(v, float) for v in (cost, cost0, npix))
    ok = (n > 0) & (c > 0) & (c0 > 0) & np.isfinite(c) & np.isfinite(c0)
    if not ok.any():
        return 0.0
    d = n[ok] * np.log(c[ok] / c0[ok]) + extra * np.log(n[ok])
    return float(np.mean(d < -float(threshold)))


def evidence(cost, cost0, npix, extra: int, threshold: float, forced: bool = False, *, disk_extra: int = 0,
             disk_threshold: float | None = None) -> dict:
    """A frame's model-selection record for one term: ``delta_bic`` (:func:`delta_bic` with
    ``extra`` more parameters), ``disks_favouring`` (:func:`disk_vote` with ``disk_extra``
    parameters per disk and ``disk_threshold``, default ``threshold``), ``used`` (``forced``,
    or ``delta_bic < -threshold`` with more than :data:`MAJORITY` of the disks favouring the
    term), ``rss_ratio`` (``RSS / RSS0`` over the disks with data) and ``n_pixels``."""
    cost, cost0, npix = (np.asarray(v, float) for v in (cost, cost0, npix))
    dbic = delta_bic(cost, cost0, npix, extra)
    vote = disk_vote(cost, cost0, npix, threshold if disk_threshold is None else disk_threshold, disk_extra)
    ok = npix > 0
    return {"used": bool(forced or (dbic < -float(threshold) and vote > MAJORITY)), "delta_bic": dbic,
            "disks_favouring": vote,
            "rss_ratio": float(cost[ok].sum() / max(cost0[ok].sum(), 1e-300)) if ok.any() else 1.0,
            "n_pixels": int(npix.sum())}


def select_contact_width(image, scene, settings, point: FitResult, noise=None):
    """The frame's fit with or without the finite-width term, and the evidence.

    Args:
      image: (H, W) the fitted fringe image.
      scene: ``(disks, contacts, optics)`` of the point-load fit.
      settings: :class:`~photojax.inverse.settings.SolveSettings` (``contact_width`` and the
        ``contact_*`` / ``width_*`` fields).
      point: the point-load (independent) :class:`FitResult`.
      noise: image noise sigma or :class:`~photojax.inverse.noise.NoiseModel` (default: estimated,
        as in the point-load fit).

    Returns:
      ``(result, evidence, arcs)``: ``point`` itself unless the term is used;
      ``evidence`` (for ``summary.json``): ``mode``, ``used``, ``half_width_R`` (the fitted
      ``h``), ``law``, ``profile``, ``delta_bic``, ``disks_favouring`` (:func:`disk_vote`),
      ``rss_ratio``, ``n_pixels``, ``time_s``;
      ``arcs``: where used, the contacts' :class:`~photojax.forward.stress.ArcLoad` (arc
      half-lengths (N, K) px and the profile, to render the fit), else None.
    """
    from photojax.inverse.width import fit_width, half_widths, width_problem

    mode = settings.contact_width
    ev = {"mode": mode, "used": False}
    if mode == "off":
        return point, ev, None
    t0 = time.perf_counter()
    prob = width_problem(image, scene, settings, point, noise)
    wf = fit_width(prob, settings)
    ev |= {"used": False, "half_width_R": wf.h, "law": settings.contact_width_law,
           "profile": settings.contact_profile}
    ev |= evidence(wf.cost, wf.cost0, wf.npix, 1, settings.width_evidence, mode == "on", disk_extra=0)
    ev["time_s"] = time.perf_counter() - t0
    if not ev["used"]:
        return point, ev, None
    return wf.result, ev, ArcLoad(half_widths(prob, wf.h, settings.contact_width_law), settings.contact_profile)
