"""Newton's third law mode, dense (``solver.newton3_solver = "dense"``): every shared
disk-disk contact carries one force, the frame is fitted jointly through its dense normal
matrix (small frames; the default is the block-sparse :mod:`~photojax.inverse.newton3_sparse`).

Each disk-disk contact carries one Cartesian force shared (equal and opposite) by both disks;
walls are one-sided. The frame's unknowns ``z`` map linearly onto every disk's
``x = [fn, ft]`` (``x_i = L_i z``), and balance is exact through a frame-level null space
``z = N eta`` of the stacked balance constraints (scipy) when the frame has at most
``newton3_exact_max`` unknowns, else it is enforced by penalty residuals. A blocked
Levenberg-Marquardt assembles the frame's normal matrix from per-disk Jacobian blocks
(parameters ``v = [eta, I0 (N), bg (N)]``). It starts from the independent fit.
"""
from __future__ import annotations

import warnings
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from photojax import runtime
from photojax.inverse import lsq
from photojax.inverse.model import ModelSpec, model_intensity
from photojax.inverse.result import FrameFit
from photojax.scene import balance_matrix
from photojax.status import Status

__all__ = ["JointFit", "fit_newton3", "pair_contacts"]


def pair_contacts(partner, kmask, beta):
    """Match both sides of each disk-disk contact: (Q, 4) int ``(i, k, j, l)``, ``i < j``."""
    pairs = []
    used = set()
    for i, k in zip(*np.nonzero(kmask & (partner >= 0))):
        j = int(partner[i, k])
        if j < i or (i, k) in used:
            continue
        cand = [l for l in np.nonzero(kmask[j] & (partner[j] == i))[0] if (j, l) not in used]
        if not cand:
            continue
        # several contacts between the same two disks: closest to beta_i + pi
        l = min(cand, key=lambda l: abs(np.angle(np.exp(1j * (beta[j, l] - beta[i, k] - np.pi)))))
        used.add((i, k))
        used.add((j, l))
        pairs.append((int(i), int(k), j, int(l)))
    return np.asarray(pairs, np.int64).reshape(-1, 4)


@partial(jax.jit, static_argnames=("spec",), compiler_options=runtime.JIT_OPTIONS)
def _blocks(params, S, y, w, inside, sat, spec):
    """Per-disk cost, J^T J and J^T r w.r.t. (x [2K, fringe units], I0, bg)."""

    def one(p, S, y, w, ins, s):
        args = {"S": S, "y": y, "w": w, "inside": ins, "sat": s}
        f = lambda q: jnp.where(w, model_intensity(spec, q, args) - y, 0.0)
        r = f(p)
        Jm = jax.jacfwd(f)(p)
        return 0.5 * jnp.sum(r * r), Jm.T @ Jm, Jm.T @ r

    return jax.vmap(one)(params, S, y, w, inside, sat)


@partial(jax.jit, static_argnames=("spec",), compiler_options=runtime.JIT_OPTIONS)
def _costs(params, S, y, w, inside, sat, spec):
    """Per-disk cost ``1/2 sum r^2``."""

    def one(p, S, y, w, ins, s):
        args = {"S": S, "y": y, "w": w, "inside": ins, "sat": s}
        r = jnp.where(w, model_intensity(spec, p, args) - y, 0.0)
        return 0.5 * jnp.sum(r * r)

    return jax.vmap(one)(params, S, y, w, inside, sat)


def _frame_unknowns(pairs, plan, fn0, ft0, st0):
    """The map ``L`` (N, 2K, nz) from the frame's unknowns (per pair a Cartesian force on
    disk i, per other active contact its (fn, ft); N) to every disk's x in its fringe units,
    and the start ``z0`` (nz,): each pair's two one-sided estimates averaged, a converged side
    weighted 10x."""
    beta, kmask, K, F1 = plan.beta, plan.kmask, plan.K, plan.F1
    nb, tb = np.stack([np.cos(beta), np.sin(beta)], -1), np.stack([np.sin(beta), -np.cos(beta)], -1)
    Lrows, z0, nz = [], [], 0  # Lrows: (i, row, col, value)
    paired = np.zeros_like(kmask)
    for (i, k, j, l) in pairs:
        # F_i = (Fx, Fy); fn_i = -F_i . n_i, ft_i = -F_i . t_i ; F_j = -F_i
        for comp in range(2):
            col = nz + comp
            Lrows += [(i, k, col, -nb[i, k, comp]), (i, K + k, col, -tb[i, k, comp]),
                      (j, l, col, nb[j, l, comp]), (j, K + l, col, tb[j, l, comp])]
        Fi = -(fn0[i, k] * nb[i, k] + ft0[i, k] * tb[i, k])
        Fj = -(fn0[j, l] * nb[j, l] + ft0[j, l] * tb[j, l])
        wi = 1.0 if st0[i] == Status.CONVERGED else 0.1
        wj = 1.0 if st0[j] == Status.CONVERGED else 0.1
        z0 += list((wi * Fi - wj * Fj) / (wi + wj))
        nz += 2
        paired[i, k] = paired[j, l] = True
    for i, k in zip(*np.nonzero(kmask & ~paired)):
        Lrows += [(i, k, nz, 1.0), (i, K + k, nz + 1, 1.0)]
        z0 += [fn0[i, k], ft0[i, k]]
        nz += 2
    Lmat = np.zeros((plan.n, 2 * K, nz))
    for (i, r, c, v) in Lrows:
        Lmat[i, r, c] += v / F1[i]  # x in fringe units of disk i
    return Lmat, np.asarray(z0, float)


class JointFit:
    """The blocked Levenberg-Marquardt of the frame (see the module docstring)."""

    def __init__(self, plan, pix, best, spec: ModelSpec, start):
        import scipy.linalg

        fn0, ft0, I00, bg0, st0 = start.fn, start.ft, start.I0, start.bg, start.status
        n, s = plan.n, plan.settings
        self.n, self.K, self.plan = n, plan.K, plan
        self.pairs = pair_contacts(plan.partner, plan.kmask, plan.beta)
        Lmat, z0 = _frame_unknowns(self.pairs, plan, fn0, ft0, st0)
        nz = Lmat.shape[-1]
        Fs = np.full(nz, np.median(plan.F1) if n else 1.0)  # scale unknowns to O(1)
        Lmat = Lmat * Fs[None, None, :]
        self.A = balance_matrix(plan.beta, plan.kmask)  # (n,3,2K)
        Cb = np.einsum("nij,njz->niz", self.A, Lmat).reshape(3 * n, nz)
        self.exact = nz <= s.newton3_exact_max
        if self.exact:
            Nb = scipy.linalg.null_space(Cb, rcond=1e-10) if nz else np.zeros((0, 0))
        else:
            Nb = np.eye(nz)
        self.mode = "newton3-exact" if self.exact else "newton3-penalty"
        self.q = Nb.shape[1]
        self.eta = Nb.T @ (z0 / Fs)  # v = [eta (q), I0 (n), bg (n)]; z = Nb eta
        self.I0, self.bg = I00.copy(), bg0.copy()
        self.LN = np.einsum("nkz,zq->nkq", Lmat, Nb)  # (n,2K,q)
        self.spec = spec
        self.dev = lambda a: lsq.to_device(a, plan.dtype)
        sat = pix.sat if pix.censor else np.inf
        self.data = (lsq.to_device(best.G, plan.dtype), self.dev(pix.yv), lsq.to_device(pix.w_fit),
                     lsq.to_device(pix.inside), self.dev(np.full(n, sat)))
        self.sw_bal = 1.0 * np.sqrt(np.maximum(best.npix, 1.0))
        self.act = np.concatenate([np.ones(self.q, bool), np.full(n, s.fit_I0), np.full(n, s.fit_background)])

    def params_of(self, eta, I0, bg):
        x = np.einsum("nkq,q->nk", self.LN, eta)
        return np.concatenate([x, I0[:, None], bg[:, None]], -1)

    def total(self, eta, I0, bg):
        """Per-disk cost (balance penalties included in penalty mode)."""
        c = np.asarray(_costs(self.dev(self.params_of(eta, I0, bg)), *self.data, self.spec), float)
        if not self.exact:
            rb = np.einsum("nij,nj->ni", self.A, np.einsum("nkq,q->nk", self.LN, eta)) * self.sw_bal[:, None]
            c = c + 0.5 * np.sum(rb * rb, 1)
        return c

    def normal_equations(self):
        """The frame's ``J^T J`` (q + 2N, q + 2N) and ``J^T r`` in ``v = [eta, I0, bg]``
        (``d p_i / d v = [LN_i, e_I0_i, e_bg_i]``)."""
        n, K, q, LN = self.n, self.K, self.q, self.LN
        _, JTJ, JTr = _blocks(self.dev(self.params_of(self.eta, self.I0, self.bg)), *self.data, self.spec)
        JTJ, JTr = np.asarray(JTJ, float), np.asarray(JTr, float)
        Hee = np.einsum("nkq,nkl,nlr->qr", LN, JTJ[:, :2 * K, :2 * K], LN)
        ge = np.einsum("nkq,nk->q", LN, JTr[:, :2 * K])
        HeI = np.einsum("nkq,nk->qn", LN, JTJ[:, :2 * K, 2 * K])
        Heb = np.einsum("nkq,nk->qn", LN, JTJ[:, :2 * K, 2 * K + 1])
        if not self.exact:
            Ab = np.einsum("nij,njq->niq", self.A, LN) * self.sw_bal[:, None, None]
            Hee = Hee + np.einsum("niq,nir->qr", Ab, Ab)
            ge = ge + np.einsum("niq,ni->q", Ab, np.einsum("niq,q->ni", Ab, self.eta))
        Hm = np.zeros((q + 2 * n, q + 2 * n))
        Hm[:q, :q] = Hee
        Hm[:q, q:q + n], Hm[:q, q + n:] = HeI, Heb
        Hm[q:q + n, :q], Hm[q + n:, :q] = HeI.T, Heb.T
        ii = np.arange(n)
        Hm[q + ii, q + ii] = JTJ[:, 2 * K, 2 * K]
        Hm[q + n + ii, q + n + ii] = JTJ[:, 2 * K + 1, 2 * K + 1]
        Hm[q + ii, q + n + ii] = Hm[q + n + ii, q + ii] = JTJ[:, 2 * K, 2 * K + 1]
        return Hm, np.concatenate([ge, JTr[:, 2 * K], JTr[:, 2 * K + 1]])

    def damped_step(self, Hm, g, c, lam):
        """Up to 12 damping increases until a step lowers the cost ``c``. Returns ``(accepted,
        new cost, lam)`` and updates the parameters when accepted."""
        import scipy.linalg

        q, n, act = self.q, self.n, self.act
        d = np.maximum(np.diag(Hm), 1e-12 * max(np.diag(Hm).max(), 1e-300))
        for _ in range(12):
            Aa = Hm + lam * np.diag(d)
            Aa[~act, :] = 0.0
            Aa[:, ~act] = 0.0
            Aa[~act, ~act] = 1.0
            with warnings.catch_warnings():  # ill-conditioned at small damping: the LM rejects bad steps
                warnings.simplefilter("ignore", scipy.linalg.LinAlgWarning)
                step = -scipy.linalg.solve(Aa, np.where(act, g, 0.0), assume_a="sym")
            en, In, bn = self.eta + step[:q], self.I0 + step[q:q + n], self.bg + step[q + n:]
            cn_d = self.total(en, In, bn)
            cn = cn_d.sum()
            if np.isfinite(cn) and cn < c:
                self.eta, self.I0, self.bg, self.cost_d = en, In, bn, cn_d
                return True, cn, max(lam / 3.0, 1e-9)
            lam *= 4.0
        return False, c, lam

    def run(self, steps: int):
        """Iterate; returns ``(status, iterations)``."""
        lam = 1e-3
        self.cost_d = self.total(self.eta, self.I0, self.bg)
        c = self.cost_d.sum()
        it, status = 0, Status.MAX_STEPS
        for it in range(1, steps + 1):
            ok, cn, lam = self.damped_step(*self.normal_equations(), c, lam)
            if not ok or c - cn <= 1e-9 * c:
                status = Status.CONVERGED
                break
            c = cn
        return status, it

    def covariance(self, npix):
        """Covariance of every disk's x (N, 2K, 2K) in fringe units squared: the frame's
        normal matrix restricted to eta, scaled by the residual variance."""
        n, K, LN = self.n, self.K, self.LN
        _, JTJ, _ = _blocks(self.dev(self.params_of(self.eta, self.I0, self.bg)), *self.data, self.spec)
        JTJ = np.asarray(JTJ, float)
        Hee = np.einsum("nkq,nkl,nlr->qr", LN, JTJ[:, :2 * K, :2 * K], LN)
        dof = max(int(npix.sum()) - self.q - 2 * n, 1)
        cov_eta = np.linalg.pinv(Hee, rcond=1e-12) * (2.0 * self.cost_d.sum() / dof)
        return np.einsum("nkq,qr,nlr->nkl", LN, cov_eta, LN)


def fit_newton3(plan, pix, best, spec: ModelSpec, start: FrameFit) -> FrameFit:
    """The joint fit (a :class:`~photojax.inverse.result.FrameFit`) from the independent one,
    ``start``."""
    jf = JointFit(plan, pix, best, spec, start)
    status, it = jf.run(int(plan.settings.newton3_steps))
    F1, K = plan.F1, plan.K
    covx = jf.covariance(best.npix) * (F1 ** 2)[:, None, None]
    x = np.einsum("nkq,q->nk", jf.LN, jf.eta) * F1[:, None]
    st = np.where(start.status == Status.DIVERGED, Status.MAX_STEPS, np.full(plan.n, status, np.int64))
    return FrameFit(x[:, :K], x[:, K:], jf.I0, jf.bg, jf.cost_d, st, np.full(plan.n, it, np.int64) + best.it, covx,
                    jf.pairs, jf.mode, start.npix)
