"""Convergence of the force fit from the automatic guess (issue 21), before/after in one run.

Cases (each small enough for a few minutes on a loaded 2-core machine):

* ``high_8_12`` / ``high_12_20``: independent disks, R = 40-50 px, 2-6 contacts, mean force
  8-12 / 12-20 rim fringes (:func:`photojax.synthetic.rim_fringes_to_scale`), rendered with
  ``supersample=2`` plus noise 0.02 I0;
* ``moderate``: the same at 1.5-4 rim fringes (ordinary frames: point-load accuracy and time);
* ``movie_<k>``: frames of the benchmark movie (:mod:`photojax.jamming.movie`, 320 disks of
  R ~ 14 px, blur 0.8 px, noise, vignetting; the default :class:`~photojax.jamming.movie.MovieSpec`) fitted with their
  true disks and contacts (the solver alone, no detection), from the movie cached by
  ``benchmarks/series.py``.

Per disk: the worst contact's force error relative to the disk's mean force (at least half a
fringe force, as ``tests/test_status.py``), and its status. Per case and setting: the fraction
within 2 %, the fraction ``converged``, the number ``converged`` while off by more than 10 %
(must be 0), the number within 2 % yet ``failed``, the median contact force error (contacts
above 10 % of the mean force) and the wall time of a second (compiled) fit.

Settings compared: ``before`` (no retry rounds, ``retry_exclusion = []``: the rescue rounds, the
second on the dense 141 x 17 grid, and the neighbour rounds) and ``after`` (the defaults: then
the retry rounds of :mod:`photojax.inverse.retry` for the disks still unresolved).

``--before`` / ``--after`` replace these by other settings (``name=value`` pairs, values as
Python literals, e.g. ``--before retry_search=0``); ``--seed`` shifts every synthetic case's
seed (the ``i``-th of ``high_8_12``, ``high_12_20``, ``moderate`` uses ``seed + i``, whichever
cases run).

    python benchmarks/convergence.py [--quick] [--disks 64] [--seed 11] [--cases high_8_12,movie_100]
        [--before k=v,...] [--after k=v,...] [--out FILE]
"""
from __future__ import annotations

import argparse
import ast
import tempfile
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

from photojax import scene, synthetic  # noqa: E402
from photojax.files import write_json_atomic  # noqa: E402
from photojax.forward.render import render  # noqa: E402
from photojax.forward.stress import fringe_force  # noqa: E402
from photojax.inverse.settings import SolveSettings  # noqa: E402
from photojax.inverse.solve import fit_forces  # noqa: E402
from photojax.status import Status  # noqa: E402

RES = Path(__file__).resolve().parent / "results"
OPT = scene.Optics()
SETTINGS = {"before": SolveSettings(retry_exclusion=()), "after": SolveSettings()}
SYNTH = {"high_8_12": (8.0, 12.0), "high_12_20": (12.0, 20.0), "moderate": (1.5, 4.0)}
MOVIE_FRAMES = (96, 100, 106)


def synthetic_case(name, n, seed):
    """(image, disks, contacts, forces, optics) of a synthetic case."""
    lo, hi = SYNTH[name]
    r2s = synthetic.rim_fringes_to_scale
    rng = np.random.default_rng(seed)
    shape, disks, contacts, forces = synthetic.random_frame(rng, n, radii=(40.0, 50.0), k=(2, 6),
                                                            fringes=(r2s(lo), r2s(hi)), K=6)
    img = np.asarray(render(shape, disks, contacts, forces, OPT, supersample=2)) + rng.normal(0, 0.02, shape)
    return img, disks, contacts, forces, OPT


def movie_case(k, cache):
    """A movie frame with its true disks, contacts and forces (None when no movie is cached)."""
    from photojax.jamming.movie import MovieSpec, load_movie, movie_frame

    # the movie of this checkout's default spec (others may share the folder prefix)
    folders = sorted(Path(cache).glob("movie_n320_a92_s0_*"))
    mv = next((m for m in (load_movie(f, MovieSpec()) for f in folders) if m is not None), None)
    if mv is None:
        return None
    mf = movie_frame(mv, k)
    rs = mf.render
    return np.asarray(mf.fringe, np.float64), rs["disks"], rs["contacts"], rs["forces"], mf.optics


def disk_errors(res, forces, contacts, disks, optics):
    """(N,) worst contact error over the disk's mean force (at least F1 / 2) and the contact
    relative errors of the contacts above 10 % of their disk's mean force."""
    m = np.asarray(contacts.mask)
    f = np.asarray(forces.f, float)
    F1 = fringe_force(np.asarray(disks.radii), optics.f_sigma, optics.m_per_px)
    mean = np.where(m, f, 0.0).sum(1) / np.maximum(m.sum(1), 1)
    fe = np.abs(np.asarray(res.forces.f) - f)
    worst = np.where(m, fe, 0.0).max(1) / np.maximum(mean, 0.5 * F1)
    strong = m & (f > 0.1 * mean[:, None])
    return worst, fe[strong] / f[strong]


def measure(case, settings):
    """One case under one setting: the figures listed in the module docstring."""
    img, disks, contacts, forces, optics = case
    fit_forces(img, disks, contacts, optics, settings)  # compile
    t = time.perf_counter()
    res = fit_forces(img, disks, contacts, optics, settings)
    dt = time.perf_counter() - t
    worst, rel = disk_errors(res, forces, contacts, disks, optics)
    st = np.asarray(res.status)
    has = np.asarray(contacts.mask).any(1) & (st != Status.NO_DATA)
    w, s = worst[has], st[has]
    conv, fail = s == Status.CONVERGED, s == Status.FAILED
    return {"disks": int(has.sum()), "within_2pct": float(np.mean(w <= 0.02)), "converged": float(conv.mean()),
            "failed": int(fail.sum()), "converged_off_10pct": int((conv & (w > 0.10)).sum()),
            "within_2pct_failed": int(((w <= 0.02) & fail).sum()),
            "median_force_err": float(np.median(rel)) if len(rel) else float("nan"),
            "p95_disk_err": float(np.percentile(w, 95)), "seconds": dt}


SHOWN = ("grid_magnitudes", "grid_directions", "rescue", "rescue_grid_magnitudes", "rescue_grid_directions",
         "retry_exclusion", "retry_search", "warm_refit")


def _pairs(text: str) -> dict:
    """``"a=1,b=[0.2, 0.3]"`` -> ``{"a": 1, "b": (0.2, 0.3)}`` (values as Python literals; a
    comma inside brackets stays in its value)."""
    out, depth, cur = {}, 0, ""
    for ch in text + ",":
        depth += (ch in "[(") - (ch in "])")
        if ch == "," and depth == 0:
            if cur.strip():
                k, v = cur.split("=", 1)
                v = ast.literal_eval(v.strip())
                out[k.strip()] = tuple(v) if isinstance(v, list) else v
            cur = ""
        else:
            cur += ch
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="8 disks per synthetic case, one movie frame")
    ap.add_argument("--disks", type=int, default=0, help="disks per synthetic case (default 24, 8 with --quick)")
    ap.add_argument("--cases", default="", help="comma-separated case names (default: all)")
    ap.add_argument("--seed", type=int, default=11, help="seed of the first synthetic case (default 11)")
    ap.add_argument("--before", default=None, help="settings of 'before', k=v,... (default retry_exclusion=[])")
    ap.add_argument("--after", default=None, help="settings of 'after', k=v,... (default: the defaults)")
    ap.add_argument("--note", default="", help="a note stored with the results (e.g. the command line)")
    ap.add_argument("--cache", default=str(Path(tempfile.gettempdir()) / "photojax_movies"))
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    n = a.disks or (8 if a.quick else 24)
    names = list(SYNTH) + [f"movie_{k}" for k in (MOVIE_FRAMES[1:2] if a.quick else MOVIE_FRAMES)]
    if a.cases:
        names = [c for c in names if c in a.cases.split(",")]
    path = Path(a.out) if a.out else RES / ("convergence_quick.json" if a.quick else "convergence.json")
    for k in ("before", "after"):
        if getattr(a, k) is not None:
            SETTINGS[k] = SolveSettings(**_pairs(getattr(a, k)))
    out = {"settings": {k: {f: getattr(v, f) for f in SHOWN} for k, v in SETTINGS.items()}, "seed": a.seed,
           "note": a.note, "cases": {}}
    for name in names:
        case = movie_case(int(name.split("_")[1]), a.cache) if name.startswith("movie") else \
            synthetic_case(name, n, a.seed + list(SYNTH).index(name))
        if case is None:
            print(f"{name}: no cached movie under {a.cache} (run benchmarks/series.py first); skipped")
            continue
        out["cases"][name] = {k: measure(case, s) for k, s in SETTINGS.items()}
        for k, r in out["cases"][name].items():
            print(f"{name:12s} {k:7s} " + " ".join(f"{q}={v:.4g}" if isinstance(v, float) else f"{q}={v}"
                                                  for q, v in r.items()), flush=True)
        write_json_atomic(path, out)  # after every case: an interrupted run keeps the cases done
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
