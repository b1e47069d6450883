"""Warm starts on a slowly evolving series: the solve stage cold vs warm, frame by frame.

A synthetic packing (``--n`` disks, R ~ 20 / 27 px, mean force 0.5 fringe forces, blur 0.8 px,
noise 0.01) drifts by (0.2, 0.1) px per frame while every disk's forces change by ~2 % per
frame (:func:`photojax.synthetic.drift.drifting_frames`). Frame 0 is solved cold; then each later
frame is solved twice through :func:`photojax.pipeline.frame.solve_image`, cold and
warm-started from the warm chain's previous result (``previous=``), in alternating order
(the shared machine drifts). Reported per frame: the solve (and detect) stage times and their
ratio cold / warm, the median |F| error against the truth of both, status counts and the
warm-start counts. The first warm frame compiles the warm kernels (once per process); the
summary ratio is the median over the later frames, and the first is reported too.

Usage: ``python benchmarks/warm_start.py [--n 200] [--frames 6] [--out benchmarks/results/warm_start.json]``.
"""
from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _measure(fr, truth):
    from photojax.synthetic import match_frame

    m = match_frame(truth, fr.disks, fr.contacts)
    s = fr.summary
    return {"solve_s": s["timings_s"]["solve"], "detect_s": s["timings_s"]["detect"],
            "force_err_median": float(np.median(m["force_err"])), "contact_recall": m["recall"],
            "status_counts": s["status_counts"], "warm": s["warm"]}


def run(n: int, n_frames: int, seed: int = 0) -> dict:
    from photojax.pipeline.frame import solve_image
    from photojax.synthetic import Camera, PackingSpec, packing_frame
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

    solve = lambda f, prev=None: solve_image(f.image, cfg(f), disk_image=f.disk_image, previous=prev)
    prev = solve(frames[0])
    rows = []
    for t, f in enumerate(frames[1:], 1):
        out = {}
        for mode in (("cold", "warm") if t % 2 else ("warm", "cold")):
            fr = solve(f, prev if mode == "warm" else None)
            out[mode] = _measure(fr, f)
            if mode == "warm":
                prev = fr
        out["frame"] = t
        out["solve_ratio"] = out["cold"]["solve_s"] / out["warm"]["solve_s"]
        out["detect_ratio"] = out["cold"]["detect_s"] / out["warm"]["detect_s"]
        rows.append(out)
        print(f"frame {t}: solve cold {out['cold']['solve_s']:.2f} s, warm {out['warm']['solve_s']:.2f} s "
              f"(x{out['solve_ratio']:.2f}); |F| err {out['cold']['force_err_median']:.4f} / "
              f"{out['warm']['force_err_median']:.4f}; {out['warm']['warm']}", flush=True)
    later = rows[1:] if len(rows) > 1 else rows
    med = lambda key, rs: float(np.median([r[key] for r in rs]))
    err = lambda mode, rs: float(np.median([r[mode]["force_err_median"] for r in rs]))
    return {"n_disks": n, "n_frames": n_frames, "frames": rows,
            "summary": {"solve_ratio_median_after_first": med("solve_ratio", later),
                        "solve_ratio_first_warm_frame": rows[0]["solve_ratio"],
                        "detect_ratio_median": med("detect_ratio", rows),
                        "force_err_median_cold": err("cold", rows), "force_err_median_warm": err("warm", rows)}}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--frames", type=int, default=6)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "warm_start.json"))
    a = ap.parse_args(argv)
    t0 = time.perf_counter()
    res = run(a.n, a.frames)
    res.update(machine=platform.machine(), python=platform.python_version(), wall_s=time.perf_counter() - t0,
               note="ratios, not absolute times: a shared 2-core machine; each frame's cold and warm solves "
                    "interleaved in alternating order")
    from photojax.files import jsonable, write_json_atomic

    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(a.out, res)
    print(json.dumps(jsonable(res["summary"]), indent=1))


if __name__ == "__main__":
    main()
