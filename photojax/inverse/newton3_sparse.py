"""Newton's third law mode, block-sparse: one force per shared contact, the frame fitted
jointly at the cost of a few independent Levenberg-Marquardt steps.

Unknowns ``z``: per disk-disk contact one Cartesian force ``(Fx, Fy)`` on its first disk
(its partner carries ``-F``), per wall (or unmatched) contact its own ``(fn, ft)``, all in
units of the frame's median fringe force; plus each disk's nuisance ``u_i = (I0_i, bg_i)``.
Disk ``i``'s forces are ``x_i = T_i z[idx_i]`` (a 2x2 block per contact slot,
:class:`ContactMap`), so disk ``i``'s pixel residuals depend on its own contacts and ``u_i``
only and the Gauss-Newton matrix is block-sparse:

    H = sum_i P_i^T [T_i^T H^xx_i T_i, T_i^T H^xu_i; ., H^uu_i] P_i

with the per-disk dense blocks ``J_i^T J_i`` over ``(x_i, u_i)`` from one vmapped kernel over
the disks (per pixel the model depends on ``x`` only through the phase components, which are
linear in ``x``: the Jacobian is the per-pixel gradient times the phase basis). The ``u_i``
are eliminated per disk (Schur complement, ``S = H_zz - sum_i H_zu_i (H^uu_i)^-1 H_uz_i``),
``S dz = -g_red`` is solved by a sparse LU (SuperLU, :func:`scipy.sparse.linalg.splu`) and
``du_i`` back-substituted. The LM damping is Marquardt's (the diagonal of the data part),
Nielsen's update; the fit starts from the independent one (each pair's two one-sided
estimates averaged), so a few steps suffice.

Balance (each disk's net force and torque zero, as the independent mode's ``"exact"``
balance) enters as a stiff penalty ``1/2 w_i^2 |A_i x_i|^2`` with ``w_i =``
:data:`BALANCE_STIFFNESS` ``sqrt(n_pix_i)`` in fringe units: it lives inside each disk's
block (sparsity kept), equals the quasi-definite regularisation of the exact constraint's
KKT system (violations ~ 1e-9 of the forces) and tolerates the constraints' redundancy
(one-contact disks, clusters without walls) that an exact null space must detect. Its
covariance ``s^2 S^-1`` is the constrained one. The bounds penalties are not applied (as in
the dense mode, :mod:`~photojax.inverse.newton3`).
"""
from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from photojax import runtime
from photojax.inverse import lsq
from photojax.inverse.model import ModelSpec, model_intensity, phase_basis
from photojax.inverse.result import FrameFit
from photojax.scene import balance_matrix
from photojax.status import Status

__all__ = ["BALANCE_STIFFNESS", "MAX_REJECTS", "ContactMap", "SparseJoint", "contact_map", "fit_newton3_sparse"]

#: weight of the balance residuals per sqrt(fitted pixel), fringe units
BALANCE_STIFFNESS = 1e4
#: consecutive rejected steps after which the joint LM stops (converged)
MAX_REJECTS = 4
#: columns of the identity solved at once for the covariance blocks (SuperLU's solve slows
#: down sharply with wide right-hand sides: 468 columns took 0.04 s in batches of 8, 1.3 s in 128)
_COV_BATCH = 8


class ContactMap(NamedTuple):
    """Where every disk's contact forces live in the frame's unknowns (N disks, K slots).

    Attributes:
      idx: (N, K) int, the contact (pair or wall contact) of each slot (0 on padded slots;
        ``z[2 c: 2 c + 2]`` are contact c's unknowns).
      T: (N, K, 2, 2) ``(fn_ik, ft_ik) = T[i, k] z[2 c: 2 c + 2]`` in disk i's fringe units
        (zero on padded slots).
      nc: number of contacts (``nz = 2 nc`` unknowns).
      pairs: (Q, 4) int ``(i, k, j, l)``, the shared contacts (contacts ``0..Q-1``).
    """

    idx: np.ndarray
    T: np.ndarray
    nc: int
    pairs: np.ndarray


def contact_map(beta, kmask, F1, pairs, fref: float) -> ContactMap:
    """The :class:`ContactMap` of a frame: ``beta``, ``kmask`` (N, K), fringe forces ``F1``
    (N,) N, shared contacts ``pairs`` (Q, 4) (:func:`~photojax.inverse.newton3.pair_contacts`),
    unknowns in units of ``fref`` (N).

    For a pair ``(i, k, j, l)`` with force ``F`` on disk i, ``fn_ik = -F . n_ik``,
    ``ft_ik = -F . t_ik`` (``n = (cos b, sin b)``, ``t = (sin b, -cos b)``); disk j carries
    ``-F`` in the frame ``n_jl = -n_ik``, so ``(fn, ft)`` are the same numbers on both sides
    (detected betas of one contact differ from exactly opposite by rounding, 1e-7 rad in
    float32: the frame is not taken from them)."""
    n, K = kmask.shape
    nb = np.stack([np.cos(beta), np.sin(beta)], -1)
    tb = np.stack([np.sin(beta), -np.cos(beta)], -1)
    rot = np.stack([nb, tb], -2)  # (N, K, 2, 2): rows n, t
    idx = np.zeros((n, K), np.int64)
    T = np.zeros((n, K, 2, 2))
    Q = len(pairs)
    if Q:
        i, k, j, l = pairs.T
        idx[i, k] = idx[j, l] = np.arange(Q)
        T[i, k] = T[j, l] = -rot[i, k]  # disk j's contact frame: exactly the opposite of disk i's
    paired = np.zeros((n, K), bool)
    if Q:
        paired[pairs[:, 0], pairs[:, 1]] = paired[pairs[:, 2], pairs[:, 3]] = True
    ii, kk = np.nonzero(kmask & ~paired)
    idx[ii, kk] = Q + np.arange(len(ii))
    T[ii, kk] = np.eye(2)
    T *= (fref / np.asarray(F1, float))[:, None, None, None]
    T[~kmask] = 0.0
    return ContactMap(idx, T, Q + len(ii), np.asarray(pairs, np.int64).reshape(-1, 4))


def _local_map(cm: ContactMap):
    """Per disk the (2K, 2K) map from its local unknowns ``zl = z[cols]`` (``cols`` (N, 2K):
    slot k's two unknowns at 2k, 2k + 1) to ``x = [fn, ft]``."""
    n, K = cm.idx.shape
    L = np.zeros((n, 2 * K, 2 * K))
    k = np.arange(K)
    for a in range(2):
        for b in range(2):
            L[:, a * K + k, 2 * k + b] = cm.T[:, :, a, b]
    cols = np.stack([2 * cm.idx, 2 * cm.idx + 1], -1).reshape(n, 2 * K)
    return L, cols


def start_z(cm: ContactMap, fn, ft, status, F1, fref: float):
    """The start ``z`` (2 nc,) from the independent fit's forces ``fn, ft`` (N, K) (N): each
    pair's two one-sided Cartesian estimates averaged, a converged side weighted 10x.

    ``T[i, k] = (fref / F1_i) Q`` with ``Q`` orthogonal, so ``z = T^T (f / F1_i) / (fref / F1_i)^2``."""
    F1 = np.asarray(F1, float)[:, None, None]
    xk = np.stack([fn, ft], -1) / F1  # (N, K, 2) fringe units of each disk
    zk = np.einsum("nkba,nkb->nka", cm.T, np.nan_to_num(xk)) * (F1 / fref) ** 2
    on = np.abs(cm.T).sum((-1, -2)) > 0
    wk = np.where(np.asarray(status) == Status.CONVERGED, 1.0, 0.1)[:, None] * on
    z = np.zeros((cm.nc, 2))
    ws = np.zeros(cm.nc)
    np.add.at(z, cm.idx[on], wk[on][:, None] * zk[on])
    np.add.at(ws, cm.idx[on], wk[on])
    return (z / np.maximum(ws, 1e-300)[:, None]).ravel()


class DiskData(NamedTuple):
    """The per-disk pixel data of the joint fit (device arrays, N disks, P pixels, K slots):
    ``pts`` (N, P, 2) px from the centre, ``y`` (N, P), ``w`` (N, P) fitted pixels,
    ``inside`` (N, P), ``R`` (N,), ``beta``, ``kmask`` (N, K), ``sat`` (N,) clip level."""

    pts: jnp.ndarray
    y: jnp.ndarray
    w: jnp.ndarray
    inside: jnp.ndarray
    R: jnp.ndarray
    beta: jnp.ndarray
    kmask: jnp.ndarray
    sat: jnp.ndarray


def _pixel_params(spec: ModelSpec) -> int:
    """Per-pixel model inputs: phase (2), with the local blur model its x / y derivatives."""
    return 6 if spec.blur > 0 and spec.side == 0 else 2


def _pixel_model(spec: ModelSpec, q, y, sat):
    """The model intensity of one pixel from ``q = [phase inputs, I0, bg]`` (the per-disk model
    :func:`~photojax.inverse.model.model_intensity` with a unit basis)."""
    m = _pixel_params(spec)
    e = jnp.eye(m, dtype=q.dtype)
    args = {"S": e[None, :2], "y": y[None], "sat": sat, "inside": jnp.ones((1,), bool)}
    if m == 6:
        args |= {"Sx": e[None, 2:4], "Sy": e[None, 4:6]}
    return model_intensity(spec, q, args)[0]


def _disk_linearise(spec: ModelSpec, p, d: DiskData):
    """One disk's ``(cost, J^T J, J^T r)`` over ``p = [x (2K, fringe units), I0, bg]``."""
    S = phase_basis(d.pts, d.R, d.beta, d.kmask)  # (P, 2, 2K)
    K2 = S.shape[-1]
    x = p[:K2]
    if spec.side > 0:  # exact blur on crops: the model couples the pixels
        args = {"S": S, "y": d.y, "w": d.w, "inside": d.inside, "sat": d.sat}
        f = lambda q: jnp.where(d.w, model_intensity(spec, q, args) - d.y, 0.0)
        r, J = f(p), jax.jacfwd(f)(p)
    else:
        bases = [S]
        if _pixel_params(spec) == 6:
            basis = lambda pts: phase_basis(pts, d.R, d.beta, d.kmask)
            for c in range(2):
                bases.append(jax.jvp(basis, (d.pts,), (jnp.zeros_like(d.pts).at[:, c].set(1.0),))[1])
        q = jnp.concatenate([b @ x for b in bases] + [jnp.broadcast_to(p[K2:], (S.shape[0], 2))], -1)
        pm = partial(_pixel_model, spec)
        m = jax.vmap(pm, (0, 0, None))(q, d.y, d.sat)
        dq = jax.vmap(jax.grad(pm), (0, 0, None))(q, d.y, d.sat)  # (P, nq + 2)
        Jx = sum(jnp.einsum("pc,pck->pk", dq[:, 2 * i:2 * i + 2], b) for i, b in enumerate(bases))
        J = jnp.where(d.w[:, None], jnp.concatenate([Jx, dq[:, -2:]], -1), 0.0)
        r = jnp.where(d.w, m - d.y, 0.0)
    return 0.5 * jnp.sum(r * r), J.T @ J, J.T @ r


@partial(jax.jit, static_argnames=("spec", "bs"), compiler_options=runtime.JIT_OPTIONS)
def _linearise(params, data: DiskData, spec: ModelSpec, bs: int):
    """Every disk's ``(cost, J^T J, J^T r)``, ``bs`` disks at a time."""
    return jax.lax.map(lambda a: _disk_linearise(spec, *a), (params, data), batch_size=bs)


class _Normal(NamedTuple):
    """The linearisation at the current point: per-disk data cost (N,), the reduced blocks in
    local unknowns ``Hz`` (N, 2K, 2K) (penalty included), ``Hzu`` (N, 2K, 2), ``Huu`` (N, 2, 2),
    gradients ``gz`` (N, 2K), ``gu`` (N, 2), and the damping diagonal ``dz`` (nz,)."""

    cost: np.ndarray
    pen: np.ndarray
    Hz: np.ndarray
    Hzu: np.ndarray
    Huu: np.ndarray
    gz: np.ndarray
    gu: np.ndarray
    dz: np.ndarray


class SparseJoint:
    """The block-sparse Levenberg-Marquardt of the frame (see the module docstring).

    Args:
      plan: the frame's :class:`~photojax.inverse.plan.FramePlan`.
      pix: its :class:`~photojax.inverse.pixels.FramePixels`.
      spec: the image model (:class:`~photojax.inverse.model.ModelSpec`).
      start: the independent :class:`~photojax.inverse.result.FrameFit`.
      w: optional (N, P) fitted pixels of the lists of ``pix`` (default: the independent
        fit's, :func:`photojax.inverse.chunks.adaptive_exclusion` at its forces).
    """

    def __init__(self, plan, pix, spec: ModelSpec, start: FrameFit, w=None):
        from photojax.inverse.newton3 import pair_contacts

        n, K, s = plan.n, plan.K, plan.settings
        self.n, self.K, self.plan, self.spec = n, K, plan, spec
        self.fref = float(np.median(plan.F1)) if n else 1.0
        self.cm = contact_map(plan.beta, plan.kmask, plan.F1, pair_contacts(plan.partner, plan.kmask, plan.beta),
                              self.fref)
        self.L, self.cols = _local_map(self.cm)
        self.z = start_z(self.cm, start.fn, start.ft, start.status, plan.F1, self.fref)
        self.u = np.stack([start.I0, start.bg], -1).astype(float)
        w = _fitted_pixels(plan, pix, start) if w is None else np.asarray(w, bool)
        self.npix = w.sum(1).astype(float)
        self.data = _disk_data(plan, pix, w)
        self.act_u = np.stack([np.full(n, s.fit_I0), np.full(n, s.fit_background)], -1) & (self.npix > 0)[:, None]
        A = balance_matrix(plan.beta, plan.kmask)  # (N, 3, 2K)
        wb2 = BALANCE_STIFFNESS ** 2 * np.maximum(self.npix, 1.0)
        self.P = np.einsum("nij,nik->njk", A, A) * wb2[:, None, None]  # (N, 2K, 2K) penalty normal matrix
        self.bs = int(min(plan.bs, max(n, 1)))
        self.mode = "newton3-sparse"

    # ---- the linearisation
    def x_of(self, z):
        """Every disk's ``x = [fn, ft]`` (N, 2K), fringe units."""
        return np.einsum("nab,nb->na", self.L, z[self.cols])

    def linearise(self, z, u) -> _Normal:
        """Costs, Schur-ready blocks and gradients at ``(z, u)``."""
        x = self.x_of(z)
        p = lsq.to_device(np.concatenate([x, u], -1), self.plan.dtype)
        c, JTJ, JTr = (np.asarray(a, float) for a in _linearise(p, self.data, self.spec, self.bs))
        K2 = 2 * self.K
        Hx, gx = JTJ[:, :K2, :K2], JTr[:, :K2]
        Lt = self.L.transpose(0, 2, 1)
        Hd = Lt @ Hx @ self.L  # data part, local unknowns
        dz = np.bincount(self.cols.ravel(), np.diagonal(Hd, 0, 1, 2).ravel(), 2 * self.cm.nc)
        Px = np.einsum("nab,nb->na", self.P, x)
        pen = 0.5 * np.einsum("na,na->n", x, Px)
        act = self.act_u.astype(float)
        Huu = JTJ[:, K2:, K2:] * act[:, :, None] * act[:, None, :] + np.eye(2) * (1.0 - act)[:, :, None]
        return _Normal(c, pen, Hd + Lt @ self.P @ self.L, Lt @ JTJ[:, :K2, K2:] * act[:, None, :], Huu,
                       np.einsum("nba,nb->na", self.L, gx + Px), JTr[:, K2:] * act, dz)

    # ---- the step
    def reduced(self, nm: _Normal, lam: float):
        """The Schur complement ``S`` (sparse CSC, nz x nz) and ``g_red`` (nz,) at damping
        ``lam``, and the per-disk ``(H^uu + lam D_u)^-1`` (N, 2, 2)."""
        import scipy.sparse as sp

        du = np.maximum(np.diagonal(nm.Huu, 0, 1, 2), 1e-12 * max(float(np.max(nm.Huu, initial=0.0)), 1e-300))
        Hinv = np.linalg.inv(nm.Huu + (lam + 1e-12) * du[:, :, None] * np.eye(2))  # ridge: I0 with no fringe
        HzuHi = nm.Hzu @ Hinv
        Sd = nm.Hz - HzuHi @ nm.Hzu.transpose(0, 2, 1)
        gd = nm.gz - np.einsum("nab,nb->na", HzuHi, nm.gu)
        nz = 2 * self.cm.nc
        keep = np.repeat(self.plan.kmask, 2, axis=1)  # local unknowns of active slots
        kk = keep[:, :, None] & keep[:, None, :]
        rows = np.broadcast_to(self.cols[:, :, None], Sd.shape)[kk]
        cols = np.broadcast_to(self.cols[:, None, :], Sd.shape)[kk]
        dmax = max(float(nm.dz.max(initial=0.0)), 1e-300)
        d = lam * np.maximum(nm.dz, 1e-12 * dmax) + 1e-12 * dmax  # damping, and a ridge on undetermined forces
        ar = np.arange(nz)
        S = sp.csc_matrix((np.concatenate([Sd[kk], d]), (np.concatenate([rows, ar]), np.concatenate([cols, ar]))),
                          shape=(nz, nz))
        g = np.bincount(self.cols[keep], gd[keep], nz)
        return S, g, Hinv

    def step(self, nm: _Normal, lam: float):
        """The damped step ``(dz, du)`` and its predicted cost decrease."""
        S, g, Hinv = self.reduced(nm, lam)
        dz = -_factor(S).solve(g) if len(g) else g
        dzl = dz[self.cols] * np.repeat(self.plan.kmask, 2, axis=1)
        du = -np.einsum("nab,nb->na", Hinv, nm.gu + np.einsum("nab,na->nb", nm.Hzu, dzl)) * self.act_u
        # predicted decrease of the Gauss-Newton model: -g.d - 1/2 d^T H d, per disk summed
        Hd = np.einsum("nab,nb->na", nm.Hz, dzl) + np.einsum("nab,nb->na", nm.Hzu, du)
        Hu = np.einsum("nba,nb->na", nm.Hzu, dzl) + np.einsum("nab,nb->na", nm.Huu, du)
        pred = -(np.sum(nm.gz * dzl) + np.sum(nm.gu * du)) - 0.5 * (np.sum(dzl * Hd) + np.sum(du * Hu))
        return dz, du, float(pred)

    def run(self, steps: int, tol: float):
        """Levenberg-Marquardt from the start; returns ``(status, iterations)``. Converged when
        the predicted or the actual relative decrease falls below ``tol``, or after
        :data:`MAX_REJECTS` rejected steps in a row (a stationary point at the cost's
        precision: each rejection costs a linearisation of the frame)."""
        nm = self.linearise(self.z, self.u)
        c = float(np.sum(nm.cost + nm.pen))
        lam, nu, it, rejects, status = 1e-3, 2.0, 0, 0, Status.MAX_STEPS
        if not np.isfinite(c):
            status, steps = Status.DIVERGED, 0
        while it < steps:
            it += 1
            dz, du, pred = self.step(nm, lam)
            if not np.isfinite(pred) or pred <= tol * c:
                status = Status.CONVERGED
                break
            nn = self.linearise(self.z + dz, self.u + du)
            cn = float(np.sum(nn.cost + nn.pen))
            if np.isfinite(cn) and cn < c:
                rho = (c - cn) / pred
                self.z, self.u, nm, rejects = self.z + dz, self.u + du, nn, 0
                lam, nu = lam * max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3), 2.0
                c, done = cn, c - cn <= tol * c
            else:
                lam, nu, rejects = lam * nu, nu * 2.0, rejects + 1
                done = rejects >= MAX_REJECTS
            if done:
                status = Status.CONVERGED
                break
        self.nm = nm
        return status, it

    def covariance(self):
        """Covariance of every disk's x (N, 2K, 2K), fringe units squared: blocks of
        ``s^2 S^-1`` (``S`` the undamped Schur complement, ``s^2 = 2 cost / dof``)."""
        nm, n, K2 = self.nm, self.n, 2 * self.K
        S, _, _ = self.reduced(nm, 0.0)
        nz = S.shape[0]
        kf = np.array([0, 2, 3])[np.minimum(self.plan.kmask.sum(1), 2)]  # balance rank per disk
        dof = max(float(self.npix.sum()) - (nz - kf.sum()) - float(self.act_u.sum()), 1.0)
        s2 = 2.0 * float(nm.cost.sum()) / dof
        Sl = np.zeros((n, K2, K2))
        if nz:
            lu = _factor(S)
            owner = [np.nonzero((self.cols >= c0) & (self.cols < c0 + _COV_BATCH)) for c0 in range(0, nz, _COV_BATCH)]
            for b, c0 in enumerate(range(0, nz, _COV_BATCH)):
                m = min(_COV_BATCH, nz - c0)
                E = np.zeros((nz, m))
                E[c0 + np.arange(m), np.arange(m)] = 1.0
                X = lu.solve(E)  # columns c0 .. c0 + m of S^-1
                ii, bb = owner[b]
                Sl[ii, :, bb] = X[self.cols[ii], (self.cols[ii, bb] - c0)[:, None]]
        return self.L @ (Sl * s2) @ self.L.transpose(0, 2, 1)


def _factor(S):
    """Sparse LU of the symmetric positive definite ``S`` (CSC): a symmetric fill-reducing
    ordering, diagonal pivots (stable for SPD; half the fill of threshold pivoting)."""
    from scipy.sparse.linalg import splu

    return splu(S, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})


def _fitted_pixels(plan, pix, start: FrameFit):
    """The fitted pixels (N, P) of the independent fit: the lists' ``w_fit`` without the
    pixels where the fitted forces' fringes alias."""
    from photojax.inverse.chunks import adaptive_exclusion

    x = np.concatenate([start.fn, start.ft], -1) / plan.F1[:, None]
    eye = np.broadcast_to(np.eye(2 * plan.K), (plan.n, 2 * plan.K, 2 * plan.K))
    return adaptive_exclusion(plan, np.arange(plan.n), (plan.beta, plan.kmask, eye), np.nan_to_num(x), pix.w_fit,
                               (pix.px, pix.py))


def _disk_data(plan, pix, w) -> DiskData:
    """The device copy of the fitted pixels (lists compacted to their fitted pixels)."""
    px, py, yv, ins = pix.px, pix.py, pix.yv, pix.inside
    if plan.side == 0:  # pixel lists: only the fitted ones, bucketed like the independent LM
        o = np.argsort(~w, axis=1, kind="stable")[:, :pix.Pl]  # w keeps at most Pl pixels
        px, py, yv, ins, w = (np.take_along_axis(a, o, 1) for a in (px, py, yv, ins, w))
    dev = lambda a: lsq.to_device(a, plan.dtype)
    sat = pix.sat if pix.censor else np.inf
    return DiskData(dev(np.stack([px, py], -1)), dev(yv), lsq.to_device(w), lsq.to_device(ins), dev(plan.R),
                    dev(plan.beta), lsq.to_device(plan.kmask), dev(np.full(plan.n, sat)))


def fit_newton3_sparse(plan, pix, spec: ModelSpec, start: FrameFit) -> FrameFit:
    """The sparse joint fit (a :class:`~photojax.inverse.result.FrameFit`) from the
    independent one, ``start``."""
    jf = SparseJoint(plan, pix, spec, start)
    status, it = jf.run(int(plan.settings.newton3_steps), float(plan.tol))
    F1, K = plan.F1, plan.K
    covx = jf.covariance() * (F1 ** 2)[:, None, None]
    x = jf.x_of(jf.z) * F1[:, None]
    st = np.where(start.status == Status.DIVERGED, Status.MAX_STEPS, np.full(plan.n, status, np.int64))
    return FrameFit(x[:, :K], x[:, K:], jf.u[:, 0], jf.u[:, 1], jf.nm.cost, st,
                    np.full(plan.n, it, np.int64) + start.it, covx, jf.cm.pairs, jf.mode, jf.npix)
