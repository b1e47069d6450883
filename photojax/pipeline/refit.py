"""The solve stage of the frame pipeline: the independent fit, the model-based check of the
contacts, and Newton's third law.

The model-based check drops the contacts whose normal force, combined over both sides, is
not positive beyond ``contacts.significance`` standard errors (except those the geometry says
touch, ``contacts.keep_touching``: their force, however small, is a measurement), and conditions each disk's fit
on zero force there (:func:`photojax.inverse.condition_on_zero`, a first-order refit balanced
on the remaining contacts) instead of fitting those disks again. Newton's third law mode
(``solver.newton3``) then refits the frame jointly with one force per shared contact.

With the previous frame of a series, the independent fit is warm-started
(:func:`photojax.series.warm.warm_start`): the disks whose contacts all persisted start from
the previous forces, the others (and warm fits that fail) are fitted cold.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from photojax.image.contacts import build_contacts
from photojax.inverse.halo import select_halo
from photojax.inverse.illumination import select_illumination
from photojax.inverse.selection import select_contact_width
from photojax.inverse.solve import condition_on_zero, fit_forces
from photojax.inverse.width import basis_cache
from photojax.pipeline.compare import per_contact, two_sided
from photojax.scene import Forces

__all__ = ["Solved", "contact_slots", "independent_problem", "model_terms", "relayout", "significant", "solve_contacts"]


class Solved(NamedTuple):
    """The solve stage's outcome: final contacts (padded), their slots (C, 2), the fit, the
    kept contact list ``(ci, cj, cb)``, the independent fit's two-sided disagreement, the
    mode, how many contacts the model check dropped, how each disk's independent fit started
    ((N,) :class:`~photojax.inverse.result.StartKind` codes), the contact-width selection's
    evidence and, where the term is used, the contacts' arcs (an ``ArcLoad``)
    (:func:`photojax.inverse.selection.select_contact_width`), the illumination planes'
    evidence (:func:`photojax.inverse.illumination.select_illumination`; the planes, where
    used, are the fit's ``illumination``), and the halo selection's evidence and, where used,
    the halos' ``(K, p)`` (:func:`photojax.inverse.halo.select_halo`)."""

    contacts: object
    slots: np.ndarray
    fit: object
    cand: tuple
    two_sided: dict
    mode: str
    n_dropped: int
    start: np.ndarray | None = None
    width: dict | None = None
    arcs: object = None
    illumination: dict | None = None
    halo: dict | None = None
    halo_stress: tuple | None = None


def _build(n, ci, cj, cb, dtype):
    """Padded contacts: slots padded to an even number (>= 4) so frames share compiled solver
    shapes (every padded slot costs a phase-basis column and two null-space dimensions)."""
    cnt = np.bincount(np.concatenate([ci, cj[cj >= 0]]), minlength=n) if len(ci) else np.zeros(n, int)
    K = max(4, int(math.ceil(max(int(cnt.max()) if n else 1, 1) / 2.0)) * 2)
    return build_contacts(n, ci, cj, cb, K=K, dtype=dtype)


def _checked_independent(fit, n, cand, z, dtype, start, protect, first=None):
    """The independent fit after the model check (contacts where ``protect`` (C,) is True are
    never dropped): ``(contacts, slots, res, cand, dropped, kept)``, ``kept`` (C,) bool
    marking the input contacts still in ``cand``; ``start(contacts)``: the warm start
    ``(init, warm)`` of a contact layout, or None; ``first``: the fit of the first layout,
    already done (None: fitted here)."""
    ci, cj, cb = cand
    contacts, slots = _build(n, ci, cj, cb, dtype)
    res = first if first is not None else fit(contacts, False,
                                              *(start(contacts) if start is not None else (None, None)))
    everything = np.ones(len(ci), bool)
    if z is None or not len(ci):
        return contacts, slots, res, cand, 0, everything
    keep = significant(res, slots, ci, cj, z) | protect
    if keep.all():
        return contacts, slots, res, cand, 0, everything
    drop = np.zeros(np.asarray(contacts.mask).shape, bool)
    drop[contact_slots(ci[~keep], cj[~keep], slots[~keep])] = True
    res = condition_on_zero(res, contacts, drop)
    disk, old = contact_slots(ci[keep], cj[keep], slots[keep])
    ci, cj, cb = ci[keep], cj[keep], cb[keep]
    contacts, slots = _build(n, ci, cj, cb, dtype)
    res = relayout(res, disk, old, contact_slots(ci, cj, slots)[1], np.asarray(contacts.mask).shape[1])
    return contacts, slots, res, (ci, cj, cb), int((~keep).sum()), keep


def independent_problem(img, disks, cand, cfg, previous=None, noise=None):
    """The first fit of :func:`solve_contacts` (independent, on the contact list ``cand``
    laid out as it lays it out, warm-started from ``previous`` the same way) as a
    :class:`~photojax.inverse.batch.FrameProblem`, to fit it with other frames' in one solve
    (:func:`~photojax.inverse.batch.fit_frames`, settings ``cfg.solver`` with ``newton3``
    off); its result is ``solve_contacts``'s ``first=``. ``noise``: as :func:`solve_contacts`'s."""
    from photojax.inverse.batch import FrameProblem

    contacts, _ = _build(len(np.asarray(disks.radii)), *cand, img.dtype)
    start = _starter(previous, disks)
    init, warm = start(contacts) if start is not None else (None, None)
    return FrameProblem(img, disks, contacts, init, warm, noise=noise, rim_px=cfg.solver.rim_px)


def _starter(previous, disks):
    """``start(contacts)``: the warm start ``(init, warm)`` from ``previous`` of a contact
    layout (:func:`photojax.series.warm.warm_start`), or None without ``previous``."""
    if previous is None:
        return None
    from photojax.series.warm import warm_start

    return lambda contacts: warm_start(previous, disks, contacts)


def solve_contacts(img, disks, cand, optics, cfg, previous=None, *, keep=None, visible=None, first=None,
                   noise=None) -> Solved:
    """Fit the frame's forces on the contact list ``cand = (ci, cj, cb)`` (disk, partner or
    WALL, beta of the first side) with the config's solver and contact checks.

    ``previous`` (a :class:`~photojax.series.warm.WarmStart` or the previous
    :class:`~photojax.pipeline.frame.FrameResult`): warm-start the independent fit from it.
    The contacts where ``keep`` (C,) bool is True (those that touch) stay whatever the model
    check says, with the force fitted there. The two-sided disagreement is measured on the
    contacts where ``visible`` (C,) bool is True (those the photoelastic G^2 test validated;
    default all). ``first``: the result of the first, independent fit when it was done
    elsewhere (on :func:`independent_problem`, e.g. batched with other frames). ``noise``: the
    image's :class:`~photojax.inverse.noise.NoiseModel` (or a known sigma; None: estimated as
    for a float image)."""
    n = len(np.asarray(disks.radii))
    solver, z = cfg.solver, cfg.contacts.significance if cfg.contacts.recheck else None

    def fit(contacts, n3, init=None, warm=None):
        return fit_forces(img, disks, contacts, optics, solver.replace(newton3=n3), init=init, warm=warm, noise=noise)

    start = _starter(previous, disks)
    C = len(cand[0])
    protect = np.zeros(C, bool) if keep is None else np.asarray(keep, bool)
    vis = np.ones(C, bool) if visible is None else np.asarray(visible, bool)
    contacts, slots, res, cand, dropped, kept = _checked_independent(fit, n, cand, z, img.dtype, start, protect,
                                                                          first)
    protect, vis = protect[kept], vis[kept]
    started = res.start  # how the point-load fit started (the width refit starts from it)
    res, (width, hw, illum, halo, hs) = model_terms(img, (disks, contacts, optics), solver, res, noise)
    ci, cj, cb = cand
    two = two_sided(res, slots[vis], ci[vis], cj[vis])
    mode = "independent"
    if solver.newton3 and len(ci):
        contacts, slots = _build(n, ci, cj, cb, img.dtype)
        res = fit(contacts, True)
        mode = res.mode
        if z is not None:
            keep = significant(res, slots, ci, cj, z) | protect
            if not keep.all():
                dropped += int((~keep).sum())
                ci, cj, cb = ci[keep], cj[keep], cb[keep]
                contacts, slots = _build(n, ci, cj, cb, img.dtype)
                res = fit(contacts, True)
    return Solved(contacts, slots, res, (ci, cj, cb), two, mode, dropped, started, width, hw, illum, halo, hs)


def model_terms(img, scene, solver, res, noise):
    """The independent fit ``res`` refitted with the model terms the frame needs, in turn:
    contact width, illumination planes, halo (each :func:`~photojax.inverse.selection.select_contact_width`,
    :func:`~photojax.inverse.illumination.select_illumination`, :func:`~photojax.inverse.halo.select_halo`;
    independent mode only). The three refits fit the same pixels at the same arcs and share
    their phase bases (:func:`~photojax.inverse.width.basis_cache`).
    Returns ``(result, (width, arcs, illumination, halo, halos))``: the evidence dicts, the
    contacts' arcs and the halos' ``(K, p)`` (None where unused)."""
    independent = not solver.newton3  # the refits are independent-mode
    width, hw = {"mode": solver.contact_width, "used": False}, None
    illum = {"mode": solver.illumination, "used": False}
    halo, hs = {"mode": solver.halo, "used": False}, None
    with basis_cache():
        if solver.contact_width != "off" and independent:
            res, width, hw = select_contact_width(img, scene, solver, res, noise)
        if solver.illumination != "off" and independent:
            res, illum = select_illumination(img, scene, solver, res, noise, hw)
        if solver.halo != "off" and independent:  # it carries the planes
            res, halo, hs = select_halo(img, scene, solver, res, noise, None if hw is None else hw.half_width)
    return res, (width, hw, illum, halo, hs)


def contact_slots(ci, cj, slots):
    """(disk, slot) index arrays of every side of the contacts ``ci, cj`` (walls: one side),
    for indexing (N, K) per-contact arrays."""
    w = cj >= 0
    return np.concatenate([ci, cj[w]]), np.concatenate([slots[:, 0], slots[w, 1]])


def relayout(res, disk, old_slot, new_slot, K):
    """``res`` with each per-contact entry moved from ``(disk, old_slot)`` to
    ``(disk, new_slot)`` of a layout K slots wide (the other slots zero)."""
    n, Ko = np.asarray(res.fn).shape

    def mv(a):
        out = np.zeros((n, K))
        out[disk, new_slot] = np.asarray(a, float)[disk, old_slot]
        return out

    src = np.full((n, 2 * K), -1)  # new x coordinate -> old one
    src[disk, new_slot], src[disk, K + new_slot] = old_slot, Ko + old_slot
    ok = src >= 0
    s0 = np.where(ok, src, 0)
    cov = np.take_along_axis(np.take_along_axis(np.asarray(res.cov_x, float), s0[:, :, None], 1), s0[:, None, :], 2)
    return res._replace(forces=Forces(mv(res.forces.f), mv(res.forces.alpha)), fn=mv(res.fn), ft=mv(res.ft),
                        stderr_fn=mv(res.stderr_fn), stderr_ft=mv(res.stderr_ft),
                        cov_x=np.where(ok[:, :, None] & ok[:, None, :], cov, 0.0))


def significant(res, slots, ci, cj, z):
    """Model-based check: keep a contact when its normal force, combined over both sides,
    is positive beyond ``z`` standard errors (sides without data, NaN, do not count; a contact
    with neither side measured is not kept)."""
    v = per_contact(res, slots, ci, cj)
    n_sides = np.sum(np.isfinite(v[:, 0]), 0)
    fn = np.nansum(v[:, 0], 0) / np.maximum(n_sides, 1)
    se = np.sqrt(np.nansum(v[:, 2] ** 2, 0)) / np.maximum(n_sides, 1)
    return (n_sides > 0) & (fn > z * se)
