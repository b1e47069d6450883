"""Solver test scenes: independent balanced disks on a grid, one disk alone, and a lattice of
touching disks with Newton's-third-law forces. Each returns ``(shape, Disks, Contacts, Forces)``."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from photojax.forward.stress import fringe_force
from photojax.scene import PEGS2_F_SIGMA, PEGS2_M_PER_PX, WALL, Contacts, Disks, Forces, balance_matrix, pad_contacts
from photojax.synthetic.forces import random_balanced_forces, random_betas, sample_balanced


def single_disk_scene(rng: np.random.Generator, *, radius: float = 40.0, k: int = 4, fringes: float = 3.0,
                      f_sigma: float = PEGS2_F_SIGMA, m_per_px: float = PEGS2_M_PER_PX, mu: float = 0.85,
                      min_sep: float = 0.5, K: int | None = None):
    """One balanced disk centred in its own image. ``fringes`` sets the mean force as a
    multiple of :func:`fringe_force`. Returns ``(shape, Disks, Contacts, Forces)``."""
    b = random_betas(rng, k, min_sep)
    contacts, _ = pad_contacts([b], [[WALL] * k], K=K)
    forces = random_balanced_forces(rng, contacts.beta, contacts.mask, mu=mu,
                                    scale=fringes * fringe_force(radius, f_sigma, m_per_px))
    h = int(np.ceil(radius)) + 3
    disks = Disks(np.array([[h + rng.uniform(-0.5, 0.5), h + rng.uniform(-0.5, 0.5)]]), np.array([radius]))
    return (2 * h + 1, 2 * h + 1), disks, contacts, forces


def grid_of_disks(rng: np.random.Generator, n: int, *, radius: float = 40.0, kmin: int = 4, kmax: int = 6,
                  fringes: tuple[float, float] = (1.0, 4.0), f_sigma: float = PEGS2_F_SIGMA, m_per_px: float = PEGS2_M_PER_PX,
                  gap: float = 4.0, K: int | None = None):
    """``n`` independent balanced disks on a square grid (no shared contacts): the
    throughput/accuracy benchmark scene. Returns ``(shape, Disks, Contacts, Forces)``."""
    cols = int(np.ceil(np.sqrt(n)))
    rows = int(np.ceil(n / cols))
    pitch = 2 * radius + gap
    ij = np.stack(np.unravel_index(np.arange(n), (rows, cols)), -1)
    centers = (ij[:, ::-1] + 0.5) * pitch + rng.uniform(-0.5, 0.5, (n, 2))
    ks = rng.integers(kmin, kmax + 1, n)
    betas = [random_betas(rng, k, 0.5) for k in ks]
    contacts, _ = pad_contacts(betas, [[WALL] * k for k in ks], K=K or kmax)
    F1 = fringe_force(radius, f_sigma, m_per_px)
    scale = rng.uniform(*fringes, n) * F1
    fs = [random_balanced_forces(rng, contacts.beta[i:i + 1], contacts.mask[i:i + 1], scale=scale[i]) for i in range(n)]
    forces = Forces(np.concatenate([f.f for f in fs]), np.concatenate([f.alpha for f in fs]))
    shape = (int(np.ceil(rows * pitch)), int(np.ceil(cols * pitch)))
    return shape, Disks(centers, np.full(n, float(radius))), contacts, forces


def _two_contact_betas(rng):
    """Two nearly diametral contact angles (rad): the second within +- 0.6 rad of opposite."""
    b0 = rng.uniform(-np.pi, np.pi)
    return np.array([b0, b0 + np.pi + rng.uniform(-0.6, 0.6)])


@dataclass(frozen=True)
class DiskDraw:
    """How :func:`random_frame` draws one disk's contacts and forces.

    Attributes:
      mu: friction coefficient of the Coulomb cone ``|ft| <= mu fn`` of the default force draw.
      min_sep: least angle between two contacts of the default angle draw (rad).
      accept: ``accept(fn, ft) -> bool``, an extra condition on the default force draw
        (e.g. a weak contact), or None.
      betas_fn: ``betas_fn(rng, k) -> angles`` (rad), replacing the default angle draw
        (:func:`random_betas` with ``min_sep``; two contacts nearly diametral), or None.
      forces_fn: ``forces_fn(rng, beta, mask) -> (fn, ft) | None``, replacing the default force
        draw (:func:`sample_balanced` with ``mu`` and ``accept``), or None.
    """

    mu: float = 0.85
    min_sep: float = 0.5
    accept: Callable | None = None
    betas_fn: Callable | None = None
    forces_fn: Callable | None = None

    def betas(self, rng: np.random.Generator, k: int) -> np.ndarray:
        """``k`` contact angles (rad), wrapped to (-pi, pi]."""
        if self.betas_fn is not None:
            b = np.asarray(self.betas_fn(rng, k), float)
        elif k == 2:
            b = _two_contact_betas(rng)
        else:
            b = random_betas(rng, k, self.min_sep)
        return np.angle(np.exp(1j * b))

    def forces(self, rng: np.random.Generator, beta, mask):
        """Unit-mean balanced forces ``(fn, ft)`` (K,) on the contacts ``beta[mask]``, or None."""
        if self.forces_fn is not None:
            return self.forces_fn(rng, beta, mask)
        return sample_balanced(rng, beta, mask, mu=self.mu, tries=300, accept=self.accept)


def _draw_disk(rng: np.random.Generator, k: int, K: int, draw: DiskDraw):
    """One disk of :func:`random_frame`: ``(beta, mask, fn, ft)`` (K,), re-drawing the angles
    until admissible forces exist (unit mean force)."""
    for _ in range(1000):
        b = draw.betas(rng, k)
        bb = np.zeros(K)
        mm = np.zeros(K, bool)
        bb[:k], mm[:k] = b, True
        out = (np.zeros(K), np.zeros(K)) if k == 0 else draw.forces(rng, bb, mm)
        if out is not None:
            return bb, mm, out[0][:K], out[1][:K]
    return None


def random_frame(rng: np.random.Generator, n: int, *, radii=(30.0, 60.0), k=(2, 6), fringes=(1.0, 4.0),
                 K: int | None = None, gap: float = 4.0, pitch: float | None = None, draw: DiskDraw | None = None):
    """``n`` independent balanced disks (radii uniform in ``radii`` px, contact counts in
    ``k``, mean force uniform in ``fringes`` x :func:`fringe_force`) on a square grid,
    re-drawing contact angles until admissible forces exist (compressive, inside the cone).

    Args:
      rng: random generator.
      n: number of disks.
      radii: ``(lo, hi)`` px or one radius.
      k: ``(lo, hi)`` contacts per disk (inclusive) or one count.
      fringes: ``(lo, hi)`` or one mean force, in :func:`fringe_force` units of each disk.
      K: contact slots per disk (default ``k``'s upper end).
      gap: space between neighbouring disks of the largest radius (px), unless ``pitch``.
      pitch: grid spacing (px), default ``2 max(radii) + gap``.
      draw: how each disk's contacts and forces are drawn (:class:`DiskDraw`, default ``DiskDraw()``).

    Returns:
      ``(shape, Disks, Contacts, Forces)`` with partners ``WALL``.
    """
    from photojax.scene import from_fnft

    draw = DiskDraw() if draw is None else draw
    rlo, rhi = (radii, radii) if np.isscalar(radii) else radii
    kk = (k, k) if np.isscalar(k) else k
    Kw = K or kk[1]
    cols = int(np.ceil(np.sqrt(n)))
    rows_ = int(np.ceil(n / cols))
    pitch = pitch or 2 * rhi + gap
    ij = np.stack(np.unravel_index(np.arange(n), (rows_, cols)), -1)
    centers = (ij[:, ::-1] + 0.5) * pitch + rng.uniform(-0.5, 0.5, (n, 2))
    R = rng.uniform(rlo, rhi, n)
    beta = np.zeros((n, Kw))
    mask = np.zeros((n, Kw), bool)
    fn = np.zeros((n, Kw))
    ft = np.zeros((n, Kw))
    for i in range(n):
        disk = _draw_disk(rng, int(rng.integers(kk[0], kk[1] + 1)), Kw, draw)
        if disk is None:
            raise RuntimeError(f"could not draw admissible forces for disk {i}")
        scale = rng.uniform(*fringes) * fringe_force(R[i], PEGS2_F_SIGMA, PEGS2_M_PER_PX) if not np.isscalar(fringes) else \
            fringes * fringe_force(R[i], PEGS2_F_SIGMA, PEGS2_M_PER_PX)
        beta[i], mask[i] = disk[0], disk[1]
        fn[i], ft[i] = disk[2] * scale, disk[3] * scale
    forces = from_fnft(fn, ft)
    forces = Forces(np.asarray(forces.f), np.where(mask, np.asarray(forces.alpha), 0.0))
    partner = np.where(mask, WALL, -2).astype(np.int32)
    shape = (int(np.ceil(rows_ * pitch)), int(np.ceil(cols * pitch)))
    return shape, Disks(centers, R), Contacts(beta, mask, partner), forces


def lattice_frame(rng: np.random.Generator, rows: int = 4, cols: int = 4, *, radius: float = 32.0,
                  fringes: float = 0.6, mu: float = 0.85, spread: float = 0.6, margin: float = 4.0):
    """Square lattice of touching disks in a walled box with Newton-3 forces: each disk-disk
    contact carries one force (listed on both sides with matching partners, betas differing
    by pi, so fn and ft are equal on both sides), walls are one-sided, every disk balances
    exactly, forces are compressive and inside the Coulomb cone. Forces: uniform compression
    plus a random frame-null-space perturbation (``spread`` of the admissible range); mean
    ``fringes`` x :func:`fringe_force`. Returns ``(shape, Disks, Contacts, Forces)``, K = 4."""
    import scipy.linalg

    from photojax.scene import from_fnft

    n = rows * cols
    idx = lambda r, c: r * cols + c
    centers = np.array([[margin + (2 * c + 1) * radius, margin + (2 * r + 1) * radius]
                        for r in range(rows) for c in range(cols)], float)
    beta = np.tile(np.array([0.0, np.pi / 2, np.pi, -np.pi / 2]), (n, 1))
    partner = np.full((n, 4), WALL, np.int32)
    for r in range(rows):
        for c in range(cols):
            i = idx(r, c)
            if c + 1 < cols:
                partner[i, 0] = idx(r, c + 1)
            if r + 1 < rows:
                partner[i, 1] = idx(r + 1, c)
            if c > 0:
                partner[i, 2] = idx(r, c - 1)
            if r > 0:
                partner[i, 3] = idx(r - 1, c)
    # physical contacts: unknowns (fn, ft) each
    opp = {0: 2, 1: 3, 2: 0, 3: 1}
    cid = -np.ones((n, 4), int)
    nc = 0
    for i in range(n):
        for k in range(4):
            if cid[i, k] >= 0:
                continue
            cid[i, k] = nc
            j = partner[i, k]
            if j >= 0:
                cid[j, opp[k]] = nc
            nc += 1
    mask = np.ones((n, 4), bool)
    A = balance_matrix(beta, mask)  # (n,3,8)
    L = np.zeros((n, 8, 2 * nc))
    for i in range(n):
        for k in range(4):
            L[i, k, 2 * cid[i, k]] = 1.0
            L[i, 4 + k, 2 * cid[i, k] + 1] = 1.0
    C = np.einsum("nij,njz->niz", A, L).reshape(3 * n, 2 * nc)
    N = scipy.linalg.null_space(C)
    z0 = np.zeros(2 * nc)
    z0[0::2] = 1.0
    for _ in range(200):
        d = N @ rng.normal(size=N.shape[1])
        d /= np.abs(d).max()

        def ok(e):
            z = z0 + e * d
            fn, ft = z[0::2], z[1::2]
            return np.all(fn >= 0.25) and np.all(np.abs(ft) <= mu * fn)

        lo, hi = 0.0, 4.0
        for _ in range(50):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if ok(mid) else (lo, mid)
        if lo > 0.05:
            break
    z = z0 + spread * lo * d
    zfn, zft = z[0::2], z[1::2]
    F1 = fringe_force(radius, PEGS2_F_SIGMA, PEGS2_M_PER_PX)
    s = fringes * F1 / np.hypot(zfn, zft).mean()
    fn = zfn[cid] * s
    ft = zft[cid] * s
    forces = from_fnft(fn, ft)
    shape = (int(np.ceil(2 * margin + 2 * rows * radius)), int(np.ceil(2 * margin + 2 * cols * radius)))
    return shape, Disks(centers, np.full(n, float(radius))), Contacts(beta, mask, partner), \
        Forces(np.asarray(forces.f), np.asarray(forces.alpha))
