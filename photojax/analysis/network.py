"""The contact network: contacts per disk, rattlers, the mean contact number Z and the
contact fabric tensor.

Conventions: contacts with ``partner == WALL`` count as contacts; padded (``NONE``/masked)
do not.
"""
from __future__ import annotations

import numpy as np

from photojax.scene import NONE, WALL, Contacts, Forces


def live_contacts(contacts: Contacts, forces: Forces | None = None, min_force: float = 0.0,
                  count_walls: bool = True):
    """Host-side ``(mask, partner)`` (N, K): ``mask`` True for real contacts (disk or wall;
    not padded or masked; with ``forces``, only those with ``f > min_force``; without walls
    when ``count_walls=False``), ``partner`` the partner index (``WALL`` for walls)."""
    mask = np.asarray(contacts.mask, bool)
    partner = np.asarray(contacts.partner)
    m = mask & (partner != NONE)
    if forces is not None:
        m = m & (np.asarray(forces.f) > min_force)
    if not count_walls:
        m = m & (partner != WALL)
    return m, partner


def contact_counts(contacts: Contacts, n_disks: int | None = None, *, forces: Forces | None = None,
                   min_force: float = 0.0, count_walls: bool = True) -> np.ndarray:
    """Contacts per disk, (N,) int. Walls count (unless ``count_walls=False``); padded or
    masked entries do not; with ``forces``, contacts with ``f <= min_force`` do not."""
    m, _ = live_contacts(contacts, forces, min_force, count_walls)
    c = m.sum(1)
    if n_disks is not None and int(n_disks) != len(c):
        raise ValueError(f"n_disks={n_disks} but contacts have {len(c)} rows")
    return c.astype(np.int64)


def rattlers(contacts: Contacts, min_contacts: int = 3, iterative: bool = True, count_walls: bool = True, *,
             forces: Forces | None = None, min_force: float = 0.0) -> np.ndarray:
    """Rattlers, (N,) bool: disks with fewer than ``min_contacts`` contacts (3 for frictionless
    mechanical stability, 2 as in the paper for frictional disks). With ``iterative=True``
    the contacts of removed disks are removed from their partners too, until nothing changes."""
    m, partner = live_contacts(contacts, forces, min_force, count_walls)
    n = m.shape[0]
    rat = np.zeros(n, bool)
    disk_partner = partner >= 0
    safe = np.where(disk_partner, partner, 0)
    while True:
        alive = m & ~(disk_partner & rat[safe])  # drop contacts with rattlers
        new = (alive.sum(1) < min_contacts) & ~rat
        if not new.any():
            return rat
        rat |= new
        if not iterative:
            return rat


def coordination(contacts: Contacts, *, exclude_rattlers: bool = False, min_contacts: int = 3,
                 forces: Forces | None = None, min_force: float = 0.0, count_walls: bool = True) -> float:
    """Mean contact number Z. Each disk-disk contact counts once per disk (so Z = 2 N_c / N for
    a periodic packing). With ``exclude_rattlers`` the mean is over non-rattlers, counting only
    contacts between non-rattlers (and walls)."""
    m, partner = live_contacts(contacts, forces, min_force, count_walls)
    n = m.shape[0]
    if n == 0:
        return float("nan")
    if not exclude_rattlers:
        return float(m.sum() / n)
    rat = rattlers(contacts, min_contacts, True, count_walls, forces=forces, min_force=min_force)
    keep = ~rat
    if not keep.any():
        return 0.0
    safe = np.where(partner >= 0, partner, 0)
    alive = m & ~((partner >= 0) & rat[safe])
    return float(alive[keep].sum() / keep.sum())


def force_threshold(contacts: Contacts, forces: Forces, threshold: float, units: str = "mean", *,
                    iterations: int = 50) -> float:
    """The force (N, or the forces' unit) above which a contact counts towards Z.

    ``units="N"``: ``threshold`` itself. ``units="mean"``: ``threshold`` times the mean force
    of the contacts that count (over contact sides, as Z counts them: a disk-disk contact twice,
    a wall contact once), the fixed point of

        t = threshold * mean(f_c | f_c > t),

    iterated from ``t = 0`` (the mean over every live contact). Contacts with a force
    consistent with zero (near-contacts a photograph cannot tell from touching ones) then do
    not dilute the mean, so the same rule applied to a simulation's forces and to forces
    measured in its photographs gives the same threshold. Non-finite forces never count.

    Args:
      contacts, forces: (N, K) padded contacts and their forces.
      threshold: the threshold in ``units`` (>= 0).
      units: ``"mean"`` (a fraction of the counted contacts' mean force) or ``"N"``.

    Returns:
      the threshold force ``t`` (0 when no contact carries a positive force).
    """
    if units not in ("mean", "N"):
        raise ValueError(f"units must be 'mean' or 'N', got {units!r}")
    if not threshold >= 0:
        raise ValueError(f"threshold must be >= 0, got {threshold!r}")
    if units == "N":
        return float(threshold)
    m, _ = live_contacts(contacts)
    f = np.asarray(forces.f, float)[m]
    f = f[np.isfinite(f)]
    t = 0.0
    for _ in range(iterations):
        above = f[f > t]
        if not above.size:
            return t
        new = float(threshold * above.mean())
        if new == t:
            break
        t = new
    return t


def rattler_fraction(contacts: Contacts, min_contacts: int = 3, **kw) -> float:
    """Fraction of disks that are rattlers (iterative removal)."""
    r = rattlers(contacts, min_contacts, **kw)
    return float(r.mean()) if len(r) else float("nan")


def fabric_tensor(contacts: Contacts, *, select=None, forces: Forces | None = None, min_force: float = 0.0) -> np.ndarray:
    """Contact fabric tensor ``<n n^T>`` over contacts (2, 2), trace 1 (NaN without contacts).
    ``select`` (N,) bool restricts to those disks (e.g. non-rattlers)."""
    m, _ = live_contacts(contacts, forces, min_force)
    if select is not None:
        m = m & np.asarray(select, bool)[:, None]
    b = np.asarray(contacts.beta, float)[m]
    if b.size == 0:
        return np.full((2, 2), np.nan)
    n = np.stack([np.cos(b), np.sin(b)], -1)
    return n.T @ n / len(b)
