"""Scene data: disks, contacts, forces and optics as immutable pytrees.

Conventions (those of PeGS/PeGS2; ``docs/conventions.md`` gives the details):

* image coordinates: ``x`` = column (right), ``y`` = row (down), in pixels; the centre of
  pixel ``[row, col]`` is at ``(x, y) = (col, row)``;
* a contact sits on the rim at angle ``beta = atan2(y_c - y_0, x_c - x_0)`` (``beta = 0``
  is the right of the disk, ``+pi/2`` the bottom of the displayed image);
* the force on the disk points along ``-(cos(beta - alpha), sin(beta - alpha))``: ``alpha = 0``
  is purely normal and compressive; ``fn = f cos(alpha)``, ``ft = f sin(alpha)``.

With the inward normal ``-n``, ``n = (cos beta, sin beta)`` and ``t = (sin beta, -cos beta)``
the force vector is ``F = -(fn n + ft t)`` and its torque about the centre is ``+R ft``.

Contacts per disk vary; every per-contact array is padded to a static ``K`` with a boolean
``mask``. Padded entries are ignored everywhere (values and gradients).
"""
from __future__ import annotations

from typing import NamedTuple, Sequence

import jax.numpy as jnp
import numpy as np

#: PeGS2's default material fringe value for its sample images (N/m)
PEGS2_F_SIGMA = 140.0
#: PeGS2's default image scale for its sample images (m per px)
PEGS2_M_PER_PX = 0.007 / 160

WALL = -1  #: ``Contacts.partner`` code for a wall contact
NONE = -2  #: ``Contacts.partner`` code for a padded (absent) contact


class Disks(NamedTuple):
    """Disk geometry.

    Attributes:
      centers: (N, 2) px, ``(x, y)`` = (column, row).
      radii: (N,) px.
    """

    centers: jnp.ndarray
    radii: jnp.ndarray


class Contacts(NamedTuple):
    """Contact positions, padded to K per disk.

    Attributes:
      beta: (N, K) rad, contact angle on the rim (image coordinates).
      mask: (N, K) bool, True for real contacts.
      partner: (N, K) int, index of the other disk, ``WALL`` (-1) or ``NONE`` (-2).
    """

    beta: jnp.ndarray
    mask: jnp.ndarray
    partner: jnp.ndarray


class Forces(NamedTuple):
    """Contact forces in PeGS polar form.

    Attributes:
      f: (N, K) N, magnitude (``fn = f cos alpha`` is compressive for ``|alpha| < pi/2``).
      alpha: (N, K) rad, angle between the force and the inward normal.
    """

    f: jnp.ndarray
    alpha: jnp.ndarray


class Optics(NamedTuple):
    """Photoelastic and camera parameters.

    Attributes:
      f_sigma: material fringe value, N/m (thickness-integrated stress per fringe).
      m_per_px: metres per pixel.
      polariscope: ``"dark"`` (``I = I0 sin^2``) or ``"bright"`` (``I = I0 cos^2``).
      I0: fringe brightness (image units, usually [0, 1]).
      background: intensity added everywhere (image units).
      blur_sigma_px: Gaussian point-spread-function width, px (0 = none).
    """

    f_sigma: float = PEGS2_F_SIGMA
    m_per_px: float = PEGS2_M_PER_PX
    polariscope: str = "dark"
    I0: float = 1.0
    background: float = 0.0
    blur_sigma_px: float = 0.0


# --------------------------------------------------------------------------- validation


def _finite(name: str, a) -> np.ndarray:
    a = np.asarray(a)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains non-finite values (NaN or inf); fix the input")
    return a


def validate_disks(disks: Disks) -> None:
    """Host-side checks; raise ``ValueError`` naming the bad field."""
    c = _finite("Disks.centers", disks.centers)
    r = _finite("Disks.radii", disks.radii)
    if c.ndim != 2 or c.shape[-1] != 2:
        raise ValueError(f"Disks.centers must have shape (N, 2), got {c.shape}")
    if r.shape != c.shape[:1]:
        raise ValueError(f"Disks.radii must have shape ({c.shape[0]},), got {r.shape}")
    if np.any(r <= 0):
        raise ValueError(f"Disks.radii must be > 0 px; got min {r.min() if r.size else None}")


def validate_contacts(contacts: Contacts, n: int | None = None) -> None:
    b = _finite("Contacts.beta", contacts.beta)
    m = np.asarray(contacts.mask)
    p = np.asarray(contacts.partner)
    if b.ndim != 2 or m.shape != b.shape or p.shape != b.shape:
        raise ValueError(
            f"Contacts.beta, mask, partner must share one (N, K) shape; got {b.shape}, {m.shape}, {p.shape}")
    if n is not None and b.shape[0] != n:
        raise ValueError(f"Contacts has {b.shape[0]} rows but there are {n} disks")


def validate_forces(forces: Forces, shape: tuple | None = None) -> None:
    f = _finite("Forces.f", forces.f)
    a = _finite("Forces.alpha", forces.alpha)
    if f.shape != a.shape:
        raise ValueError(f"Forces.f {f.shape} and Forces.alpha {a.shape} must have the same shape")
    if shape is not None and f.shape != tuple(shape):
        raise ValueError(f"Forces have shape {f.shape} but contacts have shape {tuple(shape)}")


def validate_optics(optics: Optics) -> None:
    if not np.isfinite(optics.f_sigma) or optics.f_sigma <= 0:
        raise ValueError(f"Optics.f_sigma must be a finite value > 0 N/m, got {optics.f_sigma}")
    if not np.isfinite(optics.m_per_px) or optics.m_per_px <= 0:
        raise ValueError(f"Optics.m_per_px must be a finite value > 0, got {optics.m_per_px}")
    if optics.polariscope not in ("dark", "bright"):
        raise ValueError(f"Optics.polariscope must be 'dark' or 'bright', got {optics.polariscope!r}")
    if not np.isfinite(optics.blur_sigma_px) or optics.blur_sigma_px < 0:
        raise ValueError(f"Optics.blur_sigma_px must be >= 0, got {optics.blur_sigma_px}")
    for k in ("I0", "background"):
        if not np.all(np.isfinite(np.asarray(getattr(optics, k)))):
            raise ValueError(f"Optics.{k} must be finite")


def validate_scene(disks: Disks, contacts: Contacts, forces: Forces | None = None,
                   optics: Optics | None = None) -> None:
    """Validate a whole scene on the host before anything is traced."""
    validate_disks(disks)
    n = np.asarray(disks.radii).shape[0]
    validate_contacts(contacts, n)
    if forces is not None:
        validate_forces(forces, np.asarray(contacts.beta).shape)
    if optics is not None:
        validate_optics(optics)


# --------------------------------------------------------------------------- padding


def pad_contacts(betas: Sequence[Sequence[float]], partners: Sequence[Sequence[int]] | None = None,
                 forces: Sequence[Sequence[tuple[float, float]]] | None = None, K: int | None = None,
                 dtype=np.float64) -> tuple[Contacts, Forces | None]:
    """Pad ragged per-disk contact lists to a static K (host side, numpy).

    Args:
      betas: per disk, a list of contact angles (rad).
      partners: per disk, partner indices (``WALL`` for walls); default ``WALL``.
      forces: per disk, a list of ``(f, alpha)``; optional.
      K: static width; default the longest list (at least 1).

    Returns:
      ``(Contacts, Forces or None)`` with arrays of shape (N, K); padded entries have
      ``mask = False``, ``partner = NONE``, ``beta = f = alpha = 0``.
    """
    n = len(betas)
    kmax = max([len(b) for b in betas] + [1])
    K = kmax if K is None else int(K)
    if K < kmax:
        raise ValueError(f"K={K} is smaller than the longest contact list ({kmax})")
    beta = np.zeros((n, K), dtype)
    mask = np.zeros((n, K), bool)
    partner = np.full((n, K), NONE, np.int32)
    f = np.zeros((n, K), dtype)
    alpha = np.zeros((n, K), dtype)
    for i, b in enumerate(betas):
        k = len(b)
        beta[i, :k] = b
        mask[i, :k] = True
        partner[i, :k] = WALL if partners is None else np.asarray(partners[i], np.int32).reshape(-1)[:k]
        if forces is not None and k:
            fa = np.asarray(forces[i], dtype).reshape(k, 2)
            f[i, :k], alpha[i, :k] = fa[:, 0], fa[:, 1]
    contacts = Contacts(beta, mask, partner)
    return contacts, (Forces(f, alpha) if forces is not None else None)


# --------------------------------------------------------------------------- conversions


def subset_frame(disks: Disks, contacts: Contacts, sel) -> tuple[Disks, Contacts]:
    """The disks ``sel`` (M,) and their contacts as a frame of their own: partners inside the
    subset renumbered, partners outside it become walls at the same place (an independent fit
    of each disk sees the same point loads)."""
    sel = np.asarray(sel, np.int64)
    n = np.asarray(disks.radii).shape[0]
    new = np.full(n, -1, np.int64)
    new[sel] = np.arange(len(sel))
    part = np.asarray(contacts.partner)[sel]
    inside = part >= 0
    mapped = np.where(inside, new[np.where(inside, part, 0)], part)
    mapped = np.where(inside & (mapped < 0), WALL, mapped)
    mask = np.asarray(contacts.mask, bool)[sel]
    sub_c = Contacts(np.asarray(contacts.beta)[sel], mask, np.where(mask, mapped, NONE))
    return Disks(np.asarray(disks.centers)[sel], np.asarray(disks.radii)[sel]), sub_c


def _xp(*arrays):
    """NumPy for host inputs, jax.numpy for device arrays and tracers: host tables stay on the
    host (an eager jnp op compiles a small kernel per shape on first use)."""
    import jax

    return jnp if any(isinstance(a, jax.Array) for a in arrays) else np


def to_fnft(forces: Forces) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(f, alpha) -> (fn, ft), both (N, K) in N."""
    return forces.f * jnp.cos(forces.alpha), forces.f * jnp.sin(forces.alpha)


def from_fnft(fn, ft) -> Forces:
    """(fn, ft) -> Forces. Safe (NaN-free value and gradient) at fn = ft = 0. NumPy in,
    NumPy out; JAX arrays or tracers in, JAX out."""
    xp = _xp(fn, ft)
    fn = xp.asarray(fn)
    ft = xp.asarray(ft)
    r2 = fn * fn + ft * ft
    nz = r2 > 0
    f = xp.where(nz, xp.sqrt(xp.where(nz, r2, 1.0)), 0.0)
    alpha = xp.arctan2(xp.where(nz, ft, 0.0), xp.where(nz, fn, 1.0))
    return Forces(f, alpha)


def normal_tangent(beta) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Outward normal ``n`` and tangent ``t`` at rim angle beta, each (..., 2) as (x, y)."""
    c, s = jnp.cos(beta), jnp.sin(beta)
    return jnp.stack([c, s], -1), jnp.stack([s, -c], -1)


def to_vectors(contacts: Contacts, forces: Forces) -> jnp.ndarray:
    """Cartesian force on each disk at each contact, (N, K, 2) N as (Fx, Fy); 0 where masked
    (NumPy when every input is a host array, else JAX)."""
    xp = _xp(contacts.beta, contacts.mask, forces.f, forces.alpha)
    d = xp.asarray(contacts.beta) - xp.asarray(forces.alpha)
    v = -xp.asarray(forces.f)[..., None] * xp.stack([xp.cos(d), xp.sin(d)], -1)
    return xp.where(xp.asarray(contacts.mask)[..., None], v, 0.0)


def from_vectors(contacts: Contacts, vectors) -> Forces:
    """Inverse of :func:`to_vectors`: (N, K, 2) force vectors -> Forces (0 where masked)."""
    n, t = normal_tangent(contacts.beta)
    v = jnp.where(contacts.mask[..., None], vectors, 0.0)
    fn = -jnp.sum(v * n, -1)
    ft = -jnp.sum(v * t, -1)
    return from_fnft(fn, ft)


def balance_residual(disks: Disks, contacts: Contacts, forces: Forces, m_per_px: float = 1.0):
    """Net force and torque per disk.

    Returns:
      (N, 3): ``(sum Fx [N], sum Fy [N], sum torque [N m])`` with radius ``R_px * m_per_px``.
    """
    v = to_vectors(contacts, forces)
    _, ft = to_fnft(forces)
    torque = disks.radii * m_per_px * jnp.sum(jnp.where(contacts.mask, ft, 0.0), -1)
    return jnp.concatenate([v.sum(1), torque[:, None]], -1)


def balance_matrix(beta, mask) -> np.ndarray:
    """Host-side balance matrix A (…, 3, 2K) acting on ``x = [fn_1..fn_K, ft_1..ft_K]``.

    ``A x = (sum Fx, sum Fy, sum ft)``; torque / R is used so all rows are in N. Masked
    columns are zero.
    """
    beta = np.asarray(beta, float)
    m = np.asarray(mask, bool).astype(float)
    c, s = np.cos(beta) * m, np.sin(beta) * m
    z = np.zeros_like(c)
    row_x = np.concatenate([-c, -s], -1)
    row_y = np.concatenate([-s, c], -1)
    row_t = np.concatenate([z, m], -1)
    return np.stack([row_x, row_y, row_t], -2)


def nullspace_basis(beta, mask, tol: float = 1e-9) -> tuple[np.ndarray, np.ndarray]:
    """Orthonormal basis of balanced force vectors per disk (host side).

    The admissible ``x = [fn, ft]`` (2K,) satisfy ``A x = 0`` and ``x = 0`` on masked
    contacts. Returns ``B`` (N, 2K, M) with ``M = max(2K - 3, 1)`` columns (zero columns
    pad disks with fewer free parameters) and ``free`` (N, M) bool marking real columns.
    K = 2 active contacts leave 1 free parameter, K <= 1 none.
    """
    beta = np.atleast_2d(np.asarray(beta, float))
    mask = np.atleast_2d(np.asarray(mask, bool))
    n, K = beta.shape
    M = max(2 * K - 3, 1)
    A = balance_matrix(beta, mask)  # (n,3,2K)
    sel = np.concatenate([~mask, ~mask], -1).astype(float)  # coordinates forced to 0
    E = np.einsum("ni,ij->nij", sel, np.eye(2 * K))
    C = np.concatenate([A, E], -2)  # (n, 3+2K, 2K)
    _, s, vt = np.linalg.svd(C)
    smax = np.maximum(s[:, :1], 1e-300)
    null = np.concatenate([s, np.zeros((n, 2 * K - s.shape[1]))], -1) <= tol * smax if s.shape[1] < 2 * K else s <= tol * smax
    B = np.zeros((n, 2 * K, M))
    free = np.zeros((n, M), bool)
    for i in range(n):
        vecs = vt[i][null[i]]  # (m_i, 2K)
        m_i = min(len(vecs), M)
        B[i, :, :m_i] = vecs[:m_i].T
        free[i, :m_i] = True
    return B, free
