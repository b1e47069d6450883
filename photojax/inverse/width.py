"""Refit of a frame with finite-width contacts: each contact's load spread over a rim arc.

The phase of a disk stays linear in its forces for a given arc half-length ``a``
(:func:`photojax.inverse.model.phase_basis_arc`), so the refit is the Levenberg-Marquardt fit
of :mod:`photojax.inverse.model` with the arc basis in place of the point-load one, started
from the point-load answer. One half-width parameter ``h`` serves the whole frame: either
``a = h R`` at every contact (law ``"uniform"``) or ``a = h R sqrt(f / F1)`` with the
point-load fit's force ``f`` (law ``"hertz"``: the 2-D Hertz strip grows as ``sqrt(F)``, see
:func:`photojax.forward.stress.hertz_half_width`). ``h`` is fitted by a bounded scalar search
(``scipy.optimize.minimize_scalar``) of the summed cost of the frame's most loaded disks,
then every disk is refitted at that ``h``; the same refit at ``h = 0`` gives the point-load
cost on the same pixels for the model selection (:mod:`photojax.inverse.selection`).

The refit models blur with the local plane-wave model on pixel lists (the point-load fit's
``blur_model = "exact"`` crops are not used here) and runs in independent mode.
"""
from __future__ import annotations

import contextlib
import contextvars
import hashlib
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from photojax import runtime
from photojax.forward.stress import arc_nodes
from photojax.inverse import lsq
from photojax.inverse.chunks import adaptive_exclusion, force_basis
from photojax.inverse.model import ModelSpec, phase_basis_arc, residual_fn
from photojax.inverse.pixels import build_pixels, bucket
from photojax.inverse.plan import N_NEAR, plan_frame, validate_inputs
from photojax.inverse.result import FitResult, FrameFit, finalize
from photojax.scene import balance_matrix
from photojax.status import Status

__all__ = ["BasisCache", "WidthFit", "WidthProblem", "basis_cache", "chunk_bases", "fit_width", "frame_fit",
           "half_widths", "solve_at", "solve_chunk", "solve_variants", "width_problem"]

#: most disks per compiled chunk of the refit
CHUNK = 32
#: disks of the half-width search (the most loaded ones, in fringe-force units)
SEARCH_DISKS = 16
#: LM steps per disk and trial half-width during the search (from the point-load answer)
SEARCH_STEPS = 4
#: quadrature nodes per contact arc
NODES = 8
#: LM steps of a refit round (:func:`solve_at`); the disks still iterating after it continue
ROUND = 8
#: chunk size of the disks that continue after a round
STRAGGLER_CHUNK = 8


class WidthProblem(NamedTuple):
    """Host data of a frame's width refit (N disks, K slots, M parameters, Pl fitted pixels).

    Attributes:
      plan, pix: the frame's :class:`~photojax.inverse.plan.FramePlan` and pixels.
      B, free, A: (N, 2K, M) force basis, (N, M) real columns, (N, 3, 2K) balance matrix.
      pts, y, w, inside: (N, Pl, 2) fitted pixel coordinates (px), (N, Pl) values, valid
        slots and inside-disk flags.
      p0: (N, M + 2) the point-load answer ``[theta, I0, bg]`` (fringe units), optionally
        followed by illumination-plane parameters (:func:`~photojax.inverse.illumination.carry_planes`).
      fk: (N, K) the point-load force magnitudes in fringe units.
      spec: the :class:`~photojax.inverse.model.ModelSpec`.
    """

    plan: object
    pix: object
    B: np.ndarray
    free: np.ndarray
    A: np.ndarray
    pts: np.ndarray
    y: np.ndarray
    w: np.ndarray
    inside: np.ndarray
    p0: np.ndarray
    fk: np.ndarray
    spec: ModelSpec


def width_problem(image, scene, settings, point: FitResult, noise=None) -> WidthProblem:
    """The refit's data: ``scene = (disks, contacts, optics)``, ``point`` the frame's
    point-load :class:`FitResult` (its start). The fitted pixels are the point-load fit's:
    outside the exclusion patch and the aliased-fringe zone around each contact (shrinking the
    patch to 0.3 of its size changed no fitted pixel at 1.5-4 fringe forces, R = 35-45 px:
    the aliasing bound is the larger there)."""
    disks, contacts, optics = scene
    s = settings.replace(blur_model="local", newton3=False)
    img = validate_inputs(image, disks, contacts, optics, s, None)
    plan = plan_frame(img, disks, contacts, optics, s, np.nan_to_num(point.I0), np.nan_to_num(point.background))
    pix = build_pixels(plan, img.astype(np.float64), noise, N_NEAR)
    B, free = force_basis(plan.beta, plan.kmask, s.balance)
    A = balance_matrix(plan.beta, plan.kmask)
    x0 = np.nan_to_num(np.concatenate([point.fn, point.ft], -1)) / plan.F1[:, None]
    th0 = np.einsum("nkm,nk->nm", B, x0)
    p0 = np.concatenate([th0, np.nan_to_num(point.I0)[:, None], np.nan_to_num(point.background)[:, None]], -1)
    # the point-load fit's adaptive exclusion (aliased fringes), from its answer
    wfit = adaptive_exclusion(plan, np.arange(plan.n), (plan.beta, plan.kmask, B), th0, pix.w_fit, (pix.px, pix.py))
    Pl = bucket(max(int(wfit.sum(1).max()) if plan.n else 1, 1))
    order = np.argsort(~wfit, axis=1, kind="stable")[:, :Pl]
    if order.shape[1] < Pl:  # fewer template pixels than the bucket: repeat the last slot
        order = np.concatenate([order, np.repeat(order[:, -1:], Pl - order.shape[1], 1)], 1)
    tk = lambda a: np.take_along_axis(a, order, 1)
    w = tk(wfit) & (np.arange(Pl)[None, :] < wfit.sum(1)[:, None])
    pts = np.stack([tk(pix.px), tk(pix.py)], -1)
    fk = np.hypot(x0[:, :plan.K], x0[:, plan.K:])
    spec = ModelSpec(plan.dark, plan.blur, 0, bool(pix.censor), bool(s.bounds), float(s.mu), s.balance == "penalty")
    return WidthProblem(plan, pix, B, free, A, pts, tk(pix.yv), w, tk(pix.inside), p0, fk, spec)


def half_widths(prob: WidthProblem, h: float, law: str) -> np.ndarray:
    """(N, K) arc half-lengths (px) at the frame's half-width parameter ``h`` (units of R):
    ``h R`` (``"uniform"``) or ``h R sqrt(f / F1)`` (``"hertz"``, f the point-load force)."""
    R = prob.plan.R[:, None]
    scale = np.ones_like(prob.fk) if law == "uniform" else np.sqrt(np.maximum(prob.fk, 0.0))
    return np.where(prob.plan.kmask, float(h) * R * scale, 0.0)


@partial(jax.jit, static_argnames=("nodes", "profile", "blur"))
def _bases(pts, R, beta, kmask, a, B, *, nodes: int, profile: str, blur: bool):
    """Per-disk arc phase bases (C, Pl, 2, M), and with ``blur`` their x / y derivatives (the
    local blur model's), by forward-mode differentiation in the pixel coordinates."""
    q = arc_nodes(nodes, profile)

    def one(p, r, b, m, a_, B_):
        f = lambda pp: phase_basis_arc(pp, r, b, m, a_, q, B_)
        S = f(p)
        if not blur:
            return S, S, S
        ex = jnp.broadcast_to(jnp.array([1.0, 0.0], p.dtype), p.shape)
        return S, jax.jvp(f, (p,), (ex,))[1], jax.jvp(f, (p,), (ex[..., ::-1],))[1]

    return jax.vmap(one)(pts, R, beta, kmask, a, B)


def _chunks(n: int):
    """Chunk size of a refit of n disks (a power of two, 8 to :data:`CHUNK`)."""
    return min(CHUNK, max(8, 1 << (max(n, 1) - 1).bit_length()))


class BasisCache:
    """Phase bases of a frame's refits, per disk, keyed by a digest of everything they depend
    on (pixels, radius, contact angles and mask, arc half-lengths, force basis, nodes, profile,
    blur derivatives, dtype): the width, illumination and halo refits of one frame fit the
    same pixels at the same arcs, and the bases cost more than the LM (Step09: 1.5-1.8 s of a
    32-disk chunk's refit). Holds at most ``budget`` bytes; what does not fit is recomputed."""

    def __init__(self, budget: int):
        self.budget, self.bytes, self.rows = int(budget), 0, {}

    @staticmethod
    def keys(prob: WidthProblem, a, pad, static) -> list:
        p, out = prob.plan, []
        for i in np.asarray(pad):
            h = hashlib.blake2b(repr(static).encode(), digest_size=16)
            for v in (prob.pts[i], p.R[i], p.beta[i], p.kmask[i], np.asarray(a)[i], prob.B[i]):
                h.update(np.ascontiguousarray(v).tobytes())
            out.append(h.digest())
        return out

    def get(self, keys):
        """The chunk's ``(S, Sx, Sy)`` if every disk is held (one stored chunk as it was, or
        its rows gathered), else None."""
        locs = [self.rows.get(k) for k in keys]
        if any(loc is None for loc in locs):
            return None
        first = locs[0][0]
        if all(arr is first for arr, _ in locs) and [r for _, r in locs] == list(range(first[0].shape[0])):
            return first
        return tuple(jnp.stack([arr[j][r] for arr, r in locs]) for j in range(3))

    def put(self, keys, bases) -> None:
        size = sum(x.nbytes for x in {id(x): x for x in bases}.values())
        if self.bytes + size > self.budget:
            return
        self.bytes += size
        for r, k in enumerate(keys):
            self.rows.setdefault(k, (bases, r))


_ACTIVE: contextvars.ContextVar = contextvars.ContextVar("photojax_basis_cache", default=None)


@contextlib.contextmanager
def basis_cache(budget: int | None = None):
    """Within it, :func:`chunk_bases` keeps and reuses bases (:class:`BasisCache`, at most
    ``budget`` bytes, default :data:`photojax.runtime.BASIS_CACHE_BYTES`); nested uses share
    the outer cache. The bases are released when the outermost one ends."""
    if _ACTIVE.get() is not None:
        yield _ACTIVE.get()
        return
    token = _ACTIVE.set(BasisCache(runtime.BASIS_CACHE_BYTES if budget is None else budget))
    try:
        yield _ACTIVE.get()
    finally:
        _ACTIVE.reset(token)


def chunk_bases(prob: WidthProblem, a, pad, settings):
    """``(S, Sx, Sy)`` of the disks ``pad`` (a full chunk) at arc half-lengths ``a`` (N, K) px
    (one node per contact where every ``a`` is 0: the point loads, exactly); from the active
    :func:`basis_cache` where it holds them."""
    p = prob.plan
    static = (NODES if np.any(np.asarray(a)[pad]) else 1, settings.contact_profile, p.blur > 0, str(p.dtype))
    cache = _ACTIVE.get()
    keys = cache.keys(prob, a, pad, static) if cache is not None else None
    if keys is not None and (held := cache.get(keys)) is not None:
        return held
    dev = lambda v: lsq.to_device(np.asarray(v)[pad], p.dtype)
    out = _bases(dev(prob.pts), dev(p.R), dev(p.beta), lsq.to_device(p.kmask[pad]), dev(a), dev(prob.B),
                 nodes=static[0], profile=static[1], blur=static[2])
    if keys is not None:
        cache.put(keys, out)
    return out


def solve_chunk(prob: WidthProblem, bases, pad, steps: int, settings, illum: int = 0, start=None):
    """LM refit of the chunk ``pad`` on its phase ``bases`` ``(S, Sx, Sy)`` from the
    point-load start (with ``illum`` illumination-plane parameters, started at 0:
    :class:`~photojax.inverse.model.ModelSpec`), or from ``start`` (len(pad), M + 2 + illum)
    where given; the :class:`~photojax.inverse.lsq.LSQResult`."""
    p, s = prob.plan, settings
    dev = lambda v: lsq.to_device(np.asarray(v)[pad], p.dtype)
    sw = np.sqrt(np.maximum(prob.w.sum(1), 1.0))
    pm = np.concatenate([prob.free, np.full((p.n, 1), s.fit_I0), np.full((p.n, 1), s.fit_background),
                         np.full((p.n, illum), True)], -1)
    if start is None:  # plane parameters missing from the problem's start begin at 0
        n_par = prob.B.shape[-1] + 2 + illum
        p0 = np.concatenate([prob.p0[:, :n_par], np.zeros((p.n, max(n_par - prob.p0.shape[1], 0)))], -1)[pad]
    else:
        p0 = np.asarray(start)
    args = {"S": bases[0], "y": dev(prob.y), "w": lsq.to_device(prob.w[pad]), "B": dev(prob.B),
            "kmask": lsq.to_device(p.kmask[pad]), "pw": dev(s.bound_weight * sw), "bw": dev(s.balance_weight * sw),
            "A": dev(prob.A), "sat": lsq.to_device(np.full(len(pad), prob.pix.sat if prob.pix.censor else np.inf),
                                                    p.dtype), "inside": lsq.to_device(prob.inside[pad])}
    if p.blur > 0:
        args |= {"Sx": bases[1], "Sy": bases[2]}
    if illum:
        args["xy"] = dev(prob.pts / p.R[:, None, None])
    spec = prob.spec._replace(illum=int(illum), gmax=float(s.illumination_max_gradient))
    return lsq.least_squares(residual_fn(spec), lsq.to_device(p0, p.dtype), args,
                             param_mask=lsq.to_device(pm[pad]), engine=s.engine, max_steps=int(steps), tol=p.tol)


def solve_at(prob: WidthProblem, a, idx, steps: int, settings, illum: int = 0, bases=None):
    """LM refit of the disks ``idx`` with arc half-lengths ``a`` (N, K) px from the point-load
    start (and ``illum`` illumination parameters, :func:`solve_chunk`), in chunks.
    ``bases(pad)``: the phase bases ``(S, Sx, Sy)`` of a chunk (default :func:`chunk_bases` at
    ``a``). Returns a dict of host arrays over ``idx``: ``params`` (n, M + 2 + illum),
    ``cost``, ``status``, ``iterations`` (n,), ``covariance`` (n, M + 2 + illum, M + 2 + illum).

    A batched LM runs as long as its slowest disk, so each chunk runs :data:`ROUND` steps and
    its disks still iterating continue from where they stopped, in chunks of
    :data:`STRAGGLER_CHUNK` on the same bases, :data:`ROUND` steps a round, up to ``steps``
    in all (Step09: mean 2.4 iterations, one disk at 40, had the whole chunk run 40)."""
    return solve_variants(prob, a, idx, steps, settings, (illum,), bases)[0]


def solve_variants(prob: WidthProblem, a, idx, steps: int, settings, illums=(0,), bases=None, problems=None) -> list:
    """:func:`solve_at` once per illumination parameter count of ``illums`` on the same
    pixels and bases (each chunk's bases computed once: they cost more than the LM); a list of
    records, one per entry of ``illums``. ``problems``: optionally one problem per variant in
    place of ``prob``, differing from it in ``free`` only (e.g. a column held at its start)."""
    idx = np.asarray(idx)
    bases = bases or (lambda pad: chunk_bases(prob, a, pad, settings))
    problems = problems or [prob] * len(illums)
    outs = [{k: [] for k in ("params", "cost", "status", "iterations", "covariance")} for _ in illums]
    bs = _chunks(len(idx))
    for c0 in range(0, len(idx), bs):
        sel = idx[c0:c0 + bs]
        pad = np.concatenate([sel, np.full(bs - len(sel), sel[-1])])
        S = bases(pad)
        for out, illum, pv in zip(outs, illums, problems):
            rec = _chunk_rounds(pv, S, pad, len(sel), int(steps), settings, int(illum))
            for k in out:
                out[k].append(rec[k][:len(sel)])
    return [{k: np.concatenate(v) for k, v in out.items()} for out in outs]


def _chunk_rounds(prob, S, pad, n_real: int, steps: int, settings, illum: int) -> dict:
    """:func:`solve_at` on one chunk ``pad`` with bases ``S``: a first round, then the rounds
    of its real disks (the first ``n_real``) that are still iterating."""
    o = solve_chunk(prob, S, pad, min(steps, ROUND), settings, illum)
    rec = {k: np.array(getattr(o, k)) for k in ("params", "cost", "status", "iterations", "covariance")}
    left = steps - ROUND
    while left > 0:
        go = np.nonzero(rec["status"][:n_real] == Status.MAX_STEPS)[0]
        if not len(go):
            break
        for g0 in range(0, len(go), STRAGGLER_CHUNK):
            g = go[g0:g0 + STRAGGLER_CHUNK]
            rows = np.concatenate([g, np.full(STRAGGLER_CHUNK - len(g), g[-1])])
            on = lsq.to_device(rows)
            o = solve_chunk(prob, tuple(x[on] for x in S), pad[rows], min(left, ROUND), settings, illum,
                            rec["params"][rows])
            for k in ("params", "cost", "status", "covariance"):
                rec[k][g] = np.asarray(getattr(o, k))[:len(g)]
            rec["iterations"][g] += np.asarray(o.iterations)[:len(g)]
        left -= ROUND
    return rec


class WidthFit(NamedTuple):
    """A frame refitted with finite-width contacts and at ``h = 0`` on the same pixels.

    Attributes:
      result: the width refit's :class:`FitResult`.
      h: the half-width parameter (units of R, see :func:`half_widths`).
      cost, cost0: (N,) costs with the width term and with point loads (same pixels, same
        LM budget); npix: (N,) fitted pixels.
    """

    result: FitResult
    h: float
    cost: np.ndarray
    cost0: np.ndarray
    npix: np.ndarray


def _search(prob: WidthProblem, settings) -> float:
    """The frame's half-width parameter: bounded scalar minimisation of the summed cost of the
    :data:`SEARCH_DISKS` most loaded disks (those with data and two or more contacts).

    The phase basis is even in ``h``: during the search it is the quadratic in ``t = (h /
    h_max)^2`` through the exact bases at ``t = 0, 1/4, 1`` (three basis evaluations instead
    of one per trial); the final refit uses the exact basis at the chosen ``h``."""
    from scipy.optimize import minimize_scalar

    ok = (prob.w.sum(1) > 0) & (prob.plan.kmask.sum(1) >= 2)
    load = np.where(ok, prob.fk.sum(1), -np.inf)
    idx = np.sort(np.argsort(-load, kind="stable")[:min(SEARCH_DISKS, int(ok.sum()))])
    if len(idx) == 0:
        return 0.0
    law, hmax = settings.contact_width_law, float(settings.contact_width_max)
    pad = np.concatenate([idx, np.full(_chunks(len(idx)) - len(idx), idx[-1])])[:_chunks(len(idx))]
    idx = idx[:len(pad)]
    S0, S1, S2 = (chunk_bases(prob, half_widths(prob, hmax * np.sqrt(t), law), pad, settings) for t in (0.0, 0.25, 1.0))

    def cost(h):
        t = float(h / hmax) ** 2  # Lagrange weights through t = 0, 1/4, 1 (Python floats: weak types)
        l0, l1, l2 = (t - 0.25) * (t - 1.0) / 0.25, t * (t - 1.0) / (-0.1875), t * (t - 0.25) / 0.75
        bases = tuple(l0 * a + l1 * b + l2 * c for a, b, c in zip(S0, S1, S2))
        return float(np.asarray(solve_chunk(prob, bases, pad, SEARCH_STEPS, settings).cost)[:len(idx)].sum())

    r = minimize_scalar(cost, bounds=(0.0, hmax), method="bounded", options={"xatol": 0.02 * hmax, "maxiter": 12})
    return float(r.x) if r.fun <= cost(0.0) else 0.0


def frame_fit(prob: WidthProblem, rec) -> FrameFit:
    """The refit's :class:`FrameFit` (forces in N) from :func:`solve_at`'s record of all disks."""
    p = prob.plan
    M = prob.B.shape[-1]
    x = np.einsum("nkm,nm->nk", prob.B, rec["params"][:, :M].astype(float)) * p.F1[:, None]
    cov = np.einsum("nkm,nml,njl->nkj", prob.B, rec["covariance"][:, :M, :M].astype(float), prob.B)
    return FrameFit(x[:, :p.K], x[:, p.K:], rec["params"][:, M].astype(float), rec["params"][:, M + 1].astype(float),
                    rec["cost"].astype(float), rec["status"], rec["iterations"], cov * (p.F1 ** 2)[:, None, None],
                    np.zeros((0, 4), np.int64), "independent", prob.w.sum(1).astype(float))


def fit_width(prob: WidthProblem, settings) -> WidthFit:
    """Fit the frame's half-width (or take ``settings.contact_half_width``), refit every disk
    there and at ``h = 0`` (``settings.max_steps`` LM steps each from the point-load answer;
    measured: with 8 steps at ``h = 0`` the extra steps of the width refit alone gave
    ``delta_BIC`` down to -3900 on a point-load frame)."""
    h = _search(prob, settings) if settings.contact_half_width == "fit" else float(settings.contact_half_width)
    idx = np.arange(prob.plan.n)
    rec = solve_at(prob, half_widths(prob, h, settings.contact_width_law), idx, settings.max_steps, settings)
    # the same LM budget: extra steps alone must not count as evidence for the width
    rec0 = solve_at(prob, np.zeros_like(prob.fk), idx, settings.max_steps, settings)
    fit = frame_fit(prob, rec)
    res = finalize(prob.plan, prob.pix, fit, prob.A)
    return WidthFit(res, h, rec["cost"].astype(float), rec0["cost"].astype(float), fit.npix)
