"""Chunk scheduling of the independent fits: guess stage and Levenberg-Marquardt per chunk.

Disks are fitted in chunks of ``batch_size``. In independent mode they are sorted by contact
count and each chunk carries only the contact slots its disks need (active ones first, an
even count; a padded slot costs basis columns and null-space dimensions); contact classes
merge while that costs at most 10 % more chunk work, since each class is one more set of
compiled kernels (:func:`contact_classes`). The LM runs in rounds of 8 steps; problems still
iterating are regrouped into full batches of the same shape, so a batch no longer waits for
its slowest disk.

The compiled kernels of every chunk shape are traced and compiled ahead in a worker thread
(:func:`photojax.runtime.compile_pool`) as soon as the frame's shapes are known: the guess
stage's before the pixel lists are built, from the few largest disks
(:func:`photojax.inverse.pixels.early_bucket`). A chunk whose LM is still compiling waits
while the next chunks' guess stages run. Results do not depend on any of this.

Warm starts (``warm`` disks, whose start is given): the warm disks are fitted from their
start alone (the guess stage only builds the phase basis:
:class:`~photojax.inverse.guess.GuessSpec` ``warm``), then the cold disks as usual; a warm
disk whose LM does not converge, or whose residual fails the misfit test
(:func:`~photojax.inverse.result.misfit`), is refitted cold (full guess stage, without the
start) and the lower cost kept. Each of these passes, and every rescue and neighbour round,
runs in chunks sized to its disks (full chunks, the remainder in sizes 8, 32, 128:
:func:`chunk_buckets`), so a few new disks do not pay for a full chunk, and few shapes are
ever compiled. The kernels of a warm frame's first passes compile ahead like a cold frame's
(the warm pass's, then the cold pass's: the cold disks' guess stage compiles while the warm
pass runs); those of later rounds compile on first use, once per process and shape. A
vmapped LM runs until its slowest problem stops, and a fit started at the previous frame's
optimum mostly stops after 3 steps: the warm pass's first round is :data:`WARM_ROUND`
steps, and the problems still iterating regroup into batches sized to them, not full
chunks. The LM's step budget is traced, so rounds of any length share one compiled solver.

Neighbour rescue (``neighbour_rescue`` rounds): after the rescue rounds, each disk that still
did not converge or fails the misfit test is refitted warm from its converged neighbours'
forces on the contacts they share (:mod:`photojax.inverse.neighbours`), the lower cost kept.
"""
from __future__ import annotations

import warnings
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from photojax import runtime
from photojax.inverse import lsq
from photojax.inverse.guess import GuessData, GuessSpec, starts
from photojax.inverse.model import ModelSpec, residual_fn
from photojax.inverse.neighbours import neighbour_start
from photojax.inverse.newton3 import pair_contacts
from photojax.inverse.pixels import early_bucket
from photojax.inverse.plan import N_NEAR
from photojax.inverse.result import StartKind, free_forces, misfit
from photojax.scene import balance_matrix, nullspace_basis
from photojax.status import Status

__all__ = ["Best", "ChunkScheduler", "adaptive_exclusion", "contact_classes", "force_basis", "unresolved_disks"]

_REC = ("params", "cost", "status", "iterations", "covariance")
#: the kernels compiled ahead in this process (their futures), by name, static arguments and
#: shapes
_AHEAD: dict = {}


def _shapes(tree) -> list:
    """``(shape, dtype)`` of every leaf of a pytree of arrays or ShapeDtypeStructs."""
    return [(tuple(a.shape), jnp.dtype(a.dtype)) for a in jax.tree.leaves(tree)]


def contact_classes(kmask, bs: int, mdim, tolerance: float = 0.1):
    """Contact slots per disk's chunk class, (N,) even ints in [2, K].

    Each class is one more set of compiled kernels (~4 s to compile on a 2-core CPU), so a
    class smaller than one chunk joins the next larger one, and further classes merge
    (smallest first) while the frame's chunk work, ``sum over chunks of (8 + M)`` (a 128-disk
    chunk takes ~0.43 s + 0.05 s per parameter M on a 2-core CPU), stays within
    ``1 + tolerance`` of the unmerged layout's. ``mdim(Kc)``: parameters M of a class."""
    K = kmask.shape[1]
    kcls = np.minimum(K, np.maximum(2, 2 * ((kmask.sum(1) + 1) // 2)))
    for kc in np.unique(kcls)[:-1]:
        if (kcls == kc).sum() < bs:
            kcls[kcls == kc] = np.min(kcls[kcls > kc])
    work = lambda kc: sum(-(-int((kc == c).sum()) // bs) * (8 + mdim(int(c))) for c in np.unique(kc))
    base = work(kcls)
    while len(np.unique(kcls)) > 1:
        c0, c1 = np.unique(kcls)[:2]
        trial = np.where(kcls == c0, c1, kcls)
        if work(trial) > (1.0 + tolerance) * base:
            break
        kcls = trial
    return kcls


def force_basis(beta, kmask, balance: str):
    """Per-disk basis of the force parameters, ``(B (N, 2K, M), free (N, M))``: the balanced
    null space (:func:`photojax.scene.nullspace_basis`) or, with balance by penalty, every
    active component."""
    if balance == "exact":
        return nullspace_basis(beta, kmask)
    free = np.concatenate([kmask, kmask], -1)
    return np.broadcast_to(np.eye(2 * beta.shape[1]), free.shape + free.shape[-1:]) * free[:, None, :], free


@partial(jax.jit, static_argnames=("ns",))
def lm_inputs(args, p0, pm, gi, *, ns):
    """The LM's inputs for one chunk, on the device: the pixel lists (``S``, ``Sx``, ``Sy``,
    ``y``, ``inside``; (C, P, ...)) gathered to ``gi`` (C, Pl) (None: all pixels), and every
    problem repeated once per start (C -> C ns rows). ``p0`` (C, ns, M + 2), ``pm`` (C, M + 2)."""
    if gi is not None:
        take = lambda v: jnp.take_along_axis(v, gi.reshape(gi.shape + (1,) * (v.ndim - 2)), axis=1)
        args = {k: take(v) if k in ("S", "Sx", "Sy", "y", "inside") else v for k, v in args.items()}
    rep = lambda a: jnp.repeat(a, ns, axis=0)
    return jax.tree.map(rep, args), p0.reshape(-1, p0.shape[-1]), rep(pm)


class Best:
    """The best fit so far of every disk (host arrays, updated in place; N disks, K slots):
    ``x`` (N, 2K) forces in fringe units, ``covx`` (N, 2K, 2K), ``I0``, ``bg``, ``cost``,
    ``status``, ``it``, ``npix``, ``start`` (:class:`~photojax.inverse.result.StartKind`) (N,)
    and, in Newton's-third-law mode, ``G`` (N, P, 2, 2K)."""

    def __init__(self, n: int, K: int, npix, G_shape=None):
        self.x, self.covx = np.zeros((n, 2 * K)), np.zeros((n, 2 * K, 2 * K))
        self.I0, self.bg, self.cost = np.zeros(n), np.zeros(n), np.full(n, np.inf)
        self.status, self.it = np.zeros(n, np.int64), np.zeros(n, np.int64)
        self.npix = npix
        self.start = np.full(n, StartKind.COLD, np.int64)
        self.G = np.zeros(G_shape) if G_shape is not None else None

    def take(self, rows, cols) -> "Best":
        """A copy of the disks ``rows`` and the x columns ``cols`` (one frame of a stacked
        solve; ``G`` not carried)."""
        out = Best(0, 0, self.npix[rows].copy())
        out.x, out.covx = self.x[rows][:, cols], self.covx[rows][:, cols][:, :, cols]
        for k in ("I0", "bg", "cost", "status", "it", "start"):
            setattr(out, k, getattr(self, k)[rows].copy())
        return out


def misfitted(plan, pix, best) -> np.ndarray:
    """(N,) bool: the disks with free forces whose best fit so far leaves more residual than
    noise and model error explain (:func:`~photojax.inverse.result.misfit`)."""
    s = plan.settings
    nfree = free_forces(plan.kmask, s.balance)
    I0m = np.minimum(np.abs(np.nan_to_num(best.I0)), pix.I0est)
    return misfit(s, best.cost, best.npix, nfree, pix.sig, I0m) & (nfree > 0)


def unresolved_disks(plan, pix, best) -> np.ndarray:
    """(M,) the disks with free forces whose best fit diverged or is :func:`misfitted`."""
    nfree = free_forces(plan.kmask, plan.settings.balance)
    return np.nonzero(((best.status == Status.DIVERGED) & (nfree > 0)) | misfitted(plan, pix, best))[0]


class _Chunk(NamedTuple):
    """A chunk between its guess stage and its LM."""

    idx: np.ndarray  # (m,) disks
    pad: np.ndarray  # (bs,) disks, the last repeated
    Kc: int
    Mc: int
    B: np.ndarray  # (bs, 2Kc, Mc)
    perm2: np.ndarray  # (bs, 2Kc) chunk x slots -> frame x slots
    npx: np.ndarray  # (bs,) fitted pixels
    args: dict
    p0: object
    pm: np.ndarray
    gi: object


#: the smallest chunk of a pass sized to its disks (:func:`chunk_buckets`)
CHUNK_MIN = 8


def chunk_buckets(bs: int) -> list:
    """Chunk sizes of the passes sized to their disks, ``8 * 4**j`` below the frame's chunk
    size ``bs``, then ``bs`` (8, 32, 128): each size is one more set of compiled kernels (the
    LM's alone ~3-10 s on a 2-core CPU), so steps of 4, not 2, halve their number for at most
    ~1.5x padding of a remainder (:meth:`ChunkScheduler._chunk_sizes`)."""
    out = [CHUNK_MIN * 4 ** j for j in range(16) if CHUNK_MIN * 4 ** j < bs]
    return out + [bs]


#: LM steps of a warm pass's first round: a fit started at the previous frame's optimum
#: mostly stops after 3 steps (of the drift benchmark's warm disks, 85 % within 4), so a
#: longer round only makes a chunk wait for its slowest disk; the rest continue in rounds
#: of ``s1`` steps, in batches sized to them
WARM_ROUND = 4


class ChunkScheduler:
    """Runs the independent fits of a frame chunk by chunk (see the module docstring);
    ``warm`` (N,) bool: the disks fitted from their given start alone (None: none)."""

    def __init__(self, plan, warm=None):
        self.plan, self.s = plan, plan.settings
        s = self.s
        self.warm = None if warm is None or not np.any(warm) else np.asarray(warm, bool)
        self.bs, self.split = plan.bs, False  # the current pass's chunk size, remainder split
        self.pairs = None  # the shared contacts (Q, 4), for the neighbour rounds
        self.gspec = GuessSpec(plan.dark, plan.blur, plan.side, int(s.n_scales), float(s.span), int(s.n_starts),
                               not s.fit_I0, not s.fit_background, bool(s.newton3), 1 if plan.lattice else 2,
                               grid=(int(s.grid_magnitudes), int(s.grid_directions)))
        self.ahead, self.pool, self.jobs = {}, None, ()
        self.spec = self.fn = self.pix = self.best = None
        self.done, self.pending, self.deferred, self.pads = [], [], [], []
        if runtime.PRECOMPILE and s.stage1_steps == 0 and plan.n:
            self.jobs = self._first_passes()
            # a compile in flight also holds up any new small kernel of the main thread
            self.pool = runtime.compile_pool()

    def close(self):
        if self.pool is not None:  # a compile nobody waits for is cancelled (if not started)
            self.pool.shutdown(wait=True, cancel_futures=True)

    # ---- compile ahead
    def _av(self, *sh, kind="f"):
        dt = {"f": self.plan.dtype, "b": jnp.bool_, "i": jax.dtypes.canonicalize_dtype(np.int64)}[kind]
        return jax.ShapeDtypeStruct(sh, dt)

    def _starts_avals(self, Kc, P, bs):
        """Shapes of :func:`starts`'s arguments for a chunk of bs disks of contact class Kc."""
        Mc, f, b = self.plan.mdim(Kc), self._av, partial(self._av, kind="b")
        nn = N_NEAR
        return GuessData(f(bs, P, 2), f(bs), f(bs, Kc), b(bs, Kc), f(bs, 2 * Kc, Mc), b(bs, Mc), f(bs, P), b(bs, P),
                         b(bs, P), b(bs, P), f(bs, P), f(bs), f(bs), f(bs), f(bs), f(bs, Mc), b(bs),
                         self._av(bs, Kc, nn, kind="i"), b(bs, Kc, nn)), jax.ShapeDtypeStruct((), jnp.int32)

    def _lm_avals(self, Kc, nb, Pl, Pw):
        """Shapes of a chunk's LM arguments (nb problems; Pl pixels, Pw for ``w``)."""
        Mc, f, b = self.plan.mdim(Kc), self._av, partial(self._av, kind="b")
        args = {"S": f(nb, Pl, 2, Mc), "y": f(nb, Pl), "w": b(nb, Pw), "B": f(nb, 2 * Kc, Mc), "kmask": b(nb, Kc),
                "pw": f(nb), "bw": f(nb), "A": f(nb, 3, 2 * Kc), "sat": f(nb), "inside": b(nb, Pl)}
        if self.plan.side == 0 and self.plan.blur > 0:
            args |= {"Sx": f(nb, Pl, 2, Mc), "Sy": f(nb, Pl, 2, Mc)}
        return args

    def _first_passes(self) -> tuple:
        """The chunk kernels of the frame's first passes, in order of use, ``(Kc, bs, warm)``
        each: the chunks of every disk (cold frames), or of the warm pass and then of the cold
        pass (warm frames, :meth:`_warm_passes`)."""
        p = self.plan
        if self.warm is None:
            passes = [(np.arange(p.n), p.bs, False)]
        else:
            cold, hot = np.nonzero(~self.warm)[0], np.nonzero(self.warm)[0]
            passes = [(sel, self._pass_size(len(sel)), w) for sel, w in ((hot, True), (cold, False)) if len(sel)]
        return tuple(dict.fromkeys((p.chunk_class(pad), len(pad), w) for sel, bs, w in passes
                                   for _, pad in self._layout(sel, bs, self.warm is not None)))

    def _ahead(self, key, av, static, compile_):
        """Compile a kernel ahead in the worker thread: ``compile_()``, once per process for
        each kernel ``key[0]``, static arguments and argument shapes ``av`` (a later frame's
        lowering would only find the executable in JAX's caches, holding the GIL meanwhile)."""
        sig = (key[0], static, jax.tree.structure(av), tuple(_shapes(av)))
        fut = _AHEAD.get(sig)
        if fut is None or fut.cancelled():
            fut = _AHEAD[sig] = self.pool.submit(compile_)
        if not fut.done():  # (a previous frame's compile may still run)
            self.ahead[key] = (fut, av)

    def _submit_starts(self, job, P):
        """Compile the guess stage of ``job = (Kc, bs, warm)`` for pixel bucket P ahead."""
        av, spec = self._starts_avals(job[0], P, job[1]), self.gspec._replace(warm=job[2])
        self._ahead(("starts",) + job, av, spec, lambda: starts.lower(*av, spec=spec).compile())

    def compile_early(self):
        """Where the guess stage's shapes follow from the geometry alone (pixel lists, kept
        pixels = use [& checkerboard]), start compiling it before the pixel lists exist."""
        p = self.plan
        if self.pool is None or p.side != 0 or not (int(self.s.subsample) == 1 or p.lattice):
            return
        P_early = early_bucket(p, int(self.s.subsample))
        if P_early is not None:
            for job in self.jobs:
                self._submit_starts(job, P_early)

    def compile_rest(self, P, Pl, censor):
        """Once the pixel buckets are known: the model, and every chunk kernel compiled ahead."""
        p, s = self.plan, self.s
        self.spec = ModelSpec(p.dark, p.blur, p.side, censor, bool(s.bounds), float(s.mu), s.balance == "penalty")
        self.fn = residual_fn(self.spec)
        if self.pool is None:
            return
        Pl = Pl if p.side == 0 else P
        ns = int(s.n_starts)
        for job in self.jobs:
            Kc, bs, _ = job
            self._submit_starts(job, P)  # nothing new when the early bucket was right
            Mc, gi_av = p.mdim(Kc), self._av(bs, Pl, kind="i") if p.side == 0 else None
            av = (self._lm_avals(Kc, bs, P, Pl), self._av(bs, ns, Mc + 2), self._av(bs, Mc + 2, kind="b"), gi_av)
            self._ahead(("inputs", Kc, bs), av, ns, lambda a=av: lm_inputs.lower(*a, ns=ns).compile())
            av = (self._av(bs * ns, Mc + 2), self._lm_avals(Kc, bs * ns, Pl, Pl), self._av(bs * ns, Mc + 2, kind="b"))
            self._ahead(("lm", Kc, bs), av, (self.fn, s.engine, p.tol), partial(
                lsq.precompile, self.fn, av[0], av[1], param_mask=av[2], engine=s.engine, max_steps=p.s1, tol=p.tol))

    def _wait(self, key, actual):
        """Before a kernel's first call: wait for its compilation ahead and check the shapes."""
        fut, av = self.ahead.pop(key, (None, None))
        if fut is None:
            return
        try:
            fut.result()
        except Exception as e:  # the call itself compiles then (and raises if it must)
            warnings.warn(f"photojax: compiling {key} ahead failed ({e!r}); compiling on first use")
        if _shapes(av) != _shapes(actual):
            warnings.warn(f"photojax: kernel {key} was compiled ahead for other shapes (a photojax bug; "
                          "it costs one more compilation, the results are unaffected)")

    def _ready(self, key) -> bool:
        """The kernel needs no waiting: compiled ahead (or not compiled ahead at all)."""
        return key not in self.ahead or self.ahead[key][0].done()

    # ---- the fits
    def fit(self, pix, frame_basis, x_init, use_init: bool) -> Best:
        """First pass over every disk from ``x_init`` (N, 2K) (fringe units; used as a start
        where ``use_init``), then ``rescue`` rounds for the disks whose residual stays above
        what noise and model error explain (:func:`~photojax.inverse.result.misfit`): the first
        restarted from their current answer; then the neighbour rounds; then the further
        rounds, a fresh search on the dense grid; then the neighbour rounds again. Each disk
        keeps its lower cost. ``frame_basis``: ``(B, free, A)`` of the whole frame."""
        p, s = self.plan, self.s
        self.pix, self.frame_basis = pix, frame_basis
        G_shape = (p.n, pix.P, 2, 2 * p.K) if s.newton3 else None
        self.best = best = Best(p.n, p.K, pix.w_fit.sum(1).astype(float), G_shape)
        if self.warm is None:
            self._run_pass(np.arange(p.n), x_init, use_init)
        else:
            self._warm_passes(x_init, use_init)
        first, after_neighbours = self.gspec, None
        for r in range(int(s.rescue)):
            if r == 1:  # the neighbours' forces first: a warm restart is cheaper than the dense grid
                self._neighbour_rounds()
                after_neighbours = best.cost.copy()
            bad = np.nonzero(self._misfits())[0]
            if len(bad) == 0:
                break
            # rounds after the first: a fresh search on the dense refinement grid (GuessSpec.grid),
            # without the misfitted answer as a start (its basin would win the selection again)
            if r == 1:
                self.gspec = first._replace(grid=(int(s.rescue_grid_magnitudes), int(s.rescue_grid_directions)))
            # the first pass's chunk size (no new compiled shape), except in warm fits and on the
            # dense grid (new kernels anyway: chunks sized to the disks, not padded to the frame's)
            small = self.warm is not None or r > 0
            self._run_pass(bad, best.x, r == 0, self._pass_size(len(bad)) if small else None)
        self.gspec, self.bs = first, self.plan.bs
        # (again) after the dense round, if it fixed any disk: those seed their neighbours; were
        # nothing changed, the rounds would restart the same disks from the same forces
        if after_neighbours is None or np.any(best.cost < after_neighbours * (1.0 - 1e-9)):
            self._neighbour_rounds()
        return best

    def _neighbour_rounds(self):
        """Up to ``neighbour_rescue`` neighbour rounds, while they lower some disk's cost."""
        for _ in range(int(self.s.neighbour_rescue)):
            if not self._neighbour_round():
                break

    def _neighbour_round(self) -> bool:
        """One neighbour rescue round: the disks that did not converge or fail the misfit
        test, restarted (warm, no guess stage) from their trusted neighbours' forces on shared
        contacts (:func:`~photojax.inverse.neighbours.neighbour_start`), the lower cost kept.
        True when some disk's cost went down."""
        p, best = self.plan, self.best
        if self.pairs is None:  # the shared contacts, matched once per fit
            self.pairs = pair_contacts(p.partner, p.kmask, p.beta)
        trusted = (best.status == Status.CONVERGED) & ~self._misfits()
        x0, seeded = neighbour_start(best.x, self.pairs, p.F1, trusted)
        sel = np.nonzero(seeded & (free_forces(p.kmask, self.s.balance) > 0))[0]
        if not len(sel):
            return False
        before = best.cost[sel].copy()
        self._run_pass(sel, x0, True, self._pass_size(len(sel)), warm=True)
        self.bs = p.bs
        return bool(np.any(best.cost[sel] < before * (1.0 - 1e-9)))

    def _pass_size(self, m: int) -> int:
        """The chunk size of a pass over m disks: the smallest of :func:`chunk_buckets` that
        holds them (the frame's chunk size at most)."""
        return next((b for b in chunk_buckets(self.plan.bs) if b >= m), self.plan.bs)

    def _chunk_sizes(self, m: int, bs: int, split: bool = True) -> list:
        """Chunk sizes of a pass over m disks in chunks of ``bs``: full chunks, then (``split``)
        the remainder in :func:`chunk_buckets` sizes, the next smaller one while the one that
        holds it would be more than half padding (61 disks: 32 + 32, not 128); without
        ``split`` (a cold frame's first passes: the shapes compiled ahead) every chunk is
        ``bs``."""
        full, rest = divmod(m, bs)
        sizes = [bs] * full
        if not split:
            return sizes + [bs] * (rest > 0 or m == 0)
        while rest > CHUNK_MIN and self._pass_size(rest) > 1.5 * rest:
            sizes.append(max(b for b in chunk_buckets(self.plan.bs) if b < self._pass_size(rest)))
            rest -= sizes[-1]
        return sizes + [self._pass_size(rest)] * (rest > 0 or m == 0)

    def _misfits(self):
        """:func:`misfitted` for the best fits so far (N,) bool."""
        return misfitted(self.plan, self.pix, self.best)

    def _warm_passes(self, x_init, use_init):
        """The cold disks as usual, the warm ones from ``x_init`` alone, and (``warm_refit``
        not ``"off"``) a cold refit of the warm fits that did not converge or fail the misfit test (the
        lower cost kept)."""
        best = self.best
        cold, hot = np.nonzero(~self.warm)[0], np.nonzero(self.warm)[0]
        # the warm pass first: the cold pass's kernels compile ahead meanwhile (disjoint disks)
        best.start[hot] = StartKind.WARM
        self._run_pass(hot, x_init, True, self._pass_size(len(hot)), warm=True)
        if len(cold):
            self._run_pass(cold, x_init, use_init, self._pass_size(len(cold)))
        bad = hot[(best.status[hot] != Status.CONVERGED) | self._misfits()[hot]]
        if len(bad) and self.s.warm_refit != "off":
            best.start[bad] = StartKind.REFIT
            self._run_pass(bad, x_init, False, self._pass_size(len(bad)))
        self.bs = self.plan.bs

    def _run_pass(self, sel, x0n, use_init, bs=None, warm=False):
        """Fit the disks ``sel`` in chunks of ``bs`` (default the frame's), from the guess
        stage (``warm``: from ``x0n`` alone); each disk keeps its lower cost."""
        p = self.plan
        self.split = bs is not None  # a pass sized to its disks (:meth:`_chunk_sizes`)
        self.bs = bs = p.bs if bs is None else bs
        self.round1 = min(WARM_ROUND, p.s1) if warm else p.s1
        for lst in (self.done, self.pending, self.deferred, self.pads):
            lst.clear()
        self.pads += self._layout(sel, bs, self.split)
        for idx, pad in self.pads:
            self.deferred.append(self._guess_chunk(idx, pad, x0n, use_init, warm))
            # while this class's LM is still compiling, go on with the next chunks' guess stage
            # (at most 4 chunks: each holds its phase bases, ~0.1 GB for 128 disks)
            k = len(self.done) + len(self.deferred)
            nxt = self.pads[k][1] if k < len(self.pads) else None
            can_defer = lambda: (nxt is not None and len(self.deferred) < 4 and not self._ready(
                ("lm", self.deferred[0].Kc, len(self.deferred[0].pad))) and self._ready(
                ("starts", p.chunk_class(nxt), len(nxt), bool(warm))))
            while self.deferred and not can_defer():
                self._run_lm(self.deferred.pop(0))
        while self.deferred:
            self._run_lm(self.deferred.pop(0))
        self._stragglers()
        self._collect()

    def _layout(self, sel, bs, split) -> list:
        """The chunks ``(idx, pad)`` of a pass over the disks ``sel`` in chunks of ``bs``
        (:meth:`_chunk_sizes`; grouped by contact class; ``pad`` (size,) repeats the last
        disk)."""
        p, out, c0 = self.plan, [], 0
        if p.grouped:
            sel = sel[np.argsort(p.kcls[sel], kind="stable")]
        for size in self._chunk_sizes(len(sel), bs, split):
            idx = sel[c0:c0 + size]
            c0 += size
            if len(idx):
                out.append((idx, np.concatenate([idx, np.full(size - len(idx), idx[-1])])))
        return out

    def _prep_chunk(self, pad, x0n, use_init):
        """Host inputs of one chunk: its contact slots, basis and the guess stage's data."""
        p, pix = self.plan, self.pix
        Kc = p.chunk_class(pad)
        if p.grouped:
            perm = np.argsort(~p.kmask[pad], axis=1, kind="stable")[:, :Kc]
            beta_c, km_c = np.take_along_axis(p.beta[pad], perm, 1), np.take_along_axis(p.kmask[pad], perm, 1)
            B_c, free_c = force_basis(beta_c, km_c, self.s.balance)
            A_c = balance_matrix(beta_c, km_c)
            nidx_c = np.take_along_axis(pix.near_idx[pad], perm[:, :, None], 1)
            nok_c = np.take_along_axis(pix.near_ok[pad], perm[:, :, None], 1)
        else:
            Bm, free, A = self.frame_basis
            perm = np.broadcast_to(np.arange(p.K), (len(pad), p.K))
            beta_c, km_c, B_c, free_c, A_c = p.beta[pad], p.kmask[pad], Bm[pad], free[pad], A[pad]
            nidx_c, nok_c = pix.near_idx[pad], pix.near_ok[pad]
        perm2 = np.concatenate([perm, perm + p.K], 1)  # chunk x slots -> frame x slots
        th0 = np.einsum("nkm,nk->nm", B_c, np.take_along_axis(x0n[pad], perm2, 1))
        J, Jd = lsq.to_device, lambda a: lsq.to_device(a, p.dtype)
        cut = lambda a: np.asarray(a)[pad]
        data = GuessData(Jd(np.stack([cut(pix.px), cut(pix.py)], -1)), Jd(p.R[pad]), Jd(beta_c), J(km_c), Jd(B_c),
                         J(free_c), Jd(cut(pix.yv)), J(cut(pix.w_fit)), J(cut(pix.gmask)), J(cut(pix.inside)),
                         Jd(cut(pix.g2c)), Jd(pix.I0est[pad]), Jd(p.excl[pad]), Jd(p.I0_opt[pad]), Jd(p.bg_opt[pad]),
                         Jd(th0), J(np.full(len(pad), bool(use_init))), J(nidx_c), J(nok_c))
        return Kc, perm2, (beta_c, km_c, B_c, free_c, A_c), (data, J(np.int32(self.s.n_sweeps)))

    def _guess_chunk(self, idx, pad, x0n, use_init, warm=False) -> _Chunk:
        """The guess stage of one chunk (``warm``: the phase basis and the given start
        only), and the LM's inputs from it."""
        p, s, pix = self.plan, self.s, self.pix
        Kc, perm2, (beta_c, km_c, B_c, free_c, A_c), sargs = self._prep_chunk(pad, x0n, use_init)
        Mc = B_c.shape[-1]
        self._wait(("starts", Kc, len(pad), bool(warm)), sargs)
        outs = starts(*sargs, spec=self.gspec._replace(warm=bool(warm)))
        S, p0 = outs[:2]
        wv = adaptive_exclusion(p, pad, (beta_c, km_c, B_c), np.asarray(p0)[:, 0, :Mc], pix.w_fit[pad],
                                 (pix.px[pad], pix.py[pad]))
        if s.newton3:
            self.best.G[idx] = np.asarray(outs[3])[:len(idx)]
        npx = wv.sum(1).astype(float)  # 0: no data (status NO_DATA)
        sw = np.sqrt(np.maximum(npx, 1.0))
        gi = None
        if p.side == 0:
            # the LM sees only the fitted pixels (subsampled, outside the adaptive exclusion),
            # compacted to a bucketed length: its cost scales with them
            sel_px = np.argsort(~wv, axis=1, kind="stable")[:, :pix.Pl]
            wv = np.take_along_axis(wv, sel_px, 1)
            gi = lsq.to_device(sel_px)
        dev = lambda a: lsq.to_device(a, p.dtype)
        args = {"S": S, "y": sargs[0].y, "w": lsq.to_device(wv), "B": dev(B_c), "kmask": lsq.to_device(km_c),
                "pw": dev(s.bound_weight * sw), "bw": dev(s.balance_weight * sw), "A": dev(A_c),
                "sat": dev(np.full(len(pad), pix.sat if pix.censor else np.inf)), "inside": sargs[0].inside}
        if p.side == 0 and p.blur > 0:  # local blur model: spatial derivatives of the basis
            args |= dict(zip(("Sx", "Sy"), outs[-2:]))  # starts appends them last
        pm = np.concatenate([free_c, np.full((len(pad), 1), s.fit_I0), np.full((len(pad), 1), s.fit_background)], -1)
        return _Chunk(idx, pad, Kc, Mc, B_c, perm2, npx, args, p0, pm, gi)

    def _run_lm(self, c: _Chunk):
        p, s, ns = self.plan, self.s, int(self.s.n_starts)
        self._wait(("inputs", c.Kc, len(c.pad)), (c.args, c.p0, c.pm, c.gi))
        args, p0f, pmf = lm_inputs(c.args, c.p0, lsq.to_device(c.pm), c.gi, ns=ns)
        if s.fit_I0 and s.stage1_steps > 0:
            # stage 1: brightness held at the image's estimate so that a poor start cannot
            # collapse into a flat, fringe-free model (I0 -> 0); stage 2 frees it
            p0f = p0f.at[:, c.Mc].set(jnp.repeat(lsq.to_device(self.pix.I0est[c.pad], p.dtype), ns))
            pm1 = c.pm.copy()
            pm1[:, c.Mc] = False
            o1 = lsq.least_squares(self.fn, p0f, args, param_mask=lsq.to_device(np.repeat(pm1, ns, axis=0)),
                                   engine=s.engine, max_steps=int(s.stage1_steps), tol=p.tol, covariance=False)
            p0f = o1.params
        self._wait(("lm", c.Kc, len(c.pad)), (p0f, args, pmf))
        out = lsq.least_squares(self.fn, p0f, args, param_mask=pmf, engine=s.engine, max_steps=self.round1,
                                tol=p.tol)
        rec = {k: np.array(getattr(out, k)) for k in _REC}
        rows = np.nonzero((rec["status"] == Status.MAX_STEPS) & (np.arange(len(c.pad) * ns) < len(c.idx) * ns))[0]
        if len(rows) and s.max_steps > self.round1:
            # host copies of the rows (device gathers would compile one kernel per row count)
            self.pending.append((len(self.done), rows, jax.tree.map(lambda a: np.asarray(a)[rows], (args, pmf))))
        self.done.append((c, rec))

    def _stragglers(self):
        """The rows still iterating after s1 steps continue, regrouped into full batches of the
        same shape (same compiled solver), s1 steps a round; in passes sized to their disks,
        batches sized to the rows left (:meth:`_chunk_sizes`): a few slow disks do not pay
        for a full chunk."""
        left = self.s.max_steps - self.round1
        while self.pending and left > 0:
            again = []
            for Mc in sorted({int(q[2][0]["S"].shape[-1]) for q in self.pending}):
                again += self._straggler_group([q for q in self.pending if q[2][0]["S"].shape[-1] == Mc])
            self.pending[:] = again
            left -= self.plan.s1

    def _straggler_group(self, grp):
        """One LM round of the pending rows of one parameter count; returns those still going."""
        p, s = self.plan, self.s
        src = np.concatenate([np.stack([np.full(len(q[1]), q[0]), q[1]], 1) for q in grp])
        data = jax.tree.map(lambda *a: np.concatenate(a), *[q[2] for q in grp])
        p0s = np.concatenate([self.done[c][1]["params"][r] for c, r in ((q[0], q[1]) for q in grp)])
        ns = int(s.n_starts)
        again, b0 = [], 0
        for size in self._chunk_sizes(-(-len(src) // ns), self.bs, self.split):
            B_rows, b0 = ns * size, b0 + ns * size
            sl = np.arange(b0 - B_rows, min(b0, len(src)))
            padr = np.concatenate([sl, np.full(B_rows - len(sl), sl[-1])])
            a_b, pm_b = jax.tree.map(lambda a: lsq.to_device(a[padr]), data)
            o = lsq.least_squares(self.fn, lsq.to_device(p0s[padr]), a_b, param_mask=pm_b, engine=s.engine,
                                  max_steps=p.s1, tol=p.tol)
            o = {k: np.array(getattr(o, k))[:len(sl)] for k in _REC}
            for q, (c, r) in enumerate(src[sl]):
                rec = self.done[c][1]
                for k in ("params", "cost", "status", "covariance"):
                    rec[k][r] = o[k][q]
                rec["iterations"][r] += o["iterations"][q]
            more = np.nonzero(o["status"] == Status.MAX_STEPS)[0]
            for c in np.unique(src[sl][more, 0]):
                qs = more[src[sl][more, 0] == c]
                again.append((int(c), src[sl][qs, 1], jax.tree.map(lambda a: a[sl[qs]], data)))
        return again

    def _collect(self):
        """Each disk's best start, kept where it lowers the disk's cost so far."""
        ns, K, best = int(self.s.n_starts), self.plan.K, self.best
        for c, rec in self.done:
            bs = len(c.pad)
            cost = rec["cost"].astype(float).reshape(bs, ns)
            st = rec["status"].reshape(bs, ns)
            pick = np.argmin(np.where(np.isfinite(cost) & (st != Status.DIVERGED), cost, np.inf), 1)
            take = lambda a: a.reshape((bs, ns) + a.shape[1:])[np.arange(bs), pick]
            m, Mc = len(c.idx), c.Mc
            newc = take(rec["cost"])[:m]
            better = ~(newc >= best.cost[c.idx])  # first pass: cost = inf
            ii = c.idx[better]
            prm = take(rec["params"]).astype(float)[:m][better]
            cov = take(rec["covariance"]).astype(float)[:m][better][:, :Mc, :Mc]
            Bb, p2 = c.B[:m][better], c.perm2[:m][better]
            xb = np.zeros((len(ii), 2 * K))
            np.put_along_axis(xb, p2, np.einsum("nkm,nm->nk", Bb, prm[:, :Mc]), 1)
            cb = np.zeros((len(ii), 2 * K, 2 * K))
            cb[np.arange(len(ii))[:, None, None], p2[:, :, None], p2[:, None, :]] = np.einsum(
                "nkm,nml,njl->nkj", Bb, cov, Bb)
            best.x[ii], best.covx[ii] = xb, cb
            best.I0[ii], best.bg[ii] = prm[:, Mc], prm[:, Mc + 1]
            best.cost[ii] = newc[better]
            best.status[ii] = take(rec["status"])[:m][better]
            best.it[ii] = take(rec["iterations"])[:m][better]
            best.npix[ii] = c.npx[:m][better]


def adaptive_exclusion(p, pad, chunk_geom, thb, w_c, pxy):
    """The chunk's fitted pixels ``w_c`` (bs, P) without those where the best start's Flamant
    fringe density exceeds ``max_fringe_density`` (aliased fringes make the landscape rough):
    ``dN/dr = theta R / (2 r^2)`` per px, so ``r_k >= sqrt(theta_k R / (2 rho))``."""
    beta_c, km_c, B_c = chunk_geom
    Kc = beta_c.shape[1]
    px_c, py_c = pxy
    x0 = np.einsum("nkm,nm->nk", B_c, thb)
    fk = np.hypot(x0[:, :Kc], x0[:, Kc:])
    Rp = p.R[pad, None]
    rk = np.minimum(np.sqrt(np.maximum(fk, 0.0) * Rp / (2.0 * p.rho_max)), 0.45 * Rp)
    wv = w_c.copy()
    pkx_c, pky_c = Rp * np.cos(beta_c), Rp * np.sin(beta_c)
    for k in range(Kc):
        dk = np.hypot(px_c - pkx_c[:, k:k + 1], py_c - pky_c[:, k:k + 1])
        wv &= ~((dk < rk[:, k:k + 1]) & km_c[:, k:k + 1])
    return wv
