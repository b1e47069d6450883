"""Observables of simulated states with :mod:`photojax.analysis` (the same code as for
experiments): per-state values, the sweep table and its power-law fits."""
from __future__ import annotations

import numpy as np

from photojax.jamming.state import JammingState

__all__ = ["fit_summary", "observables", "observables_table"]


def observables(state: JammingState, *, min_contacts: int = 3, cauchy: bool = True) -> dict:
    """Per-state observables with :mod:`photojax.analysis` (the same code as for experiments).

    Keys: ``phi, Z`` (all disks), ``Z_nr`` (rattlers removed iteratively, ``< min_contacts``),
    ``rattler_fraction, P`` (virial), ``P_cauchy`` (area-weighted per-disk Cauchy stress with
    Voronoi areas; equals the virial pressure), ``P_cauchy_disk`` (the paper's plain mean over
    disks), ``P_wall`` (walls only), ``shear`` ((s1 - s2)/2 of the virial stress), ``fabric_anisotropy``,
    ``overlap`` (per particle, / mean radius), ``overlap_contact``, ``energy, max_force, converged,
    status, steps``.
    """
    from photojax import analysis as an

    c, f = state.contacts, state.forces
    n = len(state.radii)
    rat = an.rattlers(c, min_contacts)
    d = {
        "phi": state.phi, "seed": state.seed, "n": n,
        "Z": an.coordination(c), "Z_nr": an.coordination(c, exclude_rattlers=True, min_contacts=min_contacts),
        "rattler_fraction": float(rat.mean()), "P": state.pressure, "P_wall": state.wall_pressure,
        "shear": an.shear_stress(state.stress),
        "fabric_anisotropy": an.anisotropy(an.fabric_tensor(c, select=~rat)) if (~rat).any() else float("nan"),
        "overlap": an.mean_overlap(state.overlaps[state.pairs[:, 1] >= 0] if len(state.pairs) else [], state.radii, n),
        "overlap_contact": an.mean_overlap(state.overlaps, state.radii, per="contact"),
        "energy": state.energy, "max_force": state.max_force, "converged": state.converged,
        "status": state.status, "steps": state.steps,
    }
    if cauchy:
        if state.periodic:
            A = an.voronoi_areas(state.positions, box=state.box)
        else:
            A = an.voronoi_areas(state.positions, bounds=(0, 0, state.box[0], state.box[1]))
        s = an.disk_stress(state.disks, c, f, A, lever=state.lever)
        d["P_cauchy"] = an.mean_pressure(s, A)
        d["P_cauchy_disk"] = an.mean_pressure(s)
    return d


def observables_table(sweeps, **kw):
    """pandas DataFrame of :func:`observables` for every state of every sweep, with the
    sample's ``phi_c``, ``dphi = phi - phi_c`` and the protocol ``tag``."""
    import pandas as pd

    rows = []
    for sw in sweeps:
        for st, tag in zip(sw.states, sw.tags):
            r = observables(st, **kw)
            r.update(phi_c=sw.phi_c, dphi=st.phi - sw.phi_c, tag=tag, protocol=sw.protocol)
            rows.append(r)
    return pd.DataFrame(rows)


def fit_summary(df, *, dphi_max: float = 0.1, dphi_min: float = 0.0, level: float = 0.95) -> dict:
    """Fits of a sweep table (seeds pooled, each with its own phi_c, i.e. in ``dphi``):
    ``Z - Zc = a dphi^beta`` with and without rattlers, ``P = b dphi^psi`` (log fit), rattler
    decay, Henkes-Chakraborty; and per-seed fits with phi_c free. Returns a JSON-able dict."""
    from photojax import analysis as an
    from scipy import stats

    above = (df.dphi > dphi_min) & (df.dphi <= dphi_max) & df.converged
    x = df.dphi[above].to_numpy()
    out = {}

    def rep(r: "an.FitReport"):
        return {"params": r.params, "ci95": {k: list(v) for k, v in r.ci.items()}, "rmse": r.rmse, "n": r.n,
                "ok": r.ok, "message": r.message, **({"extra": r.extra} if r.extra else {})}

    fz_nr = an.fit_contact_number(x, df.Z_nr[above], phi_c=0.0, level=level)
    fz_r = an.fit_contact_number(x, df.Z[above], phi_c=0.0, level=level)
    fp = an.fit_pressure(x, df.P[above], phi_c=0.0, level=level)
    out["Z_without_rattlers"] = rep(fz_nr)
    # Zc fixed at the isostatic value 4 (fit a, beta only)
    sel4 = above & (df.Z_nr > 4.0)
    r4 = rep(an.fit_pressure(df.dphi[sel4].to_numpy(), df.Z_nr[sel4] - 4.0, phi_c=0.0, level=level))
    ren = {"b": "a", "psi": "beta", "log10_b": "log10_a"}
    for k in ("params", "ci95"):
        r4[k] = {ren.get(kk, kk): v for kk, v in r4[k].items() if kk != "P0"}
    r4["model"] = "log10(Z_nr - 4) = log10 a + beta log10(phi - phi_c)"
    out["Z_without_rattlers_Zc4"] = r4
    out["Z_with_rattlers"] = rep(fz_r)
    out["P"] = rep(fp)
    if "P_cauchy" in df:
        out["P_cauchy"] = rep(an.fit_pressure(x, df.P_cauchy[above], phi_c=0.0, level=level))
    out["rattler_decay"] = rep(an.fit_rattler_decay(x, df.rattler_fraction[above], 0.0, level=level))
    hc = an.fit_henkes_chakraborty(df.Z_nr[above], df.P[above], level=level)
    out["henkes_chakraborty"] = rep(hc)
    # per seed, phi_c fitted
    per = []
    for seed, g in df.groupby("seed"):
        sel = g.converged & (g.dphi <= dphi_max)
        fz = an.fit_contact_number(g.phi[sel], g.Z_nr[sel], phi_c0=float(g.phi_c.iloc[0]) - 1e-5, level=level)
        fpp = an.fit_pressure(g.phi[sel], g.P[sel], phi_c0=float(g.phi_c.iloc[0]) - 1e-5, level=level)
        per.append({"seed": int(seed), "phi_c_bisection": float(g.phi_c.iloc[0]),
                    "Z_fit_phi_c": fz.params.get("phi_c"), "Zc": fz.params.get("Zc"), "beta": fz.params.get("beta"),
                    "P_fit_phi_c": fpp.params.get("phi_c"), "psi": fpp.params.get("psi"), "ok": fz.ok and fpp.ok})
    out["per_seed_phi_c_free"] = per
    pcs = np.array(sorted({float(v) for v in df.phi_c}))
    m = float(pcs.mean())
    half = float(stats.t.ppf(0.5 + level / 2, len(pcs) - 1) * pcs.std(ddof=1) / np.sqrt(len(pcs))) if len(pcs) > 1 else float("nan")
    out["phi_c"] = {"per_seed": pcs.tolist(), "mean": m, "ci95": [m - half, m + half],
                    "std": float(pcs.std(ddof=1)) if len(pcs) > 1 else float("nan")}
    out["not_converged"] = int((~df.converged).sum())
    return out
