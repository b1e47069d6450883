"""The result of a force fit: per-disk status and uncertainties, and what to do with them."""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from photojax.scene import Contacts, Forces, balance_matrix, from_fnft
from photojax.status import Status

__all__ = ["ZERO_FORCE_P", "FitResult", "StartKind", "FrameFit", "condition_on_zero", "contact_table", "finalize", "free_forces", "misfit", "misfit_limit", "zero_force"]


class StartKind:
    """How a disk's fit started (:attr:`FitResult.start`)."""

    COLD = 0  #: the guess stage and multi-start search
    WARM = 1  #: Levenberg-Marquardt from the given start alone
    REFIT = 2  #: warm start that did not converge or failed the misfit test, refitted cold (the better kept)
    RETRY = 3  #: unresolved after the rescue rounds, refitted on a wider exclusion patch (:mod:`~photojax.inverse.retry`)
    NAMES = {0: "cold", 1: "warm", 2: "refit_cold", 3: "retry"}


class FitResult(NamedTuple):
    """Result of :func:`fit_forces` (host numpy arrays; N disks, K contacts).

    Attributes:
      forces: :class:`Forces` (N, K) magnitude (N) and alpha (rad); 0 on masked contacts, NaN
        on the contacts of ``NO_DATA`` disks.
      fn, ft: (N, K) normal and tangential force, N.
      stderr_fn, stderr_ft: (N, K) one-sigma uncertainties, N (from the parameter covariance).
      status: (N,) int, :class:`photojax.status.Status` (``FAILED``: residual far above the noise
        and model error; ``NO_DATA``: no pixel of the disk in the image, forces NaN).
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
      start: (N,) int :class:`StartKind` codes (cold, warm, warm refitted cold, retried).
      illumination: (N, 2) ``gx, gy`` (or (N, 4) with ``bx, by``) of the illumination planes
        where the fit used them (:mod:`~photojax.inverse.illumination`; ``I0`` is then the
        brightness at the centre), else None.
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
    start: np.ndarray | None = None
    illumination: np.ndarray | None = None


class FrameFit(NamedTuple):
    """A frame's fit before the per-disk status and uncertainty (N disks, K slots; forces in N).

    Attributes:
      fn, ft: (N, K) normal and tangential forces.
      I0, bg: (N,) fitted brightness and background.
      cost: (N,) ``1/2 sum r^2``; status: (N,) solver status; it: (N,) iterations.
      covx: (N, 2K, 2K) covariance of ``[fn, ft]`` (N^2).
      pairs: (Q, 4) shared contacts ``(i, k, j, l)`` (Newton's third law), else empty.
      mode: ``"independent"``, ``"newton3-exact"`` or ``"newton3-penalty"``.
      npix: (N,) fitted pixels.
    """

    fn: np.ndarray
    ft: np.ndarray
    I0: np.ndarray
    bg: np.ndarray
    cost: np.ndarray
    status: np.ndarray
    it: np.ndarray
    covx: np.ndarray
    pairs: np.ndarray
    mode: str
    npix: np.ndarray


#: p-value of the zero-force test (:func:`zero_force`)
ZERO_FORCE_P = 1e-6


def misfit_limit(settings, noise, I0):
    """The largest residual rms per degree of freedom of a fit that explains its pixels:
    ``fail_factor sqrt(sigma^2 + (model_error I0)^2)`` (N,).

    ``sigma`` is the image noise; ``model_error |I0|`` the model's own error on noiseless images
    (it samples the fringe pattern at pixel centres, while a camera, and
    ``render(..., supersample=2)``, average it over the pixel: 0.6 % of I0 rms at 0.5 fringe
    forces, 1.1 % at 1 and up to 3 % at 2-4 on R = 40 px disks, growing with the fringe density).
    A wrong fit leaves 15-35 % of I0 (fringes out of phase). ``I0`` (N,) is the fitted
    brightness, at most the image's estimate: a wrong fit can inflate its I0 (up to 24 x the
    true one at 16 fringe forces) and must not widen its own tolerance with it.
    """
    I0 = np.nan_to_num(np.abs(np.asarray(I0, float)))
    return float(settings.fail_factor) * np.sqrt(np.square(np.maximum(noise, 1e-12)) +
                                                  np.square(float(settings.model_error) * I0))


def _mean_square(cost, npix, n_free):
    """Residual mean square per degree of freedom, ``2 cost / max(n_pix - M, 1)`` (N,), M the
    fitted parameters (forces, I0, background)."""
    dof = np.maximum(np.asarray(npix, float) - np.asarray(n_free, float) - 2.0, 1.0)
    return np.maximum(2.0 * np.asarray(cost, float), 0.0) / dof


def misfit(settings, cost, npix, n_free, noise, I0):
    """Which fits leave far more residual than noise and model error explain: ``2 cost /
    (n_pix - M) > misfit_limit^2`` (M fitted parameters: forces, I0, background), (N,) bool."""
    with np.errstate(invalid="ignore"):
        return ~(_mean_square(cost, npix, n_free) <= np.square(misfit_limit(settings, noise, I0)))


def reduced_chi2(result, kmask, balance: str = "exact") -> np.ndarray:
    """Per-disk reduced chi^2 of a fit against its noise estimate, (N,):
    ``chi2_red = 2 cost / (sigma^2 (n_pix - M))``, ``sigma`` = ``result.noise``. About 1 where
    the model explains a disk's pixels down to the noise; NaN for a disk without pixels.

    Args:
      result: a :class:`FitResult`.
      kmask: (N, K) bool, the fit's active contacts (``Contacts.mask``).
      balance: the fit's ``SolveSettings.balance`` (it sets the number of free forces).
    """
    ms = _mean_square(result.cost, result.n_pixels, free_forces(kmask, balance))
    with np.errstate(divide="ignore", invalid="ignore"):
        out = ms / np.square(np.asarray(result.noise, float))
    return np.where(np.asarray(result.n_pixels) > 0, out, np.nan)


def free_forces(kmask, balance: str):
    """Free force parameters per disk (N,): ``2 k - 3`` with exact balance, ``2 k`` with the
    penalty, 0 for a disk with fewer than two active contacts (k of them)."""
    k = np.asarray(kmask, bool).sum(1)
    return np.where(k >= 2, 2 * k - 3 if balance == "exact" else 2 * k, 0)


def zero_force(pix, cost, npix, n_free, noise):
    """Disks whose fit explains their pixels no better than zero forces do (N,) bool.

    Zero forces leave a flat disk (``I0 s2(0) + bg`` is a constant in either polariscope), so
    the likelihood-ratio statistic is ``(2 cost_0 - 2 cost) / sigma^2`` with ``2 cost_0 = n_pix
    var(y)`` over the disk's fitted pixels; below the chi^2 quantile ``1 - ZERO_FORCE_P`` of
    the ``M + 1`` extra parameters (forces and I0) the forces are indistinguishable from zero.
    On an unloaded disk in noise the fit otherwise trades I0 -> 0 against arbitrary forces
    (measured: forces up to 17x the half fringe force reported ``converged``)."""
    from scipy.stats import chi2

    w = np.asarray(pix.w_fit, bool)
    nw = np.maximum(w.sum(1), 1)
    mean = np.where(w, pix.yv, 0.0).sum(1) / nw
    var = np.where(w, np.square(pix.yv - mean[:, None]), 0.0).sum(1) / nw
    gain = np.asarray(npix, float) * var - 2.0 * np.asarray(cost, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        stat = gain / np.square(np.maximum(noise, 1e-300))
    return (np.asarray(n_free) > 0) & ~(stat >= chi2.ppf(1.0 - ZERO_FORCE_P, np.asarray(n_free) + 1))


def finalize(plan, pix, fit: FrameFit, A) -> FitResult:
    """The :class:`FitResult` of a frame from its final :class:`FrameFit`.

    Per disk: non-finite values are flagged ``DIVERGED`` (zeroed, stderr inf); a disk with no
    fitted pixel is ``NO_DATA`` with NaN forces and stderr on its contacts; forces
    indistinguishable from zero (:data:`ZERO_FORCE_P`) are reported as 0 (independent fits only:
    in Newton's-third-law mode each shared force belongs to two disks); ``FAILED`` where the
    residual exceeds what noise and model error explain (:func:`misfit`). Also the rms
    residual over the fitted pixels and the balance residual."""
    fnv, ftv, I0f, bgf, cost, status, it, covx, pairs, mode, npix = fit
    K, kmask = plan.K, plan.kmask
    kk = np.concatenate([kmask, kmask], -1)
    covx = np.nan_to_num(np.where(kk[:, :, None] & kk[:, None, :], covx, 0.0), nan=np.inf)
    # zero-contact (K <= 1 active) disks have no free force parameter
    nfree = free_forces(kmask, plan.settings.balance)
    fnv, ftv = np.where(kmask, fnv, 0.0), np.where(kmask, ftv, 0.0)
    # data residual rms over the fitted pixels (penalties excluded)
    rms = np.sqrt(np.maximum(2.0 * cost, 0.0) / np.maximum(npix, 1))
    status = status.copy()
    bad = ~(np.all(np.isfinite(fnv), 1) & np.all(np.isfinite(ftv), 1) & np.isfinite(rms))
    fnv, ftv = np.nan_to_num(fnv), np.nan_to_num(ftv)
    status[bad] = Status.DIVERGED
    rms = np.nan_to_num(rms, nan=np.inf)
    I0m = np.minimum(np.abs(np.nan_to_num(I0f)), pix.I0est)  # the fit's I0, at most the image's
    zero = zero_force(pix, cost, npix, nfree, misfit_limit(plan.settings, pix.sig, I0m) / plan.settings.fail_factor)
    zero &= ~bad & (len(pairs) == 0)  # Newton's third law: a shared force is not one disk's to zero
    fnv, ftv = np.where(zero[:, None], 0.0, fnv), np.where(zero[:, None], 0.0, ftv)
    status[zero] = Status.CONVERGED
    failed = misfit(plan.settings, cost, npix, nfree, pix.sig, I0m) & (status != Status.DIVERGED)
    status[failed] = Status.FAILED
    se = np.nan_to_num(np.sqrt(np.maximum(np.diagonal(covx, axis1=1, axis2=2), 0.0)), nan=np.inf)
    se_fn, se_ft = np.where(kmask, se[:, :K], 0.0), np.where(kmask, se[:, K:], 0.0)
    # no data: nothing measured, nothing reported
    none = np.asarray(npix) == 0
    status[none] = Status.NO_DATA
    nan_k = none[:, None] & kmask
    fnv, ftv, se_fn, se_ft = (np.where(nan_k, np.nan, a) for a in (fnv, ftv, se_fn, se_ft))
    covx = np.where(none[:, None, None] & kk[:, :, None] & kk[:, None, :], np.nan, covx)
    forces = from_fnft(fnv, ftv)  # NumPy in, NumPy out: no device kernels
    forces = Forces(np.where(nan_k, np.nan, forces.f), np.where(nan_k, np.nan, np.where(kmask, forces.alpha, 0.0)))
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


#: the physical-bounds codes of a contact (:func:`bounds_codes`)
BOUNDS_CODES = ("ok", "fn<0", "|ft|>mu*fn", "nan")


def bounds_codes(fn, ft, mu: float, rtol: float = 1e-6) -> np.ndarray:
    """Which contacts violate the physical bounds ``fn >= 0`` (no tension) and ``|ft| <= mu fn``
    (Coulomb friction), same shape as ``fn``, strings of :data:`BOUNDS_CODES`.

    ``"fn<0"``: ``fn < -eps``; ``"|ft|>mu*fn"``: ``fn >= -eps`` but ``|ft| > mu fn + eps``;
    ``"nan"``: a force is not finite (no data); ``"ok"`` otherwise. ``eps = rtol max |f|`` over
    the finite forces given (round-off of a zero force is not a violation).

    Args:
      fn, ft: normal and tangential forces (N), any shape (equal).
      mu: friction coefficient of the bound (``solver.mu``).
      rtol: tolerance relative to the largest force.
    """
    fn = np.asarray(fn, float)
    ft = np.asarray(ft, float)
    fin = np.isfinite(fn) & np.isfinite(ft)
    scale = float(np.max(np.hypot(fn, ft)[fin])) if fin.any() else 0.0
    eps = rtol * scale
    with np.errstate(invalid="ignore"):
        tensile = fin & (fn < -eps)
        slip = fin & ~tensile & (np.abs(ft) > mu * fn + eps)
    out = np.full(fn.shape, "ok", dtype=object)
    out[tensile] = "fn<0"
    out[slip] = "|ft|>mu*fn"
    out[~fin] = "nan"
    return out


def contact_table(result: FitResult, contacts: Contacts, mu: float | None = None):
    """One row per physical contact (pandas DataFrame).

    Columns ``id1, k1, id2, k2, fn, ft, f, alpha, stderr_fn, stderr_ft`` as seen from
    ``id1`` (the lower index for shared contacts), and with ``mu`` given, ``bounds`` (a code
    of :func:`bounds_codes`) and ``physical`` (``bounds == "ok"``). In ``newton3`` mode a
    shared contact appears once; in independent mode each side's fit is its own row (``id2``
    = partner).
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
    df = pd.DataFrame(rows)
    if mu is not None and len(df):
        df["bounds"] = bounds_codes(df["fn"].to_numpy(float), df["ft"].to_numpy(float), mu)
        df["physical"] = df["bounds"] == "ok"
    return df
