"""Model selection of a frame's contact terms: finite contact width only where the scene needs it.

The point-load model and the finite-width one (:mod:`photojax.inverse.width`, one extra
parameter per frame, the half-width ``h``) are fitted to the same pixels with the same LM
budget. With Gaussian residuals of unknown variance the Bayesian information criterion of a
model with residual sum of squares ``RSS`` over ``n`` pixels and ``k`` parameters is
``n ln(RSS / n) + k ln n``, so

    delta_BIC = n ln(RSS_width / RSS_point) + ln n

(``k`` grows by one: the forces, brightness and background are fitted in both). The term is
kept (``contact_width = "auto"``) when ``delta_BIC < -width_evidence``; ``"on"`` keeps it
always and ``"off"`` never fits it. The unknown-variance form is used because on photographs
the residual is dominated by model error, not by the image noise. The illumination planes
(:mod:`photojax.inverse.illumination`) are selected the same way (:func:`evidence`), with two
(or four) parameters per disk with data.
"""
from __future__ import annotations

import math
import time

import numpy as np

from photojax.forward.stress import ArcLoad
from photojax.inverse.result import FitResult

__all__ = ["delta_bic", "evidence", "select_contact_width"]


def delta_bic(cost, cost0, npix, extra: int = 1) -> float:
    """``n ln(RSS / RSS0) + extra ln n`` over the disks with data (``cost = RSS / 2`` per disk,
    (N,) arrays; ``npix`` (N,) fitted pixels). 0 when no pixel was fitted."""
    ok = (np.asarray(npix) > 0) & np.isfinite(cost) & np.isfinite(cost0)
    n = float(np.sum(np.asarray(npix)[ok]))
    rss, rss0 = float(np.sum(np.asarray(cost)[ok])), float(np.sum(np.asarray(cost0)[ok]))
    if n <= 0 or rss0 <= 0 or rss <= 0:
        return 0.0
    return n * math.log(rss / rss0) + extra * math.log(n)


def evidence(cost, cost0, npix, extra: int, threshold: float, forced: bool = False) -> dict:
    """A frame's model-selection record for one term: ``delta_bic`` (:func:`delta_bic` with
    ``extra`` more parameters), ``used`` (``forced``, or ``delta_bic < -threshold``),
    ``rss_ratio`` (``RSS / RSS0`` over the disks with data) and ``n_pixels``."""
    cost, cost0, npix = (np.asarray(v, float) for v in (cost, cost0, npix))
    dbic = delta_bic(cost, cost0, npix, extra)
    ok = npix > 0
    return {"used": bool(forced or dbic < -float(threshold)), "delta_bic": dbic,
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
      ``h``), ``law``, ``profile``, ``delta_bic``, ``rss_ratio``, ``n_pixels``, ``time_s``;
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
    ev |= evidence(wf.cost, wf.cost0, wf.npix, 1, settings.width_evidence, mode == "on")
    ev["time_s"] = time.perf_counter() - t0
    if not ev["used"]:
        return point, ev, None
    return wf.result, ev, ArcLoad(half_widths(prob, wf.h, settings.contact_width_law), settings.contact_profile)
