"""Several frames' force fits in one batched solve: :func:`fit_frames`.

A small frame (a few hundred disks) leaves most of a GPU idle: its chunks are few and short.
:func:`fit_frames` fits the disks of several frames in one scheduled solve
(:class:`~photojax.inverse.chunks.ChunkScheduler`), so the Levenberg-Marquardt chunks mix the
disks of different frames, and returns for each frame the
:class:`~photojax.inverse.result.FitResult` that :func:`~photojax.inverse.solve.fit_forces`
returns for that frame alone.

What is per frame and stays so: each frame is validated and planned on its own
(:func:`~photojax.inverse.plan.plan_frame`) and its pixels built from its own image
(:func:`~photojax.inverse.pixels.build_pixels`: the background noise, the saturation level and
the brightness floor are frame-level statistics), and each frame's result is finalised with
its own plan and pixels (:func:`~photojax.inverse.result.finalize`). The solve works on the
frames' disks stacked in one list: per-disk arrays are concatenated, contact slots padded to
the largest K of the frames (padded slots are masked and change nothing), pixel lists padded
to the longest (padded pixels are neither fitted nor counted) and partner indices offset, so
the shared contacts that the neighbour rescue rounds pair (:mod:`photojax.inverse.neighbours`)
never join disks of two frames. Every disk's fit is its own problem in the vmapped solver; the
chunk composition, chunk size and contact class of a disk change, which moves the answer by
round-off and by the solver's tolerance only (``tests/test_batch.py`` measures it).

What cannot be batched is refused with :class:`NotBatchable` (a ``ValueError``):

* Newton's third law (``settings.newton3``): one joint solve per frame couples all of its
  disks, and a joint solve over several frames would share its damping and its acceptance of
  steps; fit the frames independently here and refit each with ``newton3`` on its own, as
  :func:`photojax.pipeline.refit.solve_contacts` does;
* frames whose frame-level model choices differ (the rim band may differ: it selects each
  frame's pixels, built per frame): the blur model (exact on crops or local,
  chosen from the median radius), the crop side, the checkerboard lattice, the computation
  dtype (``dtype = "auto"`` follows each image), or the clip level of saturated pixels
  (``saturation = "auto"`` is each image's top value where it is reached).

One optics and one :class:`~photojax.inverse.settings.SolveSettings` serve every frame (pass
frames of different optics to separate calls). Frames with a start (``init``) and frames
without are fitted in two solves (whether the guess stage also tries the given start is one
flag per solve).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from photojax.inverse.chunks import ChunkScheduler, force_basis
from photojax.inverse.pixels import FramePixels, build_pixels
from photojax.inverse.plan import N_NEAR, plan_frame, validate_inputs
from photojax.inverse.result import FitResult, finalize
from photojax.inverse.retry import retry_rounds
from photojax.inverse.settings import SolveSettings
from photojax.inverse.solve import independent_fit, start_vector, warm_mask
from photojax.scene import NONE, Contacts, Disks, Forces, Optics, balance_matrix

__all__ = ["FrameProblem", "NotBatchable", "fit_frames"]

#: plan fields every frame of one batched solve must share (frame-level model choices)
SHARED_PLAN = ("dtype", "tol", "blur", "dark", "exact_blur", "margin", "side", "rho_max", "grouped", "s1",
               "lattice")


class NotBatchable(ValueError):
    """Frames that cannot share one batched solve (the message names the difference and the fix)."""


class FrameProblem(NamedTuple):
    """One frame's fit, the arguments of :func:`~photojax.inverse.solve.fit_forces` for it.

    Attributes:
      image: (H, W) photoelastic intensity.
      disks, contacts: geometry (px) and contacts padded to the frame's K.
      init, warm: optional start Forces (N, K) and (N,) bool warm disks.
      noise: optional image noise sigma or :class:`~photojax.inverse.noise.NoiseModel`; I0,
        background: optional (N,) starting values.
      rim_px: optional rim band of this frame (px; default ``settings.rim_px``): it selects
        the frame's pixels only, so frames of different rim bands share a solve (the frame
        pipeline grows it by each frame's contact-gap correction).
    """

    image: object
    disks: Disks
    contacts: Contacts
    init: Forces | None = None
    warm: object = None
    noise: object = None
    I0: object = None
    background: object = None
    rim_px: float | None = None


class _Frame(NamedTuple):
    """A frame prepared for the batched solve: its own plan, pixels, start and warm mask."""

    plan: object
    pix: FramePixels
    x0: np.ndarray
    warm: np.ndarray | None
    use_init: bool
    problem: FrameProblem  # for the retry rounds (photojax.inverse.retry)


def fit_frames(problems, optics: Optics, settings: SolveSettings | None = None) -> list[FitResult]:
    """Fit the contact forces of several frames in one batched solve (module docstring).

    Args:
      problems: sequence of :class:`FrameProblem` (or tuples in its field order).
      optics: the :class:`~photojax.scene.Optics` of every frame.
      settings: :class:`SolveSettings` (default: its defaults); ``newton3`` must be False.

    Returns:
      One :class:`FitResult` per problem, in order, each with the fields
      :func:`~photojax.inverse.solve.fit_forces` gives that frame alone (N and K of the frame).

    Raises:
      ValueError: a frame's bad input (as :func:`fit_forces` raises it, prefixed with the
        frame's index); :class:`NotBatchable` for frames that cannot share one solve.
    """
    s = SolveSettings() if settings is None else settings
    if not isinstance(s, SolveSettings):
        raise TypeError(f"settings must be a SolveSettings, got {type(s).__name__}")
    if s.newton3:
        raise NotBatchable("fit_frames fits frames independently (settings.newton3 = True couples each frame's "
                           "disks in one joint solve): fit with newton3=False and refit each frame with "
                           "fit_forces(newton3=True), or solve the frames one by one")
    frames = [_prepare(FrameProblem(*p), optics, s, k) for k, p in enumerate(problems)]
    out: list = [None] * len(frames)
    for use_init in (False, True):
        sel = [k for k, f in enumerate(frames) if f.use_init == use_init and f.plan.n]
        for k, res in zip(sel, _solve([frames[k] for k in sel], optics, s)):
            out[k] = res
    for k, f in enumerate(frames):
        if out[k] is None:  # a frame without disks: nothing to batch
            out[k] = _solve([f], optics, s)[0]
    return out


def _prepare(p: FrameProblem, optics: Optics, s: SolveSettings, k: int) -> _Frame:
    """One frame validated, planned and its pixels built, exactly as ``fit_forces`` does."""
    s = s if p.rim_px is None else s.replace(rim_px=float(p.rim_px))
    try:
        img = validate_inputs(p.image, p.disks, p.contacts, optics, s, p.init)
        warm = warm_mask(p.warm, p.init, np.asarray(p.disks.radii).shape[0])
    except ValueError as e:
        raise ValueError(f"frame {k}: {e}") from None
    plan = plan_frame(img, p.disks, p.contacts, optics, s, p.I0, p.background)
    pix = build_pixels(plan, img.astype(np.float64), p.noise, N_NEAR)
    return _Frame(plan, pix, start_vector(plan, p.init), warm, p.init is not None, p._replace(image=img))


def _check_shared(frames: list[_Frame]) -> None:
    """:class:`NotBatchable` unless the frames share every frame-level model choice."""
    first = frames[0]
    for k, f in enumerate(frames[1:], 1):
        for name in SHARED_PLAN:
            a, b = getattr(first.plan, name), getattr(f.plan, name)
            if a != b:
                raise NotBatchable(f"frames 0 and {k} differ in the fit's {name} ({a!r} / {b!r}; it follows from "
                                   "their disks, images and the solver settings): solve them in separate batches or "
                                   "one by one, or fix it in the settings (solver.blur_model, solver.dtype, "
                                   "solver.subsample)")
    censor = {(f.pix.censor, f.pix.sat if f.pix.censor else None) for f in frames}
    if len(censor) > 1:
        raise NotBatchable(f"the frames' saturated pixels differ (clip levels {sorted(str(c[1]) for c in censor)}): "
                           "set solver.saturation to one level or 'none', or solve the frames one by one")


def _stack(frames: list[_Frame], optics: Optics, s: SolveSettings):
    """The frames' disks as one list: the plan (partners offset, slots padded to the largest
    K), the pixels (padded to the longest list), the starts and the warm mask."""
    Km = max(f.plan.K for f in frames)
    off = np.cumsum([0] + [f.plan.n for f in frames])
    padK = lambda a, fill, K: np.pad(a, [(0, 0), (0, Km - K)] + [(0, 0)] * (a.ndim - 2), constant_values=fill)
    cat = lambda get: np.concatenate([get(f) for f in frames])
    beta = cat(lambda f: padK(f.plan.beta, 0.0, f.plan.K))
    kmask = cat(lambda f: padK(f.plan.kmask, False, f.plan.K))
    partner = np.concatenate([padK(np.where(f.plan.partner >= 0, f.plan.partner + o, f.plan.partner), NONE, f.plan.K)
                              for f, o in zip(frames, off)])
    disks = Disks(cat(lambda f: f.plan.C), cat(lambda f: f.plan.R))
    plan = plan_frame(np.zeros((3, 3), frames[0].plan.dtype), disks, Contacts(beta, kmask, partner), optics, s,
                      cat(lambda f: f.plan.I0_opt), cat(lambda f: f.plan.bg_opt))
    # the frame-level choices are the frames' own (equal, :func:`_check_shared`), not the stack's
    plan = plan._replace(shape=frames[0].plan.shape, **{k: getattr(frames[0].plan, k) for k in SHARED_PLAN})
    x0 = cat(lambda f: np.concatenate([padK(f.x0[:, :f.plan.K], 0.0, f.plan.K),
                                       padK(f.x0[:, f.plan.K:], 0.0, f.plan.K)], 1))
    warm = None if all(f.warm is None for f in frames) else cat(
        lambda f: np.zeros(f.plan.n, bool) if f.warm is None else f.warm)
    return plan, _stack_pixels(frames, Km), x0, warm


def _stack_pixels(frames: list[_Frame], Km: int) -> FramePixels:
    """The frames' :class:`FramePixels` stacked: lists padded to the longest (the last pixel
    repeated, neither fitted nor used for statistics), near fields padded to Km slots."""
    P = max(f.pix.P for f in frames)
    Pl = max(f.pix.Pl for f in frames)

    def lists(name):
        def pad(a):
            return np.pad(a, [(0, 0), (0, P - a.shape[1])], mode="constant" if a.dtype == bool else "edge")
        return np.concatenate([pad(getattr(f.pix, name)) for f in frames])

    near = lambda name: np.concatenate([np.pad(getattr(f.pix, name), [(0, 0), (0, Km - f.plan.K), (0, 0)])
                                        for f in frames])
    per_disk = lambda name: np.concatenate([getattr(f.pix, name) for f in frames])
    p0 = frames[0].pix
    return FramePixels(*(lists(k) for k in ("px", "py", "yv", "g2c", "w_fit", "gmask", "inside")),
                       near("near_idx"), near("near_ok"), *(per_disk(k) for k in ("sig", "lo", "hi", "I0est")),
                       P, Pl, p0.sat, p0.censor)


def _solve(frames: list[_Frame], optics: Optics, s: SolveSettings) -> list[FitResult]:
    """One scheduled solve of the frames' disks, split back into one result per frame."""
    if not frames:
        return []
    _check_shared(frames)
    plan, pix, x0, warm = _stack(frames, optics, s)
    basis = (*force_basis(plan.beta, plan.kmask, s.balance), balance_matrix(plan.beta, plan.kmask))
    sched = ChunkScheduler(plan, warm)
    try:
        sched.compile_rest(pix.P, pix.Pl, pix.censor)
        best = sched.fit(pix, basis, x0, frames[0].use_init)
    finally:
        sched.close()
    out, o = [], 0
    for f in frames:
        n, K = f.plan.n, f.plan.K
        rows, cols = slice(o, o + n), np.concatenate([np.arange(K), plan.K + np.arange(K)])
        o += n
        fb = best.take(rows, cols)  # the frame's own retry rounds, as fit_forces runs them
        q = f.problem
        retry_rounds(q.image, q.disks, q.contacts, optics, f.plan, f.pix, fb, q.noise)
        fit = independent_fit(fb, f.plan.F1, K)
        A = balance_matrix(f.plan.beta, f.plan.kmask)
        out.append(finalize(f.plan, f.pix, fit, A)._replace(start=fb.start))
    return out
