"""The noise model on synthetic frames stored as float, 8-bit PNG and JPEG, and on the real
photographs: estimated sigma vs the true error, chi2_red of the disks.

Synthetic: one packing (120 disks, r_small = 20 px, 0.5 fringe forces, blur 0.8 px), the
clean rendering plus Gaussian noise of known sigma, stored as a file (float: passed as an
array) and solved with ``solve_image`` (the exact model: the same optics). The true error of
a disk is the rms of (stored image - clean image) over its interior. Real: ``photojax solve``
on each image with the configs of tests/test_real.py (channels, radius ranges) and the fast
solver settings of its end-to-end test.

    PYTHONPATH=$PWD python benchmarks/noise_model.py [--quick]

Writes benchmarks/results/noise_model.json.
"""
from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
REAL = ROOT.parent / "shared" / "data" / "real"
FAST = {"subsample": 8, "n_scales": 6, "max_steps": 25, "newton3": False}
REAL_CASES = {
    "Step09-0002": ("step09/Step09-0002.tif", {}),
    "Step06-0011": ("step06/Step06-0011.jpg", {}),
    "DSC_0022": ("shoham_day4/DSC_0022.jpg", {"image": {"disk_channel": "green", "fringe_channel": "green"}}),
    "hopper": ("hopper/hopper.jpg", {"image": {"disk_channel": "red", "fringe_channel": "red"},
                                     "detect": {"radius_ranges": [[105, 140]]}}),
}


def _store(img, kind, folder):
    """The image as the pipeline gets it: an array (float) or a file path (8-bit PNG, JPEG)."""
    if kind == "float":
        return img
    u8 = np.clip(np.rint(np.asarray(img, np.float64) * 255), 0, 255).astype(np.uint8)
    if kind == "png8":
        path = Path(folder) / "f.png"
        cv2.imwrite(str(path), u8)
    else:
        path = Path(folder) / "f.jpg"
        cv2.imwrite(str(path), u8, [cv2.IMWRITE_JPEG_QUALITY, int(kind[4:])])
    return str(path)


def synthetic(quick: bool):
    from photojax.image.io import load_frame
    from photojax.pipeline.frame import solve_image
    from photojax.synthetic import Camera, PackingSpec, packing_frame

    pf = packing_frame(np.random.default_rng(11), 120, packing=PackingSpec(r_small=20.0, phi=0.845), fringes=0.5,
                       camera=Camera(noise=0.0, blur_sigma_px=0.8, vignetting=0.15, dtype=np.float32))
    clean = pf.image.astype(np.float64)
    cfg = {"image": {"fringe_channel": "gray"},
           "detect": {"walls": list(pf.walls), "radius_ranges": [[17, 23], [23, 31]]},
           "optics": {"f_sigma": pf.optics.f_sigma, "m_per_px": pf.optics.m_per_px,
                      "blur_sigma_px": pf.optics.blur_sigma_px}, "solver": {"subsample": 8}}
    H, W = clean.shape
    yy, xx = np.mgrid[0:H, 0:W]
    out = []
    sigmas = (0.002, 0.01) if quick else (0.002, 0.005, 0.01, 0.02)
    kinds = ("float", "png8", "jpeg90", "jpeg75")
    for s in sigmas:
        noisy = clean + s * np.random.default_rng(1).standard_normal(clean.shape)
        for kind in kinds:
            with tempfile.TemporaryDirectory() as tmp:
                src = _store(noisy, kind, tmp)
                stored = noisy if kind == "float" else load_frame(src, fringe_channel="gray").fringe_image
                fr = solve_image(src, cfg, disk_image=pf.disk_image)
            d = fr.disks
            true = np.array([np.sqrt(np.mean((stored - clean)[(xx - x) ** 2 + (yy - y) ** 2 < (r - 3) ** 2] ** 2))
                             for x, y, r in zip(d.x, d.y, d.r)])
            ok = d.status.to_numpy() == 0
            row = {"sigma": s, "storage": kind, "n_disks": len(d), "n_converged": int(ok.sum()),
                   "true_error_median": float(np.median(true)),
                   "noise_median": float(np.median(d.noise)),
                   "noise_over_true_median": float(np.median(d.noise.to_numpy() / true)),
                   "chi2_red_converged_median": float(np.median(d.chi2_red[ok])) if ok.any() else None,
                   "chi2_red_median": float(np.nanmedian(d.chi2_red))}
            print(row, flush=True)
            out.append(row)
    return out


def real():
    from photojax import cli

    rows = {}
    if not REAL.is_dir():
        return rows
    with tempfile.TemporaryDirectory() as tmp:
        for name, (rel, cfg) in REAL_CASES.items():
            import pandas as pd

            c = {**cfg, "solver": FAST, "output": {"overlay": False}}
            path = Path(tmp) / f"{name}.toml"
            path.write_text("".join(f"[{sec}]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in kv.items())
                                    for sec, kv in c.items()))
            assert cli.main(["solve", str(REAL / rel), "--out", str(Path(tmp) / "o"), "--config", str(path),
                             "--quiet"]) == 0
            d = pd.read_csv(Path(tmp) / "o" / Path(rel).stem / "disks.csv")
            s = json.loads((Path(tmp) / "o" / Path(rel).stem / "summary.json").read_text())
            rows[name] = {"n_disks": len(d), "noise_median": float(d.noise.median()),
                          "noise_min": float(d.noise.min()), "noise_max": float(d.noise.max()),
                          "chi2_red_median": float(d.chi2_red.median()), "chi2_red_max": float(d.chi2_red.max()),
                          "status_counts": s["status_counts"], "noise_model": s.get("noise_model")}
            print(name, rows[name], flush=True)
    return rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--no-real", action="store_true")
    a = ap.parse_args()
    res = {"synthetic": synthetic(a.quick), "real": {} if a.no_real else real()}
    out = ROOT / "benchmarks" / "results" / ("noise_model_quick.json" if a.quick else "noise_model.json")
    out.write_text(json.dumps(res, indent=1))
    print("wrote", out)


if __name__ == "__main__":
    main()
