"""Protocols through the jamming point: :func:`sweep` (one sample), :func:`sweep_batch` (samples
in lockstep), :func:`find_jamming` and :func:`run_ensemble`.

A protocol is a generator that yields minimisation requests ``(R, phi)`` and receives
``(R, JammingState)``; the driver minimises them alone (:func:`sweep`) or batched with other
samples (:func:`sweep_batch`), so both follow exactly the same path.
"""
from __future__ import annotations

import time
import warnings
from typing import NamedTuple

import numpy as np

from photojax.jamming.settings import PHI_CAP, ProtocolSettings
from photojax.jamming.state import JammingState, RelaxStatus
from photojax.jamming.system import JammingSystem, minimize_batch

__all__ = ["Sweep", "default_offsets", "find_jamming", "run_ensemble", "sweep", "sweep_batch"]


class Sweep(NamedTuple):
    """One sample's protocol run.

    Attributes:
      states: JammingStates in the order visited (the path; rejected bisection trials are
        not on the path and not kept).
      tags: per state ``"quench"``, ``"coarse"``, ``"fine"``, ``"bisect"`` or ``"below"``.
      phi_c: the sample's jamming point: inside the final bisection bracket, refined by
        extrapolating ``P^(1/(alpha-1))`` of the two jammed states closest above it to 0.
      bracket: ``(phi_unjammed, phi_jammed)`` around phi_c.
      seed, protocol: as run.
      seconds: wall time; ``steps``: FIRE steps (all minimisations, trials included).
      n_minimisations: minimisations run (trials included).
    """

    states: list
    tags: list
    phi_c: float
    bracket: tuple
    seed: int
    protocol: str
    seconds: float
    steps: int
    n_minimisations: int


def default_offsets(n_fine: int = 20, lo: float = 2e-5, hi: float = 1e-2) -> np.ndarray:
    """Log-spaced ``phi - phi_c`` targets of the fine part of a sweep (descending)."""
    return np.geomspace(hi, lo, int(n_fine))


def _extrapolate_jamming(states, alpha):
    """phi where P -> 0 from the last two jammed states, linear in ``P^(1/(alpha-1))``
    (``P ~ (phi - phi_c)^(alpha - 1)`` near jamming)."""
    js = [s for s in states if s.pressure > 0][-2:]
    if len(js) < 2:
        return None
    g = [s.pressure ** (1.0 / (alpha - 1.0)) for s in js]
    if js[0].phi == js[1].phi or g[0] == g[1]:
        return None
    slope = (g[0] - g[1]) / (js[0].phi - js[1].phi)
    if slope <= 0:
        return None
    return js[1].phi - g[1] / slope


def _refine(states, alpha, lo, hi):
    """phi_c inside the final bisection bracket ``(lo, hi)``: the extrapolation of the jammed
    states closest above it (``P^(1/(alpha-1))`` linear), clipped to the bracket; the bracket
    centre when that fails."""
    js = sorted([s for s in states if s.pressure > 0 and s.phi >= hi - 1e-12], key=lambda s: s.phi)[:2]
    est = _extrapolate_jamming(js[::-1], alpha) if len(js) == 2 else None
    if est is None or not np.isfinite(est):
        return 0.5 * (lo + hi)
    return float(min(max(est, lo), hi))


class _Path:
    """The states a protocol keeps, and its minimisation requests (generator methods: use
    them with ``yield from``)."""

    def __init__(self, system: JammingSystem, settings: ProtocolSettings, offsets, progress):
        self.system, self.s, self.offsets, self.progress = system, settings, offsets, progress
        self.states, self.tags = [], []
        self.steps = self.n = 0

    def run(self, R, phi):
        """Request the minimisation of R at phi; returns ``(R, JammingState)``."""
        R2, st = yield (R, phi)  # the driver minimises (alone or in lockstep with other seeds)
        self.steps += st.steps
        self.n += 1
        if st.status != RelaxStatus.CONVERGED:
            warnings.warn(f"jamming: seed {self.system.seed} phi={phi:.6f} not converged "
                          f"({RelaxStatus.name(st.status)}, max force {st.max_force:.2e} > ftol "
                          f"{self.system.ftol:.1e})", stacklevel=3)
        return R2, st

    def keep(self, st, tag):
        self.states.append(st)
        self.tags.append(tag)
        if self.progress is not None:
            self.progress(st, tag)

    def down(self, R, phi, tag):
        """Minimise R at phi and keep the state (as ``tag``) if it is jammed; returns
        ``(R, jammed)``."""
        R, st = yield from self.run(R, phi)
        jammed = self.system.jammed(st)
        if jammed:
            self.keep(st, tag)
        return R, jammed

    def bisect(self, Ra, pa, Rb, pb, jammed_side_start):
        """pa jammed, pb unjammed. Trials start from the jammed (decompress) or the unjammed
        (compress) minimum, the trials on that side are kept; returns the final (Ra, pa, Rb, pb)."""
        for _ in range(self.s.max_trials):
            if abs(pa - pb) <= self.s.phi_tol:
                break
            mid = 0.5 * (pa + pb)
            Rm, st = yield from self.run(Ra if jammed_side_start else Rb, mid)
            if self.system.jammed(st):
                Ra, pa = Rm, mid
                if jammed_side_start:
                    self.keep(st, "bisect")
            else:
                Rb, pb = Rm, mid
                if not jammed_side_start:
                    self.keep(st, "bisect")
        return Ra, pa, Rb, pb


def _decompress_coarse(p: _Path, Rj):
    """Coarse decompression from phi_max while comfortably above the largest fine offset;
    returns ``(Rj, pj, unjammed)`` (the last jammed minimum, and ``(R, phi)`` of the first
    unjammed state or None)."""
    s = p.s
    pj = phi = s.phi_max
    while True:
        est = _extrapolate_jamming(p.states, p.system.alpha)
        nxt = phi - s.coarse_step
        if est is not None and nxt - est < p.offsets[0] * 1.5:
            break
        if nxt <= s.phi_min:
            break
        R, jammed = yield from p.down(Rj, nxt, "coarse")
        phi = nxt
        if not jammed:
            return Rj, pj, (R, phi)
        Rj, pj = R, phi
    return Rj, pj, None


def _decompress_fine(p: _Path, Rj, pj):
    """Decompress to ``phi_c* + offsets`` (``phi_c*`` re-extrapolated after every state);
    returns ``(Rj, pj, unjammed)`` as :func:`_decompress_coarse`."""
    for d in p.offsets:
        est = _extrapolate_jamming(p.states, p.system.alpha)
        if est is None:
            break
        target = est + d
        if target >= pj - 0.25 * d or target <= est:
            continue
        R, jammed = yield from p.down(Rj, target, "fine")
        if not jammed:
            return Rj, pj, (R, target)
        Rj, pj = R, target
    return Rj, pj, None


def _step_down(p: _Path, Rj, pj):
    """Decompress in doubling steps (from the smallest offset) until unjammed; returns
    ``(Rj, pj, unjammed)`` as :func:`_decompress_coarse`."""
    dstep = p.offsets[-1]
    for _ in range(p.s.max_trials):
        target = pj - dstep
        R, jammed = yield from p.down(Rj, target, "fine")
        if not jammed:
            return Rj, pj, (R, target)
        Rj, pj = R, target
        dstep *= 2
    return Rj, pj, None


def _decompress(p: _Path):
    """The decompression protocol (see :func:`sweep`); returns ``(phi_c, bracket)``."""
    s, system = p.s, p.system
    R, st = yield from p.run(system.random_positions(s.phi_max), s.phi_max)
    if not system.jammed(st):
        raise ValueError(f"phi_max={s.phi_max} is not jammed for this sample (P={st.pressure:.2e}); raise phi_max")
    p.keep(st, "quench")
    Rj, pj, unj = yield from _decompress_coarse(p, R)
    for stage in (_decompress_fine, _step_down):
        if unj is None:
            Rj, pj, unj = yield from stage(p, Rj, pj)
    if unj is None:
        raise RuntimeError("jamming: could not unjam the sample; lower phi_min")
    Rj, pj, _, pb = yield from p.bisect(Rj, pj, unj[0], unj[1], True)
    phi_c = _refine(p.states, system.alpha, pb, pj)
    for d in sorted(s.below):
        R, st = yield from p.run(Rj, phi_c - d)
        p.keep(st, "below")
    return phi_c, (pb, pj)


def _compress(p: _Path):
    """The compression protocol (see :func:`sweep`); returns ``(phi_c, bracket)``."""
    s, system = p.s, p.system
    R, st = yield from p.run(system.random_positions(s.phi_min), s.phi_min)
    if system.jammed(st):
        raise ValueError(f"phi_min={s.phi_min} is jammed for this sample; lower phi_min")
    p.keep(st, "below")
    Ru, pu = R, s.phi_min
    jam = None
    phi = s.phi_min
    while phi + s.coarse_step <= s.phi_max:
        R, st = yield from p.run(Ru, phi + s.coarse_step)
        phi += s.coarse_step
        if system.jammed(st):
            jam = (R, phi)
            break
        p.keep(st, "below")
        Ru, pu = R, phi
    if jam is None:
        raise RuntimeError("jamming: the sample did not jam below phi_max; raise phi_max")
    Rj, pj, Ru, pu = yield from p.bisect(jam[0], jam[1], Ru, pu, False)
    phi_c = _refine(p.states + [system.state(Rj, pj)], system.alpha, pu, pj)
    R, phi = Rj, pj
    for d in p.offsets[::-1]:
        if phi_c + d <= phi:
            continue
        R, st = yield from p.run(R, phi_c + d)
        phi = phi_c + d
        p.keep(st, "fine")
    phi = phi + s.coarse_step
    while phi <= s.phi_max + 1e-12:
        R, st = yield from p.run(R, phi)
        p.keep(st, "coarse")
        phi += s.coarse_step
    return phi_c, (pu, pj)


def _sweep_gen(system: JammingSystem, settings: ProtocolSettings, offsets=None, progress=None):
    """Generator form of :func:`sweep`: yields ``(R, phi)`` minimisation requests and
    receives ``(R, JammingState)``; returns the :class:`Sweep`."""
    s = settings
    if not (0 < s.phi_min < s.phi_max <= PHI_CAP):
        raise ValueError(f"need 0 < phi_min < phi_max <= {PHI_CAP}, got {s.phi_min}, {s.phi_max}")
    if offsets is None:
        offsets = default_offsets(s.n_fine, s.offset_lo, s.offset_hi)
    else:
        offsets = np.sort(np.asarray(offsets, float))[::-1]
    t0 = time.perf_counter()
    p = _Path(system, s, offsets, progress)
    phi_c, bracket = yield from (_decompress(p) if s.protocol == "decompress" else _compress(p))
    return Sweep(p.states, p.tags, float(phi_c), tuple(map(float, bracket)), system.seed, s.protocol,
                 time.perf_counter() - t0, p.steps, p.n)


def sweep(system: JammingSystem, settings: ProtocolSettings | None = None, *, offsets=None, progress=None,
          **overrides) -> Sweep:
    """Run one sample through a protocol and find its jamming point by bisection.

    ``"decompress"`` (default, the paper's): quench a random configuration at ``phi_max``, then
    decompress in ``coarse_step`` steps, then to ``phi_c* + offsets`` (``phi_c*`` re-estimated
    after every state by extrapolating ``P^(1/(alpha-1))`` to 0), each step starting from the
    last minimum (affine rescaling). At the first unjammed state an O'Hern-style bisection
    between the last jammed and that unjammed phi (every trial from the last jammed minimum)
    narrows phi_c to ``phi_tol``; jammed trials are on the path and kept (tag ``"bisect"``).
    Finally states at ``phi_c - below`` (unjammed).

    ``"compress"``: from a dilute random state at ``phi_min``, compress in ``coarse_step``
    steps until jammed, bisect between the last unjammed and the first jammed (trials from the
    last unjammed minimum), then compress the marginal state to ``phi_c + offsets`` (ascending)
    and in coarse steps to ``phi_max``.

    Args:
      system: the sample.
      settings: the protocol (default: the system's :class:`ProtocolSettings`).
      offsets: fine ``phi - phi_c`` targets (default
        ``default_offsets(n_fine, offset_lo, offset_hi)`` of the settings).
      progress: ``progress(state, tag)`` is called for every kept state.
      **overrides: :class:`ProtocolSettings` fields replaced in ``settings``
        (``protocol, phi_max, phi_min, coarse_step, below, phi_tol, max_trials``, ...).

    Returns:
      :class:`Sweep`.
    """
    s = (settings or system.settings).replace(**overrides)
    gen = _sweep_gen(system, s, offsets, progress)
    try:
        req = next(gen)
        while True:
            req = gen.send(system.minimize(*req))
    except StopIteration as stop:
        return stop.value


def sweep_batch(systems, settings: ProtocolSettings | None = None, *, offsets=None, progress=None,
                **overrides) -> list:
    """:func:`sweep` for several samples of the same N and potential in lockstep: at every
    protocol step the pending minimisations of all samples run as one batched FIRE loop
    (``vmap`` over samples; per-step cost on a CPU is dominated by fixed overheads, so B
    samples cost far less than B sequential runs). Results are identical in kind to
    :func:`sweep` (each sample follows its own protocol path); ``progress(i, state, tag)``
    names the sample."""
    systems = list(systems)
    if len(systems) == 1:
        cb = (lambda st, tag: progress(0, st, tag)) if progress is not None else None
        return [sweep(systems[0], settings, offsets=offsets, progress=cb, **overrides)]
    key = {(s.n, s.alpha, s.periodic, s.cutoff, s.ftol, s.c) for s in systems}
    if len(key) != 1:
        raise ValueError("sweep_batch needs systems with the same n, potential, box type and tolerances")
    gens, reqs, results = [], [], [None] * len(systems)
    for i, s in enumerate(systems):
        cb = (lambda st, tag, _i=i: progress(_i, st, tag)) if progress is not None else None
        gens.append(_sweep_gen(s, (settings or s.settings).replace(**overrides), offsets, cb))
        reqs.append(next(gens[i]))
    active = list(range(len(systems)))
    while active:
        outs = minimize_batch([systems[i] for i in active], [reqs[i] for i in active], len(systems))
        still = []
        for i, out in zip(active, outs):
            try:
                reqs[i] = gens[i].send(out)
                still.append(i)
            except StopIteration as stop:
                results[i] = stop.value
        active = still
    return results


def find_jamming(system: JammingSystem, *, protocol: str = "decompress", **kw) -> tuple[float, JammingState]:
    """The sample's jamming point by the O'Hern-style bisection of :func:`sweep` with a
    coarse path only; returns ``(phi_c, the jammed state closest above it)``."""
    kw.setdefault("offsets", [2e-3, 5e-4])
    kw.setdefault("below", ())
    sw = sweep(system, protocol=protocol, **kw)
    jammed = [s for s in sw.states if s.pressure > system.p_jam]
    return sw.phi_c, min(jammed, key=lambda s: s.phi)


def run_ensemble(n: int, *, dist: str = "poly", potential: str = "harmonic", seeds=(0, 1, 2),
                 settings: ProtocolSettings | None = None, progress: bool = True, batch: bool = False,
                 system_kw=None, offsets=None, **overrides) -> list[Sweep]:
    """:func:`sweep` for every seed (systems of one N share their compiled functions), with a
    tqdm progress bar (one tick per kept state). ``batch=True`` runs the seeds in lockstep
    (:func:`sweep_batch`); ``batch=False`` one after the other.

    ``system_kw`` and ``overrides`` are :class:`ProtocolSettings` fields replaced in
    ``settings`` (``None`` keeps the value): e.g. ``protocol, periodic, ftol, phi_max, phi_tol,
    below``; ``offsets`` as in :func:`sweep`.
    """
    changes = {k: v for k, v in {**(system_kw or {}), **overrides}.items() if v is not None}
    s = (settings or ProtocolSettings()).replace(**changes)
    seeds = [int(x) for x in seeds]
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(desc=f"jamming N={n} {dist} {potential}", unit="state")

    def tick(i, st, tag):
        if bar is not None:
            bar.update(1)
            bar.set_postfix(seed=seeds[i], phi=f"{st.phi:.5f}", P=f"{st.pressure:.1e}", tag=tag)

    try:
        systems = [JammingSystem(n, dist, potential, seed=x, settings=s) for x in seeds]
        if batch and len(systems) > 1:
            return sweep_batch(systems, offsets=offsets, progress=tick)
        return [sweep(sysm, offsets=offsets, progress=lambda st, tag, _i=i: tick(_i, st, tag))
                for i, sysm in enumerate(systems)]
    finally:
        if bar is not None:
            bar.close()
