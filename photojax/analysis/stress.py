"""Stress of a packing: per-disk Cauchy stress and pressure, the frame mean, the virial and
wall pressures, and the mean overlap.

Stress is compressive-positive, in N/m (2D), and the pressure is its trace ``P = tr(sigma)``.
"""
from __future__ import annotations

import numpy as np

from photojax.analysis.network import live_contacts
from photojax.scene import NONE, WALL, Contacts, Disks, Forces, to_vectors


def contact_vectors(disks: Disks, contacts: Contacts, lever=None) -> np.ndarray:
    """Vector from each centre to its contact points, (N, K, 2) px: ``lever * (cos b, sin b)``
    with ``lever`` (N, K) (default the radius: the contact on the rim)."""
    R = np.asarray(disks.radii, float)
    beta = np.asarray(contacts.beta, float)
    lv = R[:, None] * np.ones_like(beta) if lever is None else np.asarray(lever, float)
    return lv[..., None] * np.stack([np.cos(beta), np.sin(beta)], -1)


def disk_stress(disks: Disks, contacts: Contacts, forces: Forces, areas, m_per_px: float = 1.0, *,
                lever=None) -> np.ndarray:
    """Per-disk Cauchy stress (N, 2, 2), N/m (compressive positive):
    ``sigma = -1/(2A) sum_c (F x^T + x F^T)`` with F the force on the disk and x the contact
    vector from the centre (``lever`` (N, K) px, default the radius), A the Voronoi area (px^2,
    converted with ``m_per_px``). Disks with non-finite or zero area get NaN."""
    F = np.asarray(to_vectors(contacts, forces), float)  # (N,K,2) N
    x = contact_vectors(disks, contacts, lever) * m_per_px
    m = np.asarray(contacts.mask, bool) & (np.asarray(contacts.partner) != NONE)
    F = np.where(m[..., None], F, 0.0)
    s = np.einsum("nki,nkj->nij", F, x)
    A = np.asarray(areas, float) * m_per_px ** 2
    with np.errstate(invalid="ignore", divide="ignore"):
        sig = -(s + np.swapaxes(s, -1, -2)) / (2 * A[:, None, None])
    return np.where((np.isfinite(A) & (A > 0))[:, None, None], sig, np.nan)


def pressure(stress) -> np.ndarray:
    """Per-disk pressure = trace of the per-disk stress, (N,)."""
    s = np.asarray(stress)
    return s[..., 0, 0] + s[..., 1, 1]


def mean_stress(stress, areas=None, select=None) -> np.ndarray:
    """Frame stress tensor (2, 2): the mean of the per-disk tensors, area-weighted if
    ``areas`` are given (the area-weighted mean is the exact frame average, equal to the
    virial stress of a periodic packing). ``select`` (N,) bool restricts the disks."""
    s = np.asarray(stress, float)
    ok = np.all(np.isfinite(s), (-1, -2))
    if select is not None:
        ok &= np.asarray(select, bool)
    if areas is None:
        return s[ok].mean(0) if ok.any() else np.full((2, 2), np.nan)
    A = np.asarray(areas, float)
    ok &= np.isfinite(A)
    return np.einsum("n,nij->ij", A[ok], s[ok]) / A[ok].sum()


def mean_pressure(stress, areas=None, select=None) -> float:
    """Frame pressure: trace of :func:`mean_stress` (disk average as in the paper when
    ``areas`` is None, area-weighted otherwise)."""
    return float(np.trace(mean_stress(stress, areas, select)))


def virial_stress(disks: Disks, contacts: Contacts, forces: Forces, area: float, *, box=None,
                  m_per_px: float = 1.0, lever=None) -> np.ndarray:
    """Virial (frame) stress (2, 2), N/m: ``-(1/A) sum_disks sum_c (F l^T + l F^T)/2 / 2`` with,
    for disk-disk contacts, the branch vector ``l`` = centre-to-centre vector (minimum image in
    a periodic ``box``) shared half by each disk, and for walls the contact vector. ``area`` in px^2."""
    F = np.asarray(to_vectors(contacts, forces), float)
    m, partner = live_contacts(contacts)
    c = np.asarray(disks.centers, float)
    safe = np.where(partner >= 0, partner, 0)
    l = c[safe] - c[:, None, :]
    if box is not None:
        L = np.broadcast_to(np.asarray(box, float), (2,))
        l = l - L * np.round(l / L)
    xw = contact_vectors(disks, contacts, lever)
    wall = partner == WALL
    l = np.where(wall[..., None], 2 * xw, l)  # walls: whole contact vector (factor 1/2 below)
    F = np.where(m[..., None], F, 0.0)
    s = np.einsum("nki,nkj->ij", F, l) * m_per_px / 2
    return -(s + s.T) / 2 / (area * m_per_px ** 2)


def virial_pressure(disks: Disks, contacts: Contacts, forces: Forces, area: float, **kw) -> float:
    """Trace of :func:`virial_stress`."""
    return float(np.trace(virial_stress(disks, contacts, forces, area, **kw)))


def wall_pressure(contacts: Contacts, forces: Forces, bounds, *, m_per_px: float = 1.0) -> float:
    """Pressure from the forces on the walls of a rectangle ``(xmin, ymin, xmax, ymax)`` px:
    ``F_x / L_y + F_y / L_x`` with ``F_x`` the mean of the total normal force on the two x-walls
    (N/m, trace convention)."""
    F = np.asarray(to_vectors(contacts, forces), float)
    m, partner = live_contacts(contacts)
    w = m & (partner == WALL)
    x0, y0, x1, y1 = map(float, bounds)
    Fw = F[w]
    Fx = 0.5 * np.abs(Fw[:, 0]).sum()
    Fy = 0.5 * np.abs(Fw[:, 1]).sum()
    return float((Fx / (y1 - y0) + Fy / (x1 - x0)) / m_per_px)


def mean_overlap(overlaps, radii, n_disks: int | None = None, per: str = "particle") -> float:
    """Mean overlap in units of the mean radius: ``per="particle"``: sum of pair overlaps / N
    (the paper's "average overlap per particle"); ``per="contact"``: mean over contacts."""
    d = np.asarray(overlaps, float)
    R = float(np.mean(radii))
    if per == "contact":
        return float(d.mean() / R) if d.size else 0.0
    if per != "particle":
        raise ValueError(f"per must be 'particle' or 'contact', got {per!r}")
    n = len(np.asarray(radii)) if n_disks is None else int(n_disks)
    return float(d.sum() / n / R)
