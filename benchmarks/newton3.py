"""Newton's-third-law mode against the independent mode: time, accuracy, two-sided consistency.

Synthetic packings (:func:`photojax.synthetic.packing_frame`, the frame benchmark's camera:
noise 0.01, blur 0.8 px, vignetting 0.15, float32, half a fringe force; R ~ 40 px at the
paper's density) of 100, 400 and 1200 disks are fitted with their true disks and contacts by
:func:`photojax.inverse.fit_forces`, in the same process:

* ``independent``: the default mode, each disk on its own;
* ``newton3``: ``solver.newton3 = True`` with the sparse joint fit
  (:mod:`photojax.inverse.newton3_sparse`), which includes its own independent fit.

Each mode is timed ``--repeat`` times after one warm-up solve of the same frame (the compiled
kernels are then cached, as for every frame of a folder after the first); the warm-up's time
is recorded too (``first_s``: compilation included). Wall and process CPU time are both
recorded (on a loaded machine the CPU time is the steadier measure), and the joint stage's own
share (``joint_stage``). Reported per frame: the
times and their ratio, median / p90 of ``|F_fit - F_true| / |F_true|`` over the active
contacts (and relative to each disk's mean true force), the two-sided disagreement of the
shared contacts (:func:`photojax.pipeline.compare.two_sided_stats`; 0 by construction in the
joint fit), the largest balance residual and the status counts. With ``../shared/data/real``
present, PeGS2's Step09 frame 1 is also solved through the pipeline in both modes (fit
correlation with the photograph, :func:`photojax.pipeline.compare.forces_correlation`).

Usage: ``python benchmarks/newton3.py [--sizes 100 400 1200] [--repeat 1] [--no-real]
[--out benchmarks/results/newton3.json]``. The JSON is rewritten after every case.
"""
from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
REAL = ROOT.parent / "shared" / "data" / "real"


def make_frame(n: int, seed: int = 0):
    """The frame benchmark's synthetic packing of ``n`` disks (see the module docstring)."""
    from photojax.synthetic import Camera, PackingSpec, packing_frame

    ratio, phi = 0.74 / 0.86, 0.845
    area = 3264 * 2448 * (n / 1200)
    rs = np.sqrt(phi * area / (np.pi * n * (0.8 + 0.2 / ratio ** 2)))
    cam = Camera(noise=0.01, blur_sigma_px=0.8, vignetting=0.15, dtype=np.float32)
    return packing_frame(np.random.default_rng(seed), n, packing=PackingSpec(r_small=rs, size_ratio=ratio,
                                                                             frac_small=0.8, phi=phi),
                         fringes=0.5, camera=cam)


def accuracy(res, pf):
    """Force errors against the truth, two-sided disagreement, balance and status counts."""
    from photojax.inverse.newton3 import pair_contacts
    from photojax.pipeline.compare import two_sided_stats

    m = np.asarray(pf.contacts.mask, bool)
    ft_ = np.asarray(pf.forces.f, float)
    f = np.asarray(res.forces.f, float)
    rel = (np.abs(f - ft_)[m] / np.maximum(ft_[m], 1e-300))
    mean = np.array([ft_[i][m[i]].mean() if m[i].any() else 1.0 for i in range(len(ft_))])
    vs_mean = (np.abs(f - ft_) / mean[:, None])[m]
    p = pair_contacts(np.asarray(pf.contacts.partner), m, np.asarray(pf.contacts.beta, float))
    a = np.stack([res.fn[p[:, 0], p[:, 1]], res.ft[p[:, 0], p[:, 1]]], -1)
    b = np.stack([res.fn[p[:, 2], p[:, 3]], res.ft[p[:, 2], p[:, 3]]], -1)
    return {"force_err_median": float(np.median(rel)), "force_err_p90": float(np.percentile(rel, 90)),
            "force_err_vs_mean_median": float(np.median(vs_mean)),
            "force_err_vs_mean_p90": float(np.percentile(vs_mean, 90)),
            "two_sided": two_sided_stats(a, b), "shared_contacts": int(len(p)),
            "balance_max_rel": float(np.abs(res.balance).max() / max(np.abs(res.fn).max(), 1e-300)),
            "status_counts": {int(k): int(v) for k, v in zip(*np.unique(res.status, return_counts=True))},
            "median_iterations": float(np.median(res.iterations)), "mode": res.mode}


def synthetic_case(n: int, repeat: int):
    """Both modes on the ``n``-disk frame (see the module docstring)."""
    from photojax.inverse.settings import SolveSettings
    from photojax.inverse.solve import fit_forces

    t = time.perf_counter()
    pf = make_frame(n)
    out = {"case": f"synthetic_{n}", "n_disks": n, "shape": list(pf.image.shape), "generate_s": time.perf_counter() - t,
           "n_contacts": int(np.asarray(pf.contacts.mask).sum())}
    for name, s in (("independent", SolveSettings()), ("newton3", SolveSettings(newton3=True))):
        times, cpu, joint = [], [], []
        for r in range(repeat + 1):
            JOINT.clear()
            t, c = time.perf_counter(), time.process_time()
            res = fit_forces(pf.image, pf.disks, pf.contacts, pf.optics, s)
            times.append(time.perf_counter() - t)
            cpu.append(time.process_time() - c)
            joint.append(dict(JOINT))
        out[name] = {"first_s": times[0], "times_s": times[1:], "time_s": float(np.min(times[1:])),
                     "first_cpu_s": cpu[0], "cpu_s": float(np.min(cpu[1:])), "joint_stage": joint[1:],
                     **accuracy(res, pf)}
    for k in ("time_s", "cpu_s", "first_s"):
        out[f"ratio_{k}"] = out["newton3"][k] / out["independent"][k]
    return out


#: wall / CPU seconds of the last sparse joint stage (fit_newton3_sparse), set by _timed_joint
JOINT: dict = {}


def _timed_joint():
    """Time the joint stage inside fit_forces (the solver's own function, wrapped)."""
    import photojax.inverse.solve as solve

    inner = solve.fit_newton3_sparse

    def timed(*a, **k):
        t, c = time.perf_counter(), time.process_time()
        r = inner(*a, **k)
        JOINT.update(wall_s=time.perf_counter() - t, cpu_s=time.process_time() - c)
        return r

    solve.fit_newton3_sparse = timed


def real_case():
    """Step09 frame 1 through the pipeline in both modes: fit correlation and time."""
    from photojax.image.pegs import read_adjacency, read_centers
    from photojax.pipeline.compare import forces_correlation, pegs_forces
    from photojax.pipeline.config import validate_config
    from photojax.pipeline.frame import solve_image

    adj = read_adjacency(REAL / "step09" / "pegs2_reference" / "Adjacency_list.txt")
    pos = read_centers(REAL / "step09" / "particle_positions.txt")
    opt = validate_config(None).optics.optics()
    out = {"case": "step09_frame1"}
    for n3 in (False, True):
        cfg = {"detect": {"radius_ranges": [[45, 56], [68, 80]]}, "solver": {"newton3": n3}}
        solve_image(REAL / "step09" / "Step09-0001.tif", cfg)  # warm-up: compiled kernels cached
        t = time.perf_counter()
        fr = solve_image(REAL / "step09" / "Step09-0001.tif", cfg)
        wall = time.perf_counter() - t
        disks, contacts = fr.geometry
        pc, pfz, two = pegs_forces(adj, pos, fr.disks, 1)
        out["newton3" if n3 else "independent"] = {
            "mode": fr.summary["mode"], "wall_s": wall, "solve_s": fr.summary["timings_s"]["solve"],
            "n_disks": fr.summary["n_disks"], "n_contacts": fr.summary["n_contacts"],
            "fit_correlation": fr.summary["fit_correlation"],
            "correlation_photojax": forces_correlation(fr.observed, disks, contacts, fr.fit.forces, opt),
            "correlation_pegs2": forces_correlation(fr.observed, disks, pc, pfz, opt),
            "two_sided_independent": fr.summary["two_sided_disagreement"], "two_sided_pegs2": two}
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[100, 400, 1200])
    ap.add_argument("--repeat", type=int, default=1, help="timed solves per mode after the warm-up")
    ap.add_argument("--no-real", action="store_true", help="skip PeGS2's Step09 frame")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "newton3.json"))
    a = ap.parse_args(argv)
    import jax

    from photojax.files import write_json_atomic

    _timed_joint()
    res = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "jax": jax.__version__,
                       "device": str(jax.devices()[0]), "load_avg_at_start": os.getloadavg()},
           "note": "wall times on a shared machine (see load_avg); ratios from the same process", "cases": []}
    cases = [lambda n=n: synthetic_case(n, a.repeat) for n in a.sizes]
    if not a.no_real and REAL.is_dir():
        cases.append(real_case)
    for case in cases:
        res["cases"].append(case())
        res["machine"]["load_avg_now"] = os.getloadavg()
        write_json_atomic(Path(a.out), res)
        print(res["cases"][-1], flush=True)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
