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
per frame: the solve (and detect) stage times and their ratio cold / warm, the seconds of
XLA compilation inside each solve (``compile_s``: JAX's backend-compile events, the compile
pool's included), the median |F| error against the truth of both, status counts and the
warm-start counts. The first warm frame compiles the warm kernels (once per process, and
again for each new shape); the summary separates

* steady state: the ratio's median and range over the frames after the first warm one, and
  its median with each solve's compilation seconds taken out (a cold frame's rescue rounds
  may meet a new chunk size and compile it);
* compilation included: the first warm frame's ratio, and the ratio of the summed solve
  times over every frame after frame 0 (the warm chain paying its compilation, the cold one
  compiled by frame 0);
* ``--fresh``: the same frames as two series in fresh processes (no persistent compilation
  cache), one cold throughout and one warm-started after frame 0; the ratio of their summed
  solve times, compilation included, frame 0 included and excluded.

Usage: ``python benchmarks/warm_start.py [--n 200] [--frames 6] [--out benchmarks/results/warm_start.json]``
or ``python benchmarks/warm_start.py --movie 60 66 [--fresh] [--out benchmarks/results/warm_start_movie.json]``.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


_COMPILE_S = [0.0]  # seconds of XLA backend compilation so far in this process


def _count_compiles():
    """Sum JAX's backend-compile durations (every thread's) into ``_COMPILE_S``."""
    from jax import monitoring

    def listen(event, secs, **kw):
        if event == "/jax/core/compile/backend_compile_duration":
            _COMPILE_S[0] += secs

    monitoring.register_event_duration_secs_listener(listen)


def _timed(solve):
    """``solve`` returning ``(result, seconds compiled during it)``."""
    def run(*a):
        c0 = _COMPILE_S[0]
        fr = solve(*a)
        return fr, _COMPILE_S[0] - c0
    return run


def _summary(fr, err: float, compile_s: float) -> dict:
    s = fr.summary
    return {"solve_s": s["timings_s"]["solve"], "detect_s": s["timings_s"]["detect"], "compile_s": compile_s,
            "force_err_median": err, "status_counts": s["status_counts"], "warm": s["warm"]}


def pairs(frames, solve, error) -> dict:
    """Frame 0 cold, then every later frame cold and warm (alternating order), the warm chain
    started from the previous warm result. ``solve(t, previous)`` -> FrameResult,
    ``error(t, result)`` -> median |F| error."""
    solve = _timed(solve)
    first, c0 = solve(frames[0], None)
    prev = first
    rows = []
    for t, f in enumerate(frames[1:], 1):
        out = {}
        for mode in (("cold", "warm") if t % 2 else ("warm", "cold")):
            fr, comp = solve(f, prev if mode == "warm" else None)
            out[mode] = _summary(fr, error(f, fr), comp)
            if mode == "warm":
                prev = fr
        out["frame"] = f
        out["solve_ratio"] = out["cold"]["solve_s"] / out["warm"]["solve_s"]
        run_s = lambda m: max(out[m]["solve_s"] - out[m]["compile_s"], 1e-9)
        out["solve_ratio_without_compile"] = run_s("cold") / run_s("warm")
        out["detect_ratio"] = out["cold"]["detect_s"] / out["warm"]["detect_s"]
        rows.append(out)
        print(f"frame {f}: solve cold {out['cold']['solve_s']:.2f} s, warm {out['warm']['solve_s']:.2f} s "
              f"(x{out['solve_ratio']:.2f}; compiling {out['cold']['compile_s']:.1f} / {out['warm']['compile_s']:.1f} s); |F| err {out['cold']['force_err_median']:.4f} / "
              f"{out['warm']['force_err_median']:.4f}; {out['cold']['status_counts']} / "
              f"{out['warm']['status_counts']}; {out['warm']['warm']}", flush=True)
    later = rows[1:] if len(rows) > 1 else rows
    med = lambda key, rs: float(np.median([r[key] for r in rs]))
    err = lambda mode, rs: float(np.median([r[mode]["force_err_median"] for r in rs]))
    total = lambda mode, key: float(sum(r[mode][key] for r in rows))
    return {"frames": rows, "frame0_solve_s": first.summary["timings_s"]["solve"], "frame0_compile_s": c0,
            "summary": {"solve_ratio_median_after_first": med("solve_ratio", later),
                        "solve_ratio_min_after_first": float(min(r["solve_ratio"] for r in later)),
                        "solve_ratio_max_after_first": float(max(r["solve_ratio"] for r in later)),
                        "solve_ratio_without_compile_median_after_first": med("solve_ratio_without_compile", later),
                        "solve_ratio_first_warm_frame": rows[0]["solve_ratio"],
                        "first_warm_frame_compile_s": rows[0]["warm"]["compile_s"],
                        "solve_ratio_sum_compile_included": total("cold", "solve_s") / total("warm", "solve_s"),
                        "compile_s_cold": total("cold", "compile_s"), "compile_s_warm": total("warm", "compile_s"),
                        "detect_ratio_median": med("detect_ratio", rows),
                        "force_err_median_cold": err("cold", rows), "force_err_median_warm": err("warm", rows)}}


def chain(frames, solve, error, warm: bool) -> list:
    """One series in this process: frame 0 cold, the others cold or warm-started from the
    previous result; per frame the :func:`_summary`."""
    solve, prev, rows = _timed(solve), None, []
    for t, f in enumerate(frames):
        fr, comp = solve(f, prev if warm and t else None)
        rows.append({"frame": f, **_summary(fr, error(f, fr), comp)})
        prev = fr
        print(f"{'warm' if warm else 'cold'} chain, frame {f}: solve {rows[-1]['solve_s']:.2f} s "
              f"(compiling {comp:.1f} s)", flush=True)
    return rows


def fresh(argv_movie, cache: str) -> dict:
    """The movie's frames as two series, each in a fresh process (module docstring)."""
    out = {}
    for mode in ("cold", "warm"):
        cmd = [sys.executable, __file__, "--movie", *map(str, argv_movie), "--cache", cache, "--chain", mode]
        env = dict(os.environ, PHOTOJAX_CACHE_DIR="none")
        res = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
        out[mode] = json.loads(res.stdout.strip().splitlines()[-1])
    tot = lambda mode, k0: float(sum(r["solve_s"] for r in out[mode][k0:]))
    return {"chains": out, "summary": {"solve_ratio_all_frames": tot("cold", 0) / tot("warm", 0),
                                       "solve_ratio_after_frame0": tot("cold", 1) / tot("warm", 1),
                                       "compile_s_cold": float(sum(r["compile_s"] for r in out["cold"])),
                                       "compile_s_warm": float(sum(r["compile_s"] for r in out["warm"]))}}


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


def run_movie(k0: int, k1: int, cache: str, chain_mode: str | None = None):
    """Frames k0 .. k1 of the series benchmark's movie (module docstring); ``chain_mode``
    (``"cold"`` / ``"warm"``): one :func:`chain` of them instead of the pairs."""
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
    if chain_mode is not None:
        return chain(list(range(k0, k1 + 1)), solve, error, chain_mode == "warm")
    return {"series": "movie", "n_disks": 320, "movie_frames": [k0, k1], **pairs(list(range(k0, k1 + 1)), solve, error)}


def main(argv=None):
    import tempfile

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--frames", type=int, default=6)
    ap.add_argument("--movie", type=int, nargs=2, metavar=("K0", "K1"), default=None,
                    help="frames K0..K1 of the series benchmark's movie instead of the drift series")
    ap.add_argument("--cache", default=str(Path(tempfile.gettempdir()) / "photojax_movies"))
    ap.add_argument("--fresh", action="store_true",
                    help="with --movie: also the two series in fresh processes (compilation included)")
    ap.add_argument("--chain", choices=("cold", "warm"), default=None, help=argparse.SUPPRESS)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    _count_compiles()
    if a.chain:  # one series of --fresh, in this (fresh) process: its rows on stdout's last line
        from photojax.files import jsonable

        print(json.dumps(jsonable(run_movie(*a.movie, a.cache, a.chain))))
        return
    out = a.out or str(ROOT / "benchmarks" / "results" / ("warm_start_movie.json" if a.movie else "warm_start.json"))
    t0 = time.perf_counter()
    res = run_movie(*a.movie, a.cache) if a.movie else run(a.n, a.frames)
    if a.movie and a.fresh:
        res["fresh_processes"] = fresh(a.movie, a.cache)
        res["summary"]["fresh_processes"] = res["fresh_processes"]["summary"]
    res.update(machine=platform.machine(), python=platform.python_version(), wall_s=time.perf_counter() - t0,
               note="ratios, not absolute times: a shared 2-core machine; each frame's cold and warm solves "
                    "interleaved in alternating order")
    from photojax.files import jsonable, write_json_atomic

    Path(out).parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out, res)
    print(json.dumps(jsonable(res["summary"]), indent=1))


if __name__ == "__main__":
    main()
