# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 03 - Real photographs: the PeGS/PeGS2 samples
#
# Point `DATA` at the folder of the PeGS samples (default `../shared/data/real` beside the
# repository, if present). Without it the notebook runs on a synthetic stand-in rendered
# by photojax (a dense bidisperse packing with noise, blur and vignetting).
#
# Step09 (PeGS2 test images): RGB, disks in the red channel, fringes in green - 0.5 red;
# PeGS2's default calibration 0.007/160 m per px and f_sigma = 140 N/m.

# %%
import os
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from photojax.pipeline.frame import solve_image
from photojax.plot import frame_overlay

SMALL = os.environ.get("PHOTOJAX_SMALL", "0") == "1"
here = Path.cwd()
candidates = [Path(os.environ["PHOTOJAX_DATA"])] if "PHOTOJAX_DATA" in os.environ else []
candidates += [p / "shared" / "data" / "real" for p in [here, *here.parents]]
DATA = next((p for p in candidates if (p / "step09").is_dir()), None)
print("real data:", DATA)

# %% [markdown]
# ## One frame end to end: detect disks, detect contacts, solve forces

# %%
if DATA is not None:
    path = DATA / "step09" / "Step09-0001.tif"
    config = {"detect": {"radius_ranges": [[45, 56], [68, 80]]}, "solver": {"subsample": 4 if SMALL else 2}}
    res = solve_image(path, config)
else:
    from photojax.synthetic import packing_frame

    pf = packing_frame(np.random.default_rng(0), 40 if SMALL else 200)
    config = {"image": {"disk_channel": "gray", "fringe_channel": "gray"},
              "optics": {"blur_sigma_px": float(pf.optics.blur_sigma_px)}}
    res = solve_image(pf.image, config, disk_image=pf.disk_image)
s = res.summary
print(f"{s['n_disks']} disks, {s['n_contacts']} contacts ({s['n_wall_contacts']} on walls), Z = {s['Z']:.2f}, "
      f"fit correlation {s['fit_correlation']:.3f}, mode {s['mode']}")
print("timings (s):", {k: round(v, 2) for k, v in s["timings_s"].items()})
res.disks.head()

# %%
frame_overlay(res.observed, res.fitted, res.disks, res.contacts, walls=res.walls)
plt.show()

# %% [markdown]
# ## Contacts table (PeGS2 users: `photojax.image.pegs.write_adjacency` writes their format)

# %%
res.contacts.head(10)

# %% [markdown]
# ## Shared contacts: the two one-sided estimates
# Fitting each disk alone (as PeGS does and as photojax's default independent mode does)
# gives every disk-disk contact twice; PeGS2's two force magnitudes differ by a median
# 17-30 % on Step09 (`magnitude_median`: |F1 - F2| / max). photojax reports that measure and
# the stricter vector one (`median`, direction included) for its independent fit; in
# Newton's-third-law mode (`solver.newton3 = true`) each shared contact is one force.

# %%
print("two-sided disagreement (independent fit):", s["two_sided_disagreement"])
