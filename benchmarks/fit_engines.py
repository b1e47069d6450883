"""Least-squares engines on the same force problems: photojax's batched LM ('lm') vs
jaxopt.LevenbergMarquardt vs optimistix.LevenbergMarquardt, all under vmap through
``photojax.inverse.lsq.least_squares`` (via ``fit_forces(engine=...)``, same starts, same pixels).

Writes ``benchmarks/results/fit_engines.json``: wall time (second call, compiled) and
accuracy per engine, and the winner (set as ``photojax.inverse.lsq.DEFAULT_ENGINE``).

    python benchmarks/fit_engines.py [--quick]
"""
from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

from photojax import scene, synthetic  # noqa: E402
from photojax.inverse.lsq import Status  # noqa: E402
from photojax.forward.render import render  # noqa: E402
from photojax.inverse.settings import SolveSettings
from photojax.inverse.solve import fit_forces  # noqa: E402

OUT = Path(__file__).resolve().parent / "results" / "fit_engines.json"


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default=str(OUT))
    a = ap.parse_args(argv)
    n = 16 if a.quick else 48
    rng = np.random.default_rng(0)
    opt = scene.Optics()
    shape, disks, contacts, forces = synthetic.random_frame(
        rng, n, radii=(40.0, 40.0), k=(3, 5), fringes=(synthetic.rim_fringes_to_scale(2), synthetic.rim_fringes_to_scale(10)), K=5)
    img = np.asarray(render(shape, disks, contacts, forces, opt)) + rng.normal(0, 0.02, shape)
    m = np.asarray(contacts.mask)
    rows = []
    for engine in ("lm", "jaxopt", "optimistix"):
        try:
            t = time.perf_counter()
            fit_forces(img, disks, contacts, opt, SolveSettings(engine=engine))
            t_first = time.perf_counter() - t
            t = time.perf_counter()
            res = fit_forces(img, disks, contacts, opt, SolveSettings(engine=engine))
            dt = time.perf_counter() - t
        except Exception as e:  # an engine that fails is recorded, not fatal
            rows.append(dict(engine=engine, error=repr(e)))
            print(engine, "failed:", e)
            continue
        rel = (np.abs(res.forces.f - forces.f)[m] / forces.f[m])
        row = dict(engine=engine, n_disks=n, seconds=dt, seconds_first_call=t_first, s_per_disk=dt / n,
                   median_rel_error=float(np.median(rel)), p95_rel_error=float(np.percentile(rel, 95)),
                   converged=float(np.mean(res.status == Status.CONVERGED)),
                   median_iterations=float(np.median(res.iterations)))
        rows.append(row)
        print(json.dumps(row))
    ok = [r for r in rows if "error" not in r and r["converged"] >= max(x.get("converged", 0) for x in rows) - 0.05]
    winner = min(ok, key=lambda r: r["seconds"])["engine"] if ok else "lm"
    out = dict(problem=f"{n} disks R=40 px, 3-5 contacts, 2-10 fringes at 0.1 R, noise 0.02, float64",
               machine=f"{os.cpu_count()} CPU cores (shared)", results=rows, winner=winner,
               note="photojax.inverse.lsq.DEFAULT_ENGINE is set to the winner")
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=2))
    print("winner:", winner)


if __name__ == "__main__":
    main()
