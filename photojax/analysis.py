"""Jamming analysis shared by experiments (image pipeline) and simulations (jamming.py).

Contact numbers and rattlers, Voronoi areas, per-disk Cauchy stress and pressure, the mean
stress and fabric tensors, virial and wall pressures, and the paper's fits (Majmudar et al.
2007): power laws ``Z - Zc = a (phi - phi_c)^beta`` and ``P = b (phi - phi_c)^psi``, the phi_c
scan of Table S-I, phi_c by the paper's two criteria, the Henkes-Chakraborty relation,
exponential rattler decay and the bulk modulus ``B = phi dP/dphi``.

Every fit goes through :func:`photojax.inverse.lsq.least_squares` and returns a :class:`FitReport`
whose ``ok`` is False (with a ``message``) when the solver did not converge or the result
fails sanity checks (non-finite values or intervals, exponent out of range, phi_c outside the
data, too few points): failure is reported, never garbage.

Conventions: contacts with ``partner == WALL`` count as contacts; padded (``NONE``/masked)
do not. Stress is compressive-positive, ``P = tr(sigma)`` (REFERENCE.md section 3).
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from photojax.inverse.lsq import Status, least_squares
from photojax.scene import NONE, WALL, Contacts, Disks, Forces, to_vectors

# --------------------------------------------------------------------------- contacts and Z


def _host_contacts(contacts: Contacts):
    mask = np.asarray(contacts.mask, bool)
    partner = np.asarray(contacts.partner)
    return mask & (partner != NONE), partner


def contact_counts(contacts: Contacts, n_disks: int | None = None, *, forces: Forces | None = None,
                   min_force: float = 0.0, count_walls: bool = True) -> np.ndarray:
    """Contacts per disk, (N,) int. Walls count (unless ``count_walls=False``); padded or
    masked entries do not; with ``forces``, contacts with ``f <= min_force`` do not."""
    m, partner = _host_contacts(contacts)
    if forces is not None:
        m = m & (np.asarray(forces.f) > min_force)
    if not count_walls:
        m = m & (partner != WALL)
    c = m.sum(1)
    if n_disks is not None and int(n_disks) != len(c):
        raise ValueError(f"n_disks={n_disks} but contacts have {len(c)} rows")
    return c.astype(np.int64)


def rattlers(contacts: Contacts, min_contacts: int = 3, iterative: bool = True, count_walls: bool = True, *,
             forces: Forces | None = None, min_force: float = 0.0) -> np.ndarray:
    """Rattlers, (N,) bool: disks with fewer than ``min_contacts`` contacts (3 for frictionless
    mechanical stability, 2 as in the paper for frictional disks). With ``iterative=True``
    the contacts of removed disks are removed from their partners too, until nothing changes."""
    m, partner = _host_contacts(contacts)
    if forces is not None:
        m = m & (np.asarray(forces.f) > min_force)
    if not count_walls:
        m = m & (partner != WALL)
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
    m, partner = _host_contacts(contacts)
    if forces is not None:
        m = m & (np.asarray(forces.f) > min_force)
    if not count_walls:
        m = m & (partner != WALL)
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


def rattler_fraction(contacts: Contacts, min_contacts: int = 3, **kw) -> float:
    """Fraction of disks that are rattlers (iterative removal)."""
    r = rattlers(contacts, min_contacts, **kw)
    return float(r.mean()) if len(r) else float("nan")


# --------------------------------------------------------------------------- Voronoi


def _polygon_area(v: np.ndarray) -> float:
    c = v.mean(0)
    order = np.argsort(np.arctan2(v[:, 1] - c[1], v[:, 0] - c[0]))
    v = v[order]
    x, y = v[:, 0], v[:, 1]
    return 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def voronoi_areas(centers, *, box=None, bounds=None) -> np.ndarray:
    """Voronoi cell area of every centre, (N,).

    Args:
      centers: (N, 2) ``(x, y)``.
      box: ``(Lx, Ly)`` of a periodic box with origin 0 (3 x 3 periodic images are added).
      bounds: ``(xmin, ymin, xmax, ymax)`` of a bounded frame: cells are clipped to the
        rectangle exactly (each centre is mirrored across the four edges, whose bisectors are
        the edges themselves). Centres must lie inside.

    Exactly one of ``box`` / ``bounds``. The areas tile the box / rectangle.
    """
    from scipy.spatial import Voronoi

    c = np.asarray(centers, float)
    if c.ndim != 2 or c.shape[1] != 2:
        raise ValueError(f"centers must have shape (N, 2), got {c.shape}")
    n = len(c)
    if (box is None) == (bounds is None):
        raise ValueError("give exactly one of box=(Lx, Ly) (periodic) or bounds=(xmin, ymin, xmax, ymax)")
    if n == 0:
        return np.zeros(0)
    if box is not None:
        L = np.broadcast_to(np.asarray(box, float), (2,))
        c = np.mod(c, L)
        shifts = np.array([(i, j) for i in (0, -1, 1) for j in (0, -1, 1)], float) * L
        pts = (c[None] + shifts[:, None]).reshape(-1, 2)
    else:
        x0, y0, x1, y1 = map(float, bounds)
        if not (x1 > x0 and y1 > y0):
            raise ValueError(f"bounds must be (xmin, ymin, xmax, ymax) with max > min, got {bounds}")
        if np.any((c[:, 0] < x0) | (c[:, 0] > x1) | (c[:, 1] < y0) | (c[:, 1] > y1)):
            raise ValueError("all centers must lie inside bounds")
        mirrors = [c, c * [-1, 1] + [2 * x0, 0], c * [-1, 1] + [2 * x1, 0], c * [1, -1] + [0, 2 * y0],
                   c * [1, -1] + [0, 2 * y1]]
        pts = np.concatenate(mirrors)
        if n < 3:  # Qhull needs some spread: add far corners (outside every original cell)
            big = 10 * max(x1 - x0, y1 - y0)
            pts = np.concatenate([pts, [[x0 - big, y0 - big], [x1 + big, y0 - big], [x0 - big, y1 + big],
                                        [x1 + big, y1 + big]]])
    vor = Voronoi(pts)
    areas = np.empty(n)
    for i in range(n):
        reg = vor.regions[vor.point_region[i]]
        if len(reg) == 0 or -1 in reg:
            areas[i] = np.nan
        else:
            areas[i] = _polygon_area(vor.vertices[reg])
    return areas


# --------------------------------------------------------------------------- stress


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


def principal_stresses(sigma) -> tuple[float, float]:
    """(s1, s2), s1 >= s2, of a (2, 2) tensor."""
    w = np.linalg.eigvalsh(np.asarray(sigma, float))
    return float(w[1]), float(w[0])


def shear_stress(sigma) -> float:
    """Shear part (s1 - s2) / 2 of a (2, 2) stress tensor."""
    s = np.asarray(sigma, float)
    return float(np.sqrt(0.25 * (s[0, 0] - s[1, 1]) ** 2 + s[0, 1] ** 2))


def fabric_tensor(contacts: Contacts, *, select=None, forces: Forces | None = None, min_force: float = 0.0) -> np.ndarray:
    """Contact fabric tensor ``<n n^T>`` over contacts (2, 2), trace 1 (NaN without contacts).
    ``select`` (N,) bool restricts to those disks (e.g. non-rattlers)."""
    m, _ = _host_contacts(contacts)
    if forces is not None:
        m = m & (np.asarray(forces.f) > min_force)
    if select is not None:
        m = m & np.asarray(select, bool)[:, None]
    b = np.asarray(contacts.beta, float)[m]
    if b.size == 0:
        return np.full((2, 2), np.nan)
    n = np.stack([np.cos(b), np.sin(b)], -1)
    return n.T @ n / len(b)


def anisotropy(tensor) -> float:
    """``(l1 - l2) / (l1 + l2)`` of a symmetric (2, 2) tensor (0 isotropic); for a fabric
    tensor this is half the usual ``a = 2 (l1 - l2)``."""
    l1, l2 = principal_stresses(tensor)
    return float((l1 - l2) / (l1 + l2)) if (l1 + l2) != 0 else float("nan")


def virial_stress(disks: Disks, contacts: Contacts, forces: Forces, area: float, *, box=None,
                  m_per_px: float = 1.0, lever=None) -> np.ndarray:
    """Virial (frame) stress (2, 2), N/m: ``-(1/A) sum_disks sum_c (F l^T + l F^T)/2 / 2`` with,
    for disk-disk contacts, the branch vector ``l`` = centre-to-centre vector (minimum image in
    a periodic ``box``) shared half by each disk, and for walls the contact vector. ``area`` in px^2."""
    F = np.asarray(to_vectors(contacts, forces), float)
    m, partner = _host_contacts(contacts)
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
    m, partner = _host_contacts(contacts)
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


# --------------------------------------------------------------------------- fits


class FitReport(NamedTuple):
    """A fit's outcome.

    Attributes:
      name: model name.
      params, stderr: dicts by parameter name (fixed parameters have stderr 0).
      ci: dict of (low, high) 95 % (or ``level``) Student-t intervals.
      rmse: root mean squared residual (in the fitted space: log10 for ``log=True`` fits).
      n: number of data points used.
      status: :class:`photojax.inverse.lsq.Status` code of the solver.
      ok: solver converged and all sanity checks passed.
      message: "" or why the fit is not ok.
      extra: dict of model-specific information (e.g. the Henkes-Chakraborty bound).
    """

    name: str
    params: dict
    stderr: dict
    ci: dict
    rmse: float
    n: int
    status: int
    ok: bool
    message: str
    extra: dict

    def pm(self, key: str) -> float:
        """Half width of the interval of ``key``."""
        lo, hi = self.ci[key]
        return 0.5 * (hi - lo)


def _safe_pow(x, p):
    pos = x > 0
    return jnp.where(pos, jnp.where(pos, x, 1.0) ** p, 0.0)


def _zlaw_res(p, args):
    """Z = Zc + a max(phi - phi_c, 0)^beta, params (Zc, a, beta, phi_c). Points below phi_c
    count (as Zc) only when ``flat`` (phi_c fitted: keeps the cost continuous in phi_c)."""
    phi, y, w, valid, flat = args
    zc, a, b, pc = p
    model = zc + a * _safe_pow(phi - pc, b)
    ok = valid & ((phi > pc) | flat)
    return jnp.where(ok, (model - y) * w, 0.0), ok


def _plaw_res(p, args):
    """P = P0 + b (phi - phi_c)^psi (linear), params (b, psi, phi_c, P0)."""
    phi, y, w, valid, flat = args
    b, s, pc, p0 = p
    model = p0 + b * _safe_pow(phi - pc, s)
    ok = valid & ((phi > pc) | flat)
    return jnp.where(ok, (model - y) * w, 0.0), ok


def _plaw_log_res(p, args):
    """log10 P = log10 b + psi log10(phi - phi_c), params (log10 b, psi, phi_c, unused)."""
    phi, y, w, valid, _ = args
    lb, s, pc, _ = p
    x = phi - pc
    ok = valid & (x > 0) & (y > 0)
    lx = jnp.log10(jnp.where(ok, x, 1.0))
    ly = jnp.log10(jnp.where(ok, y, 1.0))
    return jnp.where(ok, (lb + s * lx - ly) * w, 0.0), ok


def _report(name, names, res_row, fixed, level, n_used, checks, extra=None, transform=None):
    from scipy import stats

    p = np.asarray(res_row.params, float)
    se = np.asarray(res_row.stderr, float)
    dof = max(int(res_row.dof), 1)
    t = stats.t.ppf(0.5 + level / 2, dof)
    params = {k: float(v) for k, v in zip(names, p)}
    stderr = {k: (0.0 if fixed[i] else float(se[i])) for i, k in enumerate(names)}
    ci = {k: (params[k] - t * stderr[k], params[k] + t * stderr[k]) for k in names}
    if transform:
        params, stderr, ci = transform(params, stderr, ci)
    rmse = float(np.sqrt(2 * float(res_row.cost) / max(n_used, 1)))
    status = int(res_row.status)
    msgs = []
    if status != Status.CONVERGED:
        msgs.append(f"solver status {Status.name(status)}")
    if n_used < len(names) - int(np.sum(fixed)) + 1:
        msgs.append(f"too few points ({n_used})")
    if not all(np.isfinite(v) for v in params.values()):
        msgs.append("non-finite parameters")
    free_se = [stderr[k] for i, k in enumerate(names) if not fixed[i]]
    if not all(np.isfinite(free_se)):
        msgs.append("non-finite uncertainties (degenerate fit)")
    for ok, msg in checks(params):
        if not ok:
            msgs.append(msg)
    return FitReport(name, params, stderr, ci, rmse, int(n_used), status, not msgs, "; ".join(msgs), extra or {})


def _prep(phi, y, sigma=None, select=None):
    phi = np.asarray(phi, float).ravel()
    y = np.asarray(y, float).ravel()
    if phi.shape != y.shape:
        raise ValueError(f"phi {phi.shape} and the data {y.shape} must have the same length")
    w = np.ones_like(y) if sigma is None else 1.0 / np.asarray(sigma, float).ravel()
    valid = np.isfinite(phi) & np.isfinite(y) & np.isfinite(w) & (w > 0)
    if select is not None:
        valid &= np.asarray(select, bool)
    return phi, np.where(valid, y, 0.0), np.where(valid, w, 1.0), valid


def fit_contact_number(phi, Z, *, phi_c=None, phi_c0=None, Zc0=None, beta0=0.5, sigma=None, select=None,
                       level=0.95, max_steps=200) -> FitReport:
    """Fit ``Z - Zc = a (phi - phi_c)^beta`` to the points with ``phi > phi_c``.

    ``phi_c`` given: fixed (Table S-I); else fitted from ``phi_c0`` (default: just below the
    smallest phi where Z exceeds its median). Parameters ``Zc, a, beta, phi_c``."""
    phi, y, w, valid = _prep(phi, Z, sigma, select)
    fixed_pc = phi_c is not None
    if phi_c0 is None:
        phi_c0 = phi_c if fixed_pc else float(np.min(phi[valid])) - 1e-4
    pc = float(phi_c if fixed_pc else phi_c0)
    above = valid & (phi > pc)
    if above.sum() < 2:
        return FitReport("contact_number", {}, {}, {}, float("nan"), int(above.sum()), Status.DIVERGED, False,
                         "fewer than 2 points above phi_c", {})
    zc0 = float(np.min(y[above])) - 0.05 * float(np.ptp(y[above]) + 1e-12) if Zc0 is None else float(Zc0)
    x = phi[above] - pc
    a0 = float((np.max(y[above]) - zc0) / max(np.max(x), 1e-12) ** beta0)
    p0 = np.array([[zc0, a0, beta0, pc]])
    pm = np.array([[True, True, True, not fixed_pc]])
    args = tuple(np.asarray(v)[None] for v in (phi, y, w, valid)) + (np.asarray([False]),)
    res = least_squares(_zlaw_res, p0, args, param_mask=pm, max_steps=max_steps)
    row = _row(res)
    n_used = int(np.sum(valid & (phi > float(row.params[3]))))
    lo, hi = float(np.min(phi[valid])), float(np.max(phi[valid]))
    checks = lambda p: [(0.0 < p["beta"] < 3.0, f"beta={p['beta']:.3g} outside (0, 3)"),
                        (p["a"] > 0, f"amplitude a={p['a']:.3g} <= 0"),
                        (fixed_pc or (lo - 0.05 <= p["phi_c"] < hi), f"phi_c={p['phi_c']:.5f} outside the data")]
    return _report("contact_number", ["Zc", "a", "beta", "phi_c"], row, [False, False, False, fixed_pc], level,
                   n_used, checks)


def fit_pressure(phi, P, *, phi_c=None, phi_c0=None, psi0=1.0, log=True, background=None, sigma=None,
                 select=None, level=0.95, max_steps=200) -> FitReport:
    """Fit ``P = b (phi - phi_c)^psi`` (+ a fitted background ``P0`` when ``log=False`` and
    ``background="fit"``) to the points with ``phi > phi_c``.

    ``log=True`` fits ``log10 P`` (relative errors, for data spanning decades; points with
    ``P <= 0`` are dropped); ``sigma`` then is the uncertainty of ``log10 P``. Parameters
    ``b, psi, phi_c`` (and ``P0``)."""
    phi, y, w, valid = _prep(phi, P, sigma, select)
    fixed_pc = phi_c is not None
    if phi_c0 is None:
        phi_c0 = phi_c if fixed_pc else float(np.min(phi[valid])) - 1e-4
    pc = float(phi_c if fixed_pc else phi_c0)
    above = valid & (phi > pc) & ((y > 0) if log else True)
    if above.sum() < 2:
        return FitReport("pressure", {}, {}, {}, float("nan"), int(above.sum()), Status.DIVERGED, False,
                         "fewer than 2 usable points above phi_c", {})
    x = phi[above] - pc
    if log:
        lx, ly = np.log10(x), np.log10(y[above])
        s0, lb0 = np.polyfit(lx, ly, 1) if len(lx) > 1 else (psi0, ly[0])
        s0 = float(np.clip(s0, 0.2, 4.0))
        p0 = np.array([[lb0, s0, pc, 0.0]])
        pm = np.array([[True, True, not fixed_pc, False]])
        fn = _plaw_log_res
    else:
        fitbg = background == "fit"
        p00 = 0.0 if background in (None, "fit") else float(background)
        b0 = float((np.max(y[above]) - p00) / max(np.max(x), 1e-12) ** psi0)
        p0 = np.array([[b0, psi0, pc, p00]])
        pm = np.array([[True, True, not fixed_pc, fitbg]])
        fn = _plaw_res
    flat = (not log) and (not fixed_pc) and background == "fit"  # a fitted background: P0 below phi_c
    args = tuple(np.asarray(v)[None] for v in (phi, y, w, valid)) + (np.asarray([flat]),)
    res = least_squares(fn, p0, args, param_mask=pm, max_steps=max_steps)
    row = _row(res)
    pcf = float(row.params[2])
    n_used = int(np.sum(valid & ((phi > pcf) | flat) & ((y > 0) if log else True)))
    lo, hi = float(np.min(phi[valid])), float(np.max(phi[valid]))
    names = ["log10_b" if log else "b", "psi", "phi_c", "P0"]
    fixed = [False, False, fixed_pc, bool(pm[0, 3] == False)]  # noqa: E712

    def transform(p, se, ci):
        if log:
            p = dict(p)
            p["b"] = 10 ** p["log10_b"]
            se = dict(se)
            se["b"] = p["b"] * np.log(10) * se["log10_b"]
            ci = dict(ci)
            ci["b"] = (10 ** ci["log10_b"][0], 10 ** ci["log10_b"][1])
        return p, se, ci

    checks = lambda p: [(0.0 < p["psi"] < 6.0, f"psi={p['psi']:.3g} outside (0, 6)"),
                        (p.get("b", 1.0) > 0, "amplitude b <= 0"),
                        (fixed_pc or (lo - 0.05 <= p["phi_c"] < hi), f"phi_c={p['phi_c']:.5f} outside the data")]
    return _report("pressure", names, row, fixed, level, n_used, checks, {"log": bool(log)}, transform)


def _row(res):
    return type(res)(*[np.asarray(v)[0] for v in res])


def power_law_curve(phi, report: FitReport, kind: str = "Z") -> np.ndarray:
    """Evaluate a fitted Z or P power law at phi (NaN below phi_c)."""
    p = report.params
    x = np.asarray(phi, float) - p["phi_c"]
    with np.errstate(invalid="ignore"):
        if kind == "Z":
            return np.where(x > 0, p["Zc"] + p["a"] * np.abs(x) ** p["beta"], np.nan)
        return np.where(x > 0, p.get("P0", 0.0) + p["b"] * np.abs(x) ** p["psi"], np.nan)


def phi_c_scan(phi, Z_without, Z_with=None, phi_cs=None, *, level=0.95, beta0=0.5, max_steps=200):
    """Table S-I: for each fixed phi_c, fit ``Z - Zc = a (phi - phi_c)^beta`` (Zc, a, beta free)
    without and with rattlers, all phi_c at once (one batched least-squares call).

    Returns a pandas DataFrame with columns ``phi_c, Zc_nr, Zc_nr_pm, beta_nr, beta_nr_pm,
    rmse_nr, n_nr, ok_nr`` and the same with ``_r`` for the data with rattlers (``pm`` = half
    width of the ``level`` interval)."""
    import pandas as pd
    from scipy import stats

    phi = np.asarray(phi, float).ravel()
    if phi_cs is None:
        lo = float(np.min(phi))
        phi_cs = lo + np.linspace(-0.001, 0.002, 8)
    phi_cs = np.asarray(phi_cs, float).ravel()
    out = {"phi_c": phi_cs}
    for tag, Z in (("nr", Z_without), ("r", Z_with)):
        if Z is None:
            continue
        ph, y, w, valid = _prep(phi, Z)
        B = len(phi_cs)
        p0 = []
        for pc in phi_cs:
            ab = valid & (ph > pc)
            if ab.sum() == 0:
                p0.append([0.0, 1.0, beta0, pc])
                continue
            zc0 = float(np.min(y[ab])) - 0.05 * float(np.ptp(y[ab]) + 1e-12)
            a0 = float((np.max(y[ab]) - zc0) / max(np.max(ph[ab] - pc), 1e-12) ** beta0)
            p0.append([zc0, a0, beta0, pc])
        pm = np.tile([True, True, True, False], (B, 1))
        args = tuple(np.broadcast_to(np.asarray(v), (B, len(ph))) for v in (ph, y, w, valid)) + (np.zeros(B, bool),)
        res = least_squares(_zlaw_res, np.array(p0), args, param_mask=pm, max_steps=max_steps)
        P = np.asarray(res.params)
        se = np.asarray(res.stderr)
        n_used = np.array([int(np.sum(valid & (ph > pc))) for pc in phi_cs])
        t = stats.t.ppf(0.5 + level / 2, np.maximum(n_used - 3, 1))
        rmse = np.sqrt(2 * np.asarray(res.cost) / np.maximum(n_used, 1))
        ok = (np.asarray(res.status) == Status.CONVERGED) & np.all(np.isfinite(se[:, :3]), 1) & (n_used >= 4) \
            & (P[:, 2] > 0) & (P[:, 2] < 3) & (P[:, 1] > 0) & (t * se[:, 2] < P[:, 2])
        out.update({f"Zc_{tag}": P[:, 0], f"Zc_{tag}_pm": t * se[:, 0], f"beta_{tag}": P[:, 2],
                    f"beta_{tag}_pm": t * se[:, 2], f"rmse_{tag}": rmse, f"n_{tag}": n_used, f"ok_{tag}": ok})
    return pd.DataFrame(out)


def table_markdown(df) -> str:
    """Table S-I as markdown (``value +- pm`` cells)."""
    has_r = "Zc_r" in df
    head = "| phi_c | Zc (no rattlers) | beta (no rattlers) | RMSE |" + (" Zc (rattlers) | beta (rattlers) | RMSE |" if has_r else "")
    sep = "|---" * (4 + 3 * has_r) + "|"
    rows = []
    for _, r in df.iterrows():
        if bool(r.ok_nr):
            s = f"| {r.phi_c:.5f} | {r.Zc_nr:.3f} ± {r.Zc_nr_pm:.3f} | {r.beta_nr:.3f} ± {r.beta_nr_pm:.3f} | {r.rmse_nr:.3f} |"
        else:
            s = f"| {r.phi_c:.5f} | fit failed | fit failed | {r.rmse_nr:.3f} |"
        if has_r:
            if bool(r.ok_r):
                s += f" {r.Zc_r:.3f} ± {r.Zc_r_pm:.3f} | {r.beta_r:.3f} ± {r.beta_r_pm:.3f} | {r.rmse_r:.3f} |"
            else:
                s += f" fit failed | fit failed | {r.rmse_r:.3f} |"
        rows.append(s)
    return "\n".join([head, sep] + rows)


def phi_c_criteria(phi, P, Z=None, *, z_target: float = 4.0, n_background: int | None = None,
                   n_sigma: float = 3.0) -> dict:
    """phi_c by the paper's two criteria.

    * ``"pressure"``: where P rises above the background: the background level and noise are
      the median and MAD-scale of the lowest-phi points (``n_background``, default the lowest
      quarter); phi_c is interpolated where P first exceeds ``level + n_sigma * noise`` and stays
      above it for all larger phi.
    * ``"contact"``: where Z (e.g. without rattlers) first reaches ``z_target`` (4 for
      frictionless disks, 3 in the paper's frictional experiment), interpolated linearly.

    Returns ``{"pressure": phi_c or NaN, "contact": phi_c or NaN, "background": level,
    "noise": noise}``.
    """
    phi = np.asarray(phi, float).ravel()
    order = np.argsort(phi)
    phi = phi[order]
    P = np.asarray(P, float).ravel()[order]
    out = {"pressure": float("nan"), "contact": float("nan")}
    nb = max(3, len(phi) // 4) if n_background is None else int(n_background)
    bg = P[:nb]
    level = float(np.median(bg))
    noise = float(1.4826 * np.median(np.abs(bg - level)))
    thr = level + n_sigma * max(noise, 1e-300)
    above = P > thr
    if above.any() and not above.all():
        # last index below threshold after which all points are above
        idx = np.nonzero(~above)[0]
        k = int(idx[-1])
        if k + 1 < len(phi):
            p0, p1 = P[k], P[k + 1]
            fr = (thr - p0) / (p1 - p0) if p1 != p0 else 0.0
            out["pressure"] = float(phi[k] + fr * (phi[k + 1] - phi[k]))
    out["background"], out["noise"] = level, noise
    if Z is not None:
        Z = np.asarray(Z, float).ravel()[order]
        hit = np.nonzero(Z >= z_target)[0]
        if len(hit):
            k = int(hit[0])
            if k == 0:
                out["contact"] = float(phi[0])
            else:
                z0, z1 = Z[k - 1], Z[k]
                fr = (z_target - z0) / (z1 - z0) if z1 != z0 else 0.0
                out["contact"] = float(phi[k - 1] + fr * (phi[k] - phi[k - 1]))
    return out


def henkes_chakraborty(Z, Pc, Zc, C):
    """The printed relation: ``P = Pc (1 + u - [(4u^2 + 1)^(1/2) - 1]/2)``, ``u = C (Z - Zc)``.
    ``(P - Pc)/Pc`` is bounded above by 1/2 (``u -> inf``)."""
    u = C * (np.asarray(Z, float) - Zc)
    return Pc * (1 + u - 0.5 * (np.sqrt(4 * u * u + 1) - 1))


def _hc_res(p, args):
    Z, y, w, valid = args
    pc, zc, c = p
    u = c * (Z - zc)
    model = pc * (1 + u - 0.5 * (jnp.sqrt(4 * u * u + 1) - 1))
    return jnp.where(valid, (model - y) * w, 0.0), valid


def fit_henkes_chakraborty(Z, P, *, Pc0=None, Zc0=None, C0=1.0, sigma=None, select=None, level=0.95,
                           max_steps=300) -> FitReport:
    """Fit the Henkes-Chakraborty relation as printed for ``Pc, Zc, C``; ``extra`` reports the
    bound (``(P - Pc)/Pc <= 1/2``, i.e. ``P <= 1.5 Pc``) and how many data exceed it."""
    Z = np.asarray(Z, float).ravel()
    _, y, w, valid = _prep(Z, P, sigma, select)
    if valid.sum() < 4:
        return FitReport("henkes_chakraborty", {}, {}, {}, float("nan"), int(valid.sum()), Status.DIVERGED, False,
                         "fewer than 4 points", {"bound": 0.5})
    pc0 = float(np.max(y[valid]) / 1.5 * 1.05) if Pc0 is None else float(Pc0)
    zc0 = float(np.median(Z[valid])) if Zc0 is None else float(Zc0)
    starts = [[pc0, zc0, C0], [pc0, zc0, 10 * C0], [pc0, float(np.min(Z[valid])), C0],
              [pc0 * 2, zc0, 0.3 * C0]]
    B = len(starts)
    args = tuple(np.broadcast_to(np.asarray(v), (B, len(Z))) for v in (Z, y, w, valid))
    res = least_squares(_hc_res, np.array(starts, float), args, max_steps=max_steps)
    cost = np.where(np.asarray(res.status) == Status.CONVERGED, np.asarray(res.cost), np.inf)
    k = int(np.argmin(cost)) if np.isfinite(cost).any() else int(np.argmin(np.asarray(res.cost)))
    row = type(res)(*[np.asarray(v)[k] for v in res])
    p = np.asarray(row.params)
    ratio = (y[valid] - p[0]) / p[0]
    extra = {"bound": 0.5, "max_ratio": float(np.max(ratio)), "n_above_bound": int(np.sum(ratio > 0.5)),
             "P_max_model": float(1.5 * p[0])}
    checks = lambda q: [(q["Pc"] > 0, "Pc <= 0"), (q["C"] > 0, "C <= 0")]
    return _report("henkes_chakraborty", ["Pc", "Zc", "C"], row, [False] * 3, level, int(valid.sum()), checks, extra)


def _exp_res(p, args):
    phi, y, w, valid = args
    a, xi, pc, c = p
    model = c + a * jnp.exp(-(phi - pc) / xi)
    return jnp.where(valid, (model - y) * w, 0.0), valid


def fit_rattler_decay(phi, fraction, phi_c, *, offset: bool = False, sigma=None, level=0.95,
                      max_steps=200) -> FitReport:
    """Fit the exponential decay of the rattler fraction above phi_c (the paper's finding):
    ``n_r = A exp(-(phi - phi_c)/xi)`` (``+ c`` with ``offset=True``) on ``phi > phi_c``."""
    phi, y, w, valid = _prep(phi, fraction, sigma)
    valid &= phi > phi_c
    if valid.sum() < 3:
        return FitReport("rattler_decay", {}, {}, {}, float("nan"), int(valid.sum()), Status.DIVERGED, False,
                         "fewer than 3 points above phi_c", {})
    x, yy = phi[valid] - phi_c, y[valid]
    pos = yy > 0
    if pos.sum() >= 2:
        sl, ic = np.polyfit(x[pos], np.log(yy[pos]), 1)
        xi0 = -1.0 / sl if sl < 0 else float(np.ptp(x) or 1e-3)
        a0 = float(np.exp(ic))
    else:
        xi0, a0 = float(np.ptp(x) or 1e-3), float(np.max(yy) or 1e-3)
    p0 = np.array([[a0, xi0, phi_c, 0.0]])
    pm = np.array([[True, True, False, bool(offset)]])
    args = tuple(np.asarray(v)[None] for v in (phi, y, w, valid))
    row = _row(least_squares(_exp_res, p0, args, param_mask=pm, max_steps=max_steps))
    checks = lambda q: [(q["xi"] > 0, "decay length xi <= 0"), (q["A"] > 0, "A <= 0")]
    return _report("rattler_decay", ["A", "xi", "phi_c", "c"], row, [False, False, True, not offset], level,
                   int(valid.sum()), checks)


def bulk_modulus(phi, P, report: FitReport | None = None) -> np.ndarray:
    """Bulk modulus ``B = phi dP/dphi``: from the fitted power law if ``report`` is given
    (``B = phi b psi (phi - phi_c)^(psi - 1)``), else by finite differences on the sorted data
    (returned in the input order)."""
    phi = np.asarray(phi, float).ravel()
    if report is not None:
        p = report.params
        x = phi - p["phi_c"]
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(x > 0, phi * p["b"] * p["psi"] * np.abs(x) ** (p["psi"] - 1), np.nan)
    P = np.asarray(P, float).ravel()
    o = np.argsort(phi)
    B = np.empty_like(phi)
    B[o] = phi[o] * np.gradient(P[o], phi[o])
    return B
