"""Synthetic scenes for tests, benchmarks, examples and the demo (host side, numpy)."""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from photojax.forward.stress import fringe_force
from photojax.scene import PEGS2_F_SIGMA, PEGS2_M_PER_PX, WALL, Contacts, Disks, Forces, nullspace_basis, pad_contacts


def random_betas(rng: np.random.Generator, k: int, min_sep: float = 0.5, max_gap: float = 0.9 * np.pi) -> np.ndarray:
    """k contact angles on the rim, pairwise at least ``min_sep`` rad apart.

    For k >= 3 no gap between neighbours exceeds ``max_gap`` (< pi), so strictly compressive
    balanced forces exist; for k = 2 the contacts are diametral within +- 0.3 rad.
    """
    if k == 2:
        b0 = rng.uniform(-np.pi, np.pi)
        return np.sort(np.angle(np.exp(1j * np.array([b0, b0 + np.pi + rng.uniform(-0.3, 0.3)]))))
    for _ in range(10000):
        b = np.sort(rng.uniform(-np.pi, np.pi, k))
        gaps = np.diff(np.concatenate([b, b[:1] + 2 * np.pi]))
        if k < 2 or (gaps.min() >= min_sep and gaps.max() <= max_gap):
            return b
    raise RuntimeError(f"could not place {k} contacts {min_sep} rad apart")


def _interior_point(beta, mu):
    """A strictly feasible balanced force vector x = [fn, ft] (LP: maximise the margin)."""
    from scipy.optimize import linprog

    k = len(beta)
    A = np.zeros((3, 2 * k + 1))
    A[:, :2 * k] = np.asarray(__import__("photojax.scene", fromlist=["balance_matrix"]).balance_matrix(
        beta[None], np.ones((1, k), bool))[0])
    # variables [fn, ft, t]; constraints fn >= t, |ft| <= mu fn - t, sum fn = k
    G = []
    for i in range(k):
        g = np.zeros(2 * k + 1); g[i] = -1; g[-1] = 1; G.append(g)
        g = np.zeros(2 * k + 1); g[k + i] = 1; g[i] = -mu; g[-1] = 1; G.append(g)
        g = np.zeros(2 * k + 1); g[k + i] = -1; g[i] = -mu; g[-1] = 1; G.append(g)
    Aeq = np.vstack([A, np.r_[np.ones(k), np.zeros(k), 0]])
    beq = np.r_[np.zeros(3), k]
    c = np.zeros(2 * k + 1); c[-1] = -1
    res = linprog(c, A_ub=np.array(G), b_ub=np.zeros(len(G)), A_eq=Aeq, b_eq=beq,
                  bounds=[(None, None)] * (2 * k + 1), method="highs")
    if not res.success or res.x[-1] <= 1e-9:
        return None
    return res.x[:2 * k]


def random_balanced_forces(rng: np.random.Generator, beta, mask, *, scale: float = 1.0, mu: float = 0.85,
                           min_fraction: float = 0.0, steps: int = 4, max_tries: int = 200) -> Forces:
    """Random forces that balance exactly (net force and torque 0), compressive
    (``fn > 0``) and inside the Coulomb cone ``|ft| <= mu fn``; mean ``f`` = ``scale``.

    Hit-and-run sampling of the feasible polytope inside each disk's balance null space,
    started from its most interior point (a small LP). ``min_fraction`` rejects draws
    where a force is below that fraction of the disk's mean force. Raises ``ValueError``
    for a contact geometry that admits no such forces (e.g. all contacts on one half).
    """
    beta = np.atleast_2d(np.asarray(beta, float))
    mask = np.atleast_2d(np.asarray(mask, bool))
    n, K = beta.shape
    fn = np.zeros((n, K))
    ft = np.zeros((n, K))
    for i in range(n):
        m = mask[i]
        k = int(m.sum())
        if k < 2:
            continue
        b = beta[i, m]
        x0 = _interior_point(b, mu)
        if x0 is None:
            raise ValueError(f"disk {i}: contacts at {np.round(b, 3)} admit no compressive balanced forces within mu={mu}")
        Bi, free = nullspace_basis(b[None], np.ones((1, k), bool))
        Bi = Bi[0][:, free[0]]
        # constraints G x <= 0: -fn, ft - mu fn, -ft - mu fn
        G = np.concatenate([np.c_[-np.eye(k), np.zeros((k, k))], np.c_[-mu * np.eye(k), np.eye(k)],
                            np.c_[-mu * np.eye(k), -np.eye(k)]])
        for _ in range(max_tries):
            x = x0.copy()
            for _ in range(steps):
                d = Bi @ rng.normal(size=Bi.shape[1])
                gd, gx = G @ d, G @ x
                with np.errstate(divide="ignore"):
                    lim = -gx / gd
                hi = np.min(lim[gd > 0]) if np.any(gd > 0) else 1.0
                lo = np.max(lim[gd < 0]) if np.any(gd < 0) else -1.0
                x = x + rng.uniform(0.02, 0.98) * (hi - lo) * d + lo * d
            f = np.hypot(x[:k], x[k:])
            if f.min() >= min_fraction * f.mean():
                break
        else:
            raise ValueError(f"disk {i}: no draw with min force >= {min_fraction} x mean in {max_tries} tries")
        s = scale / f.mean()
        fn[i, m], ft[i, m] = x[:k] * s, x[k:] * s
    f = np.hypot(fn, ft)
    alpha = np.arctan2(ft, np.where(f > 0, fn, 1.0))
    return Forces(f, np.where(mask, alpha, 0.0))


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


# --------------------------------------------------------------------------- dense packings


def _pair_energy_grad(q, radii, box, pi, pj):
    """Harmonic soft-disk energy on a fixed pair list + walls, and its gradient (numpy)."""
    n = len(radii)
    x = q.reshape(n, 2)
    d = x[pj] - x[pi]
    dist = np.sqrt(np.sum(d * d, 1)) + 1e-12
    s = radii[pi] + radii[pj]
    ov = np.maximum(0.0, 1.0 - dist / s)
    e = 0.5 * np.sum(ov * ov)
    # dE/d dist = -ov / s ; d dist / d x_j = d / dist
    g_pair = (-ov / s / dist)[:, None] * d
    g = np.zeros((n, 2))
    np.add.at(g, pj, g_pair)
    np.add.at(g, pi, -g_pair)
    w2 = 2 * radii
    for ax in (0, 1):
        lo = np.maximum(0.0, (radii - x[:, ax]) / w2)
        hi = np.maximum(0.0, (x[:, ax] + radii - box[ax]) / w2)
        e += 0.5 * np.sum(lo * lo + hi * hi)
        g[:, ax] += -lo / w2 + hi / w2
    return e, g.ravel()


def soft_disk_packing(rng: np.random.Generator, radii, box, *, max_rounds: int = 400, steps: int = 40):
    """Energy-minimised soft-disk packing of ``radii`` in the walled box ``(Lx, Ly)`` (px),
    from random positions: scipy L-BFGS on the harmonic energy (relative overlaps) with a
    neighbour list (Verlet skin) rebuilt whenever a disk has moved by half the skin.
    Returns centres (N, 2)."""
    from scipy.optimize import minimize
    from scipy.spatial import cKDTree

    radii = np.asarray(radii, float)
    box = np.asarray(box, float)
    n = len(radii)
    x = np.stack([rng.uniform(radii, box[0] - radii), rng.uniform(radii, box[1] - radii)], -1)
    skin = 0.6 * radii.min()
    e_old = np.inf
    for _ in range(max_rounds):
        pairs = np.array(sorted(cKDTree(x).query_pairs(2 * radii.max() + skin)), int).reshape(-1, 2)
        pi, pj = pairs[:, 0], pairs[:, 1]
        ref = x.copy()

        def fun(q):
            # keep each step inside the skin: penalise nothing, just clip via the list rebuild
            return _pair_energy_grad(q, radii, box, pi, pj)

        res = minimize(fun, x.ravel(), jac=True, method="L-BFGS-B",
                       options=dict(maxiter=steps, ftol=1e-16, gtol=1e-13, maxcor=20))
        xn = res.x.reshape(n, 2)
        moved = np.max(np.linalg.norm(xn - ref, axis=1))
        if moved > 0.5 * skin:  # list may be stale: take a damped step and rebuild
            s = 0.5 * skin / moved
            xn = ref + s * (xn - ref)
        x = xn
        e = float(res.fun)
        if moved <= 0.5 * skin and (res.success or abs(e_old - e) <= 1e-12 * max(e, 1e-30)):
            break
        e_old = e
    return x


def packing_contacts(centers, radii, box, *, tol: float = 0.0):
    """Overlapping pairs and wall contacts of a packing in the box ``(Lx, Ly)``.

    Disks with fewer than 2 contacts lose them (iteratively): they cannot be balanced.
    Returns ``pairs`` (C, 2) int (``j = WALL`` for walls) and ``normals`` (C, 2), the unit
    vector from disk ``i`` towards its contact.
    """
    from scipy.spatial import cKDTree

    c = np.asarray(centers, float)
    r = np.asarray(radii, float)
    tree = cKDTree(c)
    pairs = np.array(sorted(tree.query_pairs(2 * r.max() + tol)), int).reshape(-1, 2)
    d = np.linalg.norm(c[pairs[:, 1]] - c[pairs[:, 0]], axis=1) if len(pairs) else np.zeros(0)
    keep = d < r[pairs[:, 0]] + r[pairs[:, 1]] + tol if len(pairs) else np.zeros(0, bool)
    pairs = pairs[keep]
    nrm = (c[pairs[:, 1]] - c[pairs[:, 0]]) / d[keep, None] if len(pairs) else np.zeros((0, 2))
    wp, wn = [], []
    for i in range(len(r)):
        for ax, side in ((0, -1), (1, -1), (0, 1), (1, 1)):
            pos = c[i, ax] - r[i] if side < 0 else c[i, ax] + r[i] - box[ax]
            if (pos < tol) if side < 0 else (pos > -tol):
                v = np.zeros(2)
                v[ax] = side
                wp.append((i, WALL))
                wn.append(v)
    pairs = np.concatenate([pairs, np.array(wp, int).reshape(-1, 2)])
    nrm = np.concatenate([nrm, np.array(wn, float).reshape(-1, 2)])
    while True:  # disks with < 2 contacts cannot carry balanced forces
        cnt = np.bincount(pairs[:, 0], minlength=len(r)) + np.bincount(pairs[pairs[:, 1] >= 0, 1], minlength=len(r))
        bad = cnt < 2
        drop = bad[pairs[:, 0]] | ((pairs[:, 1] >= 0) & bad[np.maximum(pairs[:, 1], 0)])
        if not drop.any():
            break
        pairs, nrm = pairs[~drop], nrm[~drop]
    return pairs, nrm


def network_forces(rng: np.random.Generator, pairs, normals, n_disks: int, *, scale: float = 1.0, mu: float = 0.5,
                   fmin: float = 0.3, fmax: float = 2.5, draws: int = 4):
    """Contact forces of a whole network obeying Newton's third law, exact force and torque
    balance on every disk, ``fmin * scale <= fn <= fmax * scale`` and ``|ft| <= mu fn``: the
    mean of ``draws`` random vertices of that polytope (linear programming, scipy HiGHS).

    Returns ``(fn, ft)`` (C,) in N, in the frame of disk ``pairs[:, 0]`` (Newton's third law
    gives the same ``fn, ft`` in the partner's frame). Raises RuntimeError if infeasible.
    """
    from scipy import sparse
    from scipy.optimize import linprog

    pairs = np.asarray(pairs, int)
    nv = np.asarray(normals, float)
    C = len(pairs)
    rows, cols, vals = [], [], []

    def add(i, c, nx, ny):  # force on disk i: -(fn n + ft t), t = (ny, -nx)
        rows.extend([3 * i, 3 * i, 3 * i + 1, 3 * i + 1, 3 * i + 2])
        cols.extend([c, C + c, c, C + c, C + c])
        vals.extend([-nx, -ny, -ny, nx, 1.0])

    for c, ((i, j), (nx, ny)) in enumerate(zip(pairs, nv)):
        add(i, c, nx, ny)
        if j >= 0:
            add(j, c, -nx, -ny)
    A_eq = sparse.csr_matrix((vals, (rows, cols)), shape=(3 * n_disks, 2 * C))
    I = sparse.identity(C, format="csr")
    A_ub = sparse.vstack([sparse.hstack([-mu * I, I]), sparse.hstack([-mu * I, -I])]).tocsr()
    bounds = [(fmin * scale, fmax * scale)] * C + [(None, None)] * C
    sols = []
    for _ in range(draws):
        cost = np.concatenate([rng.normal(size=C), rng.normal(size=C) * 0.3])
        res = linprog(cost, A_ub=A_ub, b_ub=np.zeros(2 * C), A_eq=A_eq, b_eq=np.zeros(3 * n_disks),
                      bounds=bounds, method="highs")
        if res.status != 0:
            raise RuntimeError(f"no admissible network forces: {res.message}")
        sols.append(res.x)
    x = np.mean(sols, 0)
    return x[:C], x[C:]


class PackingFrame(NamedTuple):
    """A synthetic photograph of a dense packing with its ground truth (0-based pixels).

    Attributes:
      image: (H, W) fringe image (noise, blur, vignetting applied).
      disk_image: (H, W) unpolarised disk image (same lighting, blur and noise).
      disks, contacts, forces: the truth (per-disk padded contacts, partners filled in).
      pairs: (C, 2) contact list ``(i, j)``, ``j = WALL`` for walls; ``fn, ft``: (C,) N.
      walls: (xmin, ymin, xmax, ymax) px (may lie outside the image).
      edge: (N,) PeGS edge codes of disks cut by the image border (0 inside).
      optics: the optics used; I0, background: (N,) per-disk values before lighting.
      lighting: (H, W) the vignetting field.
    """

    image: np.ndarray
    disk_image: np.ndarray
    disks: Disks
    contacts: Contacts
    forces: Forces
    pairs: np.ndarray
    fn: np.ndarray
    ft: np.ndarray
    walls: tuple
    edge: np.ndarray
    optics: object
    I0: np.ndarray
    background: np.ndarray
    lighting: np.ndarray


def _disk_coverage(shape, centers, radii, ss: int = 4):
    """Anti-aliased disk coverage (H, W) in [0, 1] (ss x ss sub-samples per pixel)."""
    H, W = shape
    cov = np.zeros(shape, np.float32)
    o = (np.arange(ss) + 0.5) / ss - 0.5
    for (x, y), r in zip(np.asarray(centers), np.asarray(radii)):
        x0, x1 = max(int(np.floor(x - r)) - 1, 0), min(int(np.ceil(x + r)) + 2, W)
        y0, y1 = max(int(np.floor(y - r)) - 1, 0), min(int(np.ceil(y + r)) + 2, H)
        if x0 >= x1 or y0 >= y1:
            continue
        xx = np.arange(x0, x1)[None, :, None, None] + o[None, None, None, :] - x
        yy = np.arange(y0, y1)[:, None, None, None] + o[None, None, :, None] - y
        inside = (xx * xx + yy * yy <= r * r).mean((2, 3))
        cov[y0:y1, x0:x1] = np.maximum(cov[y0:y1, x0:x1], inside)
    return cov


def packing_frame(rng: np.random.Generator, n: int = 250, *, r_small: float = 28.0, size_ratio: float = 0.74,
                  frac_small: float = 0.5, aspect: float = 4 / 3, phi: float = 0.86, fringes: float = 1.5,
                  mu: float = 0.5, f_sigma: float = PEGS2_F_SIGMA, m_per_px: float = PEGS2_M_PER_PX, noise: float = 0.01,
                  blur_sigma_px: float = 0.8, vignetting: float = 0.15, cut_px: float | None = None,
                  margin_px: float = 8.0, I0: float = 0.8, background: float = 0.04, disk_level: float = 0.75,
                  supersample: int = 2, K: int | None = None, dtype=np.float64) -> PackingFrame:
    """Render a dense bidisperse packing the way a camera would see it.

    ``n`` disks (``frac_small`` of radius ``r_small``, the rest ``r_small / size_ratio``) are
    packed by energy minimisation in a walled box at packing fraction ``phi`` (a little above
    jamming); contacts are the overlapping pairs and wall contacts; forces come from
    :func:`network_forces` (Newton's third law, exact balance, Coulomb cone, mean ~ ``fringes``
    fringe forces of a small disk). The box's left and top walls lie ``cut_px`` outside the
    image (default 0.3 r_small), so the disks along them are cut by the image border.
    Lighting: a radial vignetting ``1 - vignetting * rho^2`` multiplies both images; Gaussian
    blur and noise (``noise`` std) are applied after.
    """
    import jax.numpy as jnp

    from photojax.forward.render import gaussian_blur, render
    from photojax.scene import Optics

    r_large = r_small / size_ratio
    ns = int(round(frac_small * n))
    radii = np.concatenate([np.full(ns, r_small), np.full(n - ns, r_large)])
    rng.shuffle(radii)
    area = np.sum(np.pi * radii ** 2) / phi
    Ly = np.sqrt(area / aspect)
    box = (aspect * Ly, Ly)
    cen = soft_disk_packing(rng, radii, box)
    pairs, nrm = packing_contacts(cen, radii, box)
    scale = fringes * fringe_force(r_small, f_sigma, m_per_px)
    fn, ft = network_forces(rng, pairs, nrm, n, scale=scale, mu=mu)
    cut = 0.3 * r_small if cut_px is None else cut_px
    centers = cen - cut
    walls = (-cut, -cut, box[0] - cut, box[1] - cut)
    W = int(np.ceil(box[0] - cut + margin_px))
    H = int(np.ceil(box[1] - cut + margin_px))
    # per-disk contact lists
    betas = [[] for _ in range(n)]
    partners = [[] for _ in range(n)]
    fl = [[] for _ in range(n)]
    for c, ((i, j), v) in enumerate(zip(pairs, nrm)):
        f = np.hypot(fn[c], ft[c])
        a = np.arctan2(ft[c], fn[c])
        betas[i].append(np.arctan2(v[1], v[0]))
        partners[i].append(j)
        fl[i].append((f, a))
        if j >= 0:
            betas[j].append(np.arctan2(-v[1], -v[0]))
            partners[j].append(i)
            fl[j].append((f, a))
    contacts, forces = pad_contacts(betas, partners, fl, K=K, dtype=dtype)
    disks = Disks(centers.astype(dtype), radii.astype(dtype))
    I0s = I0 * (1 + 0.05 * rng.standard_normal(n))
    bgs = background * (1 + 0.2 * rng.standard_normal(n)).clip(0.2)
    optics = Optics(f_sigma=f_sigma, m_per_px=m_per_px, I0=I0, background=background * 0.5, blur_sigma_px=0.0)
    img = np.asarray(render((H, W), disks, contacts, forces, optics, I0=jnp.asarray(I0s), background=jnp.asarray(bgs),
                            supersample=supersample, dtype=jnp.float64 if dtype == np.float64 else jnp.float32))
    yy, xx = np.mgrid[0:H, 0:W]
    rho2 = ((xx - W / 2) ** 2 + (yy - H / 2) ** 2) / ((W / 2) ** 2 + (H / 2) ** 2)
    light = 1.0 - vignetting * rho2
    cov = _disk_coverage((H, W), centers, radii)
    dimg = 0.1 + (disk_level - 0.1) * cov
    out = []
    for a in (img, dimg):
        a = a * light
        if blur_sigma_px > 0:
            a = np.asarray(gaussian_blur(jnp.asarray(a), float(blur_sigma_px)))
        out.append((a + noise * rng.standard_normal(a.shape)).astype(np.float32))
    edge = np.zeros(n, int)
    x, y, r = centers[:, 0], centers[:, 1], radii
    pen = np.stack([r - x, x + r - (W - 1), r - y, y + r - (H - 1)], -1)
    codes = np.array([-1, 1, -2, 2])
    k = np.argmax(pen, 1)
    edge = np.where(pen.max(1) > 0, codes[k], 0)
    return PackingFrame(out[0], out[1], disks, contacts, forces, pairs, fn, ft, walls, edge, optics._replace(
        blur_sigma_px=blur_sigma_px), I0s, bgs, light.astype(np.float32))


def contact_key(i, j, beta):
    """Key of a contact seen from disk ``i``: ``(i, j)`` for a disk-disk contact, ``(i, -1, side)``
    for a wall, ``side`` = the nearest quarter turn of ``beta`` (0 right, 1 bottom, 2 left, 3 top)."""
    return (i, j) if j >= 0 else (i, -1, int(np.round(beta / (np.pi / 2))) % 4)


def truth_contacts(frame) -> dict:
    """``{contact_key: (fn, ft)}`` (N) of a :class:`PackingFrame`'s true contacts, per disk side."""
    beta = np.asarray(frame.contacts.beta)
    part = np.asarray(frame.contacts.partner)
    f = np.asarray(frame.forces.f)
    al = np.asarray(frame.forces.alpha)
    return {contact_key(i, part[i, k], beta[i, k]): (f[i, k] * np.cos(al[i, k]), f[i, k] * np.sin(al[i, k]))
            for i, k in zip(*np.nonzero(np.asarray(frame.contacts.mask)))}


def match_frame(frame, disks_df, contacts_df) -> dict:
    """Compare a pipeline result with a :class:`PackingFrame`'s truth.

    Args:
      frame: the truth.
      disks_df, contacts_df: :class:`photojax.pipeline.frame.FrameResult` tables (``x, y, r`` and
        ``id1, id2, beta, fn, ft``).

    Returns:
      dict with ``k`` (truth index of each detected disk), ``centre_err`` and ``radius_err``
      (px, per detected disk), ``precision`` and ``recall`` of the contacts (per disk side),
      and ``force_err`` (``|F_found - F_true| / |F_true|`` of each matched contact).
    """
    from scipy.spatial import cKDTree

    c = np.asarray(frame.disks.centers, float)
    r = np.asarray(frame.disks.radii, float)
    d, k = cKDTree(c).query(disks_df[["x", "y"]].to_numpy())
    tr = truth_contacts(frame)
    found = {contact_key(k[row.id1], k[row.id2] if row.id2 >= 0 else -1, row.beta): (row.fn, row.ft)
             for row in contacts_df.itertuples()}
    tp = set(found) & set(tr)
    err = np.array([np.hypot(found[q][0] - tr[q][0], found[q][1] - tr[q][1]) / np.hypot(*tr[q]) for q in tp])
    return {"k": k, "centre_err": d, "radius_err": np.abs(disks_df.r.to_numpy() - r[k]),
            "precision": len(tp) / max(len(found), 1), "recall": len(tp) / max(len(tr), 1), "force_err": err}


# --------------------------------------------------------------------------- solver test scenes


def rim_fringes_to_scale(fringes: float, depth: float = 0.1) -> float:
    """Mean force, in :func:`fringe_force` units, whose Flamant field alone shows ``fringes``
    fringe orders at ``depth * R`` from the contact (along its normal): ``2 f / (pi d) =
    N f_sigma`` with ``d = depth R`` and ``F1 = pi R f_sigma / 4`` gives ``f / F1 = 2 N depth``
    (checked against the forward model in tests/test_forward.py)."""
    return 2.0 * fringes * depth


def sample_balanced(rng: np.random.Generator, beta, mask, *, mu: float = 0.85, tries: int = 2000,
                    accept=None):
    """One disk's balanced, compressive, Coulomb-admissible forces (fn, ft) with mean |f| = 1,
    or None. ``accept(fn, ft) -> bool`` adds a condition (e.g. a weak contact)."""
    beta = np.asarray(beta, float).reshape(1, -1)
    mask = np.asarray(mask, bool).reshape(1, -1)
    K = beta.shape[1]
    B, free = nullspace_basis(beta, mask)
    Bi = B[0][:, free[0]]
    m = mask[0]
    if m.sum() < 2:
        return np.zeros(K), np.zeros(K)
    for _ in range(tries):
        x = Bi @ rng.normal(size=Bi.shape[1])
        a, t = x[:K], x[K:]
        if a[m].sum() < 0:
            a, t = -a, -t
        if np.all(a[m] > 0) and np.all(np.abs(t[m]) <= mu * a[m]):
            s = 1.0 / np.hypot(a, t)[m].mean()
            a, t = np.where(m, a * s, 0.0), np.where(m, t * s, 0.0)
            if accept is None or accept(a[m], t[m]):
                return a, t
    return None


def friction_limit_forces(rng: np.random.Generator, beta, mask, *, mu: float = 0.85, tries: int = 200):
    """Balanced forces with one contact exactly on the Coulomb cone ``|ft| = mu fn`` (the
    others inside), mean |f| = 1: an interior admissible point pushed along a random
    null-space direction to the first cone boundary. Returns (fn, ft, k_limit) or None."""
    beta = np.asarray(beta, float).reshape(1, -1)
    mask = np.asarray(mask, bool).reshape(1, -1)
    K = beta.shape[1]
    m = mask[0]
    B, free = nullspace_basis(beta, mask)
    Bi = B[0][:, free[0]]
    for _ in range(tries):
        x0 = sample_balanced(rng, beta, mask, mu=0.5 * mu)
        if x0 is None:
            return None
        x0 = np.concatenate(x0)
        d = Bi @ rng.normal(size=Bi.shape[1])
        # largest s with all |ft| <= mu fn along x0 + s d (scan then bisect)
        ok = lambda s: np.all(mu * (x0[:K] + s * d[:K])[m] - np.abs(x0[K:] + s * d[K:])[m] >= 0)
        hi = 1e-3
        while ok(hi) and hi < 1e3:
            hi *= 2
        if hi >= 1e3:
            continue
        lo = 0.0
        for _ in range(80):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if ok(mid) else (lo, mid)
        x = x0 + lo * d
        fn, ft = x[:K], x[K:]
        g = mu * fn - np.abs(ft)
        k = int(np.argmin(np.where(m, g, np.inf)))
        s = 1.0 / np.hypot(fn, ft)[m].mean()
        return np.where(m, fn * s, 0.0), np.where(m, ft * s, 0.0), k
    return None


def _two_contact_betas(rng):
    b0 = rng.uniform(-np.pi, np.pi)
    return np.array([b0, b0 + np.pi + rng.uniform(-0.6, 0.6)])


def random_frame(rng: np.random.Generator, n: int, *, radii=(30.0, 60.0), k=(2, 6), fringes=(1.0, 4.0),
                 mu: float = 0.85, min_sep: float = 0.5, K: int | None = None, gap: float = 4.0, accept=None,
                 betas_fn=None, forces_fn=None, pitch: float | None = None):
    """``n`` independent balanced disks (radii uniform in ``radii`` px, contact counts in
    ``k``, mean force uniform in ``fringes`` x :func:`fringe_force`) on a square grid,
    re-drawing contact angles until admissible forces exist (compressive, inside the cone).

    ``betas_fn(rng, k) -> angles`` and ``forces_fn(rng, beta, mask) -> (fn, ft) | None``
    customise the draw (defaults: :func:`random_betas` with ``min_sep``, two contacts nearly
    diametral, and :func:`sample_balanced`). Returns ``(shape, Disks, Contacts, Forces)``
    with partners ``WALL``.
    """
    from photojax.scene import from_fnft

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
        ki = int(rng.integers(kk[0], kk[1] + 1))
        for _ in range(1000):
            if betas_fn is not None:
                b = np.asarray(betas_fn(rng, ki), float)
            elif ki == 2:
                b = _two_contact_betas(rng)
            else:
                b = random_betas(rng, ki, min_sep)
            b = np.angle(np.exp(1j * b))
            bb = np.zeros(Kw)
            mm = np.zeros(Kw, bool)
            bb[:ki], mm[:ki] = b, True
            if ki == 0:
                out = (np.zeros(Kw), np.zeros(Kw))
            else:
                out = (forces_fn or (lambda r, be, ma: sample_balanced(r, be, ma, mu=mu, tries=300, accept=accept)))(
                    rng, bb, mm)
            if out is not None:
                break
        else:
            raise RuntimeError(f"could not draw admissible forces for disk {i}")
        scale = rng.uniform(*fringes) * fringe_force(R[i], PEGS2_F_SIGMA, PEGS2_M_PER_PX) if not np.isscalar(fringes) else \
            fringes * fringe_force(R[i], PEGS2_F_SIGMA, PEGS2_M_PER_PX)
        beta[i], mask[i] = bb, mm
        fn[i], ft[i] = out[0][:Kw] * scale, out[1][:Kw] * scale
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
    A = balance_matrix_np(beta, mask)  # (n,3,8)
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


def balance_matrix_np(beta, mask):
    from photojax.scene import balance_matrix

    return balance_matrix(beta, mask)
