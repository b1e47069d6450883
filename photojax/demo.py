"""``photojax demo``: the paper's experiment end to end, on built-in synthetic data.

1. simulate a frictionless packing (:mod:`photojax.jamming`, walls, the experiment's 80/20
   bidisperse mixture) and decompress it through phi_c;
2. render each selected state as a pair of photographs: an unpolarised disk image and the
   dark-field photoelastic image (per-disk brightness variations, blur, noise);
3. run the full image pipeline on the images alone (:func:`photojax.pipeline.frame.solve_image`:
   detect disks, detect contacts, solve forces);
4. compute Z (with and without rattlers) and P per frame, fit the power laws, and compare
   every recovered quantity with the simulation's truth.

Writes to ``--out``: ``demo_table.csv``, ``demo_summary.json``, ``frame_overlay.png`` (one
frame: observed | fitted | residual | force network), ``jamming_recovered.png`` (Z and P vs
phi - phi_c, truth and recovered, with fits) and ``speed_vs_error.png``.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

SIZES = {
    # n disks, mean radius px, frames above phi_c, frames below
    "small": dict(n=80, radius_px=22.0, frames=6, below=1, subsample=4),
    "large": dict(n=1200, radius_px=40.0, frames=12, below=2, subsample=2),
}


def _camera(rs, rng, *, noise=0.01, blur=0.8, I0_spread=0.08):
    """Turn a rendered state into the two photographs a camera would take."""
    import jax.numpy as jnp

    from photojax.forward.blur import gaussian_blur
    from photojax.forward.render import render
    from photojax.synthetic import disk_coverage

    disks, contacts, forces, optics = rs["disks"], rs["contacts"], rs["forces"], rs["optics"]
    n = len(np.asarray(disks.radii))
    I0 = 0.8 * (1 + I0_spread * rng.standard_normal(n)).clip(0.6, 1.4)
    bg = (0.03 * (1 + 0.3 * rng.standard_normal(n))).clip(0.0, 0.1)
    opt = optics._replace(I0=0.8, background=0.02, blur_sigma_px=0.0)
    img = np.asarray(render(rs["shape"], disks, contacts, forces, opt, I0=jnp.asarray(I0), background=jnp.asarray(bg),
                            supersample=2))
    cov = disk_coverage(rs["shape"], np.asarray(disks.centers), np.asarray(disks.radii))
    dimg = 0.08 + 0.7 * cov
    out = []
    for a in (img, dimg):
        a = np.asarray(gaussian_blur(jnp.asarray(a), blur))
        out.append(np.clip(a + noise * rng.standard_normal(a.shape), 0, 1).astype(np.float32))
    return out[0], out[1], opt._replace(blur_sigma_px=blur)


def _truth_tables(rs):
    """Per-disk truth as arrays (px, N): centres, radii, Z, contacts list."""
    c = rs["contacts"]
    f = rs["forces"]
    mask = np.asarray(c.mask, bool)
    ii, kk = np.nonzero(mask)
    return {"centers": np.asarray(rs["disks"].centers), "radii": np.asarray(rs["disks"].radii),
            "id1": ii, "id2": np.asarray(c.partner)[ii, kk], "f": np.asarray(f.f)[ii, kk]}


def _pressure(disks, contacts, forces, bounds, m_per_px):
    """Frame pressure (N/m): the disk mean of the per-disk Cauchy pressure, Voronoi cells
    clipped to ``bounds``."""
    from photojax import analysis as A

    cen = np.asarray(disks.centers, float)
    lo = np.array(bounds[:2]) + 1e-6
    hi = np.array(bounds[2:]) - 1e-6
    areas = A.voronoi_areas(np.clip(cen, lo, hi), bounds=bounds)
    return float(np.mean(A.pressure(A.disk_stress(disks, contacts, forces, areas, m_per_px))))


def _compare(rs, res, m_per_px, min_contacts=3):
    """Match recovered disks/contacts to the truth; Z, P and force errors. Z counts the
    contacts above the pipeline's force threshold (``analysis.z_force_threshold``, in
    ``summary.json``) in the truth and the images alike; ``Z_nr_all_true`` counts every
    simulated contact."""
    from scipy.spatial import cKDTree

    from photojax import analysis as A

    t = _truth_tables(rs)
    d = res.disks
    tree = cKDTree(t["centers"])
    dist, idx = tree.query(d[["x", "y"]].to_numpy())
    ok = dist < 0.5 * t["radii"][idx]
    found = int(ok.sum())
    rec2true = np.where(ok, idx, -1)
    # contacts: keyed by unordered (true i, true j) pairs; walls keyed (i, -1, beta bin)
    truth = {}
    for i, j, f in zip(t["id1"], t["id2"], t["f"]):
        key = (min(i, j), max(i, j)) if j >= 0 else (i, -1)
        truth.setdefault(key, []).append(f)
    c = res.contacts
    errs, found_keys = [], set()
    for i1, i2, f in zip(c.id1.to_numpy(), c.id2.to_numpy(), c.f.to_numpy()):
        a = rec2true[i1]
        b = rec2true[i2] if i2 >= 0 else -1
        if a < 0 or (i2 >= 0 and b < 0):
            continue
        key = (min(a, b), max(a, b)) if b >= 0 else (a, -1)
        if key in truth:
            found_keys.add(key)
            ft = np.mean(truth[key])
            if ft > 0:
                errs.append(abs(f - ft) / ft)
    n_true = len(truth)
    disks_t, contacts_t, forces_t = rs["disks"], rs["contacts"], rs["forces"]
    bounds = res.walls if res.walls is not None else (0, 0, rs["shape"][1] - 1, rs["shape"][0] - 1)
    rdisks, rcontacts = res.geometry
    zt = res.summary["z_force_threshold"]
    zf = dict(forces=forces_t, min_force=A.force_threshold(contacts_t, forces_t, zt["value"], zt["units"]))
    return {
        "disks_true": len(t["radii"]), "disks_found": found,
        "contacts_true": n_true, "contacts_found": len(found_keys),
        "Z_true": float(A.coordination(contacts_t, **zf)),
        "Z_rec": float(res.summary["Z"]),
        "Z_nr_true": float(A.coordination(contacts_t, exclude_rattlers=True, min_contacts=min_contacts, **zf)),
        "Z_nr_rec": float(res.summary["Z_no_rattlers"]),
        "Z_nr_all_true": float(A.coordination(contacts_t, exclude_rattlers=True, min_contacts=min_contacts)),
        "P_true": _pressure(disks_t, contacts_t, forces_t, bounds, m_per_px),
        "P_rec": _pressure(rdisks, rcontacts, res.fit.forces, bounds, m_per_px),
        "median_force_err": float(np.median(errs)) if errs else float("nan"),
        "p95_force_err": float(np.percentile(errs, 95)) if errs else float("nan"),
    }


def _select_states(sw, n_above, n_below):
    """The states to photograph: ``n_above`` converged states spread logarithmically in
    phi - phi_c (4e-3 to 0.035) and the ``n_below`` nearest below phi_c, sorted by phi."""
    phi_c = sw.phi_c
    st = [(s, tag) for s, tag in zip(sw.states, sw.tags) if s.converged]
    above = [(s.phi - phi_c, s) for s, _ in st if s.phi > phi_c + 1e-5]
    below = [(s.phi - phi_c, s) for s, _ in st if s.phi < phi_c]
    chosen = []
    if above:
        targets = np.geomspace(4e-3, max(min(0.035, max(d for d, _ in above)), 3e-3), n_above)
        for tg in targets:
            d, s = min(above, key=lambda x: abs(np.log(x[0] / tg)))
            if all(s is not c for c in chosen):
                chosen.append(s)
    for d, s in sorted(below, key=lambda x: -x[0])[:n_below]:
        chosen.append(s)
    return sorted(chosen, key=lambda s: s.phi)


def run_demo(size: str = "small", out="demo_out", seed: int = 0, progress: bool = True) -> dict:
    """Run the demo; returns the summary dict (also written to ``out/demo_summary.json``)."""
    import pandas as pd
    from tqdm.auto import tqdm

    from photojax.jamming import JammingSystem, default_offsets, render_state, sweep  # needs the jamming extra
    from photojax.pipeline.frame import solve_image

    if size not in SIZES:
        raise ValueError(f"size must be one of {sorted(SIZES)}, got {size!r}")
    cfg = SIZES[size]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()

    # 1. simulation: decompression through phi_c, walls, the experiment's size ratio
    system = JammingSystem(cfg["n"], dist="exp", potential="harmonic", seed=seed, periodic=False)
    bar = tqdm(desc="simulate (decompress)", unit="state", disable=not progress)
    sw = sweep(system, protocol="decompress", offsets=default_offsets(8, 1e-3, 5e-2),
               progress=lambda s, tag: (bar.update(1), bar.set_postfix(phi=f"{s.phi:.4f}")))
    bar.close()
    t_sim = time.perf_counter() - t0
    states = _select_states(sw, cfg["frames"], cfg["below"])

    # 2-4. render, photograph, solve, compare
    # one force scale (N per simulation unit) for every frame, as one material and one camera
    # would give: the most compressed frame shows ~6 fringes in its most loaded disks
    ref = render_state(states[-1], radius_px=cfg["radius_px"], fringes=6.0, render=False)
    npu = ref["newton_per_unit"]
    rows = []
    first = None
    bar = tqdm(states, desc="frames (render + detect + solve)", unit="frame", disable=not progress)
    for k, st in enumerate(bar):
        rs = render_state(st, radius_px=cfg["radius_px"], fringes=4.0, render=False)
        rs["forces"] = rs["forces"]._replace(f=np.asarray(rs["forces"].f) / rs["newton_per_unit"] * npu)
        rs["newton_per_unit"] = npu
        fringe, disk_img, optics = _camera(rs, rng)
        tf = time.perf_counter()
        # the camera's PSF is modelled (known blur); independent per-disk fits (Newton's
        # third-law coupling is `solver.newton3`, slower on a CPU)
        config = {"image": {"disk_channel": "gray", "fringe_channel": "gray"},
                  "optics": {"f_sigma": float(optics.f_sigma), "m_per_px": float(rs["m_per_px"]),
                             "blur_sigma_px": float(optics.blur_sigma_px)},
                  "solver": {"newton3": False, "subsample": cfg["subsample"]},
                  "analysis": {"rattler_min_contacts": 3}}  # frictionless disks (the simulation's definition)
        res = solve_image(fringe, config, frame=k + 1, disk_image=disk_img)
        dt = time.perf_counter() - tf
        cmp = _compare(rs, res, float(rs["m_per_px"]))
        row = {"frame": k + 1, "phi": st.phi, "dphi": st.phi - sw.phi_c, **cmp, "time_s": dt}
        rows.append(row)
        bar.set_postfix(phi=f"{st.phi:.4f}", Z=f"{cmp['Z_rec']:.2f}/{cmp['Z_true']:.2f}")
        if first is None and st.phi > sw.phi_c:
            first = (res, rs, fringe, disk_img, optics)
    bar.close()
    df = pd.DataFrame(rows)
    df.to_csv(out / "demo_table.csv", index=False)

    fits = _fit_laws(df)
    figs = _figures(out, df, fits, first)
    summary = {"size": size, "n_disks": cfg["n"], "phi_c_simulation": sw.phi_c, "frames": len(df),
               "time_simulation_s": t_sim, "time_total_s": time.perf_counter() - t0,
               "median_time_per_frame_s": float(df.time_s.median()), "fits": fits, "figures": figs,
               "table": rows}
    (out / "demo_summary.json").write_text(json.dumps(summary, indent=2, default=float))
    _print_table(df, fits, summary)
    return summary


def _fit_laws(df) -> dict:
    """The Z and P power laws of the truth and of the recovered data, phi_c fixed at the
    simulation's (``dphi = 0``); a failed fit is reported, not raised."""
    from photojax import analysis as A

    jam = df.dphi > 0
    fits = {}
    for name, col, fn in (("Z_nr_rec", "Z_nr_rec", A.fit_contact_number), ("Z_nr_true", "Z_nr_true", A.fit_contact_number),
                          ("Z_nr_all_true", "Z_nr_all_true", A.fit_contact_number),
                          ("P_rec", "P_rec", A.fit_pressure), ("P_true", "P_true", A.fit_pressure)):
        try:
            r = fn(df.dphi[jam].to_numpy(), df[col][jam].to_numpy(), phi_c=0.0)
            fits[name] = {"params": r.params, "ci95": {k: list(v) for k, v in r.ci.items()}, "ok": r.ok,
                          "message": r.message}
        except Exception as e:  # noqa: BLE001 - a failed fit is reported, not fatal
            fits[name] = {"ok": False, "message": f"{type(e).__name__}: {e}"}
    return fits


def _print_table(df, fits, summary):
    """Print the per-frame truth / recovered table and the fits."""
    cols = ["phi", "Z_true", "Z_rec", "Z_nr_true", "Z_nr_rec", "P_true", "P_rec", "median_force_err", "time_s"]
    print()
    print(f"{'phi':>8s} {'Z true':>7s} {'Z rec':>7s} {'Znr tr':>7s} {'Znr rec':>7s} {'P true':>9s} {'P rec':>9s} "
          f"{'med |F| err':>11s} {'s/frame':>8s}")
    for _, r in df[cols].iterrows():
        print(f"{r.phi:8.5f} {r.Z_true:7.3f} {r.Z_rec:7.3f} {r.Z_nr_true:7.3f} {r.Z_nr_rec:7.3f} {r.P_true:9.3g} "
              f"{r.P_rec:9.3g} {100 * r.median_force_err:10.2f}% {r.time_s:8.2f}")
    for k in ("Z_nr_true", "Z_nr_rec", "Z_nr_all_true", "P_true", "P_rec"):
        f = fits.get(k, {})
        if f.get("ok"):
            print(f"fit {k:10s}: " + ", ".join(f"{n}={v:.3g}" for n, v in f["params"].items() if v is not None))
        else:
            print(f"fit {k:10s}: failed ({f.get('message')})")
    print(f"phi_c (simulation) = {summary['phi_c_simulation']:.5f}; total {summary['time_total_s']:.1f} s; "
          f"figures: {', '.join(summary['figures'])}")


def _recovered_panel(ax, x, xs, df, fits, law: str):
    """One panel of ``jamming_recovered.png``: truth and recovered Z - Zc (``law="Z"``) or P
    (``law="P"``) against phi - phi_c, with their fitted power laws."""
    for col, mk, lab in ((f"{law}_nr_true" if law == "Z" else "P_true", "o", "simulation truth"),
                         (f"{law}_nr_rec" if law == "Z" else "P_rec", "x", "recovered from images")):
        f = fits.get(col, {})
        if law == "Z":
            zc = f.get("params", {}).get("Zc", np.nan) if f.get("ok") else np.nan
            ax.loglog(x, df[col][df.dphi > 0] - zc, mk, label=f"{lab} (Zc={zc:.2f})")
        else:
            ax.loglog(x, df[col][df.dphi > 0], mk, label=lab)
        if f.get("ok"):
            p = f["params"]
            amp, ex, name = (p["a"], p["beta"], "beta") if law == "Z" else (p["b"], p["psi"], "psi")
            ax.loglog(xs, amp * xs ** ex, "-", lw=1, label=f"fit {name}={ex:.2f}")
    ax.set_xlabel("phi - phi_c")
    ax.set_ylabel("Z - Zc (rattlers removed)" if law == "Z" else "P (N/m)")
    ax.legend(fontsize=7)


def _figures(out, df, fits, first):
    """Write ``frame_overlay.png`` (the first frame above phi_c), ``jamming_recovered.png`` and
    ``speed_vs_error.png`` to ``out``; returns their names."""
    from photojax.plot import frame_overlay, pyplot, save_figure

    plt = pyplot()
    paths = []
    if first is not None:
        res = first[0]
        p = out / "frame_overlay.png"
        frame_overlay(res.observed, res.fitted, res.disks, res.contacts, p, walls=res.walls,
                      title="synthetic frame: observed | fitted | residual | force network")
        paths.append(p.name)
    jam = df.dphi > 0
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    x = df.dphi[jam].to_numpy()
    xs = np.geomspace(x.min(), x.max(), 50) if len(x) else x
    _recovered_panel(ax[0], x, xs, df, fits, "Z")
    _recovered_panel(ax[1], x, xs, df, fits, "P")
    paths.append(save_figure(fig, out / "jamming_recovered.png", dpi=110).name)
    # speed vs error on the frames of this demo
    fig, ax = plt.subplots(figsize=(5, 4))
    ax.scatter(df.time_s, 100 * df.median_force_err, c=df.dphi, cmap="viridis")
    ax.set_xlabel("wall time per frame (s): detect + contacts + solve")
    ax.set_ylabel("median |F| error (%)")
    ax.set_title("speed vs error, demo frames (colour: phi - phi_c)", fontsize=9)
    paths.append(save_figure(fig, out / "speed_vs_error.png", dpi=110).name)
    return paths
