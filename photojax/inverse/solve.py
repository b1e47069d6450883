"""Force inversion: fit the contact forces of every disk of a frame at once.

The method (each step its own module):

1. validate the inputs and derive the frame's constants (:mod:`~photojax.inverse.plan`);
2. build every disk's pixel list, masks, noise and brightness estimates
   (:mod:`~photojax.inverse.pixels`);
3. per chunk of disks, the initial guess and multi-start selection
   (:mod:`~photojax.inverse.guess`) and a batched Levenberg-Marquardt fit of the per-pixel
   residuals of the image model (:mod:`~photojax.inverse.model`,
   :func:`photojax.inverse.lsq.least_squares`), scheduled by
   :mod:`~photojax.inverse.chunks`; rescue and neighbour rounds for disks whose residual stays
   high, then retry rounds on a wider exclusion patch (:mod:`~photojax.inverse.retry`);
4. optionally Newton's third law: one force per shared contact, the frame fitted jointly
   (:mod:`~photojax.inverse.newton3_sparse`, or the dense :mod:`~photojax.inverse.newton3`);
5. per-disk status and uncertainty (:mod:`~photojax.inverse.result`).

Forces are parametrised in the null space of each disk's 3 x 2K balance matrix
(:func:`photojax.scene.nullspace_basis`), so net force and torque vanish exactly, in units of
the disk's fringe force :func:`photojax.forward.stress.fringe_force`. Pixels used: the disk's
in-image pixels, minus a rim band, minus an exclusion patch around every contact (the
point-load model is invalid there), optionally subsampled; saturated pixels are modelled as
clipped. Every disk is an independent problem: its answer does not depend on the batch.
"""
from __future__ import annotations

import numpy as np

from photojax.inverse.chunks import ChunkScheduler, force_basis
from photojax.inverse.newton3 import fit_newton3
from photojax.inverse.newton3_sparse import fit_newton3_sparse
from photojax.inverse.pixels import build_pixels
from photojax.inverse.plan import N_NEAR, plan_frame, validate_inputs
from photojax.inverse.retry import retry_rounds
from photojax.inverse.result import FitResult, FrameFit, StartKind, condition_on_zero, contact_table, finalize
from photojax.inverse.settings import SolveSettings
from photojax.scene import Contacts, Disks, Forces, Optics, balance_matrix

__all__ = ["FitResult", "StartKind", "condition_on_zero", "contact_table", "fit_forces", "independent_fit",
           "start_vector", "warm_mask"]


def fit_forces(image, disks: Disks, contacts: Contacts, optics: Optics, settings: SolveSettings | None = None, *,
               init: Forces | None = None, warm=None, noise=None, I0=None,
               background=None) -> FitResult:
    """Fit the contact forces of every disk in ``image``.

    Minimises, per disk, ``1/2 sum_p (I0 s2(phi_p(theta)) + bg - y_p)^2`` over the fitted
    pixels ``p`` (plus bound / balance penalty residuals when asked), with the forces
    ``x = F1 B theta`` balanced by construction; the covariance of ``x`` is
    ``s^2 (J^T J)^-1`` at the solution.

    Args:
      image: (H, W) photoelastic intensity (float or integer; with ``settings.dtype = "auto"``
        the fit runs in the image's float dtype, else in JAX's default float).
      disks, contacts: geometry (px) and contacts padded to K (``partner``: disk index,
        ``WALL`` or ``NONE``).
      optics: ``f_sigma``, ``m_per_px``, polariscope and ``blur_sigma_px`` are used;
        ``I0`` / ``background`` are the starting (or fixed) values.
      settings: :class:`SolveSettings` (default: its defaults).
      init: optional starting Forces (N, K); projected onto the balanced subspace and used
        as the first start (the multi-start grid is still searched, except on ``warm`` disks).
      warm: optional (N,) bool, the disks whose fit starts from ``init`` alone (warm start,
        e.g. the previous frame's forces: :func:`photojax.series.warm_start`): no guess stage,
        Levenberg-Marquardt from the start; a warm disk whose fit does not converge or whose
        residual exceeds what noise and model error explain is refitted cold (full guess stage,
        ``init`` ignored; ``settings.warm_refit``) and the lower cost kept. ``FitResult.start`` says which happened.
        Requires ``init``.
      noise: image noise sigma, or the image file's :class:`~photojax.inverse.noise.NoiseModel`
        (its quantisation step, JPEG) from which each disk's sigma is estimated (default: a
        float image's, :func:`~photojax.inverse.noise.disk_noise`).
      I0, background: optional per-disk (N,) starting (or fixed) brightness and background
        (default: the optics' values).

    Returns:
      :class:`FitResult`: forces (N), standard errors, per-disk status, residuals.

    Raises:
      ValueError: before any work, naming the input: non-finite pixels, centres or radii;
        radii <= 0 or above the image's larger side; contacts without a slot (shape (N, 0):
        pad to K >= 1, a disk without contacts has ``mask`` False everywhere); a blur of half
        the median radius or more; inconsistent shapes.
    """
    s = SolveSettings() if settings is None else settings
    if not isinstance(s, SolveSettings):
        raise TypeError(f"settings must be a SolveSettings, got {type(s).__name__}")
    img = validate_inputs(image, disks, contacts, optics, s, init)
    warm = warm_mask(warm, init, np.asarray(disks.radii).shape[0])
    # the sparse joint fit starts from the plain independent fit (its chunks, pixels, blur model)
    sparse_n3 = s.newton3 and s.newton3_solver == "sparse"
    plan = plan_frame(img, disks, contacts, optics, s.replace(newton3=False) if sparse_n3 else s, I0, background)
    frame_basis = (*force_basis(plan.beta, plan.kmask, s.balance), balance_matrix(plan.beta, plan.kmask))
    sched = ChunkScheduler(plan, warm)
    try:
        sched.compile_early()
        pix = build_pixels(plan, img.astype(np.float64), noise, N_NEAR, on_sizes=sched.compile_rest)
        best = sched.fit(pix, frame_basis, start_vector(plan, init), init is not None)
    finally:
        sched.close()
    retry_rounds(img, disks, contacts, optics, plan, pix, best, noise)
    fit = independent_fit(best, plan.F1, plan.K)
    if sparse_n3:
        fit = fit_newton3_sparse(plan, pix, sched.spec, fit)
    elif s.newton3:
        fit = fit_newton3(plan, pix, best, sched.spec, fit)
    return finalize(plan, pix, fit, frame_basis[2])._replace(start=best.start)


def independent_fit(best, F1, K: int) -> FrameFit:
    """The independent :class:`FrameFit` of the scheduled solve's ``best`` (fringe units) in N:
    ``x = F1 x_fringe``, ``covx = F1^2 covx_fringe`` (one frame of a stacked solve:
    :meth:`~photojax.inverse.chunks.Best.take`)."""
    x = best.x * F1[:, None]
    covx = best.covx * (F1 ** 2)[:, None, None]
    return FrameFit(x[:, :K], x[:, K:], best.I0, best.bg, best.cost, best.status, best.it, covx,
                    np.zeros((0, 4), np.int64), "independent", best.npix)


def warm_mask(warm, init, n):
    """The warm-start mask (N,) bool, or None (``ValueError`` naming the bad input)."""
    if warm is None:
        return None
    w = np.asarray(warm)
    if w.shape != (n,) or w.dtype != bool:
        raise ValueError(f"warm must be an ({n},) bool array (one flag per disk), got {w.dtype} {w.shape}")
    if init is None and w.any():
        raise ValueError("warm disks start from init: pass init=Forces (N, K) with warm")
    return w


def start_vector(plan, init):
    """The start ``x`` (N, 2K) in fringe units (zeros without ``init``), projected per chunk."""
    x_init = np.zeros((plan.n, 2 * plan.K))
    if init is not None:
        fi = np.asarray(init.f, float)
        ai = np.asarray(init.alpha, float)
        x0 = np.concatenate([fi * np.cos(ai), fi * np.sin(ai)], -1) / plan.F1[:, None]
        x_init = np.where(np.concatenate([plan.kmask, plan.kmask], -1), x0, 0.0)
    return x_init
