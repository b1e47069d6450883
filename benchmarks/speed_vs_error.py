"""Speed against error of the force fit (issue 3), with pepe side by side.

* photojax on a fixed seeded suite (moderate: 1.5-4 fringes at 0.1 R; high: 8-12 fringes;
  R = 30-50 px, 2-6 contacts, noise 0.02) over solver settings (subsampling, iterations,
  starts, float32/float64, engine): wall time per disk, median / 95th-percentile |F| error,
  convergence; the Pareto front.
* pepe (``pip install pepe-granular``; skipped with a message if absent): its
  ``forceOptimize`` with its own defaults on a subset, on images rendered by pepe's own
  forward model (dark field; conventions beta_pegs = pi/2 - beta_pepe, alpha_pegs =
  -alpha_pepe, (row, col) centres, checked by rendering both), and photojax on the same
  pepe-rendered images.
* the 1200-disk frame (R = 40 px, 4-5 contacts) fit time: the first call (compilation
  included) and the fastest of two warm calls; photojax on pepe's images: the fastest of three.

Writes ``benchmarks/results/speed_vs_error.json`` and ``.png``.

    python benchmarks/speed_vs_error.py [--quick] [--no-pepe] [--no-big] [--n N] [--only LABEL ...]
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
import types
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

from photojax import scene, synthetic  # noqa: E402
from photojax.inverse.lsq import Status  # noqa: E402
from plots import speed_vs_error_plot  # noqa: E402
from photojax.forward.render import render  # noqa: E402
from photojax.inverse.settings import SolveSettings  # noqa: E402
from photojax.inverse.solve import fit_forces  # noqa: E402

RES = Path(__file__).resolve().parent / "results"
OPT = scene.Optics()
r2s = synthetic.rim_fringes_to_scale


def errors(res, forces, contacts, sel=None):
    m = np.asarray(contacts.mask).copy()
    if sel is not None:
        m &= sel[:, None]
    rel = np.abs(res.forces.f - forces.f)[m] / forces.f[m]
    da = np.abs(np.angle(np.exp(1j * (res.forces.alpha - forces.alpha))))[m]
    return rel, da


def suite(n, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for name, fr in (("moderate", (r2s(1.5), r2s(4.0))), ("high", (r2s(8.0), r2s(12.0)))):
        shape, disks, contacts, forces = synthetic.random_frame(rng, n // 2, radii=(30.0, 50.0), k=(2, 6), fringes=fr,
                                                                K=6)
        img = np.asarray(render(shape, disks, contacts, forces, OPT)) + rng.normal(0, 0.02, shape)
        out.append((name, img, disks, contacts, forces))
    return out


def run_setting(frames, label, **kw):
    dtype = kw.pop("dtype", np.float64)
    base = SolveSettings.preset(kw.pop("preset", "default"))
    tot_t, n_tot = 0.0, 0
    rel_all, da_all, conv, per = [], [], [], {}
    for name, img, disks, contacts, forces in frames:
        im = img.astype(dtype)
        st = base.replace(dtype=np.dtype(dtype).name, **kw)
        fit_forces(im, disks, contacts, OPT, st)  # compile
        t = time.perf_counter()
        res = fit_forces(im, disks, contacts, OPT, st)
        dt = time.perf_counter() - t
        rel, da = errors(res, forces, contacts)
        tot_t += dt
        n_tot += len(disks.radii)
        rel_all.append(rel)
        da_all.append(da)
        conv.append(res.status == Status.CONVERGED)
        per[name] = dict(median_err=float(np.median(rel)), p95_err=float(np.percentile(rel, 95)),
                         median_alpha_err=float(np.median(da)), converged=float(np.mean(res.status == Status.CONVERGED)),
                         seconds=dt)
    rel, da, conv = np.concatenate(rel_all), np.concatenate(da_all), np.concatenate(conv)
    row = dict(label=label, s_per_disk=tot_t / n_tot, median_err=float(np.median(rel)),
               p95_err=float(np.percentile(rel, 95)), median_alpha_err=float(np.median(da)),
               converged=float(conv.mean()), per_load=per, settings={k: str(v) for k, v in kw.items()} | {"dtype": np.dtype(dtype).name})
    print(json.dumps(row), flush=True)
    return row


#: warm photojax fits timed per pepe case (the fastest kept: timeit's rule; the machine is shared)
REPEATS = 3


def _best_of(k: int, fn):
    """``(result, seconds)`` of the fastest of ``k`` calls of ``fn``."""
    best = None
    for _ in range(k):
        t = time.perf_counter()
        out = fn()
        dt = time.perf_counter() - t
        if best is None or dt < best[1]:
            best = (out, dt)
    return best


def _import_pepe():
    try:
        import cv2

        if not hasattr(cv2, "dnn_superres"):  # pepe imports it at module level; unused here
            stub = types.ModuleType("cv2.dnn_superres")
            stub.DnnSuperResImpl_create = lambda: None
            cv2.dnn_superres = stub
            sys.modules["cv2.dnn_superres"] = stub
        from pepe.analysis import forceOptimize
        from pepe.simulate import genSyntheticResponse

        return forceOptimize, genSyntheticResponse
    except Exception as e:  # pragma: no cover - optional dependency
        print(f"pepe is not available ({e!r}); skipping the pepe comparison "
              "(pip install 'photojax[bench]' or pepe-granular)")
        return None


def pepe_block(n, seed=5):
    imp = _import_pepe()
    if imp is None:
        return None
    forceOptimize, gen = imp
    rng = np.random.default_rng(seed)
    out = {}
    for name, fr in (("moderate", (r2s(1.5), r2s(4.0))), ("high", (r2s(8.0), r2s(12.0)))):
        nn = n if name == "moderate" else max(n // 2, 2)
        shape, disks, contacts, forces = synthetic.random_frame(rng, nn, radii=(40.0, 40.0), k=(3, 5), fringes=fr, K=5)
        m = np.asarray(contacts.mask)
        # pepe's forward model renders the frame (dark field)
        img = np.zeros(shape)
        for i in range(nn):
            c = disks.centers[i]
            img += np.asarray(gen(np.asarray(forces.f[i][m[i]], float), -np.asarray(forces.alpha[i][m[i]], float),
                                  np.pi / 2 - np.asarray(contacts.beta[i][m[i]], float), OPT.f_sigma,
                                  float(disks.radii[i]), 1.0 / OPT.m_per_px, False, imageSize=shape,
                                  center=np.array([c[1], c[0]])))
        ours = np.asarray(render(shape, disks, contacts, forces, OPT))
        inside = np.zeros(shape, bool)
        yy, xx = np.mgrid[0:shape[0], 0:shape[1]]
        for c, r in zip(disks.centers, disks.radii):
            inside |= np.hypot(xx - c[0], yy - c[1]) < r - 2
        max_render_diff = float(np.abs(img - ours)[inside].max())
        img = img + rng.normal(0, 0.02, shape)
        # photojax on pepe's image
        fit_forces(img, disks, contacts, OPT)
        res, t_pj = _best_of(REPEATS, lambda: fit_forces(img, disks, contacts, OPT))
        t_pj /= nn
        rel, da = errors(res, forces, contacts)
        # photojax at the frame benchmark's fast setting (float32, checkerboard pixels, one start)
        fast = dict(dtype="float32", subsample=2, n_starts=1)
        img32 = img.astype(np.float32)
        fit_forces(img32, disks, contacts, OPT, SolveSettings(**fast))
        res_f, t_fast = _best_of(REPEATS, lambda: fit_forces(img32, disks, contacts, OPT, SolveSettings(**fast)))
        t_fast /= nn
        rel_f, da_f = errors(res_f, forces, contacts)
        # pepe, its own defaults; guess: each disk's mean force on every contact, alpha = 0,
        # exact contact positions (a generous start: pepe's own G^2 contact detection needs
        # neighbours / a boundary mask)
        pf, pa = np.zeros_like(forces.f), np.zeros_like(forces.alpha)
        t = time.perf_counter()
        for i in range(nn):
            k = m[i].sum()
            g = np.full(k, forces.f[i][m[i]].mean())
            o = forceOptimize(g, np.pi / 2 - contacts.beta[i][m[i]], np.zeros(k), float(disks.radii[i]),
                              np.array([disks.centers[i][1], disks.centers[i][0]]), img, OPT.f_sigma,
                              1.0 / OPT.m_per_px, False)
            fo, bo, ao = np.asarray(o[0], float), np.asarray(o[1], float), np.asarray(o[2], float)
            if len(fo) == k:
                pf[i, m[i]], pa[i, m[i]] = fo, -ao
            else:  # pepe added/removed contacts: match to the nearest true contact
                bp = np.pi / 2 - bo
                for kk, b in enumerate(contacts.beta[i][m[i]]):
                    if len(bp):
                        j = int(np.argmin(np.abs(np.angle(np.exp(1j * (bp - b))))))
                        pf[i, kk], pa[i, kk] = fo[j], -ao[j]
            if i == 0:
                t_first = time.perf_counter() - t
        t_pp = (time.perf_counter() - t - t_first) / max(nn - 1, 1)
        prel = np.abs(pf - forces.f)[m] / forces.f[m]
        pda = np.abs(np.angle(np.exp(1j * (pa - forces.alpha))))[m]
        out[name] = dict(n_disks=nn, max_render_difference_pepe_vs_photojax=max_render_diff,
                         photojax=dict(s_per_disk=t_pj, median_err=float(np.median(rel)),
                                       p95_err=float(np.percentile(rel, 95)), mean_err=float(np.mean(rel)),
                                       median_alpha_err=float(np.median(da)),
                                       converged=float(np.mean(res.status == Status.CONVERGED))),
                         photojax_fast=dict(s_per_disk=t_fast, settings={k: str(v) for k, v in fast.items()},
                                            median_err=float(np.median(rel_f)),
                                            p95_err=float(np.percentile(rel_f, 95)),
                                            median_alpha_err=float(np.median(da_f)),
                                            converged=float(np.mean(res_f.status == Status.CONVERGED))),
                         pepe=dict(s_per_disk=t_pp, median_err=float(np.median(prel)),
                                   p95_err=float(np.percentile(prel, 95)), mean_err=float(np.mean(prel)),
                                   median_alpha_err=float(np.median(pda))))
        print(name, json.dumps(out[name]), flush=True)
    return out


def big_frame(n=1200, **kw):
    rng = np.random.default_rng(7)
    shape, disks, contacts, forces = synthetic.random_frame(rng, n, radii=(40.0, 40.0), k=(4, 5),
                                                            fringes=(r2s(1.5), r2s(4.0)), K=5)
    img = (np.asarray(render(shape, disks, contacts, forces, OPT)) + rng.normal(0, 0.02, shape)).astype(np.float32)
    t = time.perf_counter()
    st = SolveSettings(dtype="float32", **kw)
    fit_forces(img, disks, contacts, OPT, st)
    t_first = time.perf_counter() - t
    res, dt = _best_of(2, lambda: fit_forces(img, disks, contacts, OPT, st))
    rel, da = errors(res, forces, contacts)
    row = dict(n_disks=n, image_shape=list(shape), seconds=dt, seconds_first_call_incl_compile=t_first,
               s_per_disk=dt / n, median_err=float(np.median(rel)), p95_err=float(np.percentile(rel, 95)),
               converged=float(np.mean(res.status == Status.CONVERGED)),
               settings={k: str(v) for k, v in kw.items()} | {"dtype": "float32"})
    print("big frame", json.dumps(row), flush=True)
    return row


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="small suite and subsets")
    ap.add_argument("--no-pepe", action="store_true")
    ap.add_argument("--no-big", action="store_true")
    ap.add_argument("--only", nargs="*", help="run only these settings labels")
    ap.add_argument("--n", type=int, default=None, help="disks in the suite (default 200, quick 48)")
    ap.add_argument("--out", default=str(RES / ("speed_vs_error_quick" if "--quick" in (argv or sys.argv) else "speed_vs_error")))
    a = ap.parse_args(argv)
    n = a.n or (48 if a.quick else 200)
    frames = suite(n)
    settings = [("default", {}), ("bounds off", dict(bounds=False)), ("fast preset", dict(preset="fast")), ("2 starts", dict(n_starts=2)),
                ("sub2", dict(subsample=2)), ("f32", dict(dtype=np.float32)),
                ("fast preset f32", dict(preset="fast", dtype=np.float32)), ("no rescue", dict(rescue=0)),
                ("jaxopt", dict(engine="jaxopt"))]
    if a.quick:
        settings = settings[:2] + settings[4:6]
    if a.only:
        settings = [s for s in settings if s[0] in a.only]
    rows = [run_setting(frames, lab, **kw) for lab, kw in settings]
    pepe = None if a.no_pepe else pepe_block(6 if a.quick else 24)
    big = None if a.no_big else big_frame(200 if a.quick else 1200, subsample=2, n_starts=1)
    if pepe is None or big is None:  # keep the earlier blocks of a full run
        old = Path(a.out + ".json")
        prev = json.loads(old.read_text()) if old.exists() else {}
        pepe = pepe if pepe is not None else prev.get("pepe")
        big = big if big is not None else prev.get("big_frame")
    out = dict(suite=f"{n} disks (half moderate 1.5-4 fringes at 0.1 R, half high 8-12), R 30-50 px, 2-6 contacts, "
                     "noise 0.02 I0, seed 0", machine=f"{os.cpu_count()} CPU cores, load average {os.getloadavg()[0]:.2f} at the end",
               error_metric="|f_fit - f_true| / f_true per contact", settings=rows, pepe=pepe, big_frame=big)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out + ".json").write_text(json.dumps(out, indent=2))
    pts = None
    if pepe:
        pts = [dict(label=f"pepe {k}", s_per_disk=v["pepe"]["s_per_disk"], median_err=v["pepe"]["median_err"],
                    p95_err=v["pepe"]["p95_err"]) for k, v in pepe.items()]
        pts += [dict(label=f"photojax on pepe img {k}", s_per_disk=v["photojax"]["s_per_disk"],
                     median_err=v["photojax"]["median_err"], p95_err=v["photojax"]["p95_err"]) for k, v in pepe.items()]
    if rows or pts:  # (--only with no setting: the pepe / big-frame blocks alone)
        speed_vs_error_plot(rows, a.out + ".png", pepe=pts, title=out["suite"])
    print("wrote", a.out + ".json")


if __name__ == "__main__":
    main()
