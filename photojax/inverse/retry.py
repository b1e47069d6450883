"""Retry round of the force fit: the disks still unresolved, refitted on a wider exclusion patch.

At many fringes (8-20 along the rim) a disk's cost has a narrow basin around its optimum: on
synthetic disks of R = 40-50 px at 12-20 rim fringes, Levenberg-Marquardt reaches it from
starts within ~5 % of every contact force and ~0.1 rad of every direction, and fails from 10 %.
The fringes near each contact are densest and partly aliased, which roughens the landscape the
guess stage scans. A disk whose fit still fails after the rescue and neighbour rounds is
refitted (guess stage and rescue rounds, :func:`~photojax.inverse.solve.fit_forces` on the
unresolved disks alone) with every pixel nearer than ``retry_exclusion R`` to a contact left
out, then warm from that answer on the ordinary pixels. The warm answer replaces the disk's
fit where its cost per fitted pixel is lower; the final status is decided as for any fit
(:func:`~photojax.inverse.result.finalize`), so a retried disk is never called converged
because it was retried.
"""
from __future__ import annotations

import numpy as np

from photojax.inverse.chunks import unresolved_disks
from photojax.inverse.result import StartKind
from photojax.scene import Contacts, Disks, Forces, subset_frame
from photojax.status import Status

__all__ = ["retry_rounds", "retry_unresolved"]


def retry_rounds(img, disks: Disks, contacts: Contacts, optics, plan, pix, best, noise=None) -> list:
    """One retry round per distance of ``plan.settings.retry_exclusion`` (units of R), each on
    the disks then unresolved (:func:`~photojax.inverse.chunks.unresolved_disks` of the frame's
    ``plan``, ``pix`` and ``best``), while they are at most ``retry_max_fraction`` of the
    frame; ``best`` is updated in place. Returns ``(retried, improved)`` per round."""
    out, s = [], plan.settings
    for d in s.retry_exclusion:
        sel = unresolved_disks(plan, pix, best)
        # most of a frame unresolved is a model problem (real disks the model does not
        # describe), not a search problem: retrying the search would only cost time
        if not len(sel) or len(sel) > s.retry_max_fraction * plan.n:
            break
        out.append((len(sel), retry_unresolved(img, disks, contacts, optics, plan, best, sel, d, noise)))
    return out


def retry_unresolved(img, disks: Disks, contacts: Contacts, optics, plan, best, sel, d: float,
                     noise=None) -> int:
    """Refit the disks ``sel`` with the pixels nearer than ``d R`` (R: their median radius) to
    a contact left out, then warm on the ordinary pixels (module docstring), and update
    ``best`` (:class:`~photojax.inverse.chunks.Best`, fringe units) in place where the retry's
    cost per fitted pixel is lower. Returns the number of disks improved."""
    from photojax.inverse.solve import fit_forces  # the driver calls this module

    s = plan.settings
    sub_d, sub_c = subset_frame(disks, contacts, sel)
    base = s.replace(retry_exclusion=(), newton3=False, neighbour_rescue=0)
    wide = base.replace(exclusion_px=float(d * np.median(plan.R[sel])))
    per = dict(I0=plan.I0_opt[sel], background=plan.bg_opt[sel], noise=noise)
    first = fit_forces(img, sub_d, sub_c, optics, wide, **per)
    start = Forces(np.nan_to_num(first.forces.f), np.nan_to_num(first.forces.alpha))  # NaN: no-data disks
    warm = fit_forces(img, sub_d, sub_c, optics, base.replace(rescue=0), init=start,
                      warm=np.ones(len(sel), bool), **per)
    return _merge(best, warm, np.asarray(sel), plan.F1)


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
