"""Finite contact width (issue 19): accuracy, selection and cost of the width term.

* finite-width frames: ``random_frame`` disks (R = 35-45 px, 2-5 contacts, 1.5-4 fringe
  forces) rendered with Hertz-profile arcs of half-width ``h R`` (``render_width``,
  supersample 2, noise 0.01 I0); the point-load fit and the ``contact_width = "auto"``
  refit: median |F| error, statuses, the fitted ``h`` and delta-BIC, and the time of both
  (the same run, after a warm-up frame that pays the compilations);
* point-load frames (rendered with point loads, same draws): how often the selection
  switches the term on, and the force error with the selection's result;
* Step09 frames 1-4 (``../shared/data/real``; skipped when absent) through
  :func:`photojax.pipeline.frame.solve_image` with ``contact_width`` off and auto: fit
  correlation, fraction of disks with residual rms <= 2x noise, two-sided disagreement.

Writes (updates the parts run into) ``benchmarks/results/contact_width.json``.

    python benchmarks/contact_width.py [--quick] [--no-real] [--no-synthetic]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

from photojax.files import write_json_atomic  # noqa: E402
from photojax.forward.render import render, render_width  # noqa: E402
from photojax.forward.stress import ArcLoad  # noqa: E402
from photojax.inverse.selection import select_contact_width  # noqa: E402
from photojax.inverse.settings import SolveSettings  # noqa: E402
from photojax.inverse.solve import fit_forces  # noqa: E402
from photojax.scene import Optics  # noqa: E402
from photojax.status import Status  # noqa: E402
from photojax.synthetic.scenes import random_frame  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
RES = ROOT / "benchmarks" / "results"
REAL = (ROOT / ".." / "shared" / "data" / "real").resolve()
S9_RADII = [[45, 56], [68, 80]]


def _frame(seed, n, h):
    rng = np.random.default_rng(seed)
    shape, d, c, f = random_frame(rng, n, radii=(35.0, 45.0), k=(2, 5), fringes=(1.5, 4.0))
    o = Optics()
    if h > 0:
        a = h * np.asarray(d.radii)[:, None] * np.ones(np.shape(c.mask))
        img = render_width(shape, d, c, f, o, ArcLoad(a), supersample=2)
    else:
        img = render(shape, d, c, f, o, supersample=2)
    return np.asarray(img) + 0.01 * rng.normal(size=shape), (d, c, o), f


def _errors(res, c, f):
    m = np.asarray(c.mask)
    e = np.abs(np.asarray(res.forces.f) - np.asarray(f.f)) / np.where(m, np.asarray(f.f), 1.0)
    return e[m]


def _one(seed, n, h, s):
    img, scene, f = _frame(seed, n, h)
    t0 = time.perf_counter()
    point = fit_forces(img, scene[0], scene[1], scene[2], s)
    t1 = time.perf_counter()
    res, ev, _ = select_contact_width(img, scene, s, point)
    t2 = time.perf_counter()
    return dict(seed=seed, n=n, h_true=h, err_point=_errors(point, scene[1], f), err_width=_errors(res, scene[1], f),
                conv_point=float(np.mean(point.status == Status.CONVERGED)),
                conv_width=float(np.mean(res.status == Status.CONVERGED)), t_point=t1 - t0, t_width=t2 - t1,
                used=ev["used"], h=ev.get("half_width_R"), delta_bic=ev.get("delta_bic"))


def synthetic(a):
    s = SolveSettings(contact_width="auto")
    n = 8 if a.quick else 16
    _one(99, n, 0.08, s)  # warm-up: compilations
    out = {}
    for h in (0.05, 0.08, 0.12):
        rows = [_one(seed, n, h, s) for seed in range(1 if a.quick else 3)]
        out[f"width_{h}"] = _summarise(rows)
        print(f"h = {h}", json.dumps(out[f"width_{h}"]), flush=True)
    rows = [_one(100 + seed, 8, 0.0, s) for seed in range(4 if a.quick else 12)]
    out["point_frames"] = _summarise(rows)
    print("point frames", json.dumps(out["point_frames"]), flush=True)
    return out


def _summarise(rows):
    cat = lambda k: np.concatenate([r[k] for r in rows])
    tp, tw = sum(r["t_point"] for r in rows), sum(r["t_width"] for r in rows)
    return dict(frames=len(rows), disks=sum(r["n"] for r in rows),
                median_err_point=float(np.median(cat("err_point"))), median_err_width=float(np.median(cat("err_width"))),
                p90_err_point=float(np.quantile(cat("err_point"), 0.9)),
                p90_err_width=float(np.quantile(cat("err_width"), 0.9)),
                converged_point=float(np.mean([r["conv_point"] for r in rows])),
                converged_width=float(np.mean([r["conv_width"] for r in rows])),
                fraction_used=float(np.mean([r["used"] for r in rows])),
                h=[r["h"] for r in rows], delta_bic=[r["delta_bic"] for r in rows],
                time_point_s=tp, time_width_s=tw, time_ratio=tw / tp)


def step09(a):
    from photojax.pipeline.frame import solve_image

    if not (REAL / "step09").is_dir():
        print("Step09 absent: skipped")
        return None
    out = {}
    for fr in ((1,) if a.quick else (1, 2, 3, 4)):
        row = {}
        for mode in ("off", "auto"):
            r = solve_image(REAL / "step09" / f"Step09-000{fr}.tif",
                            {"detect": {"radius_ranges": S9_RADII}, "solver": {"contact_width": mode}})
            s = r.summary
            within = np.asarray(r.disks.rms) <= 2.0 * np.asarray(r.fit.noise)
            row[mode] = dict(fit_correlation=s["fit_correlation"], within_2x_noise=float(np.mean(within)),
                             two_sided=s["two_sided_disagreement"], status_counts=s["status_counts"],
                             contact_width=s["contact_width"], solve_s=s["timings_s"]["solve"])
            print(f"Step09 frame {fr} {mode}", json.dumps(row[mode], default=float), flush=True)
        out[str(fr)] = row
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--no-real", action="store_true")
    p.add_argument("--no-synthetic", action="store_true")
    a = p.parse_args(argv)
    path = RES / "contact_width.json"
    out = json.loads(path.read_text()) if path.exists() else {}
    if not a.no_synthetic:
        out["synthetic"] = synthetic(a)
    if not a.no_real:
        out["step09"] = step09(a)
    RES.mkdir(parents=True, exist_ok=True)
    write_json_atomic(path, out)
    print("wrote", RES / "contact_width.json")


if __name__ == "__main__":
    sys.exit(main())
