"""Frictionless soft-disk jamming with jax-md: states, protocols, the ``photojax jamming`` CLI.

Model (O'Hern et al. 2003 conventions, as in ``jax_md.energy.soft_sphere``)::

    U_ij = eps / a * (1 - r_ij / s_ij)^a   for r_ij < s_ij = (d_i + d_j) / 2

with ``a = 2`` (``"harmonic"``: linear force law) or ``a = 5/2`` (``"hertz"``). The normal
force is ``f = eps / s (delta / s)^(a - 1)``, ``delta = s - r`` the overlap. Walls (``walls=True``)
are an external potential of the same form on each disk, ``U = eps / a (delta_w / d_i)^a`` with
``delta_w`` the disk's overlap with the wall.

Units of every returned :class:`JammingState`: lengths in units of the distribution's mean
diameter (``mean(d) = 1``), energies in ``eps``, forces in ``eps / d``, pressure (trace of the
stress, compressive positive, as in REFERENCE.md) in ``eps / d^2``.

Internally the box is fixed (side ``sqrt(N)``) and a change of packing fraction scales all
diameters: this *is* the affine rescaling of positions of the decompression protocol (up to
the unit of length), and it keeps every shape and every compiled function identical across
phi steps and across seeds of the same N.

Minimisation: ``jax_md.minimize.fire_descent`` inside one ``lax.while_loop`` (neighbour-list
updates inside the loop, overflow checked afterwards and the list reallocated), stopped when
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

from .scene import NONE, WALL, Contacts, Disks, Forces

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


def _dtype():
    return jnp.float64 if jax.config.jax_enable_x64 else jnp.float32


FORCE_SCALE = 1e8  #: FIRE runs on (c F, c m): same dynamics, keeps jax-md's |F| floor (1e-3) irrelevant


@functools.lru_cache(maxsize=32)
def _compiled(n: int, alpha: float, periodic: bool, cutoff: float, dr_threshold: float, dtype_name: str,
              dt_start: float, dt_max: float, fmt: str = "dense") -> _Compiled:
    """Build (once per shape/physics key) the jax-md space, neighbour list, energy and the jitted
    FIRE loop. Seeds and phi steps of the same N share these compiled functions.

    The pair energy is ``jax_md.energy.soft_sphere`` evaluated on a Dense neighbour list; the
    force is its analytic derivative summed over each disk's neighbours (no scatter), which
    the tests check against ``-grad`` of ``jax_md.energy.soft_sphere_pair``.
    """
    from jax_md import energy, minimize, partition, space

    dtype = jnp.dtype(dtype_name)
    L = float(math.sqrt(n))
    if periodic:
        displacement, shift = space.periodic(jnp.asarray(L, dtype))
    else:
        displacement, shift = space.free()
    neighbor_fn = partition.neighbor_list(displacement, jnp.asarray(L, dtype), cutoff, dr_threshold,
                                          capacity_multiplier=1.3, format=partition.Dense)
    dmap = space.map_neighbor(displacement)

    def pair_geometry(R, neighbor, sigma):
        idx = neighbor.idx  # (N, M), padding index N
        valid = idx < n
        j = jnp.where(valid, idx, 0)
        dR = dmap(R, R[j])  # R_i - R_j
        r2 = jnp.sum(dR * dR, -1)
        sig = 0.5 * (sigma[:, None] + sigma[j])
        touch = valid & (r2 < sig * sig)
        r = jnp.sqrt(jnp.where(touch, r2, 1.0))
        return dR, r, sig, touch

    def total_energy(R, neighbor, sigma):
        _, r, sig, touch = pair_geometry(R, neighbor, sigma)
        e = 0.5 * jnp.sum(jnp.where(touch, energy.soft_sphere(r, sigma=sig, alpha=jnp.asarray(alpha, r.dtype)), 0.0))
        if not periodic:
            e = e + wall_energy(R, sigma, L, alpha)
        return e

    def total_force(R, neighbor, sigma):
        dR, r, sig, touch = pair_geometry(R, neighbor, sigma)
        x = jnp.where(touch, 1.0 - r / sig, 0.0)
        f = jnp.where(touch, x ** (alpha - 1.0) / sig, 0.0)  # eps = 1
        F = jnp.sum((f / r)[..., None] * dR, 1)
        if not periodic:
            F = F - jax.grad(wall_energy)(R, sigma, L, alpha)
        return F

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

    return _Compiled(neighbor_fn, jax.jit(relax), jax.jit(total_energy), L, cutoff,
                     jax.jit(total_force))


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
                 max_steps: int = 200_000, poly_width: float = 0.2, p_jam: float | None = None,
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
        self.ftol = float(ftol if ftol is not None else ((1e-14 if hertz else 1e-13) if x64 else 1e-5))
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
        dtm = dt_max if dt_max is not None else 0.2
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
                          energy=energy, status=status, seed=self.seed)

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


def make_state(positions, radii, box, *, periodic=True, potential="harmonic", epsilon=1.0, steps=0,
               max_force=float("nan"), energy=float("nan"), status=RelaxStatus.CONVERGED, seed=0) -> JammingState:
    """Contacts, forces, stress and the photojax pytrees of a packing (host, numpy)."""
    pos = np.asarray(positions, float)
    radii = np.asarray(radii, float)
    box = np.asarray(box, float).reshape(2)
    n = len(radii)
    a = POTENTIALS[potential]
    pairs, dr, r = _pairs_periodic(pos, radii, box, periodic)
    sig = radii[pairs[:, 0]] + radii[pairs[:, 1]]
    delta = sig - r
    f = epsilon / sig * (delta / sig) ** (a - 1)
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
        wf = epsilon / d[wi] * (wd / d[wi]) ** (a - 1)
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
