"""Warm starts on a slowly evolving series: the solve stage cold vs warm, frame by frame.

Drift series (default): a synthetic packing (``--n`` disks, R ~ 20 / 27 px, mean force 0.5
fringe forces, blur 0.8 px, noise 0.01) drifts by (0.2, 0.1) px per frame while every disk's
forces change by ~2 % per frame (:func:`photojax.synthetic.drift.drifting_frames`).

Movie (``--movie K0 K1``): frames ``K0 .. K1`` of the series benchmark's jamming movie
(:mod:`photojax.jamming.movie`, 320 disks, compressed quasi-statically; cached like
``benchmarks/series.py`` does, ``--cache``), configured as that benchmark does.

Frame 0 (K0) is solved cold; then each later frame is solved twice through
:func:`photojax.pipeline.frame.solve_image`, cold and warm-started from the warm chain's
previous result (``previous=``), in alternating order (the shared machine drifts). Reported
per frame: the solve (and detect) stage times and their ratio cold / warm, the median |F|
error against the truth of both, status counts and the warm-start counts. The first warm
frame compiles the warm kernels (once per process, and again for each new shape); the
summary ratio is the median over the later frames, and the first is reported too.

Usage: ``python benchmarks/warm_start.py [--n 200] [--frames 6] [--out benchmarks/results/warm_start.json]``
or ``python benchmarks/warm_start.py --movie 60 66 [--out benchmarks/results/warm_start_movie.json]``.
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _summary(fr, err: float) -> dict:
    s = fr.summary
    return {"solve_s": s["timings_s"]["solve"], "detect_s": s["timings_s"]["detect"], "force_err_median": err,
            "status_counts": s["status_counts"], "warm": s["warm"]}


def pairs(frames, solve, error) -> dict:
    """Frame 0 cold, then every later frame cold and warm (alternating order), the warm chain
    started from the previous warm result. ``solve(t, previous)`` -> FrameResult,
    ``error(t, result)`` -> median |F| error."""
    prev = solve(frames[0], None)
    rows = []
    for t, f in enumerate(frames[1:], 1):
        out = {}
        for mode in (("cold", "warm") if t % 2 else ("warm", "cold")):
            fr = solve(f, prev if mode == "warm" else None)
            out[mode] = _summary(fr, error(f, fr))
            if mode == "warm":
                prev = fr
        out["frame"] = f
        out["solve_ratio"] = out["cold"]["solve_s"] / out["warm"]["solve_s"]
        out["detect_ratio"] = out["cold"]["detect_s"] / out["warm"]["detect_s"]
        rows.append(out)
        print(f"frame {f}: solve cold {out['cold']['solve_s']:.2f} s, warm {out['warm']['solve_s']:.2f} s "
              f"(x{out['solve_ratio']:.2f}); |F| err {out['cold']['force_err_median']:.4f} / "
              f"{out['warm']['force_err_median']:.4f}; {out['cold']['status_counts']} / "
              f"{out['warm']['status_counts']}; {out['warm']['warm']}", flush=True)
    later = rows[1:] if len(rows) > 1 else rows
    med = lambda key, rs: float(np.median([r[key] for r in rs]))
    err = lambda mode, rs: float(np.median([r[mode]["force_err_median"] for r in rs]))
    return {"frames": rows,
            "summary": {"solve_ratio_median_after_first": med("solve_ratio", later),
                        "solve_ratio_first_warm_frame": rows[0]["solve_ratio"],
                        "solve_ratio_min_after_first": float(min(r["solve_ratio"] for r in later)),
                        "detect_ratio_median": med("detect_ratio", rows),
                        "force_err_median_cold": err("cold", rows), "force_err_median_warm": err("warm", rows)}}


def run(n: int, n_frames: int, seed: int = 0) -> dict:
    """The drift series (module docstring)."""
    from photojax.pipeline.frame import solve_image
    from photojax.synthetic import Camera, PackingSpec, match_frame, packing_frame
    from photojax.synthetic.drift import drifting_frames

    cam = Camera(noise=0.01, blur_sigma_px=0.8, vignetting=0.15, dtype=np.float32)
    rng = np.random.default_rng(seed)
    base = packing_frame(rng, n, packing=PackingSpec(r_small=20.0, phi=0.845), fringes=0.5, camera=cam)
    frames = drifting_frames(rng, base, n_frames, camera=cam, shift=(0.2, 0.1), rate=0.02)

    def cfg(f):
        return {"image": {"fringe_channel": "gray", "flat_field": "auto"},
                "detect": {"walls": list(f.walls), "radius_ranges": [[17, 23], [23, 31]]},
                "optics": {"f_sigma": f.optics.f_sigma, "m_per_px": f.optics.m_per_px,
                           "blur_sigma_px": f.optics.blur_sigma_px}}

    solve = lambda t, prev: solve_image(frames[t].image, cfg(frames[t]), disk_image=frames[t].disk_image,
                                        previous=prev)
    error = lambda t, fr: float(np.median(match_frame(frames[t], fr.disks, fr.contacts)["force_err"]))
    return {"series": "drift", "n_disks": n, "n_frames": n_frames, **pairs(list(range(n_frames)), solve, error)}


def run_movie(k0: int, k1: int, cache: str) -> dict:
    """Frames k0 .. k1 of the series benchmark's movie (module docstring)."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import series as bench  # benchmarks/series.py: the movie, its frame config and comparison

    import jax

    from photojax.jamming.movie import MovieSpec, movie_frame
    from photojax.pipeline.frame import solve_image

    jax.config.update("jax_enable_x64", True)  # the simulation needs float64; the solver follows the images
    args = bench.parse(["--cache", cache])
    mv = bench.movie(MovieSpec(n=320, n_above=92, radius_px=args.radius), args.cache)
    mfs = {k: movie_frame(mv, k, threshold=args.threshold, min_contacts=3) for k in range(k0, k1 + 1)}
    solve = lambda k, prev: solve_image(mfs[k].fringe, bench.frame_config(mfs[k], args), frame=k,
                                        disk_image=mfs[k].disk_image, previous=prev)
    error = lambda k, fr: float(bench.compare(mfs[k], fr)["median_force_err"])
    return {"series": "movie", "n_disks": 320, "movie_frames": [k0, k1], **pairs(list(range(k0, k1 + 1)), solve, error)}


def main(argv=None):
    import tempfile

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--frames", type=int, default=6)
    ap.add_argument("--movie", type=int, nargs=2, metavar=("K0", "K1"), default=None,
                    help="frames K0..K1 of the series benchmark's movie instead of the drift series")
    ap.add_argument("--cache", default=str(Path(tempfile.gettempdir()) / "photojax_movies"))
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    out = a.out or str(ROOT / "benchmarks" / "results" / ("warm_start_movie.json" if a.movie else "warm_start.json"))
    t0 = time.perf_counter()
    res = run_movie(*a.movie, a.cache) if a.movie else run(a.n, a.frames)
    res.update(machine=platform.machine(), python=platform.python_version(), wall_s=time.perf_counter() - t0,
               note="ratios, not absolute times: a shared 2-core machine; each frame's cold and warm solves "
                    "interleaved in alternating order")
    from photojax.files import jsonable, write_json_atomic

    Path(out).parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out, res)
    print(json.dumps(jsonable(res["summary"]), indent=1))


if __name__ == "__main__":
    main()
