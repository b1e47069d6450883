"""Retry round of the force fit: the disks still unresolved, refitted on a wider exclusion patch.

At many fringes (8-20 along the rim) a disk's cost has a narrow basin around its optimum: on
synthetic disks of R = 40-50 px at 12-20 rim fringes, Levenberg-Marquardt reaches it from
starts within ~5 % of every contact force and ~0.1 rad of every direction, and fails from 10 %.
The fringes near each contact are densest and partly aliased, which roughens the landscape the
guess stage scans. A disk whose fit still fails after the rescue and neighbour rounds is
refitted (guess stage and rescue rounds, :func:`~photojax.inverse.solve.fit_forces` on the
unresolved disks alone) with every pixel nearer than ``retry_exclusion R`` to a contact left
out, then warm from that answer on the ordinary pixels (no cold refit: that would repeat the
frame's own first pass). With ``retry_search`` sweeps, a second warm fit starts from the
per-contact coordinate search (:mod:`~photojax.inverse.search`) around the round's answer, and
after the last round one more from the search around each disk's best fit so far, then
(``retry_beam``) one from each of the best few candidates of every contact's search grid. A warm
answer replaces the disk's fit where its cost per fitted pixel is lower; the final status is
decided as for any fit (:func:`~photojax.inverse.result.finalize`), so a retried disk is never
called converged because it was retried.
"""
from __future__ import annotations

import numpy as np

from photojax.inverse.chunks import unresolved_disks
from photojax.inverse.result import StartKind
from photojax.inverse.search import beam_disks, search_disks
from photojax.scene import Contacts, Disks, Forces, from_fnft, subset_frame
from photojax.status import Status

__all__ = ["beam_unresolved", "retry_rounds", "retry_unresolved", "search_unresolved"]


def retry_rounds(img, disks: Disks, contacts: Contacts, optics, plan, pix, best, noise=None) -> list:
    """One retry round per distance of ``plan.settings.retry_exclusion`` (units of R), each on
    the disks then unresolved (:func:`~photojax.inverse.chunks.unresolved_disks` of the frame's
    ``plan``, ``pix`` and ``best``), while they are at most ``retry_max_fraction`` of the
    frame, then (``retry_search`` > 0) the search round (:func:`search_unresolved`) and
    (``retry_beam`` > 0) the beam round (:func:`beam_unresolved`); ``best`` is updated in place. Returns ``(retried, improved)`` per round."""
    out, s = [], plan.settings
    for d in s.retry_exclusion:
        sel = _retried(plan, pix, best)
        if not len(sel):
            break
        out.append((len(sel), retry_unresolved(img, disks, contacts, optics, plan, pix, best, sel, d, noise)))
    sel = _retried(plan, pix, best) if s.retry_search > 0 and s.retry_exclusion else []
    if len(sel):
        out.append((len(sel), search_unresolved(img, disks, contacts, optics, plan, pix, best, sel, noise)))
    sel = _retried(plan, pix, best) if s.retry_beam > 0 and s.retry_exclusion else []
    if len(sel):
        out.append((len(sel), beam_unresolved(img, disks, contacts, optics, plan, pix, best, sel, noise)))
    return out


def beam_unresolved(img, disks: Disks, contacts: Contacts, optics, plan, pix, best, sel, noise=None) -> int:
    """The beam round: for each disk of ``sel``, the ``retry_beam`` best candidates of each
    contact's search grid around its best fit (:func:`~photojax.inverse.search.beam_disks`),
    each a warm start on the ordinary pixels; ``best`` updated in place where a start's cost
    per fitted pixel is lower. Returns the number of improvements."""
    X, own = beam_disks(plan, pix, best.x[sel], sel, int(plan.settings.retry_beam))
    rep = np.asarray(sel)[own]
    x = X * plan.F1[rep, None]
    K = plan.K
    warm = _warm_refit(img, disks, contacts, optics, plan, rep, from_fnft(x[:, :K], x[:, K:]), noise)
    n, rank = 0, np.zeros(len(rep), int)
    for j in range(len(sel)):  # each disk's q-th start, q = 0, 1, ...: unique disks per merge
        rank[own == j] = np.arange((own == j).sum())
    for q in range(int(rank.max()) + 1 if len(rank) else 0):
        r = np.nonzero(rank == q)[0]
        n += _merge(best, _rows(warm, r), rep[r], plan.F1)
    return n


def _rows(res, r):
    """The rows ``r`` of a fit's per-disk fields that :func:`_merge` reads."""
    return res._replace(**{k: np.asarray(getattr(res, k))[r] for k in
                           ("fn", "ft", "cov_x", "I0", "background", "cost", "status", "iterations", "n_pixels")})


def _retried(plan, pix, best) -> np.ndarray:
    """The disks a retry round refits: the unresolved ones, none when they are more than
    ``retry_max_fraction`` of the frame (most of a frame unresolved is a model problem, real
    disks the model does not describe, not a search problem: a retry would only cost time)."""
    sel = unresolved_disks(plan, pix, best)
    return sel if len(sel) <= plan.settings.retry_max_fraction * plan.n else sel[:0]


def _warm_refit(img, disks, contacts, optics, plan, sel, start: Forces, noise):
    """Levenberg-Marquardt of the disks ``sel`` from ``start`` (their forces, N) on the
    ordinary pixels of a subset frame: no guess stage, no rescue round, and with ``warm_refit``
    ``"auto"`` no cold refit of the disks whose warm fit fails (it would repeat the frame's own
    first pass)."""
    from photojax.inverse.solve import fit_forces  # the driver calls this module

    sub_d, sub_c = subset_frame(disks, contacts, sel)
    s = plan.settings
    s = s.replace(retry_exclusion=(), newton3=False, neighbour_rescue=0, rescue=0,
                  warm_refit="off" if s.warm_refit == "auto" else s.warm_refit)
    start = Forces(np.nan_to_num(start.f), np.nan_to_num(start.alpha))  # NaN: no-data disks
    return fit_forces(img, sub_d, sub_c, optics, s, init=start, warm=np.ones(len(sel), bool),
                      I0=plan.I0_opt[sel], background=plan.bg_opt[sel], noise=noise)


def search_unresolved(img, disks: Disks, contacts: Contacts, optics, plan, pix, best, sel, noise=None) -> int:
    """The search round: the disks ``sel`` restarted from the per-contact coordinate search
    (:func:`~photojax.inverse.search.search_disks`, ``retry_search`` sweeps) around their best
    fit so far, then warm on the ordinary pixels; ``best`` updated in place where the cost
    per fitted pixel is lower. Returns the number of disks improved."""
    return _searched(img, disks, contacts, optics, plan, pix, best, sel, best.x[sel], noise)


def _searched(img, disks, contacts, optics, plan, pix, best, sel, x0, noise) -> int:
    """The disks ``sel`` refitted warm from the coordinate search around ``x0`` (m, 2K)
    (fringe units), merged into ``best``; returns the number improved."""
    x = search_disks(plan, pix, x0, sel, int(plan.settings.retry_search)) * plan.F1[sel, None]
    K = plan.K
    warm = _warm_refit(img, disks, contacts, optics, plan, sel, from_fnft(x[:, :K], x[:, K:]), noise)
    return _merge(best, warm, np.asarray(sel), plan.F1)


def retry_unresolved(img, disks: Disks, contacts: Contacts, optics, plan, pix, best, sel, d: float,
                     noise=None) -> int:
    """Refit the disks ``sel`` with the pixels nearer than ``d R`` (R: their median radius) to
    a contact left out, then warm on the ordinary pixels from that answer and (``retry_search``
    > 0) from the coordinate search around it (module docstring), and update ``best``
    (:class:`~photojax.inverse.chunks.Best`, fringe units) in place where a warm fit's cost per
    fitted pixel is lower. Returns the number of improvements (a disk improved by both warm
    fits counts twice)."""
    from photojax.inverse.solve import fit_forces  # the driver calls this module

    s = plan.settings
    sub_d, sub_c = subset_frame(disks, contacts, sel)
    wide = s.replace(retry_exclusion=(), newton3=False, neighbour_rescue=0,
                     exclusion_px=float(d * np.median(plan.R[sel])))
    first = fit_forces(img, sub_d, sub_c, optics, wide, I0=plan.I0_opt[sel], background=plan.bg_opt[sel],
                       noise=noise)
    warm = _warm_refit(img, disks, contacts, optics, plan, sel, first.forces, noise)
    n = _merge(best, warm, np.asarray(sel), plan.F1)
    if s.retry_search > 0:
        x = np.nan_to_num(np.concatenate([first.fn, first.ft], 1)) / plan.F1[sel, None]
        n += _searched(img, disks, contacts, optics, plan, pix, best, sel, x, noise)
    return n


def _merge(best, res, sel, F1) -> int:
    """Copy the disks of ``res`` (a fit of the disks ``sel``) into ``best`` where their cost
    per fitted pixel is lower. A ``failed`` status is stored as ``converged``: the misfit test
    of the whole frame's final step decides it again."""
    npx = np.maximum(np.asarray(res.n_pixels, float), 1.0)
    ok = np.isfinite(res.cost) & (res.status != Status.DIVERGED) & (res.status != Status.NO_DATA)
    better = ok & (res.cost / npx < best.cost[sel] / np.maximum(best.npix[sel], 1.0))
    j = np.nonzero(better)[0]
    i = sel[j]
    f1 = F1[i]
    best.x[i] = np.concatenate([res.fn[j], res.ft[j]], 1) / f1[:, None]
    best.covx[i] = res.cov_x[j] / (f1 ** 2)[:, None, None]
    best.I0[i], best.bg[i], best.cost[i] = res.I0[j], res.background[j], res.cost[j]
    best.status[i] = np.where(res.status[j] == Status.FAILED, Status.CONVERGED, res.status[j])
    best.it[i], best.npix[i] = res.iterations[j], npx[j]
    best.start[i] = StartKind.RETRY
    return len(j)
