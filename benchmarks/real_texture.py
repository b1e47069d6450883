"""The residual floor of real photographs: how much of a disk's image no load model explains.

A disk the fit leaves unloaded (its fitted image flat: no contact force) should show only
image noise if the disks were stress-free and evenly transparent. On the PeGS samples it
shows a smooth texture (frozen-in stress, uneven thickness or transmission) several times the
noise estimate. Per photograph (the ``"photograph"`` solver preset, settings of
``real_model.py``) this writes:

* ``noise``: the median per-disk noise estimate the status and chi^2 use;
* per unloaded disk (no force; summary.json's ``unloaded_residual``,
  :func:`photojax.pipeline.compare.unloaded_residual`): the residual std within 0.85 R
  (``texture_std``) and its ratio to the disk's noise (``texture_over_noise``), the residual's
  pixel-scale part (first differences / sqrt 2, ``pixel_std``) and its part smoother than
  3 px (``smooth_std``);
* the other disks' median residual rms within 0.85 R;
* for a series of the same disks (Step09 frames 1-4), the median correlation of each disk's
  residual with its residual in the next frame (disks matched by centre within 10 px): a
  residual that belongs to the disk, not to its loads, repeats from frame to frame.

    python benchmarks/real_texture.py
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
from scipy.ndimage import gaussian_filter, map_coordinates
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parent))
from real_model import IMAGES, REAL, RES, _merge  # noqa: E402

from photojax.files import write_json_atomic  # noqa: E402
from photojax.pipeline.compare import UNLOADED_INNER as INNER  # noqa: E402

NAMES = [f"Step09-000{f}" for f in (1, 2, 3, 4)] + ["Step06-0011"]


def _solve(name):
    from photojax.pipeline.frame import solve_image

    rel, cfg = IMAGES[name]
    r = solve_image(REAL / rel, _merge(cfg, {"solver": {"preset": "photograph"}}))
    d = r.disks
    return dict(obs=np.asarray(r.observed, float), fit=np.asarray(r.fitted, float), x=d.x.to_numpy(),
                y=d.y.to_numpy(), r=d.r.to_numpy(), noise=d.noise.to_numpy(), corr=r.summary["fit_correlation"],
                unloaded=r.summary["unloaded_residual"])


def _disk(s, i, n=61):
    """Observed and residual values on an n x n grid within INNER R of disk i (bilinear)."""
    u = np.linspace(-1.0, 1.0, n) * s["r"][i]
    X, Y = np.meshgrid(u, u)
    m = X ** 2 + Y ** 2 <= (INNER * s["r"][i]) ** 2
    at = lambda a: map_coordinates(a, [Y + s["y"][i], X + s["x"][i]], order=1)[m]
    return at(s["obs"]), at(s["obs"] - s["fit"])


def _parts(s, i):
    """The pixel-scale and smooth (> 3 px) parts of disk i's residual within INNER R."""
    (x, y), r = (s["x"][i], s["y"][i]), INNER * s["r"][i]
    sl = (slice(max(int(y - r) - 8, 0), int(y + r) + 9), slice(max(int(x - r) - 8, 0), int(x + r) + 9))
    Y, X = np.ogrid[sl[0], sl[1]]
    d = (X - x) ** 2 + (Y - y) ** 2 <= r * r
    res = (s["obs"] - s["fit"])[sl]
    a = np.where(d, res - res[d].mean(), 0.0)
    dx = (a[:, 1:] - a[:, :-1])[d[:, 1:] & d[:, :-1]]
    smooth = gaussian_filter(a, 3) / np.maximum(gaussian_filter(d.astype(float), 3), 1e-9)
    return {"pixel_std": float(dx.std() / np.sqrt(2)), "smooth_std": float(smooth[d].std())}


def summarise(s) -> dict:
    """The module docstring's figures of one solved photograph ``s``."""
    u = s["unloaded"]
    tex = [{"disk": i, "texture_std": v, **_parts(s, i)} for i, v in zip(u["ids"], u["residual_std"])]
    others = [i for i in range(len(s["x"])) if i not in u["ids"] and np.isfinite(s["noise"][i])]
    rms = [float(np.sqrt(np.mean(_disk(s, i)[1] ** 2))) for i in others]
    return {"fit_correlation": s["corr"], "n_disks": int(len(s["x"])), "noise": float(np.median(s["noise"])),
            "unloaded": tex, "texture_over_noise": u["over_noise"],
            "loaded_median_rms": float(np.median(rms)) if rms else None}


def repeat_correlation(a, b) -> float:
    """Median correlation of a disk's residual in ``a`` with its residual in ``b``."""
    dist, j = cKDTree(np.c_[b["x"], b["y"]]).query(np.c_[a["x"], a["y"]])
    cs = [np.corrcoef(_disk(a, i)[1], _disk(b, j[i])[1])[0, 1] for i in range(len(dist)) if dist[i] <= 10]
    return float(np.median(cs))


def main():
    if not REAL.is_dir():
        sys.exit(f"no real photographs at {REAL}")
    solved = {n: _solve(n) for n in NAMES}
    out = {n: summarise(s) for n, s in solved.items()}
    s9 = [n for n in NAMES if n.startswith("Step09")]
    out["step09_residual_repeat"] = {f"{a}|{b}": repeat_correlation(solved[a], solved[b]) for a, b in zip(s9, s9[1:])}
    path = RES / "real_texture.json"
    write_json_atomic(path, out)
    print(json.dumps(out, indent=1))
    print("wrote", path)


if __name__ == "__main__":
    main()
