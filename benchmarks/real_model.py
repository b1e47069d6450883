"""The real-image model terms on real photographs (issue 19): point loads against the
selected terms (contact width, residual-stress halo, illumination planes: each ``"auto"``).

Each photograph of ``../shared/data/real`` goes through
:func:`photojax.pipeline.frame.solve_image` as a user runs it (the settings below), once with
every optional term off and once with each term on ``"auto"`` (the ``"photograph"`` solver
preset). Per image and setting: fit correlation with the photograph, the fraction of
non-rattler disks whose residual rms is within 2x the noise estimate, median reduced chi^2,
the two-sided disagreement of shared contacts (independent mode; magnitudes and vectors),
contacts outside the physical bounds (flagged), the terms selected with their evidence, and
the solve time. Writes ``benchmarks/results/real_model.json``.

    python benchmarks/real_model.py [--quick] [--only NAME ...]
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from photojax.files import write_json_atomic

ROOT = Path(__file__).resolve().parents[1]
RES = ROOT / "benchmarks" / "results"
REAL = (ROOT / ".." / "shared" / "data" / "real").resolve()
S9 = {"detect": {"radius_ranges": [[45, 56], [68, 80]]}}
SHOHAM = {"image": {"disk_channel": "green", "fringe_channel": "green"}, "optics": {"polariscope": "bright"}}
HOPPER = {"image": {"disk_channel": "red", "fringe_channel": "red"}, "detect": {"radius_ranges": [[105, 140]]}}
IMAGES = {f"Step09-000{f}": (f"step09/Step09-000{f}.tif", S9) for f in (1, 2, 3, 4)}
IMAGES |= {"Step06-0011": ("step06/Step06-0011.jpg", {}),
           "hopper": ("hopper/hopper.jpg", HOPPER)}
IMAGES |= {f"DSC_00{f}": (f"shoham_day4/DSC_00{f}.jpg", SHOHAM) for f in range(19, 25)}
TERMS = ("contact_width", "halo", "illumination")
#: the two settings compared: every optional term off, and each on "auto"
SETTINGS = {"point": {}, "photograph": {"preset": "photograph"}}


def _merge(a: dict, b: dict) -> dict:
    out = {k: dict(v) for k, v in a.items()}
    for k, v in b.items():
        out.setdefault(k, {}).update(v)
    return out


def measure(path, cfg):
    """One solve: the figures of the module docstring."""
    from photojax.pipeline.frame import solve_image

    t = time.perf_counter()
    r = solve_image(path, cfg)
    wall = time.perf_counter() - t
    s = r.summary
    d = r.disks
    rattler = np.asarray(d["rattler"], bool) if "rattler" in d else np.zeros(len(d), bool)
    within = np.asarray(d.rms) <= 2.0 * np.asarray(r.fit.noise)
    chi2 = np.asarray(d["chi2_red"], float) if "chi2_red" in d else np.full(len(d), np.nan)
    return dict(fit_correlation=s["fit_correlation"], within_2x_noise=float(np.mean(within[~rattler])),
                chi2_red_median=float(np.nanmedian(chi2)), two_sided=s.get("two_sided_disagreement"),
                n_unphysical=s.get("n_unphysical"), n_contacts=s["n_contacts"], n_disks=s["n_disks"],
                model_terms=s.get("model_terms"), evidence={k: s.get(k) for k in TERMS},
                solve_s=s["timings_s"]["solve"], wall_s=wall)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="Step09 frame 1 only")
    p.add_argument("--only", nargs="*", help="image names (keys of IMAGES)")
    p.add_argument("--settings", nargs="*", default=list(SETTINGS), choices=list(SETTINGS),
                   help="which settings to run (default both); the others keep their stored rows")
    a = p.parse_args(argv)
    names = ["Step09-0001"] if a.quick else (a.only or list(IMAGES))
    path = RES / "real_model.json"
    out = json.loads(path.read_text()) if path.exists() else {}
    out["machine"] = f"{os.cpu_count()} CPU cores, load average {os.getloadavg()[0]:.2f} at the start"
    for name in names:
        rel, cfg = IMAGES[name]
        if not (REAL / rel).exists():
            print(f"{rel} absent: skipped")
            continue
        row = out.get(name, {})
        for label in a.settings:
            solver = SETTINGS[label]
            row[label] = measure(REAL / rel, _merge(cfg, {"solver": solver}))
            print(name, label, json.dumps(row[label], default=float), flush=True)
        if "point" in row and "photograph" in row:
            row["solve_time_ratio"] = row["photograph"]["solve_s"] / max(row["point"]["solve_s"], 1e-9)
        out[name] = row
        write_json_atomic(path, out)
    print("wrote", path)


if __name__ == "__main__":
    sys.exit(main())
