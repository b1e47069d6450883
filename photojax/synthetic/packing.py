"""Dense bidisperse packings: soft-disk energy minimisation in a walled box and its contact
network (host side, numpy, scipy)."""
from __future__ import annotations

import numpy as np

from photojax.scene import WALL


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
