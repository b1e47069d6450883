"""Random admissible contact forces: balanced (zero net force and torque), compressive and
inside the Coulomb cone, for one disk or a whole Newton's-third-law network (host side, numpy)."""
from __future__ import annotations

import numpy as np

from photojax.scene import Forces, balance_matrix, nullspace_basis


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
    A[:, :2 * k] = np.asarray(balance_matrix(beta[None], np.ones((1, k), bool))[0])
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
