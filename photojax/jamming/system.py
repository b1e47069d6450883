"""One sample of N frictionless disks: its diameters, geometry and energy minimisation.

Internally the box is fixed (side ``sqrt(N)``) and a change of packing fraction scales all
diameters: this *is* the affine rescaling of positions of the decompression protocol (up to
the unit of length), and it keeps every shape and every compiled function identical across
phi steps and across seeds of the same N. :meth:`JammingSystem.state` converts to the output
units (mean diameter 1).
"""
from __future__ import annotations

import dataclasses
import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from photojax.jamming.fire import kernels
from photojax.jamming.settings import DISTRIBUTIONS, PHI_CAP, POTENTIALS, ProtocolSettings
from photojax.jamming.state import JammingState, Relaxation, RelaxStatus, make_state

__all__ = ["JammingSystem", "minimize_batch", "sample_diameters"]


def _dist_params(dist: str, poly_width: float):
    """Diameters before normalisation and the largest possible one."""
    if dist == "exp":  # the paper's experiment: 80 % small (0.74 cm), 20 % large (0.86 cm)
        mean = 0.8 * 0.74 + 0.2 * 0.86
        return mean, 0.86 / mean
    if dist == "bidisperse":  # O'Hern: 50:50, diameter ratio 1.4
        return 1.2, 1.4 / 1.2
    if dist == "poly":  # uniform diameters in [1 - w, 1 + w]
        return 1.0, 1.0 + poly_width
    raise ValueError(f"dist must be one of {DISTRIBUTIONS}, got {dist!r}")


def sample_diameters(n: int, dist: str = "poly", rng=None, poly_width: float = 0.2) -> np.ndarray:
    """Diameters (N,), scaled so the distribution's mean diameter is 1.

    ``"exp"``: 80 % / 20 % of diameters 0.74 / 0.86 (the paper's experiment); ``"bidisperse"``:
    50:50 with ratio 1.4; ``"poly"``: uniform in ``[1 - poly_width, 1 + poly_width]``. The
    class counts of the discrete mixtures are exact (rounded) and shuffled.
    """
    n = int(n)
    if n < 2:
        raise ValueError(f"n must be >= 2 disks, got {n}")
    if dist == "poly" and not (0.0 <= poly_width < 1.0):
        raise ValueError(f"poly_width must be in [0, 1), got {poly_width}")
    rng = np.random.default_rng(rng)
    mean, _ = _dist_params(dist, poly_width)
    if dist == "exp":
        ns = int(round(0.8 * n))
        d = np.r_[np.full(ns, 0.74), np.full(n - ns, 0.86)]
    elif dist == "bidisperse":
        ns = n // 2
        d = np.r_[np.full(ns, 1.0), np.full(n - ns, 1.4)]
    else:
        d = rng.uniform(1 - poly_width, 1 + poly_width, n)
    rng.shuffle(d)
    return d / mean


def _dtype():
    return jnp.float64 if jax.config.jax_enable_x64 else jnp.float32


def _tolerances(s: ProtocolSettings, x64: bool):
    """``(ftol, e_floor, p_jam)`` with the ``"auto"`` values resolved for the precision and
    the potential."""
    hertz = s.potential == "hertz"
    auto = {"ftol": (1e-13 if hertz else 1e-12) if x64 else 1e-5, "e_floor": 1e-30 if x64 else 1e-14,
            "p_jam": (1e-11 if hertz else 1e-9) if x64 else 1e-4}
    return tuple(float(auto[k] if getattr(s, k) == "auto" else getattr(s, k)) for k in ("ftol", "e_floor", "p_jam"))


class JammingSystem:
    """N frictionless disks of one sample (diameters fixed), in a periodic box or with walls.

    Args:
      n: number of disks.
      dist: ``"exp"``, ``"bidisperse"`` or ``"poly"`` (see :func:`sample_diameters`).
      potential: ``"harmonic"`` or ``"hertz"``.
      seed: the sample's seed (diameters and initial positions).
      settings: :class:`ProtocolSettings` for everything else (default: the defaults).
      **overrides: fields of :class:`ProtocolSettings` replaced in ``settings`` (``None``
        keeps the value): ``periodic``, ``ftol`` (``eps / d``, largest net force on a disk),
        ``e_floor`` (energy per disk below which a state counts as unjammed and relaxed),
        ``max_steps`` (FIRE budget per state), ``poly_width``, ``p_jam`` (virial pressure
        above which a state counts as jammed), ``dr_threshold``, ``dt_max``.
    """

    def __init__(self, n: int, dist: str = "poly", potential: str = "harmonic", seed: int = 0, *,
                 settings: ProtocolSettings | None = None, **overrides):
        overrides = {k: v for k, v in overrides.items() if v is not None}
        s = (settings or ProtocolSettings()).replace(n=int(n), dist=dist, potential=potential, **overrides)
        self.settings = s
        self.n, self.dist, self.potential = s.n, s.dist, s.potential
        self.alpha = POTENTIALS[s.potential]
        self.seed = int(seed)
        self.periodic = bool(s.periodic)
        x64 = bool(jax.config.jax_enable_x64)
        if not x64:
            warnings.warn("photojax.jamming: float64 is off (jax_enable_x64); tolerances are relaxed to "
                          "float32 precision. Enable x64 for jamming-point studies.", stacklevel=2)
        self.ftol, self.e_floor, self.p_jam = _tolerances(s, x64)
        self.max_steps = int(s.max_steps)
        self.rng = np.random.default_rng(self.seed)
        self.d0 = sample_diameters(self.n, s.dist, self.rng, s.poly_width)
        _, dmax = _dist_params(s.dist, s.poly_width)
        self._m2 = float(np.mean(self.d0 ** 2))
        # cutoff from a deterministic bound (mean(d^2) >= 0.95 for every sample) so that all
        # seeds of one N share one compiled system
        self.cutoff = float(round(dmax * math.sqrt(4 * PHI_CAP / (math.pi * min(self._m2, 0.95))) * 1.0001, 4))
        self.dtype = _dtype()
        self.c = kernels(self.n, self.alpha, self.periodic, self.cutoff, float(s.dr_threshold),
                         jnp.dtype(self.dtype).name, float(s.dt_max))
        self.L = self.c.box
        self._nbrs = None

    @classmethod
    def from_settings(cls, settings: ProtocolSettings, seed: int = 0) -> "JammingSystem":
        """The sample ``seed`` of the study ``settings``."""
        return cls(settings.n, settings.dist, settings.potential, seed, settings=settings)

    # -- geometry ---------------------------------------------------------------------

    def diameters(self, phi: float) -> np.ndarray:
        """Internal diameters at packing fraction phi (box side sqrt(N))."""
        if not (0 < phi <= PHI_CAP):
            raise ValueError(f"phi must be in (0, {PHI_CAP}], got {phi}")
        s = math.sqrt(4 * phi * self.L ** 2 / (math.pi * self.n * self._m2))
        return self.d0 * s

    def random_positions(self, phi: float | None = None) -> np.ndarray:
        """Uniform random centres (an infinite-temperature configuration)."""
        if self.periodic:
            return self.rng.uniform(0, self.L, (self.n, 2))
        r = self.d0.max() if phi is None else self.diameters(phi).max() / 2
        return self.rng.uniform(r, self.L - r, (self.n, 2))

    def scale(self, phi: float) -> float:
        """Internal length per output length unit at phi."""
        return math.sqrt(4 * phi * self.L ** 2 / (math.pi * self.n * self._m2))

    # -- minimisation -----------------------------------------------------------------

    def place(self, R, phi: float):
        """Internal diameters at phi and R wrapped into the box (periodic) or clipped to keep
        every disk at least half inside (walls). Returns ``(R, diam)`` as device arrays."""
        diam = jnp.asarray(self.diameters(phi), self.dtype)
        R = jnp.asarray(R, self.dtype)
        R = jnp.mod(R, self.L) if self.periodic else jnp.clip(R, diam[:, None] / 2 * 0.5, self.L - diam[:, None] / 2 * 0.5)
        return R, diam

    def refresh_neighbors(self, R) -> None:
        """Update the sample's neighbour list to R (allocate it first, or again on overflow)."""
        if self._nbrs is None:
            self._nbrs = self.c.neighbor_fn.allocate(R)
        else:
            self._nbrs = self._nbrs.update(R)
            if bool(self._nbrs.did_buffer_overflow):
                self._nbrs = self.c.neighbor_fn.allocate(R)

    def outcome(self, R0, Rn, steps: int, fmax, e):
        """Internal positions and :class:`Relaxation` (internal units) of a finished FIRE run
        that started at R0: DIVERGED (positions R0) on non-finite values, else CONVERGED or
        MAX_STEPS."""
        fmax, e, Rn = float(fmax), float(e), np.asarray(Rn)
        if not (np.isfinite(fmax) and np.isfinite(e) and np.all(np.isfinite(Rn))):
            return np.asarray(R0), Relaxation(steps, fmax, e, RelaxStatus.DIVERGED)
        ok = fmax <= self.ftol or e <= self.e_floor * self.n
        return Rn, Relaxation(steps, fmax, e, RelaxStatus.CONVERGED if ok else RelaxStatus.MAX_STEPS)

    def relax(self, R, phi: float, *, max_steps: int | None = None):
        """FIRE-minimise internal positions R at phi. Returns ``(R, Relaxation)`` (internal
        units); a neighbour-list overflow reallocates the list and reruns the state (up to
        4 times, then ``OVERFLOW``)."""
        R, diam = self.place(R, phi)
        budget = int(self.max_steps if max_steps is None else max_steps)
        steps_total = 0
        for attempt in range(4):
            self.refresh_neighbors(R)
            Rn, nb, steps, fmax, e = self.c.relax(R, self._nbrs, diam, budget, self.ftol, self.e_floor)
            steps_total += int(steps)
            if bool(nb.did_buffer_overflow):  # reallocate and restart this state
                self._nbrs = self.c.neighbor_fn.allocate(R, extra_capacity=16 * (attempt + 1))
                continue
            self._nbrs = nb
            return self.outcome(R, Rn, steps_total, fmax, e)
        return np.asarray(R), Relaxation(steps_total, float("nan"), float("nan"), RelaxStatus.OVERFLOW)

    def state(self, R, phi: float, relaxation: Relaxation = Relaxation()) -> JammingState:
        """Analyse internal positions R at phi into a :class:`JammingState` (output units);
        ``relaxation`` in internal units."""
        sc = self.scale(phi)
        rx = relaxation._replace(max_force=relaxation.max_force * sc)
        return make_state(np.asarray(R) / sc, self.diameters(phi) / 2 / sc, np.array([self.L, self.L]) / sc,
                          periodic=self.periodic, potential=self.potential, relaxation=rx, seed=self.seed,
                          min_force=100 * self.ftol * sc)

    def minimize(self, R, phi: float, **kw) -> tuple[np.ndarray, JammingState]:
        """Relax then analyse: ``(internal R, JammingState)``."""
        R, rx = self.relax(R, phi, **kw)
        return R, self.state(R, phi, rx)

    def jammed(self, st: JammingState) -> bool:
        """The state's virial pressure exceeds ``p_jam``."""
        return bool(st.pressure > self.p_jam)


def _pad_neighbors(nb, occ, cap, n, ref):
    """Give a neighbour list the common capacity and static metadata of the batch (padding
    entries hold the sentinel index n; the cell-list functions of lists built for the same
    box and cutoff are interchangeable)."""
    idx = nb.idx
    if idx.shape[-1] < occ:
        pad = jnp.full(idx.shape[:-1] + (occ - idx.shape[-1],), n, idx.dtype)
        idx = jnp.concatenate([idx, pad], -1)
    return dataclasses.replace(nb, idx=idx, max_occupancy=int(occ), cell_list_capacity=cap,
                               cell_list_fn=ref.cell_list_fn, cell_size=ref.cell_size)


def minimize_batch(systems, reqs, B: int):
    """Minimise ``reqs[i] = (R, phi)`` of ``systems[i]`` together (padded to B samples so one
    compiled function serves every call); returns ``[(R, JammingState)]``."""
    s0 = systems[0]
    k = len(systems)
    Rs, ds = [], []
    for sysm, (R, phi) in zip(systems, reqs):
        R, diam = sysm.place(R, phi)
        sysm.refresh_neighbors(R)
        Rs.append(R)
        ds.append(diam)
    nbs = [s._nbrs for s in systems]
    occ = max(int(nb.idx.shape[-1]) for nb in nbs)
    caps = [nb.cell_list_capacity for nb in nbs]
    cap = None if any(c is None for c in caps) else max(caps)
    nbs = [_pad_neighbors(nb, occ, cap, s0.n, nbs[0]) for nb in nbs]
    order = list(range(k)) + [0] * (B - k)
    stack = lambda xs: jax.tree_util.tree_map(lambda *a: jnp.stack(a), *[xs[i] for i in order])  # noqa: E731
    active = jnp.asarray([True] * k + [False] * (B - k))
    Rn, nb, steps, fmax, e = s0.c.relax_batch(stack(Rs), stack(nbs), stack(ds), active, s0.max_steps, s0.ftol,
                                              s0.e_floor)
    out = []
    for i, (sysm, (R0, phi)) in enumerate(zip(systems, reqs)):
        nbi = jax.tree_util.tree_map(lambda a: a[i], nb)
        if bool(nbi.did_buffer_overflow):  # rare: redo this one alone (it reallocates)
            sysm._nbrs = sysm.c.neighbor_fn.allocate(Rs[i], extra_capacity=16)
            out.append(sysm.minimize(R0, phi))
            continue
        sysm._nbrs = nbi
        Ri, rx = sysm.outcome(Rs[i], Rn[i], int(steps[i]), fmax[i], e[i])
        out.append((Ri, sysm.state(Ri, phi, rx)))
    return out
