"""Several small frames in one batched solve vs one after another (issue 20).

``--k`` synthetic frames of ``--n`` independent disks each (R 18-24 px, 2-5 contacts, 1.5-4
rim fringes, noise 0.02; :func:`photojax.synthetic.random_frame`, one seed per frame) are fitted
two ways: one by one (:func:`photojax.inverse.fit_forces` per frame) and in one batched solve
(:func:`photojax.inverse.batch.fit_frames`). Each way runs once untimed first (compilation:
its time is reported as ``first_s``), then ``--repeats`` times, alternating the two (a shared
machine drifts); reported: the median wall time, frames/s, the speed-up, and the largest
difference between the two ways' forces (N) and statuses (there should be none beyond
round-off). A GPU is kept busy by more disks per chunk; on a CPU, where every chunk already
keeps the cores busy, batching is not expected to help much.

Usage: ``python benchmarks/batch_frames.py [--k 4] [--n 48] [--repeats 3] [--batch-size 128] [--out benchmarks/results/batch_frames.json]``
(``--quick``: k 2, n 16, one repeat).
"""
from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def make_frames(k: int, n: int, seed: int = 0):
    """``k`` frames of ``n`` disks: :class:`~photojax.inverse.batch.FrameProblem` list."""
    from photojax import scene, synthetic
    from photojax.forward.render import render
    from photojax.inverse.batch import FrameProblem

    load = (synthetic.rim_fringes_to_scale(1.5), synthetic.rim_fringes_to_scale(4.0))
    out = []
    for f in range(k):
        rng = np.random.default_rng(seed + f)
        shape, disks, contacts, forces = synthetic.random_frame(rng, n, radii=(18.0, 24.0), k=(2, 5), fringes=load,
                                                                K=6)
        img = np.asarray(render(shape, disks, contacts, forces, scene.Optics())) + rng.normal(0.0, 0.02, shape)
        out.append(FrameProblem(img, disks, contacts))
    return out


def _timed(fn):
    t = time.perf_counter()
    res = fn()
    return time.perf_counter() - t, res


def measure(problems, repeats: int, settings=None) -> dict:
    """Wall times of the two ways (first call and median of ``repeats``), and their agreement."""
    from photojax import scene
    from photojax.inverse.batch import fit_frames
    from photojax.inverse.solve import fit_forces

    opt = scene.Optics()
    ways = {"one_by_one": lambda: [fit_forces(p.image, p.disks, p.contacts, opt, settings) for p in problems],
            "batched": lambda: fit_frames(problems, opt, settings)}
    first, times, results = {}, {w: [] for w in ways}, {}
    for w, fn in ways.items():
        first[w], results[w] = _timed(fn)
    for r in range(repeats):
        for w in (list(ways) if r % 2 == 0 else list(ways)[::-1]):
            times[w].append(_timed(ways[w])[0])
    k = len(problems)
    med = {w: statistics.median(t) for w, t in times.items()}
    df = max(float(np.nanmax(np.abs(np.asarray(a.forces.f) - np.asarray(b.forces.f))))
             for a, b in zip(results["one_by_one"], results["batched"]))
    same_status = all(np.array_equal(a.status, b.status) for a, b in zip(results["one_by_one"], results["batched"]))
    conv = sum(int(np.sum(np.asarray(a.status) == 0)) for a in results["batched"])
    return {"first_s": first, "median_s": med, "times_s": times,
            "frames_per_s": {w: k / t for w, t in med.items()}, "speedup": med["one_by_one"] / med["batched"],
            "max_force_difference_N": df, "same_status": same_status, "converged_disks": conv}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--k", type=int, default=4, help="frames")
    ap.add_argument("--n", type=int, default=48, help="disks per frame")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--batch-size", type=int, default=None,
                    help="solver.batch_size, disks per chunk (default the solver's, 128)")
    ap.add_argument("--quick", action="store_true", help="k 2, n 16, one repeat")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "batch_frames.json"))
    a = ap.parse_args(argv)
    if a.quick:
        a.k, a.n, a.repeats = 2, 16, 1
    import jax

    from photojax.inverse.settings import SolveSettings

    s = SolveSettings() if a.batch_size is None else SolveSettings(batch_size=a.batch_size)
    problems = make_frames(a.k, a.n)
    res = measure(problems, a.repeats, s)
    res |= {"k": a.k, "n_per_frame": a.n, "repeats": a.repeats, "batch_size": s.batch_size, "backend": jax.default_backend(),
            "devices": [str(d) for d in jax.devices()], "machine": platform.processor() or platform.machine(),
            "x64": bool(jax.config.jax_enable_x64)}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(res, indent=2))
    print(f"{a.k} frames x {a.n} disks on {res['backend']}: one by one {res['frames_per_s']['one_by_one']:.3f} "
          f"frames/s, batched {res['frames_per_s']['batched']:.3f} frames/s (x{res['speedup']:.2f}); first calls "
          f"{res['first_s']['one_by_one']:.1f} / {res['first_s']['batched']:.1f} s; max |dF| "
          f"{res['max_force_difference_N']:.2e} N, same status: {res['same_status']} -> {a.out}")


if __name__ == "__main__":
    main()
