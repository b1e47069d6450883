"""The polariscope chosen by a fit comparison (``optics.polariscope = "auto"``).

A dark-field photograph (``I = I0 sin^2``) and a bright-field one (``I = I0 cos^2``) differ
where the stress is low: an unloaded disk is dark in one and bright in the other, and the
fringes near a contact start dark or bright. With ``I0 > 0`` (the fit's brightness starts
positive and the guess stage bounds it), a fit in the wrong mode cannot reproduce that.
:func:`choose_polariscope` fits the disks with the most fringe signal (mean G^2 over the
interior, among the disks with contacts) in both modes with the ordinary independent force
fit and compares the total cost: the lower one wins when the other is at least
``optics.polariscope_margin`` times it; otherwise the configured fallback
(``optics.polariscope_fallback``) is kept, with a warning. The choice, both costs and the
disks used go into ``summary.json`` (``polariscope``).
"""
from __future__ import annotations

import warnings

import numpy as np

from photojax.scene import Disks, subset_frame

__all__ = ["N_TRIAL", "choose_polariscope", "trial_disks"]

#: disks fitted in both modes
N_TRIAL = 8


def trial_disks(img, disks: Disks, cand, n: int = N_TRIAL) -> np.ndarray:
    """Indices of the (at most) ``n`` disks with contacts whose interiors (0.8 R) carry the
    most fringe signal, mean G^2 (:func:`photojax.inverse.pixels.g2_map`)."""
    from photojax.inverse.pixels import g2_map

    ci, cj, _ = cand
    has = np.zeros(len(np.asarray(disks.radii)), bool)
    has[np.asarray(ci, int)] = True
    has[np.asarray(cj, int)[np.asarray(cj) >= 0]] = True
    g2 = g2_map(np.asarray(img, np.float64))
    H, W = g2.shape
    score = np.full(len(has), -np.inf)
    for i in np.flatnonzero(has):
        (x, y), r = np.asarray(disks.centers[i], float), 0.8 * float(disks.radii[i])
        y0, y1, x0, x1 = max(int(y - r), 0), min(int(y + r) + 1, H), max(int(x - r), 0), min(int(x + r) + 1, W)
        if y0 >= y1 or x0 >= x1:
            continue
        yy, xx = np.ogrid[y0:y1, x0:x1]
        m = (xx - x) ** 2 + (yy - y) ** 2 <= r * r
        if m.any():
            score[i] = float(g2[y0:y1, x0:x1][m].mean())
    order = np.argsort(-score, kind="stable")
    return np.sort(order[np.isfinite(score[order])][:n])


def choose_polariscope(img, disks: Disks, cand, cfg, noise=None) -> dict:
    """Fit :func:`trial_disks` in both polariscopes (independent fits, ``cfg.solver``) and
    choose (see the module docstring). Returns summary.json's ``polariscope`` entry:
    ``chosen``, ``cost_dark``, ``cost_bright`` (total fit costs), ``ratio`` (the higher over
    the lower), ``clear`` (the ratio reached ``optics.polariscope_margin``), ``fallback``,
    ``disks`` (the ids fitted)."""
    from photojax.image.contacts import build_contacts
    from photojax.inverse.solve import fit_forces

    oc = cfg.optics
    sel = trial_disks(img, disks, cand)
    entry = {"setting": "auto", "fallback": oc.polariscope_fallback, "margin": oc.polariscope_margin,
             "disks": [int(i) for i in sel]}
    costs = {}
    if len(sel):
        # contacts with disks outside the trial become walls at the same place
        frame, _ = build_contacts(len(np.asarray(disks.radii)), *cand, dtype=np.asarray(disks.radii).dtype)
        sub, contacts = subset_frame(disks, frame, sel)
        solver = cfg.solver.replace(newton3=False)
        for mode in ("dark", "bright"):
            res = fit_forces(img, sub, contacts, oc.optics()._replace(polariscope=mode), solver, noise=noise)
            costs[mode] = float(np.nansum(np.asarray(res.cost, float)))
    lo, hi = sorted(costs.values()) if costs else (np.nan, np.nan)
    ratio = hi / lo if lo > 0 else (np.inf if hi > 0 else np.nan)
    clear = bool(np.isfinite(lo) and ratio >= oc.polariscope_margin)
    chosen = min(costs, key=costs.get) if clear else oc.polariscope_fallback
    entry.update(chosen=chosen, cost_dark=costs.get("dark"), cost_bright=costs.get("bright"),
                 ratio=float(ratio), clear=clear)
    if not clear:
        warnings.warn(f"photojax: optics.polariscope = 'auto' could not tell dark from bright field (fit cost "
                      f"ratio {ratio:.3g} < optics.polariscope_margin = {oc.polariscope_margin:g} on "
                      f"{len(sel)} disks); using optics.polariscope_fallback = {oc.polariscope_fallback!r}")
    return entry
