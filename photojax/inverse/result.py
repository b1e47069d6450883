"""The result of a force fit: per-disk status and uncertainties, and what to do with them."""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from photojax.scene import Contacts, Forces, balance_matrix, from_fnft
from photojax.status import Status

__all__ = ["FitResult", "condition_on_zero", "contact_table", "finalize"]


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


def finalize(plan, pix, fit, A) -> FitResult:
    """The :class:`FitResult` of a frame from its final fit ``fit`` = ``(fn, ft, I0, bg,
    cost, status, iterations, cov_x, pairs, mode, npix)`` (N, K in N): non-finite values
    flagged ``DIVERGED`` (and zeroed, stderr inf), the rms residual over the fitted pixels,
    ``FAILED`` where it exceeds ``fail_factor`` noise sigmas, and the balance residual."""
    fnv, ftv, I0f, bgf, cost, status, it, covx, pairs, mode, npix = fit
    K, kmask = plan.K, plan.kmask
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
    rms = np.sqrt(np.maximum(2.0 * cost, 0.0) / np.maximum(npix, 1))
    status = status.copy()
    bad = ~(np.all(np.isfinite(fnv), 1) & np.all(np.isfinite(ftv), 1) & np.isfinite(rms))
    fnv, ftv = np.nan_to_num(fnv), np.nan_to_num(ftv)
    se_fn, se_ft = np.nan_to_num(se_fn, nan=np.inf), np.nan_to_num(se_ft, nan=np.inf)
    status[bad] = Status.DIVERGED
    rms = np.nan_to_num(rms, nan=np.inf)
    failed = (rms > plan.settings.fail_factor * np.maximum(pix.sig, 1e-12)) & (status != Status.DIVERGED)
    status[failed] = Status.FAILED
    status[npix == 0] = np.where(nact[npix == 0] <= 1, Status.CONVERGED, Status.FAILED)
    forces = from_fnft(fnv, ftv)  # NumPy in, NumPy out: no device kernels
    forces = Forces(forces.f, np.where(kmask, forces.alpha, 0.0))
    bal = np.einsum("nij,nj->ni", A, np.concatenate([fnv, ftv], -1))
    return FitResult(forces, fnv, ftv, se_fn, se_ft, status, rms, pix.sig, np.nan_to_num(I0f), np.nan_to_num(bgf),
                     it, cost, npix, bal, pairs, mode, covx)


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
