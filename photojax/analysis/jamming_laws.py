"""Laws of the jammed state beyond the power laws: the Henkes-Chakraborty relation between P
and Z, the exponential decay of the rattler fraction, and the bulk modulus ``B = phi dP/dphi``."""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from photojax.analysis.fit import FitReport, first_row, fit_report, prepare
from photojax.inverse.lsq import Status, least_squares


def henkes_chakraborty(Z, Pc, Zc, C):
    """The printed relation: ``P = Pc (1 + u - [(4u^2 + 1)^(1/2) - 1]/2)``, ``u = C (Z - Zc)``.
    ``(P - Pc)/Pc`` is bounded above by 1/2 (``u -> inf``)."""
    u = C * (np.asarray(Z, float) - Zc)
    return Pc * (1 + u - 0.5 * (np.sqrt(4 * u * u + 1) - 1))


def _hc_res(p, args):
    """Residuals of the Henkes-Chakraborty relation, params (Pc, Zc, C)."""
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
    _, y, w, valid = prepare(Z, P, sigma, select)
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
    return fit_report("henkes_chakraborty", ["Pc", "Zc", "C"], row, [False] * 3, level, int(valid.sum()), checks, extra)


def _exp_res(p, args):
    """Residuals of ``c + A exp(-(phi - phi_c)/xi)``, params (A, xi, phi_c, c)."""
    phi, y, w, valid = args
    a, xi, pc, c = p
    model = c + a * jnp.exp(-(phi - pc) / xi)
    return jnp.where(valid, (model - y) * w, 0.0), valid


def fit_rattler_decay(phi, fraction, phi_c, *, offset: bool = False, sigma=None, level=0.95,
                      max_steps=200) -> FitReport:
    """Fit the exponential decay of the rattler fraction above phi_c (the paper's finding):
    ``n_r = A exp(-(phi - phi_c)/xi)`` (``+ c`` with ``offset=True``) on ``phi > phi_c``."""
    phi, y, w, valid = prepare(phi, fraction, sigma)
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
    row = first_row(least_squares(_exp_res, p0, args, param_mask=pm, max_steps=max_steps))
    checks = lambda q: [(q["xi"] > 0, "decay length xi <= 0"), (q["A"] > 0, "A <= 0")]
    return fit_report("rattler_decay", ["A", "xi", "phi_c", "c"], row, [False, False, True, not offset], level,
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
