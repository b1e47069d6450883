"""Synthetic scenes for tests, benchmarks, examples and the demo (host side, numpy)."""
from __future__ import annotations

import numpy as np

from .scene import WALL, Contacts, Disks, Forces, nullspace_basis, pad_contacts


def fringe_force(radius_px: float, f_sigma: float, m_per_px: float) -> float:
    """Diametral load (N) that puts one fringe at the centre of a Brazilian disk:
    ``8 F / (pi D) = f_sigma``."""
    return np.pi * (2 * radius_px * m_per_px) * f_sigma / 8.0


def random_betas(rng: np.random.Generator, k: int, min_sep: float = 0.5) -> np.ndarray:
    """k contact angles on the rim, pairwise at least ``min_sep`` rad apart."""
    for _ in range(10000):
        b = np.sort(rng.uniform(-np.pi, np.pi, k))
        gaps = np.diff(np.concatenate([b, b[:1] + 2 * np.pi]))
        if k < 2 or gaps.min() >= min_sep:
            return b
    raise RuntimeError(f"could not place {k} contacts {min_sep} rad apart")


def random_balanced_forces(rng: np.random.Generator, beta, mask, *, scale: float = 1.0, mu: float = 0.85,
                           min_fraction: float = 0.0, max_tries: int = 20000) -> Forces:
    """Random forces that balance exactly (net force and torque 0), compressive
    (``fn > 0``) and inside the Coulomb cone ``|ft| <= mu fn``; mean ``f`` = ``scale``.

    Rejection-samples the null space of each disk's balance matrix. ``min_fraction``
    rejects draws where some force is below that fraction of the disk's mean force.
    """
    beta = np.atleast_2d(np.asarray(beta, float))
    mask = np.atleast_2d(np.asarray(mask, bool))
    n, K = beta.shape
    B, free = nullspace_basis(beta, mask)
    fn = np.zeros((n, K))
    ft = np.zeros((n, K))
    for i in range(n):
        m = mask[i]
        if m.sum() < 2:
            continue
        Bi = B[i][:, free[i]]
        for _ in range(max_tries):
            x = Bi @ rng.normal(size=Bi.shape[1])
            a, t = x[:K], x[K:]
            if a[m].sum() < 0:
                a, t = -a, -t
            ok = np.all(a[m] > 0) and np.all(np.abs(t[m]) <= mu * a[m])
            if ok:
                f = np.hypot(a, t)[m]
                if f.min() >= min_fraction * f.mean():
                    break
        else:
            raise RuntimeError(f"no admissible balanced forces for disk {i} after {max_tries} draws")
        s = scale / np.hypot(a, t)[m].mean()
        fn[i], ft[i] = np.where(m, a * s, 0), np.where(m, t * s, 0)
    f = np.hypot(fn, ft)
    alpha = np.arctan2(ft, np.where(f > 0, fn, 1.0))
    return Forces(f, np.where(mask, alpha, 0.0))


def single_disk_scene(rng: np.random.Generator, *, radius: float = 40.0, k: int = 4, fringes: float = 3.0,
                      f_sigma: float = 140.0, m_per_px: float = 0.007 / 160, mu: float = 0.85,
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
                  fringes: tuple[float, float] = (1.0, 4.0), f_sigma: float = 140.0, m_per_px: float = 0.007 / 160,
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
