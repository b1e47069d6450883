"""Seeded vs full disk detection on the PeGS2 sample series (Step09 frames 1-4, Step06
frames 11-13): each frame t+1 detected in full (the pipeline's detect stage: size classes
estimated, Hough, rim fit, second pass) and seeded from the full detection of frame t
(:func:`photojax.image.seeded.seeded_disks`), plus the seeded detection with five disks
left out of the previous frame's (found again as entering disks).

Writes ``benchmarks/results/seeded_detection.json``: per step the median wall time of
``--repeat`` runs of each, the disk counts and the largest centre difference (px).

    python benchmarks/seeded_detection.py [--repeat 5]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from photojax.image.seeded import seeded_disks
from photojax.pipeline.config import Config
from photojax.pipeline.frame import _detect, _load

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"
OUT = Path(__file__).resolve().parent / "results" / "seeded_detection.json"
SERIES = {"step09": [f"step09/Step09-000{k}.tif" for k in (1, 2, 3, 4)],
          "step06": [f"step06/Step06-00{k}.jpg" for k in (11, 12, 13)]}


def _median_time(fn, repeat: int):
    times, out = [], None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times)), out


def _step(cfg, a, b, repeat: int) -> dict:
    """Full detection of frame ``b`` vs seeded from the full detection of frame ``a``."""
    prev = _detect(a, cfg, None)[0]
    t_full, full = _median_time(lambda: _detect(b, cfg, None)[0], repeat)
    t_seed, seeded = _median_time(lambda: seeded_disks(b.disk_image, prev, cfg.detect), repeat)
    left_out = prev.drop(index=prev.index[::6])
    t_enter, entered = _median_time(lambda: seeded_disks(b.disk_image, left_out, cfg.detect), repeat)
    tree = cKDTree(full[["x", "y"]].to_numpy())
    d_seed = tree.query(seeded[["x", "y"]].to_numpy())[0]
    d_enter = tree.query(entered[["x", "y"]].to_numpy())[0]
    return {"full_s": t_full, "seeded_s": t_seed, "speedup": t_full / t_seed, "n_full": len(full),
            "n_seeded": len(seeded), "max_centre_diff_px": float(d_seed.max()),
            "median_centre_diff_px": float(np.median(d_seed)),
            "entering": {"left_out": len(prev) - len(left_out), "seeded_s": t_enter, "n_found": len(entered),
                         "n_new": int((entered.previous < 0).sum()), "max_centre_diff_px": float(d_enter.max())}}


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--out", default=str(OUT))
    args = ap.parse_args(argv)
    if not REAL.is_dir():
        raise SystemExit(f"real data not found at {REAL}")
    cfg = Config()
    res = {"machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
           "threads": os.environ.get("PHOTOJAX_THREADS", "default"), "repeat": args.repeat, "steps": {}}
    for name, files in SERIES.items():
        frames = [_load(REAL / f, cfg, None) for f in files]
        for a, b, fa, fb in zip(frames, frames[1:], files, files[1:]):
            key = f"{Path(fa).stem}->{Path(fb).stem}"
            res["steps"][key] = _step(cfg, a, b, args.repeat)
            print(key, json.dumps(res["steps"][key]))
    steps = res["steps"].values()
    res["median_speedup"] = float(np.median([s["speedup"] for s in steps]))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(res, indent=1) + "\n")
    print("median speedup", res["median_speedup"])


if __name__ == "__main__":
    main()
