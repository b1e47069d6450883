"""Frictionless soft-disk jamming with jax-md: states, protocols, the ``photojax jamming`` CLI.

Model (O'Hern et al. 2003 conventions, as in ``jax_md.energy.soft_sphere``)::

    U_ij = eps / a * (1 - r_ij / s_ij)^a   for r_ij < s_ij = (d_i + d_j) / 2

with ``a = 2`` (``"harmonic"``: linear force law) or ``a = 5/2`` (``"hertz"``). The normal
force is ``f = eps / s (delta / s)^(a - 1)``, ``delta = s - r`` the overlap. Walls (``periodic=False``:
a square box ``[0, L]^2``) are an external potential of the same form on each disk, ``U = eps / a (delta_w / d_i)^a`` with
``delta_w`` the disk's overlap with the wall.

Units of every returned :class:`JammingState`: lengths in units of the distribution's mean
diameter (``mean(d) = 1``), energies in ``eps``, forces in ``eps / d``, pressure (trace of the
stress, compressive positive, as in REFERENCE.md) in ``eps / d^2``.

Internally the box is fixed (side ``sqrt(N)``) and a change of packing fraction scales all
diameters: this *is* the affine rescaling of positions of the decompression protocol (up to
the unit of length), and it keeps every shape and every compiled function identical across
phi steps and across seeds of the same N.

Minimisation: ``jax_md.minimize.fire_descent`` inside one jitted ``lax.while_loop`` (neighbour-list
updates inside the loop, overflow checked afterwards and the list reallocated and the state
rerun), run on ``(FORCE_SCALE F, FORCE_SCALE m)`` (identical dynamics; it keeps jax-md's
``+1e-6`` regularisation of ``|F|`` negligible at tiny forces), stopped when
the largest net force on a disk is below ``ftol`` (absolute, ``eps / d``), or when the energy
per disk is below ``e_floor`` (an unjammed state: no force-bearing network). States that hit
``max_steps`` or diverge are returned with ``converged = False`` and a :class:`RelaxStatus`
code, never silently.
"""
from __future__ import annotations

import argparse
import functools
import json
import math
import time
import warnings
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from photojax.scene import NONE, WALL, Contacts, Disks, Forces

POTENTIALS = {"harmonic": 2.0, "hertz": 2.5}
DISTRIBUTIONS = ("exp", "bidisperse", "poly")
PHI_CAP = 0.97  #: the largest packing fraction a system is built for (neighbour cutoff)


class RelaxStatus:
    """Result codes of one energy minimisation."""

    CONVERGED = 0  #: max net force < ftol (or energy per disk < e_floor: unjammed)
    MAX_STEPS = 1  #: step budget exhausted before the tolerance
    DIVERGED = 2  #: non-finite positions or energy
    OVERFLOW = 3  #: neighbour list overflowed repeatedly (could not reallocate)
    NAMES = {0: "converged", 1: "max_steps", 2: "diverged", 3: "overflow"}

    @staticmethod
    def name(code) -> str:
        return RelaxStatus.NAMES.get(int(code), f"unknown({int(code)})")


class JammingState(NamedTuple):
    """One energy-minimised packing (host numpy arrays; units in the module docstring).

    Attributes:
      positions: (N, 2) disk centres ``(x, y)`` in ``[0, Lx) x [0, Ly)``.
      radii: (N,).
      box: (2,) ``(Lx, Ly)``.
      phi: packing fraction.
      periodic: periodic box (True) or walls at ``0`` and ``L`` (False).
      potential: ``"harmonic"`` or ``"hertz"``.
      energy: total energy (eps).
      pressure: virial pressure ``tr(sigma)``, ``sigma = (1/A) sum_c f r n n`` (+ walls).
      stress: (2, 2) virial stress tensor (compressive positive).
      wall_pressure: ``F_x / Ly + F_y / Lx`` from the force on the walls at ``x = Lx`` and
        ``y = Ly`` (NaN for a periodic box).
      max_force: largest net force on a disk at the end.
      converged: minimisation reached its tolerance.
      status: :class:`RelaxStatus` code.
      steps: FIRE steps taken.
      pairs: (M, 2) int, contact ``(i, j)`` with ``i < j`` for disk pairs, ``j = WALL`` for walls.
      overlaps: (M,) ``delta``.
      normals: (M, 2) unit vector from disk i to its partner (to the wall for walls).
      normal_force: (M,) ``f >= 0`` (repulsive); the force on ``i`` is ``-f n``, on ``j`` ``+f n``.
      disks: :class:`photojax.Disks` (centres, radii; same units).
      contacts: :class:`photojax.Contacts` (beta in image coordinates: x right, y down).
      forces: :class:`photojax.Forces` (frictionless: ``alpha = 0``, ``f`` = normal force).
      lever: (N, K) distance from the centre to the contact point (lens chord / wall).
      seed: the sample's seed.
    """

    positions: np.ndarray
    radii: np.ndarray
    box: np.ndarray
    phi: float
    periodic: bool
    potential: str
    energy: float
    pressure: float
    stress: np.ndarray
    wall_pressure: float
    max_force: float
    converged: bool
    status: int
    steps: int
    pairs: np.ndarray
    overlaps: np.ndarray
    normals: np.ndarray
    normal_force: np.ndarray
    disks: Disks
    contacts: Contacts
    forces: Forces
    lever: np.ndarray
    seed: int = 0


# --------------------------------------------------------------------------- sizes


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


# --------------------------------------------------------------------------- system


class _Compiled(NamedTuple):
    neighbor_fn: object
    relax: object  # jitted (R, nbrs, diam, max_steps, ftol, e_floor) -> (R, nbrs, steps, fmax, energy)
    energy: object  # jitted (R, nbrs, diam) -> E
    box: float
    cutoff: float
    force: object  # jitted (R, nbrs, diam) -> (N, 2)
    relax_batch: object  # jitted, leading batch axis on R, nbrs, diam (+ active mask)


def _dtype():
    return jnp.float64 if jax.config.jax_enable_x64 else jnp.float32


FORCE_SCALE = 1e8  #: FIRE runs on (c F, c m): same dynamics, keeps jax-md's |F| floor (1e-3) irrelevant


@functools.lru_cache(maxsize=32)
def _compiled(n: int, alpha: float, periodic: bool, cutoff: float, dr_threshold: float, dtype_name: str,
              dt_start: float, dt_max: float) -> _Compiled:
    """Build (once per shape/physics key) the jax-md space, neighbour list, energy and the jitted
    FIRE loop. Seeds and phi steps of the same N share these compiled functions.

    The pair energy is ``jax_md.energy.soft_sphere_neighbor_list`` (the neighbour-list form
    of ``soft_sphere_pair``) on an OrderedSparse list, per-particle diameters passed as the
    dynamic ``sigma`` (pair value ``(d_i + d_j) / 2``); forces by autodiff. (A hand-written
    Dense force kernel was measured 2-4x slower on this CPU.)
    """
    from jax_md import energy, minimize, partition, quantity, space

    dtype = jnp.dtype(dtype_name)
    L = float(math.sqrt(n))
    if periodic:
        displacement, shift = space.periodic(jnp.asarray(L, dtype))
    else:
        displacement, shift = space.free()
    neighbor_fn = partition.neighbor_list(displacement, jnp.asarray(L, dtype), cutoff, dr_threshold,
                                          capacity_multiplier=1.3, format=partition.OrderedSparse)
    _, nl_energy = energy.soft_sphere_neighbor_list(displacement, jnp.asarray(L, dtype), sigma=jnp.ones((n,), dtype),
                                                    alpha=jnp.asarray(alpha, dtype), dr_threshold=dr_threshold,
                                                    format=partition.OrderedSparse)

    def total_energy(R, neighbor, sigma):
        e = nl_energy(R, neighbor=neighbor, sigma=sigma)
        if not periodic:
            e = e + wall_energy(R, sigma, L, alpha)
        return e

    total_force = quantity.force(total_energy)

    def scaled_force(R, neighbor, sigma):
        return FORCE_SCALE * total_force(R, neighbor, sigma)

    def relax(R, nbrs, diam, max_steps, ftol, e_floor):
        init_fn, apply_fn = minimize.fire_descent(scaled_force, shift, dt_start=dt_start, dt_max=dt_max)
        st = init_fn(R, mass=jnp.asarray(FORCE_SCALE, R.dtype), neighbor=nbrs, sigma=diam)

        def fmax_of(F):
            return jnp.sqrt(jnp.max(jnp.sum(F * F, -1))) / FORCE_SCALE

        def cond(c):
            st, nb, i, fm, e = c
            ok = jnp.isfinite(fm) & ~jnp.asarray(nb.did_buffer_overflow, bool)
            return ok & (i < max_steps) & (fm > ftol) & (e > e_floor * n)

        def body(c):
            st, nb, i, _, e = c
            st = apply_fn(st, neighbor=nb, sigma=diam)
            nb = nb.update(st.position)
            # every 64 steps evaluate the energy for the unjammed early exit
            e = jax.lax.cond(i % 64 == 63, lambda: total_energy(st.position, nb, diam), lambda: e)
            return st, nb, i + 1, fmax_of(st.force), e

        c = (st, nbrs, jnp.asarray(0), fmax_of(st.force), jnp.asarray(jnp.inf, R.dtype))
        st, nb, i, _, _ = jax.lax.while_loop(cond, body, c)
        F = total_force(st.position, nb, diam)
        return st.position, nb, i, jnp.sqrt(jnp.max(jnp.sum(F * F, -1))), total_energy(st.position, nb, diam)

    threshold_sq = (dr_threshold / 2.0) ** 2

    def relax_batch(R, nbrs, diam, active, max_steps, ftol, e_floor):
        """B samples at once (leading axis); per-sample convergence, frozen once done. The
        neighbour lists are rebuilt (all of them, inside one scalar ``cond``) only on the
        steps where some sample moved more than ``dr_threshold / 2``."""
        init_fn, apply_fn = minimize.fire_descent(scaled_force, shift, dt_start=dt_start, dt_max=dt_max)
        st = jax.vmap(lambda r, nb, d: init_fn(r, mass=jnp.asarray(FORCE_SCALE, R.dtype), neighbor=nb, sigma=d))(
            R, nbrs, diam)
        dmetric = jax.vmap(displacement)

        def fmax_b(F):
            return jnp.sqrt(jnp.max(jnp.sum(F * F, -1), -1)) / FORCE_SCALE

        def overflow_b(nb):
            return jnp.asarray(jax.vmap(lambda x: x.did_buffer_overflow)(nb), bool)

        def act_of(fm, e, nb, i):
            return active & jnp.isfinite(fm) & ~overflow_b(nb) & (fm > ftol) & (e > e_floor * n) & (i < max_steps)

        def cond(c):
            st, nb, i, fm, e, k = c
            return jnp.any(act_of(fm, e, nb, i))

        def body(c):
            st, nb, i, fm, e, k = c
            act = act_of(fm, e, nb, i)
            new = jax.vmap(lambda x, b, d: apply_fn(x, neighbor=b, sigma=d))(st, nb, diam)
            st = jax.tree_util.tree_map(
                lambda a, b: jnp.where(act.reshape(act.shape + (1,) * (a.ndim - 1)), a, b), new, st)
            moved = jax.vmap(lambda p, q: jnp.max(jnp.sum(dmetric(p, q) ** 2, -1)))(st.position, nb.reference_position)
            nb = jax.lax.cond(jnp.any(moved > threshold_sq),
                              lambda: jax.vmap(lambda p, b: b.update(p))(st.position, nb), lambda: nb)
            e = jax.lax.cond(i % 64 == 63, lambda: jax.vmap(total_energy)(st.position, nb, diam), lambda: e)
            return st, nb, i + 1, fmax_b(st.force), e, k + act.astype(k.dtype)

        B = R.shape[0]
        c = (st, nbrs, jnp.asarray(0), fmax_b(st.force), jnp.full((B,), jnp.inf, R.dtype), jnp.zeros((B,), jnp.int32))
        st, nb, i, _, _, k = jax.lax.while_loop(cond, body, c)
        F = jax.vmap(total_force)(st.position, nb, diam)
        return (st.position, nb, k, jnp.sqrt(jnp.max(jnp.sum(F * F, -1), -1)),
                jax.vmap(total_energy)(st.position, nb, diam))

    return _Compiled(neighbor_fn, jax.jit(relax), jax.jit(total_energy), L, cutoff,
                     jax.jit(total_force), jax.jit(relax_batch))


def wall_energy(R, diam, L, alpha, epsilon=1.0):
    """External wall potential of a square box ``[0, L]^2`` (same law as the pair contacts,
    with the disk diameter as the length scale)."""
    r = diam[:, None] / 2
    d = jnp.concatenate([r - R, R + r - L], -1)  # overlaps with x=0, y=0, x=L, y=L
    d = jnp.maximum(d, 0.0) / diam[:, None]
    return epsilon / alpha * jnp.sum(d ** alpha)


class JammingSystem:
    """N frictionless disks of one sample (diameters fixed), in a periodic box or with walls.

    Args:
      n: number of disks.
      dist: ``"exp"``, ``"bidisperse"`` or ``"poly"`` (see :func:`sample_diameters`).
      potential: ``"harmonic"`` or ``"hertz"``.
      seed: the sample's seed (diameters and initial positions).
      periodic: periodic box (default) or walls.
      ftol: force tolerance (``eps / d``, largest net force on a disk).
      e_floor: energy per disk below which a state counts as unjammed and relaxed.
      max_steps: FIRE budget per state.
      poly_width: half width of the uniform diameter distribution for ``"poly"``.
      p_jam: virial pressure above which a state counts as jammed.
    """

    def __init__(self, n: int, dist: str = "poly", potential: str = "harmonic", seed: int = 0, *,
                 periodic: bool = True, ftol: float | None = None, e_floor: float | None = None,
                 max_steps: int = 50_000, poly_width: float = 0.2, p_jam: float | None = None,
                 dr_threshold: float = 0.15, dt_max: float | None = None):
        if potential not in POTENTIALS:
            raise ValueError(f"potential must be one of {sorted(POTENTIALS)}, got {potential!r}")
        if dist not in DISTRIBUTIONS:
            raise ValueError(f"dist must be one of {DISTRIBUTIONS}, got {dist!r}")
        self.n = int(n)
        self.dist = dist
        self.potential = potential
        self.alpha = POTENTIALS[potential]
        self.seed = int(seed)
        self.periodic = bool(periodic)
        x64 = bool(jax.config.jax_enable_x64)
        if not x64:
            warnings.warn("photojax.jamming: float64 is off (jax_enable_x64); tolerances are relaxed to "
                          "float32 precision. Enable x64 for jamming-point studies.", stacklevel=2)
        hertz = potential == "hertz"
        self.ftol = float(ftol if ftol is not None else ((1e-13 if hertz else 1e-12) if x64 else 1e-5))
        self.e_floor = float(e_floor if e_floor is not None else (1e-30 if x64 else 1e-14))
        self.p_jam = float(p_jam if p_jam is not None else ((1e-11 if hertz else 1e-9) if x64 else 1e-4))
        self.max_steps = int(max_steps)
        self.rng = np.random.default_rng(self.seed)
        self.d0 = sample_diameters(self.n, dist, self.rng, poly_width)
        _, dmax = _dist_params(dist, poly_width)
        self._m2 = float(np.mean(self.d0 ** 2))
        # cutoff from a deterministic bound (mean(d^2) >= 0.95 for every sample) so that all
        # seeds of one N share one compiled system
        self.cutoff = float(round(dmax * math.sqrt(4 * PHI_CAP / (math.pi * min(self._m2, 0.95))) * 1.0001, 4))
        self.dtype = _dtype()
        dtm = dt_max if dt_max is not None else 0.5
        self.c = _compiled(self.n, self.alpha, self.periodic, self.cutoff, float(dr_threshold),
                           jnp.dtype(self.dtype).name, 0.05, float(dtm))
        self.L = self.c.box
        self._nbrs = None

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

    # -- minimisation -----------------------------------------------------------------

    def relax(self, R, phi: float, *, max_steps: int | None = None):
        """FIRE-minimise internal positions R at phi. Returns ``(R, steps, fmax, energy, status)``
        (internal units)."""
        diam = jnp.asarray(self.diameters(phi), self.dtype)
        R = jnp.asarray(R, self.dtype)
        if not self.periodic:
            lo = diam[:, None] / 2 * 0.5
            R = jnp.clip(R, lo, self.L - lo)
        else:
            R = jnp.mod(R, self.L)
        budget = int(self.max_steps if max_steps is None else max_steps)
        steps_total = 0
        for attempt in range(4):
            if self._nbrs is None:
                self._nbrs = self.c.neighbor_fn.allocate(R)
            else:
                self._nbrs = self._nbrs.update(R)
                if bool(self._nbrs.did_buffer_overflow):
                    self._nbrs = self.c.neighbor_fn.allocate(R)
            Rn, nb, steps, fmax, e = self.c.relax(R, self._nbrs, diam, budget, self.ftol, self.e_floor)
            steps_total += int(steps)
            if bool(nb.did_buffer_overflow):  # reallocate and restart this state
                self._nbrs = self.c.neighbor_fn.allocate(R, extra_capacity=16 * (attempt + 1))
                continue
            self._nbrs = nb
            fmax, e = float(fmax), float(e)
            if not (np.isfinite(fmax) and np.isfinite(e) and bool(jnp.all(jnp.isfinite(Rn)))):
                return np.asarray(R), steps_total, fmax, e, RelaxStatus.DIVERGED
            ok = fmax <= self.ftol or e <= self.e_floor * self.n
            return np.asarray(Rn), steps_total, fmax, e, (RelaxStatus.CONVERGED if ok else RelaxStatus.MAX_STEPS)
        return np.asarray(R), steps_total, float("nan"), float("nan"), RelaxStatus.OVERFLOW

    def state(self, R, phi: float, *, steps=0, fmax=float("nan"), energy=float("nan"),
              status=RelaxStatus.CONVERGED) -> JammingState:
        """Analyse internal positions R at phi into a :class:`JammingState` (output units)."""
        return make_state(np.asarray(R) / self._scale(phi), self.diameters(phi) / 2 / self._scale(phi),
                          np.array([self.L, self.L]) / self._scale(phi), periodic=self.periodic,
                          potential=self.potential, steps=steps, max_force=fmax * self._scale(phi),
                          energy=energy, status=status, seed=self.seed, min_force=100 * self.ftol * self._scale(phi))

    def _scale(self, phi):
        return math.sqrt(4 * phi * self.L ** 2 / (math.pi * self.n * self._m2))

    def minimize(self, R, phi: float, **kw) -> tuple[np.ndarray, JammingState]:
        """Relax then analyse: ``(internal R, JammingState)``."""
        R, steps, fmax, e, status = self.relax(R, phi, **kw)
        return R, self.state(R, phi, steps=steps, fmax=fmax, energy=e, status=status)

    def jammed(self, st: JammingState) -> bool:
        return bool(st.pressure > self.p_jam)


# --------------------------------------------------------------------------- analysis of a state


def _pairs_periodic(pos, radii, box, periodic):
    from scipy.spatial import cKDTree

    rmax = 2 * float(radii.max())
    if periodic:
        tree = cKDTree(np.mod(pos, box), boxsize=box)
    else:
        tree = cKDTree(pos)
    pairs = tree.query_pairs(rmax, output_type="ndarray")
    if len(pairs) == 0:
        return np.zeros((0, 2), np.int64), np.zeros((0, 2)), np.zeros(0)
    dr = pos[pairs[:, 1]] - pos[pairs[:, 0]]
    if periodic:
        dr -= box * np.round(dr / box)
    r = np.sqrt(np.sum(dr * dr, -1))
    keep = r < radii[pairs[:, 0]] + radii[pairs[:, 1]]
    return pairs[keep], dr[keep], r[keep]


def _force_law(delta, sig, a, epsilon=1.0):
    return epsilon / sig * (np.maximum(delta, 0.0) / sig) ** (a - 1)


def make_state(positions, radii, box, *, periodic=True, potential="harmonic", epsilon=1.0, steps=0,
               max_force=float("nan"), energy=float("nan"), status=RelaxStatus.CONVERGED, seed=0,
               min_force: float = 0.0) -> JammingState:
    """Contacts, forces, stress and the photojax pytrees of a packing (host, numpy).

    Contacts are overlapping pairs (and disk-wall overlaps) whose force exceeds ``min_force``
    (a state relaxed to a net-force tolerance ``ftol`` cannot resolve smaller forces:
    :class:`JammingSystem` uses ``min_force = 100 ftol``)."""
    pos = np.asarray(positions, float)
    radii = np.asarray(radii, float)
    box = np.asarray(box, float).reshape(2)
    n = len(radii)
    a = POTENTIALS[potential]
    pairs, dr, r = _pairs_periodic(pos, radii, box, periodic)
    sig = radii[pairs[:, 0]] + radii[pairs[:, 1]]
    delta = sig - r
    f = _force_law(delta, sig, a, epsilon)
    keep = f > min_force
    pairs, dr, r, sig, delta, f = pairs[keep], dr[keep], r[keep], sig[keep], delta[keep], f[keep]
    nrm = dr / r[:, None]
    # lens chord: distance from centre i (and j) to the contact point; a_i + a_j = r
    li = (r * r + radii[pairs[:, 0]] ** 2 - radii[pairs[:, 1]] ** 2) / (2 * r)
    lj = r - li
    # walls
    wi, wn, wd, wl = [], [], [], []
    if not periodic:
        d = 2 * radii
        for axis in (0, 1):
            for side, sgn in ((0.0, -1.0), (box[axis], 1.0)):
                dist = np.abs(pos[:, axis] - side)
                ov = radii - dist
                hit = np.nonzero(ov > 0)[0]
                nv = np.zeros((len(hit), 2))
                nv[:, axis] = sgn
                wi.append(hit)
                wn.append(nv)
                wd.append(ov[hit])
                wl.append(dist[hit])
        wi = np.concatenate(wi).astype(np.int64)
        wn = np.concatenate(wn)
        wd = np.concatenate(wd)
        wl = np.concatenate(wl)
        wf = _force_law(wd, d[wi], a, epsilon)
        keep = wf > min_force
        wi, wn, wd, wl, wf = wi[keep], wn[keep], wd[keep], wl[keep], wf[keep]
    else:
        wi = np.zeros(0, np.int64)
        wn = np.zeros((0, 2))
        wd = np.zeros(0)
        wl = np.zeros(0)
        wf = np.zeros(0)
    area = box[0] * box[1]
    stress = np.einsum("m,m,mi,mj->ij", f, r, nrm, nrm) + np.einsum("m,m,mi,mj->ij", wf, wl, wn, wn)
    stress = stress / area
    if not periodic:
        Fx = wf[(wn[:, 0] > 0)].sum()
        Fy = wf[(wn[:, 1] > 0)].sum()
        wall_p = Fx / box[1] + Fy / box[0]
    else:
        wall_p = float("nan")
    # per-disk padded contact lists
    all_i = np.concatenate([pairs[:, 0], pairs[:, 1], wi])
    all_p = np.concatenate([pairs[:, 1], pairs[:, 0], np.full(len(wi), WALL)])
    all_n = np.concatenate([nrm, -nrm, wn])
    all_f = np.concatenate([f, f, wf])
    all_l = np.concatenate([li, lj, wl])
    order = np.argsort(all_i, kind="stable")
    counts = np.bincount(all_i, minlength=n)
    K = max(int(counts.max()) if len(all_i) else 1, 1)
    slot = np.arange(len(all_i)) - np.repeat(np.cumsum(counts) - counts, counts)
    rows = all_i[order]
    beta = np.zeros((n, K))
    mask = np.zeros((n, K), bool)
    partner = np.full((n, K), NONE, np.int32)
    fk = np.zeros((n, K))
    lever = np.zeros((n, K))
    beta[rows, slot] = np.arctan2(all_n[order, 1], all_n[order, 0])
    mask[rows, slot] = True
    partner[rows, slot] = all_p[order]
    fk[rows, slot] = all_f[order]
    lever[rows, slot] = all_l[order]
    allpairs = np.concatenate([pairs, np.stack([wi, np.full(len(wi), WALL)], -1)]).astype(np.int64)
    return JammingState(
        positions=pos, radii=radii, box=box, phi=float(np.pi * np.sum(radii ** 2) / area), periodic=bool(periodic),
        potential=potential, energy=float(energy), pressure=float(np.trace(stress)), stress=stress,
        wall_pressure=float(wall_p), max_force=float(max_force), converged=bool(status == RelaxStatus.CONVERGED),
        status=int(status), steps=int(steps), pairs=allpairs, overlaps=np.concatenate([delta, wd]),
        normals=np.concatenate([nrm, wn]), normal_force=np.concatenate([f, wf]),
        disks=Disks(pos, radii), contacts=Contacts(beta, mask, partner), forces=Forces(fk, np.zeros_like(fk)),
        lever=lever, seed=int(seed))


# --------------------------------------------------------------------------- batched minimisation


def _pad_neighbors(nb, occ, cap, n, ref):
    """Give a neighbour list the common capacity and static metadata of the batch (padding
    entries hold the sentinel index n; the cell-list functions of lists built for the same
    box and cutoff are interchangeable)."""
    import dataclasses as dc

    idx = nb.idx
    if idx.shape[-1] < occ:
        pad = jnp.full(idx.shape[:-1] + (occ - idx.shape[-1],), n, idx.dtype)
        idx = jnp.concatenate([idx, pad], -1)
    return dc.replace(nb, idx=idx, max_occupancy=int(occ), cell_list_capacity=cap, cell_list_fn=ref.cell_list_fn,
                      cell_size=ref.cell_size)


def _minimize_batch(systems, reqs, B):
    """Minimise ``reqs[i] = (R, phi)`` of ``systems[i]`` together (padded to B samples so one
    compiled function serves every call); returns ``[(R, JammingState)]``."""
    s0 = systems[0]
    k = len(systems)
    Rs, ds = [], []
    for sysm, (R, phi) in zip(systems, reqs):
        diam = jnp.asarray(sysm.diameters(phi), sysm.dtype)
        R = jnp.asarray(R, sysm.dtype)
        R = jnp.mod(R, sysm.L) if sysm.periodic else jnp.clip(R, diam[:, None] / 4, sysm.L - diam[:, None] / 4)
        if sysm._nbrs is None:
            sysm._nbrs = sysm.c.neighbor_fn.allocate(R)
        else:
            nb = sysm._nbrs.update(R)
            sysm._nbrs = sysm.c.neighbor_fn.allocate(R) if bool(nb.did_buffer_overflow) else nb
        Rs.append(R)
        ds.append(diam)
    nbs = [s._nbrs for s in systems]
    occ = max(int(nb.idx.shape[-1]) for nb in nbs)
    caps = [nb.cell_list_capacity for nb in nbs]
    cap = None if any(c is None for c in caps) else max(caps)
    nbs = [_pad_neighbors(nb, occ, cap, s0.n, nbs[0]) for nb in nbs]
    order = list(range(k)) + [0] * (B - k)
    stack = lambda xs: jax.tree_util.tree_map(lambda *a: jnp.stack(a), *[xs[i] for i in order])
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
        fm, ee, Ri = float(fmax[i]), float(e[i]), np.asarray(Rn[i])
        if not (np.isfinite(fm) and np.isfinite(ee) and np.all(np.isfinite(Ri))):
            status, Ri = RelaxStatus.DIVERGED, np.asarray(Rs[i])
        else:
            ok = fm <= sysm.ftol or ee <= sysm.e_floor * sysm.n
            status = RelaxStatus.CONVERGED if ok else RelaxStatus.MAX_STEPS
        out.append((Ri, sysm.state(Ri, phi, steps=int(steps[i]), fmax=fm, energy=ee, status=status)))
    return out


# --------------------------------------------------------------------------- protocols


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


def default_offsets(n_fine: int = 20, lo: float = 2e-5, hi: float = 1e-2) -> np.ndarray:
    """Log-spaced ``phi - phi_c`` targets of the fine part of a sweep (descending)."""
    return np.geomspace(hi, lo, int(n_fine))


def sweep(system: JammingSystem, **kw) -> Sweep:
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

    Keywords: ``protocol="decompress", phi_max=0.86, phi_min=0.80, coarse_step=0.01,
    offsets=default_offsets(), below=(1e-4, 1e-3, 3e-3, 1e-2), phi_tol=1e-5, max_trials=40,
    progress=None`` (``progress(state, tag)`` is called for every kept state).
    """
    gen = _sweep_gen(system, **kw)
    try:
        req = next(gen)
        while True:
            req = gen.send(system.minimize(*req))
    except StopIteration as stop:
        return stop.value


def sweep_batch(systems, **kw) -> list:
    """:func:`sweep` for several samples of the same N and potential in lockstep: at every
    protocol step the pending minimisations of all samples run as one batched FIRE loop
    (``vmap`` over samples; per-step cost on a CPU is dominated by fixed overheads, so B
    samples cost far less than B sequential runs). Results are identical in kind to
    :func:`sweep` (each sample follows its own protocol path)."""
    systems = list(systems)
    if len(systems) == 1:
        return [sweep(systems[0], **kw)]
    key = {(s.n, s.alpha, s.periodic, s.cutoff, s.ftol, s.c) for s in systems}
    if len(key) != 1:
        raise ValueError("sweep_batch needs systems with the same n, potential, box type and tolerances")
    progress = kw.pop("progress", None)
    gens, reqs, results = [], [], [None] * len(systems)
    for i, s in enumerate(systems):
        cb = (lambda st, tag, _i=i: progress(_i, st, tag)) if progress is not None else None
        gens.append(_sweep_gen(s, progress=cb, **kw))
        reqs.append(next(gens[i]))
    active = list(range(len(systems)))
    while active:
        outs = _minimize_batch([systems[i] for i in active], [reqs[i] for i in active], len(systems))
        still = []
        for i, out in zip(active, outs):
            try:
                reqs[i] = gens[i].send(out)
                still.append(i)
            except StopIteration as stop:
                results[i] = stop.value
        active = still
    return results


def _sweep_gen(system: JammingSystem, *, protocol: str = "decompress", phi_max: float = 0.86, phi_min: float = 0.80,
          coarse_step: float = 0.01, offsets=None, below=(1e-4, 1e-3, 3e-3, 1e-2), phi_tol: float = 1e-5,
          max_trials: int = 40, progress=None) -> Sweep:
    """Generator form of :func:`sweep`: yields ``(R, phi)`` minimisation requests and
    receives ``(R, JammingState)``; returns the :class:`Sweep`."""
    if protocol not in ("decompress", "compress"):
        raise ValueError(f"protocol must be 'decompress' or 'compress', got {protocol!r}")
    if not (0 < phi_min < phi_max <= PHI_CAP):
        raise ValueError(f"need 0 < phi_min < phi_max <= {PHI_CAP}, got {phi_min}, {phi_max}")
    offsets = default_offsets() if offsets is None else np.sort(np.asarray(offsets, float))[::-1]
    t0 = time.perf_counter()
    states, tags = [], []
    counters = {"steps": 0, "n": 0}

    def run(R, phi):
        R2, st = yield (R, phi)  # the driver minimises (alone or in lockstep with other seeds)
        counters["steps"] += st.steps
        counters["n"] += 1
        if st.status != RelaxStatus.CONVERGED:
            warnings.warn(f"jamming: seed {system.seed} phi={phi:.6f} not converged "
                          f"({RelaxStatus.name(st.status)}, max force {st.max_force:.2e} > ftol {system.ftol:.1e})",
                          stacklevel=3)
        return R2, st

    def keep(st, tag):
        states.append(st)
        tags.append(tag)
        if progress is not None:
            progress(st, tag)

    def bisect(Ra, pa, Rb, pb, jammed_side_start):
        """pa jammed, pb unjammed. Trials start from the jammed (decompress) or the unjammed
        (compress) minimum; returns the final (Ra, pa, Rb, pb)."""
        for _ in range(max_trials):
            if abs(pa - pb) <= phi_tol:
                break
            mid = 0.5 * (pa + pb)
            Rm, st = yield from run(Ra if jammed_side_start else Rb, mid)
            if system.jammed(st):
                Ra, pa = Rm, mid
                if jammed_side_start:
                    keep(st, "bisect")
            else:
                Rb, pb = Rm, mid
                if not jammed_side_start:
                    keep(st, "bisect")
        return Ra, pa, Rb, pb

    a = system.alpha
    if protocol == "decompress":
        R, st = yield from run(system.random_positions(phi_max), phi_max)
        if not system.jammed(st):
            raise ValueError(f"phi_max={phi_max} is not jammed for this sample (P={st.pressure:.2e}); raise phi_max")
        keep(st, "quench")
        Rj, pj = R, phi_max
        phi = phi_max
        unj = None
        # coarse decompression while comfortably above the largest fine offset
        while True:
            est = _extrapolate_jamming(states, a)
            nxt = phi - coarse_step
            if est is not None and nxt - est < offsets[0] * 1.5:
                break
            if nxt <= phi_min:
                break
            R, st = yield from run(Rj, nxt)
            phi = nxt
            if system.jammed(st):
                keep(st, "coarse")
                Rj, pj = R, phi
            else:
                unj = (R, phi, st)
                break
        if unj is None:
            for d in offsets:
                est = _extrapolate_jamming(states, a)
                if est is None:
                    break
                target = est + d
                if target >= pj - 0.25 * d or target <= est:
                    continue
                R, st = yield from run(Rj, target)
                if system.jammed(st):
                    keep(st, "fine")
                    Rj, pj = R, target
                else:
                    unj = (R, target, st)
                    break
        if unj is None:  # step down until unjammed
            dstep = offsets[-1]
            for _ in range(max_trials):
                R, st = yield from run(Rj, pj - dstep)
                if system.jammed(st):
                    keep(st, "fine")
                    Rj, pj = R, pj - dstep
                    dstep *= 2
                else:
                    unj = (R, pj - dstep, st)
                    break
        if unj is None:
            raise RuntimeError("jamming: could not unjam the sample; lower phi_min")
        Rb, pb = unj[0], unj[1]
        Rj, pj, Rb, pb = yield from bisect(Rj, pj, Rb, pb, True)
        phi_c = _refine(states, a, pb, pj)
        for d in sorted(below):
            R, st = yield from run(Rj, phi_c - d)
            keep(st, "below")
        bracket = (pb, pj)
    else:
        R, st = yield from run(system.random_positions(phi_min), phi_min)
        if system.jammed(st):
            raise ValueError(f"phi_min={phi_min} is jammed for this sample; lower phi_min")
        keep(st, "below")
        Ru, pu = R, phi_min
        jam = None
        phi = phi_min
        while phi + coarse_step <= phi_max:
            R, st = yield from run(Ru, phi + coarse_step)
            phi += coarse_step
            if system.jammed(st):
                jam = (R, phi)
                break
            keep(st, "below")
            Ru, pu = R, phi
        if jam is None:
            raise RuntimeError("jamming: the sample did not jam below phi_max; raise phi_max")
        Rj, pj, Ru, pu = yield from bisect(jam[0], jam[1], Ru, pu, False)
        phi_c = _refine(states + [system.state(Rj, pj)], a, pu, pj)
        R, p = Rj, pj
        for d in offsets[::-1]:
            if phi_c + d <= p:
                continue
            R, st = yield from run(R, phi_c + d)
            p = phi_c + d
            keep(st, "fine")
        p = p + coarse_step
        while p <= phi_max + 1e-12:
            R, st = yield from run(R, p)
            keep(st, "coarse")
            p += coarse_step
        bracket = (pu, pj)
    return Sweep(states, tags, float(phi_c), tuple(map(float, bracket)), system.seed, protocol,
                 time.perf_counter() - t0, counters["steps"], counters["n"])


def find_jamming(system: JammingSystem, *, protocol: str = "decompress", **kw) -> tuple[float, JammingState]:
    """The sample's jamming point by the O'Hern-style bisection of :func:`sweep` with a
    coarse path only; returns ``(phi_c, the jammed state closest above it)``."""
    kw.setdefault("offsets", [2e-3, 5e-4])
    kw.setdefault("below", ())
    sw = sweep(system, protocol=protocol, **kw)
    jammed = [s for s in sw.states if s.pressure > system.p_jam]
    return sw.phi_c, min(jammed, key=lambda s: s.phi)


# --------------------------------------------------------------------------- observables


def observables(state: JammingState, *, min_contacts: int = 3, cauchy: bool = True) -> dict:
    """Per-state observables with :mod:`photojax.analysis` (the same code as for experiments).

    Keys: ``phi, Z`` (all disks), ``Z_nr`` (rattlers removed iteratively, ``< min_contacts``),
    ``rattler_fraction, P`` (virial), ``P_cauchy`` (area-weighted per-disk Cauchy stress with
    Voronoi areas; equals the virial pressure), ``P_cauchy_disk`` (the paper's plain mean over
    disks), ``P_wall`` (walls only), ``shear`` ((s1 - s2)/2 of the virial stress), ``fabric_anisotropy``,
    ``overlap`` (per particle, / mean radius), ``overlap_contact``, ``energy, max_force, converged,
    status, steps``.
    """
    from photojax import analysis as an

    c, f = state.contacts, state.forces
    n = len(state.radii)
    rat = an.rattlers(c, min_contacts)
    d = {
        "phi": state.phi, "seed": state.seed, "n": n,
        "Z": an.coordination(c), "Z_nr": an.coordination(c, exclude_rattlers=True, min_contacts=min_contacts),
        "rattler_fraction": float(rat.mean()), "P": state.pressure, "P_wall": state.wall_pressure,
        "shear": an.shear_stress(state.stress),
        "fabric_anisotropy": an.anisotropy(an.fabric_tensor(c, select=~rat)) if (~rat).any() else float("nan"),
        "overlap": an.mean_overlap(state.overlaps[state.pairs[:, 1] >= 0] if len(state.pairs) else [], state.radii, n),
        "overlap_contact": an.mean_overlap(state.overlaps, state.radii, per="contact"),
        "energy": state.energy, "max_force": state.max_force, "converged": state.converged,
        "status": state.status, "steps": state.steps,
    }
    if cauchy:
        if state.periodic:
            A = an.voronoi_areas(state.positions, box=state.box)
        else:
            A = an.voronoi_areas(state.positions, bounds=(0, 0, state.box[0], state.box[1]))
        s = an.disk_stress(state.disks, c, f, A, lever=state.lever)
        d["P_cauchy"] = an.mean_pressure(s, A)
        d["P_cauchy_disk"] = an.mean_pressure(s)
    return d


def observables_table(sweeps, **kw):
    """pandas DataFrame of :func:`observables` for every state of every sweep, with the
    sample's ``phi_c``, ``dphi = phi - phi_c`` and the protocol ``tag``."""
    import pandas as pd

    rows = []
    for sw in sweeps:
        for st, tag in zip(sw.states, sw.tags):
            r = observables(st, **kw)
            r.update(phi_c=sw.phi_c, dphi=st.phi - sw.phi_c, tag=tag, protocol=sw.protocol)
            rows.append(r)
    return pd.DataFrame(rows)


def fit_summary(df, *, dphi_max: float = 0.1, dphi_min: float = 0.0, level: float = 0.95) -> dict:
    """Fits of a sweep table (seeds pooled, each with its own phi_c, i.e. in ``dphi``):
    ``Z - Zc = a dphi^beta`` with and without rattlers, ``P = b dphi^psi`` (log fit), rattler
    decay, Henkes-Chakraborty; and per-seed fits with phi_c free. Returns a JSON-able dict."""
    from photojax import analysis as an
    from scipy import stats

    above = (df.dphi > dphi_min) & (df.dphi <= dphi_max) & df.converged
    x = df.dphi[above].to_numpy()
    out = {}

    def rep(r: "an.FitReport"):
        return {"params": r.params, "ci95": {k: list(v) for k, v in r.ci.items()}, "rmse": r.rmse, "n": r.n,
                "ok": r.ok, "message": r.message, **({"extra": r.extra} if r.extra else {})}

    fz_nr = an.fit_contact_number(x, df.Z_nr[above], phi_c=0.0, level=level)
    fz_r = an.fit_contact_number(x, df.Z[above], phi_c=0.0, level=level)
    fp = an.fit_pressure(x, df.P[above], phi_c=0.0, level=level)
    out["Z_without_rattlers"] = rep(fz_nr)
    # Zc fixed at the isostatic value 4 (fit a, beta only)
    sel4 = above & (df.Z_nr > 4.0)
    r4 = rep(an.fit_pressure(df.dphi[sel4].to_numpy(), df.Z_nr[sel4] - 4.0, phi_c=0.0, level=level))
    ren = {"b": "a", "psi": "beta", "log10_b": "log10_a"}
    for k in ("params", "ci95"):
        r4[k] = {ren.get(kk, kk): v for kk, v in r4[k].items() if kk != "P0"}
    r4["model"] = "log10(Z_nr - 4) = log10 a + beta log10(phi - phi_c)"
    out["Z_without_rattlers_Zc4"] = r4
    out["Z_with_rattlers"] = rep(fz_r)
    out["P"] = rep(fp)
    if "P_cauchy" in df:
        out["P_cauchy"] = rep(an.fit_pressure(x, df.P_cauchy[above], phi_c=0.0, level=level))
    out["rattler_decay"] = rep(an.fit_rattler_decay(x, df.rattler_fraction[above], 0.0, level=level))
    hc = an.fit_henkes_chakraborty(df.Z_nr[above], df.P[above], level=level)
    out["henkes_chakraborty"] = rep(hc)
    # per seed, phi_c fitted
    per = []
    for seed, g in df.groupby("seed"):
        sel = g.converged & (g.dphi <= dphi_max)
        fz = an.fit_contact_number(g.phi[sel], g.Z_nr[sel], phi_c0=float(g.phi_c.iloc[0]) - 1e-5, level=level)
        fpp = an.fit_pressure(g.phi[sel], g.P[sel], phi_c0=float(g.phi_c.iloc[0]) - 1e-5, level=level)
        per.append({"seed": int(seed), "phi_c_bisection": float(g.phi_c.iloc[0]),
                    "Z_fit_phi_c": fz.params.get("phi_c"), "Zc": fz.params.get("Zc"), "beta": fz.params.get("beta"),
                    "P_fit_phi_c": fpp.params.get("phi_c"), "psi": fpp.params.get("psi"), "ok": fz.ok and fpp.ok})
    out["per_seed_phi_c_free"] = per
    pcs = np.array(sorted({float(v) for v in df.phi_c}))
    m = float(pcs.mean())
    half = float(stats.t.ppf(0.5 + level / 2, len(pcs) - 1) * pcs.std(ddof=1) / np.sqrt(len(pcs))) if len(pcs) > 1 else float("nan")
    out["phi_c"] = {"per_seed": pcs.tolist(), "mean": m, "ci95": [m - half, m + half],
                    "std": float(pcs.std(ddof=1)) if len(pcs) > 1 else float("nan")}
    out["not_converged"] = int((~df.converged).sum())
    return out


# --------------------------------------------------------------------------- ensembles


def run_ensemble(n: int, *, dist: str = "poly", potential: str = "harmonic", seeds=(0, 1, 2),
                 protocol: str = "decompress", periodic: bool = True, progress: bool = True, system_kw=None,
                 batch: bool = False, **sweep_kw) -> list[Sweep]:
    """:func:`sweep` for every seed (systems of one N share their compiled functions), with a
    tqdm progress bar (one tick per kept state). ``batch=True`` runs the seeds in lockstep
    (:func:`sweep_batch`); ``batch=False`` one after the other."""
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(desc=f"jamming N={n} {dist} {potential}", unit="state")
    out = []
    seeds = [int(s) for s in seeds]
    try:
        systems = [JammingSystem(n, dist, potential, seed=s, periodic=periodic, **(system_kw or {})) for s in seeds]
        if batch and len(systems) > 1:
            def cbb(i, st, tag):
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(seed=seeds[i], phi=f"{st.phi:.5f}", P=f"{st.pressure:.1e}", tag=tag)

            out = sweep_batch(systems, protocol=protocol, progress=cbb, **sweep_kw)
        else:
            for s, sysm in zip(seeds, systems):
                def cb(st, tag, _s=s):
                    if bar is not None:
                        bar.update(1)
                        bar.set_postfix(seed=_s, phi=f"{st.phi:.5f}", P=f"{st.pressure:.1e}", tag=tag)

                out.append(sweep(sysm, protocol=protocol, progress=cb, **sweep_kw))
    finally:
        if bar is not None:
            bar.close()
    return out


def save_state(path, state: JammingState) -> None:
    """One state as a compressed npz (arrays and scalars; the pytrees as their arrays)."""
    d = {}
    for k, v in state._asdict().items():
        if k in ("disks", "contacts", "forces"):
            for kk, vv in v._asdict().items():
                d[f"{k}.{kk}"] = np.asarray(vv)
        else:
            d[k] = np.asarray(v)
    np.savez_compressed(path, **d)


def load_state(path) -> JammingState:
    """Inverse of :func:`save_state`."""
    z = np.load(path, allow_pickle=False)
    scal = {"phi": float, "periodic": bool, "potential": str, "energy": float, "pressure": float,
            "wall_pressure": float, "max_force": float, "converged": bool, "status": int, "steps": int, "seed": int}
    kw = {}
    for k in JammingState._fields:
        if k == "disks":
            kw[k] = Disks(z["disks.centers"], z["disks.radii"])
        elif k == "contacts":
            kw[k] = Contacts(z["contacts.beta"], z["contacts.mask"], z["contacts.partner"])
        elif k == "forces":
            kw[k] = Forces(z["forces.f"], z["forces.alpha"])
        elif k in scal:
            kw[k] = scal[k](z[k][()])
        else:
            kw[k] = z[k]
    return JammingState(**kw)


# --------------------------------------------------------------------------- synthetic photographs


def render_state(state: JammingState, *, radius_px: float = 30.0, fringes: float = 3.0, quantile: float = 0.99,
                 optics=None, margin_px: int = 4, supersample: int = 1, diameter_m: float = 0.008,
                 render: bool = True, **render_kw) -> dict:
    """Render a simulated state as a photoelastic (dark-field) image with :func:`photojax.forward.render`.

    Scales: ``px_per_unit = 2 radius_px / (2 mean radius)`` so the mean disk radius is
    ``radius_px``; one length unit (the mean diameter) is ``diameter_m`` metres (the paper's
    disks are 0.74-0.86 cm), giving ``m_per_px``. Forces are scaled so that the ``quantile``
    of the per-disk load (half the sum of its contact forces, a diametral-load equivalent)
    puts ``fringes`` fringes at the disk centre (Brazilian disk, ``8F/(pi D) = fringes f_sigma``),
    i.e. a few fringes in the most loaded disks as in the paper's images.

    Returns a dict: ``image`` (H, W) (or None with ``render=False``), ``disks`` (px), ``contacts``,
    ``forces`` (N), ``optics``, ``px_per_unit``, ``newton_per_unit`` (N per simulation force
    unit), ``shape``, ``offset_px`` (image position of the box origin).
    """
    from photojax.forward.render import render as _render  # (photojax.forward.render the module is shadowed by the function)
    from photojax.scene import Optics
    from photojax.forward.stress import fringe_force

    R = np.asarray(state.radii, float)
    ppu = float(radius_px) / float(R.mean())
    m_per_px = diameter_m / ppu  # one unit = diameter_m
    opt = optics or Optics(m_per_px=m_per_px)
    if optics is not None and not np.isclose(optics.m_per_px, m_per_px):
        m_per_px = float(optics.m_per_px)
    centers = np.asarray(state.positions, float) * ppu + margin_px
    rpx = R * ppu
    H = int(np.ceil(state.box[1] * ppu)) + 2 * margin_px
    W = int(np.ceil(state.box[0] * ppu)) + 2 * margin_px
    f = np.asarray(state.forces.f, float)
    load = 0.5 * np.where(np.asarray(state.contacts.mask), f, 0.0).sum(1)
    ref = float(np.quantile(load, quantile)) if load.size else 0.0
    if ref > 0:
        target = fringes * fringe_force(float(np.quantile(rpx, 0.5)), opt.f_sigma, m_per_px)
        npu = target / ref
    else:
        npu = 1.0
    disks = Disks(centers, rpx)
    forces = Forces(f * npu, np.zeros_like(f))
    img = None
    if render:
        img = _render((H, W), disks, state.contacts, forces, opt, supersample=supersample, **render_kw)
    return {"image": img, "disks": disks, "contacts": state.contacts, "forces": forces, "optics": opt,
            "px_per_unit": ppu, "newton_per_unit": npu, "shape": (H, W), "offset_px": margin_px,
            "m_per_px": m_per_px}


# --------------------------------------------------------------------------- CLI
