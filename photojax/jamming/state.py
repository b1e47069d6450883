"""One energy-minimised packing: :class:`JammingState`, its analysis from positions
(:func:`make_state`: contacts, forces, stress, the photojax pytrees) and its npz form.

Host numpy and scipy only (no jax-md): saved states can be read and analysed without the
``jamming`` extra.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from photojax.jamming.settings import POTENTIALS
from photojax.scene import NONE, WALL, Contacts, Disks, Forces
from photojax.status import Status

__all__ = ["JammingState", "Relaxation", "RelaxStatus", "load_state", "make_state", "save_state"]


class RelaxStatus(Status):
    """Result codes of one energy minimisation (``CONVERGED``, ``MAX_STEPS`` and ``DIVERGED``
    as in :class:`photojax.status.Status`).

    ``CONVERGED``: max net force < ftol (or energy per disk < e_floor: unjammed);
    ``MAX_STEPS``: step budget exhausted before the tolerance; ``DIVERGED``: non-finite
    positions or energy.
    """

    OVERFLOW = 5  #: neighbour list overflowed repeatedly (could not reallocate)
    NAMES = {**Status.NAMES, 5: "overflow"}


class Relaxation(NamedTuple):
    """The outcome of one minimisation (output units of :class:`JammingState`).

    Attributes:
      steps: FIRE steps taken.
      max_force: largest net force on a disk at the end (``eps / d``).
      energy: total energy (``eps``).
      status: :class:`RelaxStatus` code.
    """

    steps: int = 0
    max_force: float = float("nan")
    energy: float = float("nan")
    status: int = RelaxStatus.CONVERGED


class JammingState(NamedTuple):
    """One energy-minimised packing (host numpy arrays; units in :mod:`photojax.jamming`).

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


class _Bonds(NamedTuple):
    """Contacts of one kind (disk pairs or disk-wall), one row per contact (M rows)."""

    i: np.ndarray  #: (M,) disk
    j: np.ndarray  #: (M,) partner disk, ``WALL`` for a wall
    normal: np.ndarray  #: (M, 2) unit vector from i towards its partner
    overlap: np.ndarray  #: (M,) delta
    force: np.ndarray  #: (M,) normal force f >= 0
    branch: np.ndarray  #: (M,) centre-centre distance (pairs), centre-wall distance (walls)
    lever_i: np.ndarray  #: (M,) distance from centre i to the contact point
    lever_j: np.ndarray  #: (M,) the same from the partner (pairs only)


def _force_law(delta, sig, a, epsilon=1.0):
    """``f = eps / s (delta / s)^(a - 1)`` (zero without overlap)."""
    return epsilon / sig * (np.maximum(delta, 0.0) / sig) ** (a - 1)


def _overlapping_pairs(pos, radii, box, periodic):
    """Overlapping disk pairs ``(i < j)``, their separations ``r_j - r_i`` (minimum image)
    and distances."""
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


def _pair_bonds(pos, radii, box, periodic, a, epsilon, min_force) -> _Bonds:
    """Disk-disk contacts with force above ``min_force``; the contact point on the lens
    chord (``l_i + l_j = r``, ``l_i = (r^2 + R_i^2 - R_j^2) / 2r``)."""
    pairs, dr, r = _overlapping_pairs(pos, radii, box, periodic)
    sig = radii[pairs[:, 0]] + radii[pairs[:, 1]]
    delta = sig - r
    f = _force_law(delta, sig, a, epsilon)
    keep = f > min_force
    pairs, dr, r, sig, delta, f = pairs[keep], dr[keep], r[keep], sig[keep], delta[keep], f[keep]
    nrm = dr / r[:, None]
    li = (r * r + radii[pairs[:, 0]] ** 2 - radii[pairs[:, 1]] ** 2) / (2 * r)
    return _Bonds(pairs[:, 0], pairs[:, 1], nrm, delta, f, r, li, r - li)


def _wall_bonds(pos, radii, box, a, epsilon, min_force) -> _Bonds:
    """Disk-wall contacts of the box ``[0, Lx] x [0, Ly]`` (the disk diameter as the length
    scale of the force law) with force above ``min_force``."""
    d = 2 * radii
    wi, wn, wd, wl = [], [], [], []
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
    wn, wd, wl = np.concatenate(wn), np.concatenate(wd), np.concatenate(wl)
    wf = _force_law(wd, d[wi], a, epsilon)
    keep = wf > min_force
    wi, wn, wd, wl, wf = wi[keep], wn[keep], wd[keep], wl[keep], wf[keep]
    return _Bonds(wi, np.full(len(wi), WALL), wn, wd, wf, wl, wl, wl)


def _no_walls() -> _Bonds:
    z = np.zeros(0)
    return _Bonds(np.zeros(0, np.int64), np.full(0, WALL), np.zeros((0, 2)), z, z, z, z, z)


def _per_disk(n: int, p: _Bonds, w: _Bonds):
    """Padded per-disk contact lists ``(beta, mask, partner, f, lever)``, each (N, K): every
    pair contact appears at both disks (normal reversed at j), walls at their disk."""
    all_i = np.concatenate([p.i, p.j, w.i])
    all_p = np.concatenate([p.j, p.i, w.j])
    all_n = np.concatenate([p.normal, -p.normal, w.normal])
    all_f = np.concatenate([p.force, p.force, w.force])
    all_l = np.concatenate([p.lever_i, p.lever_j, w.lever_i])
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
    return beta, mask, partner, fk, lever


def make_state(positions, radii, box, *, periodic=True, potential="harmonic", epsilon=1.0,
               relaxation: Relaxation = Relaxation(), seed=0, min_force: float = 0.0) -> JammingState:
    """Contacts, forces, stress and the photojax pytrees of a packing (host, numpy).

    Contacts are overlapping pairs (and disk-wall overlaps) whose force exceeds ``min_force``
    (a state relaxed to a net-force tolerance ``ftol`` cannot resolve smaller forces:
    :class:`photojax.jamming.JammingSystem` uses ``min_force = 100 ftol``). The virial
    stress is ``sigma = (1/A) sum_c f_c l_c n_c n_c`` (``l_c`` the centre distance of a
    pair, the centre-wall distance of a wall contact), the pressure ``tr(sigma)``.

    Args:
      positions: (N, 2) centres; radii: (N,); box: ``(Lx, Ly)``.
      periodic: periodic box, else walls at ``0`` and ``L``.
      potential: a key of :data:`photojax.jamming.POTENTIALS`; epsilon: its energy scale.
      relaxation: the minimisation that produced the positions (steps, force, energy, status).
      seed: the sample's seed; min_force: contacts with smaller forces are dropped.

    Returns:
      :class:`JammingState`.
    """
    pos = np.asarray(positions, float)
    radii = np.asarray(radii, float)
    box = np.asarray(box, float).reshape(2)
    n = len(radii)
    a = POTENTIALS[potential]
    p = _pair_bonds(pos, radii, box, periodic, a, epsilon, min_force)
    w = _no_walls() if periodic else _wall_bonds(pos, radii, box, a, epsilon, min_force)
    area = box[0] * box[1]
    stress = (np.einsum("m,m,mi,mj->ij", p.force, p.branch, p.normal, p.normal)
              + np.einsum("m,m,mi,mj->ij", w.force, w.branch, w.normal, w.normal))
    stress = stress / area
    if not periodic:
        wall_p = w.force[(w.normal[:, 0] > 0)].sum() / box[1] + w.force[(w.normal[:, 1] > 0)].sum() / box[0]
    else:
        wall_p = float("nan")
    beta, mask, partner, fk, lever = _per_disk(n, p, w)
    allpairs = np.concatenate([np.stack([p.i, p.j], -1), np.stack([w.i, w.j], -1)]).astype(np.int64)
    rx = relaxation
    return JammingState(
        positions=pos, radii=radii, box=box, phi=float(np.pi * np.sum(radii ** 2) / area), periodic=bool(periodic),
        potential=potential, energy=float(rx.energy), pressure=float(np.trace(stress)), stress=stress,
        wall_pressure=float(wall_p), max_force=float(rx.max_force),
        converged=bool(rx.status == RelaxStatus.CONVERGED), status=int(rx.status), steps=int(rx.steps),
        pairs=allpairs, overlaps=np.concatenate([p.overlap, w.overlap]), normals=np.concatenate([p.normal, w.normal]),
        normal_force=np.concatenate([p.force, w.force]), disks=Disks(pos, radii),
        contacts=Contacts(beta, mask, partner), forces=Forces(fk, np.zeros_like(fk)), lever=lever, seed=int(seed))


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
