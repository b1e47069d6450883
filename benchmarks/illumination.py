"""The illumination planes on the real photographs: scalar brightness against planes.

Each photograph (Step09 frame 2, Step06 frame 11, shoham DSC_0022, with the channels of
tests/test_real.py; DSC_0022 in bright field) is solved with :func:`photojax.pipeline.frame.solve_image` three times in
one run: ``solver.illumination = "off"``, ``"plane"`` and ``"plane"`` with
``illumination_background`` (fast solver settings: every ``--subsample``-th pixel, 6 scales,
25 LM steps, independent mode). Per run: the median over the disks of rms residual / noise,
the fraction of disks with rms within 2 noise, the fit correlation (summary.json's
``fit_correlation``: the rendered fit against the photograph over the disks), the two-sided
disagreement of the shared contacts (the two disks' independent estimates of one force: a
consistency check of the forces without ground truth), the status counts, the illumination
evidence ('auto' keeps the planes when its delta_bic is below its threshold,
``illumination_evidence`` times the disks) and the solve time relative to the "off" run.

    PYTHONPATH=$PWD python benchmarks/illumination.py [--subsample 4] [--only Step09-0002]

Writes benchmarks/results/illumination.json.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
REAL = ROOT.parent / "shared" / "data" / "real"
CASES = {
    "Step09-0002": ("step09/Step09-0002.tif", {}),
    "Step06-0011": ("step06/Step06-0011.jpg", {}),
    # bright field (its README): in the default dark field every disk misfits (fit correlation 0.62)
    "DSC_0022": ("shoham_day4/DSC_0022.jpg", {"image": {"disk_channel": "green", "fringe_channel": "green"},
                                              "optics": {"polariscope": "bright"}}),
}
RUNS = {"off": {"illumination": "off"}, "plane": {"illumination": "plane"},
        "plane_bg": {"illumination": "plane", "illumination_background": True}}


def _figures(fr, wall: float) -> dict:
    """A run's figures from its :class:`~photojax.pipeline.frame.FrameResult`."""
    res, s = fr.fit, fr.summary
    ok = res.n_pixels > 0
    q = res.rms[ok] / res.noise[ok]
    return {"median_rms_over_noise": float(np.median(q)), "within_2_noise": float(np.mean(q <= 2.0)),
            "fit_correlation": float(s["fit_correlation"]), "status_counts": s["status_counts"],
            "two_sided_median": s["two_sided_disagreement"]["median"],
            "two_sided_magnitude_median": s["two_sided_disagreement"]["magnitude_median"],
            "illumination": s["illumination"], "n_disks": int(s["n_disks"]), "wall_s": wall}


def run_case(name: str, subsample: int) -> dict:
    from photojax.pipeline.frame import solve_image

    path, cfg = CASES[name]
    out = {}
    for run, extra in RUNS.items():
        solver = {"subsample": subsample, "n_scales": 6, "max_steps": 25, "newton3": False, **extra}
        t0 = time.perf_counter()
        fr = solve_image(REAL / path, {**cfg, "solver": solver, "output": {"overlay": False}})
        out[run] = _figures(fr, time.perf_counter() - t0)
        print(name, run, json.dumps(out[run], default=float), flush=True)
    for run in RUNS:
        out[run]["time_ratio"] = out[run]["wall_s"] / out["off"]["wall_s"]
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--subsample", type=int, default=4)
    ap.add_argument("--only", nargs="*", default=None, help="case names (default: all)")
    a = ap.parse_args(argv)
    if not REAL.is_dir():
        raise SystemExit(f"{REAL} is absent")
    dest = ROOT / "benchmarks" / "results" / "illumination.json"
    out = json.loads(dest.read_text()) if dest.exists() else {}
    out["settings"] = {"subsample": a.subsample, "n_scales": 6, "max_steps": 25, "newton3": False}
    for name in a.only or CASES:
        solve_image_warmup = name == (a.only or list(CASES))[0]
        if solve_image_warmup:  # the first solve compiles: time a second one
            run_case(name, a.subsample)
        out[name] = run_case(name, a.subsample)
        dest.write_text(json.dumps(out, indent=1, default=float))
    print(f"wrote {dest}")


if __name__ == "__main__":
    main()
