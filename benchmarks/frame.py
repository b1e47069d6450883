"""Whole-pipeline benchmark: photograph -> disks, contacts, forces, files.

Stage-by-stage wall time (load, detect, contacts, solve, analysis, write) and the accuracy
reached, for

* a synthetic frame at the paper's scale (3264 x 2448 px, 1200 disks, 80 % small / 20 %
  large, diameter ratio 0.74 / 0.86, R ~ 40 px) rendered by photojax (noise, blur,
  vignetting, disks cut by the border), written as a 16-bit RGB PNG (red: disks, green:
  fringes) and solved through ``solve_image`` exactly as ``photojax solve`` does;
* the real PeGS samples (Step09 frame 1, Step06 frame 11; hopper detection only), when
  ``../shared/data/real`` exists.

The synthetic frame is solved three times, each timed solve in a fresh process as
``photojax solve`` runs: cold (an empty persistent compilation cache: the first run on a
machine), in a second process that finds the compiled solvers in that cache (every later
``photojax solve``), and again in that same process (the next frame of a folder).

Usage: ``python benchmarks/frame.py [--quick] [--out benchmarks/results/frame.json]``.
``--quick``: a 300-disk synthetic frame and Step09 only; ``--n``, ``--subsample`` and
``--independent`` override the frame size and solver settings (recorded in the JSON);
``--no-real`` leaves out the real photographs. Results are written after every
case (JSON), so a run stopped early keeps what it measured.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
REAL = ROOT.parent / "shared" / "data" / "real"


def evaluate(pf, fr):
    from photojax.synthetic import match_frame

    c = np.asarray(pf.disks.centers, float)
    m = match_frame(pf, fr.disks, fr.contacts)
    d, err = m["centre_err"], m["force_err"]
    out = {"n_true": int(len(c)), "n_found": int(len(fr.disks)), "centre_err_max_px": float(d.max()),
           "centre_err_median_px": float(np.median(d)), "radius_err_max_px": float(m["radius_err"].max())}
    Zt = np.asarray(pf.contacts.mask).sum() / len(c)
    out.update({"contact_precision": m["precision"], "contact_recall": m["recall"],
                "force_err_median": float(np.median(err)) if err.size else None,
                "force_err_p95": float(np.percentile(err, 95)) if err.size else None,
                "Z_true": float(Zt), "Z_found": float(fr.summary["Z"]),
                "Z_relerr": float(abs(fr.summary["Z"] - Zt) / Zt)})
    return out


def synthetic_case(n, seed=0, config_extra=None):
    import cv2

    from photojax.synthetic import Camera, PackingSpec, packing_frame

    ratio = 0.74 / 0.86
    # the paper's frame: 3264 x 2448 px for 1200 disks; R_small from the packing fraction
    phi = 0.845
    area = 3264 * 2448 * (n / 1200)
    rs = np.sqrt(phi * area / (np.pi * n * (0.8 + 0.2 / ratio ** 2)))
    t = time.perf_counter()
    pf = packing_frame(np.random.default_rng(seed), n, packing=PackingSpec(r_small=rs, size_ratio=ratio, frac_small=0.8,
                                                                           phi=phi),
                       fringes=0.5, camera=Camera(noise=0.01, blur_sigma_px=0.8, vignetting=0.15, dtype=np.float32))
    t_gen = time.perf_counter() - t
    tmp = Path(tempfile.mkdtemp(prefix="photojax_frame_"))
    png = tmp / f"synthetic_{n}.png"
    rgb = np.stack([pf.disk_image, pf.image, np.zeros_like(pf.image)], -1)
    cv2.imwrite(str(png), np.clip(rgb[..., ::-1] * 65535, 0, 65535).astype(np.uint16))
    cfg = {"image": {"fringe_channel": "green", "disk_channel": "red", "flat_field": "auto"},
           "detect": {"walls": list(pf.walls)},
           "optics": {"f_sigma": pf.optics.f_sigma, "m_per_px": pf.optics.m_per_px,
                      "blur_sigma_px": pf.optics.blur_sigma_px}}
    for sec, vals in (config_extra or {}).items():
        cfg.setdefault(sec, {}).update(vals)
    # every timed solve runs in a fresh process, as `photojax solve` does: (1) cold, with an
    # empty persistent compilation cache (the first run on a machine); (2) a second process
    # that finds the compiled solvers in that cache (every later run), which then solves the
    # frame again (3) in the same process (the next frame of a folder)
    import pickle
    import subprocess

    env = dict(os.environ, PHOTOJAX_CACHE_DIR=tempfile.mkdtemp(prefix="photojax_jaxcache_"))

    def solve_in_fresh_process(runs):
        res = tmp / f"result_{runs}.pkl"
        out = subprocess.run([sys.executable, "-c", _SOLVE_CODE, str(png), json.dumps(cfg), str(tmp), str(runs),
                              str(res)], capture_output=True, text=True, env=env)
        if out.returncode:
            raise RuntimeError(f"benchmark subprocess failed:\n{out.stderr[-3000:]}")
        with open(res, "rb") as f:
            return pickle.load(f)

    (timings,), _ = solve_in_fresh_process(1)
    (cached, same), fr = solve_in_fresh_process(2)
    again = {"fresh_process_cached_compilation": cached, "same_process": same}
    return {"case": f"synthetic_{n}", "shape": list(pf.image.shape), "n_disks": n,
            "r_small_px": float(rs), "r_large_px": float(rs / ratio), "generate_s": t_gen,
            "timings_s": timings, "timings_repeat_s": again, "accuracy": evaluate(pf, fr),
            "mode": fr.summary["mode"],
            "two_sided_disagreement_independent": fr.summary["two_sided_disagreement"],
            "fit_correlation": fr.summary["fit_correlation"], "settings": fr.summary["settings"]["solver"]}, fr


# one fresh process: solve + write the frame `runs` times, pickle the stage timings and the
# last FrameResult (argv: png, config JSON, output dir, runs, result file)
_SOLVE_CODE = """
import json, pickle, sys, time
from pathlib import Path
from photojax.runtime import enable_compilation_cache, tune_malloc
tune_malloc()  # as the command line does (PHOTOJAX_MALLOC=default: glibc's own settings)
enable_compilation_cache()
from photojax.pipeline.frame import solve_image
from photojax.pipeline.outputs import write_frame
png, cfg, out, runs, res = sys.argv[1], json.loads(sys.argv[2]), Path(sys.argv[3]), int(sys.argv[4]), sys.argv[5]
timings = []
for r in range(runs):
    fr = solve_image(png, cfg)
    t = time.perf_counter()
    write_frame(fr, out / f"out_{runs}_{r}", overlay=True)
    tw = dict(fr.summary["timings_s"], write=time.perf_counter() - t)
    tw["total_with_write"] = tw["total"] + tw["write"]
    timings.append(tw)
with open(res, "wb") as f:
    pickle.dump((timings, fr), f)
"""


def real_cases(quick, extra=None):
    from photojax.image.disks import find_disks
    from photojax.image.io import load_frame
    from photojax.image.pegs import read_adjacency, read_centers
    from photojax.pipeline.config import validate_config
    from photojax.pipeline.compare import forces_correlation, pegs_forces
    from photojax.pipeline.frame import solve_image

    out = []
    if not REAL.is_dir():
        return out
    adj = read_adjacency(REAL / "step09" / "pegs2_reference" / "Adjacency_list.txt")
    pos = read_centers(REAL / "step09" / "particle_positions.txt")
    opt = validate_config(None).optics.optics()
    for n3 in (False, True):
        t = time.perf_counter()
        fr = solve_image(REAL / "step09" / "Step09-0001.tif", {"detect": {"radius_ranges": [[45, 56], [68, 80]]},
                                                               "solver": dict((extra or {}).get("solver", {}),
                                                                              newton3=n3)})
        disks, contacts = fr.geometry
        pc, pfz, two = pegs_forces(adj, pos, fr.disks, 1)
        out.append({"case": f"step09_frame1_{'newton3' if n3 else 'independent'}",
                    "timings_s": fr.summary["timings_s"], "n_disks": fr.summary["n_disks"],
                    "n_contacts": fr.summary["n_contacts"], "Z": fr.summary["Z"],
                    "correlation_photojax": forces_correlation(fr.observed, disks, contacts, fr.fit.forces, opt),
                    "correlation_pegs2": forces_correlation(fr.observed, disks, pc, pfz, opt),
                    "two_sided_photojax_independent": fr.summary["two_sided_disagreement"],
                    "two_sided_pegs2": two, "wall_s": time.perf_counter() - t})
        yield out[-1]
    if quick:
        return
    fr = solve_image(REAL / "step06" / "Step06-0011.jpg", extra)
    yield {"case": "step06_0011", "timings_s": fr.summary["timings_s"], "n_disks": fr.summary["n_disks"],
           "n_contacts": fr.summary["n_contacts"], "fit_correlation": fr.summary["fit_correlation"]}
    t = time.perf_counter()
    frm = load_frame(REAL / "hopper" / "hopper.jpg", disk_channel="red", fringe_channel="red")
    t1 = time.perf_counter()
    df = find_disks(frm.disk_image, [(105, 140)])
    t2 = time.perf_counter()
    ref = read_centers(REAL / "hopper" / "hopper_centers.txt")
    from scipy.spatial import cKDTree

    d, _ = cKDTree(df[["x", "y"]].to_numpy()).query(ref[["x", "y"]].to_numpy())
    yield {"case": "hopper_detection", "load_s": t1 - t, "detect_s": t2 - t1, "n_found": int(len(df)),
           "n_pegs2": int(len(ref)), "matched_within_10px": int((d < 10).sum())}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="300-disk synthetic frame, Step09 only")
    ap.add_argument("--out", default=None, help="JSON output (default benchmarks/results/frame[_quick].json)")
    ap.add_argument("--n", type=int, default=None, help="disks in the synthetic frame (default 1200, quick 300)")
    ap.add_argument("--subsample", type=int, default=None, help="solver.subsample (default: the config default)")
    ap.add_argument("--independent", action="store_true", help="solver.newton3 = false (one fit per disk)")
    ap.add_argument("--no-real", action="store_true", help="the synthetic frame only (no real photographs)")
    a = ap.parse_args(argv)
    out = Path(a.out or ROOT / "benchmarks" / "results" / ("frame_quick.json" if a.quick else "frame.json"))
    # a fresh, empty persistent compilation cache: the first solve below is a true cold start
    os.environ["PHOTOJAX_CACHE_DIR"] = tempfile.mkdtemp(prefix="photojax_jaxcache_")
    from photojax.runtime import enable_compilation_cache

    enable_compilation_cache()
    import jax

    from photojax.files import write_json_atomic

    res = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "jax": jax.__version__,
                       "device": str(jax.devices()[0]), "load_avg_at_start": os.getloadavg()},
           "note": "wall times on a shared machine; see load_avg", "cases": []}
    n = a.n or (300 if a.quick else 1200)
    extra = {"solver": {}}
    if a.subsample:
        extra["solver"]["subsample"] = a.subsample
    if a.independent:
        extra["solver"]["newton3"] = False
    case, fr = synthetic_case(n, config_extra=extra)
    res["cases"].append(case)
    write_json_atomic(out, res)
    print(json.dumps(case, indent=1, default=str), flush=True)
    try:
        from photojax.plot import frame_overlay

        frame_overlay(fr.observed, fr.fitted, fr.disks, fr.contacts, out.with_suffix(".png"), walls=fr.walls,
                      title=f"synthetic {n} disks")
    except Exception as e:  # figure is optional
        print("overlay failed:", e, file=sys.stderr)
    for c in () if a.no_real else real_cases(a.quick, extra):
        res["cases"].append(c)
        write_json_atomic(out, res)
        print(json.dumps(c, indent=1, default=str), flush=True)
    res["machine"]["load_avg_at_end"] = os.getloadavg()
    write_json_atomic(out, res)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
