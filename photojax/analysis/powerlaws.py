"""Power laws of jamming (Majmudar et al. 2007): ``Z - Zc = a (phi - phi_c)^beta`` and
``P = b (phi - phi_c)^psi``, the phi_c scan of Table S-I and phi_c by the paper's two criteria."""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from photojax.analysis.fit import FitReport, first_row, fit_report, prepare, safe_pow
from photojax.inverse.lsq import Status, least_squares


def _offset_power_res(offset, amp, expo, pc, args):
    """Residuals of ``y = offset + amp max(phi - phi_c, 0)^expo``. Points below phi_c count
    (as ``offset``) only when ``flat`` (phi_c fitted: keeps the cost continuous in phi_c)."""
    phi, y, w, valid, flat = args
    model = offset + amp * safe_pow(phi - pc, expo)
    ok = valid & ((phi > pc) | flat)
    return jnp.where(ok, (model - y) * w, 0.0), ok


def _zlaw_res(p, args):
    """Z = Zc + a max(phi - phi_c, 0)^beta, params (Zc, a, beta, phi_c)."""
    zc, a, b, pc = p
    return _offset_power_res(zc, a, b, pc, args)


def _plaw_res(p, args):
    """P = P0 + b (phi - phi_c)^psi (linear), params (b, psi, phi_c, P0)."""
    b, s, pc, p0 = p
    return _offset_power_res(p0, b, s, pc, args)


def _plaw_log_res(p, args):
    """log10 P = log10 b + psi log10(phi - phi_c), params (log10 b, psi, phi_c, unused)."""
    phi, y, w, valid, _ = args
    lb, s, pc, _ = p
    x = phi - pc
    ok = valid & (x > 0) & (y > 0)
    lx = jnp.log10(jnp.where(ok, x, 1.0))
    ly = jnp.log10(jnp.where(ok, y, 1.0))
    return jnp.where(ok, (lb + s * lx - ly) * w, 0.0), ok


def fit_contact_number(phi, Z, *, phi_c=None, phi_c0=None, Zc0=None, beta0=0.5, sigma=None, select=None,
                       level=0.95, max_steps=200) -> FitReport:
    """Fit ``Z - Zc = a (phi - phi_c)^beta`` to the points with ``phi > phi_c``.

    ``phi_c`` given: fixed (Table S-I); else fitted from ``phi_c0`` (default: just below the
    smallest phi where Z exceeds its median). Parameters ``Zc, a, beta, phi_c``."""
    phi, y, w, valid = prepare(phi, Z, sigma, select)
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
    row = first_row(res)
    n_used = int(np.sum(valid & (phi > float(row.params[3]))))
    lo, hi = float(np.min(phi[valid])), float(np.max(phi[valid]))
    checks = lambda p: [(0.0 < p["beta"] < 3.0, f"beta={p['beta']:.3g} outside (0, 3)"),
                        (p["a"] > 0, f"amplitude a={p['a']:.3g} <= 0"),
                        (fixed_pc or (lo - 0.05 <= p["phi_c"] < hi), f"phi_c={p['phi_c']:.5f} outside the data")]
    return fit_report("contact_number", ["Zc", "a", "beta", "phi_c"], row, [False, False, False, fixed_pc], level,
                      n_used, checks)


def _pressure_model(model):
    """``(log, background)`` of a :func:`fit_pressure` model: ``"log"`` -> (True, None),
    ``"linear"`` -> (False, None), ``"linear+background"`` -> (False, "fit"), a number ``P0``
    -> (False, P0)."""
    if isinstance(model, str):
        known = {"log": (True, None), "linear": (False, None), "linear+background": (False, "fit")}
        if model not in known:
            raise ValueError(f"model must be 'log', 'linear', 'linear+background' or a number, got {model!r}")
        return known[model]
    return False, float(model)


def _pressure_start(x, y, pc, psi0, log, background, fixed_pc):
    """Initial parameters (1, 4), their fit mask (1, 4) and the residual function of a
    :func:`fit_pressure` fit, from the points ``x = phi - phi_c > 0``, ``y = P`` above phi_c."""
    if log:
        lx, ly = np.log10(x), np.log10(y)
        s0, lb0 = np.polyfit(lx, ly, 1) if len(lx) > 1 else (psi0, ly[0])
        s0 = float(np.clip(s0, 0.2, 4.0))
        return np.array([[lb0, s0, pc, 0.0]]), np.array([[True, True, not fixed_pc, False]]), _plaw_log_res
    fitbg = background == "fit"
    p00 = 0.0 if background in (None, "fit") else float(background)
    b0 = float((np.max(y) - p00) / max(np.max(x), 1e-12) ** psi0)
    return np.array([[b0, psi0, pc, p00]]), np.array([[True, True, not fixed_pc, fitbg]]), _plaw_res


def _add_b(p, se, ci):
    """Add the amplitude ``b = 10^log10_b`` (value, stderr by the delta method, interval) to a
    log-space fit's report."""
    p = dict(p)
    p["b"] = 10 ** p["log10_b"]
    se = dict(se)
    se["b"] = p["b"] * np.log(10) * se["log10_b"]
    ci = dict(ci)
    ci["b"] = (10 ** ci["log10_b"][0], 10 ** ci["log10_b"][1])
    return p, se, ci


def fit_pressure(phi, P, *, phi_c=None, phi_c0=None, psi0=1.0, model="log", sigma=None, select=None, level=0.95,
                 max_steps=200) -> FitReport:
    """Fit ``P = b (phi - phi_c)^psi`` (+ a background ``P0``) to the points with ``phi > phi_c``.

    Args:
      phi, P: (n,) packing fractions and pressures.
      phi_c: fixed phi_c (Table S-I), or None: fitted from ``phi_c0`` (default just below the
        smallest phi).
      psi0: initial exponent of the linear models (the log model starts from a line fit).
      model: ``"log"`` fits ``log10 P`` (relative errors, for data spanning decades; points
        with ``P <= 0`` are dropped; ``sigma`` then is the uncertainty of ``log10 P``);
        ``"linear"`` fits P with ``P0 = 0``; ``"linear+background"`` also fits ``P0`` (the
        points below a fitted phi_c count as ``P0``); a number fits P with ``P0`` fixed to it.
      sigma, select: (n,) uncertainties and the points to use (None: all, unit weights).
      level: confidence level of the intervals.
      max_steps: Levenberg-Marquardt iterations.

    Returns:
      :class:`FitReport` with parameters ``b, psi, phi_c, P0`` (the log model also reports
      ``log10_b``).
    """
    log, background = _pressure_model(model)
    phi, y, w, valid = prepare(phi, P, sigma, select)
    fixed_pc = phi_c is not None
    if phi_c0 is None:
        phi_c0 = phi_c if fixed_pc else float(np.min(phi[valid])) - 1e-4
    pc = float(phi_c if fixed_pc else phi_c0)
    above = valid & (phi > pc) & ((y > 0) if log else True)
    if above.sum() < 2:
        return FitReport("pressure", {}, {}, {}, float("nan"), int(above.sum()), Status.DIVERGED, False,
                         "fewer than 2 usable points above phi_c", {})
    p0, pm, fn = _pressure_start(phi[above] - pc, y[above], pc, psi0, log, background, fixed_pc)
    flat = (not log) and (not fixed_pc) and background == "fit"  # a fitted background: P0 below phi_c
    args = tuple(np.asarray(v)[None] for v in (phi, y, w, valid)) + (np.asarray([flat]),)
    res = least_squares(fn, p0, args, param_mask=pm, max_steps=max_steps)
    row = first_row(res)
    pcf = float(row.params[2])
    n_used = int(np.sum(valid & ((phi > pcf) | flat) & ((y > 0) if log else True)))
    lo, hi = float(np.min(phi[valid])), float(np.max(phi[valid]))
    names = ["log10_b" if log else "b", "psi", "phi_c", "P0"]
    fixed = [False, False, fixed_pc, bool(pm[0, 3] == False)]  # noqa: E712
    checks = lambda p: [(0.0 < p["psi"] < 6.0, f"psi={p['psi']:.3g} outside (0, 6)"),
                        (p.get("b", 1.0) > 0, "amplitude b <= 0"),
                        (fixed_pc or (lo - 0.05 <= p["phi_c"] < hi), f"phi_c={p['phi_c']:.5f} outside the data")]
    return fit_report("pressure", names, row, fixed, level, n_used, checks, {"log": bool(log)},
                      _add_b if log else None)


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
        ph, y, w, valid = prepare(phi, Z)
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
