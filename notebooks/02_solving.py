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
# # 02 - Solving for contact forces: synthetic disks and frames
#
# `photojax.fit_forces` fits every disk of a frame in one batched Levenberg-Marquardt solve
# on per-pixel residuals, with an exact Jacobian (autodiff), forces parametrised in the null
# space of each disk's balance matrix (net force and torque are exactly zero), fitted
# per-disk brightness and background, a G^2 initial guess calibrated by the forward model
# and a vectorised multi-start over magnitudes (robust at many fringes).

# %%
import os
import time

import jax

jax.config.update("jax_enable_x64", True)
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import photojax as pj  # noqa: E402
from photojax.inverse.solve import fit_forces  # noqa: E402
from photojax.synthetic import grid_of_disks  # noqa: E402

SMALL = os.environ.get("PHOTOJAX_SMALL", "0") == "1"
optics = pj.Optics(f_sigma=140.0, m_per_px=0.007 / 160)
rng = np.random.default_rng(0)


def rel_err(res, forces, mask):
    f_true = np.asarray(forces.f)[mask]
    return np.abs(np.asarray(res.forces.f)[mask] - f_true) / f_true


# %% [markdown]
# ## A frame of independent disks at moderate load (1-4 fringes), noise 2 %

# %%
n = 16 if SMALL else 100
shape, disks, contacts, forces = grid_of_disks(rng, n, radius=40.0, kmin=2, kmax=6, fringes=(1.0, 4.0))
img = np.asarray(pj.render(shape, disks, contacts, forces, optics, supersample=2))
img = img + 0.02 * rng.standard_normal(img.shape)
t = time.perf_counter()
res = fit_forces(img, disks, contacts, optics)
t = time.perf_counter() - t
err = rel_err(res, forces, np.asarray(contacts.mask))
print(f"{n} disks in {t:.2f} s (compile included); median |F| error {100 * np.median(err):.3f} %, "
      f"95th pct {100 * np.percentile(err, 95):.3f} %; status counts {np.bincount(res.status)}")
print("net force/torque of the fit (max):", float(np.abs(res.balance).max()))

# %%
fitted = np.asarray(pj.render(shape, disks, contacts, res.forces, optics))
fig, ax = plt.subplots(1, 2, figsize=(10, 5))
ax[0].imshow(img, cmap="gray")
ax[0].set_title("observed (synthetic, 2 % noise)")
ax[1].imshow(fitted, cmap="gray")
ax[1].set_title("fitted")
for a in ax:
    a.axis("off")
plt.show()

# %% [markdown]
# ## A hard case: 8-12 fringes near the rim, where derivative-free fitters fail

# %%
from photojax.synthetic import rim_fringes_to_scale  # noqa: E402

m = 8 if SMALL else 40
shape, disks, contacts, forces = grid_of_disks(rng, m, radius=40.0, kmin=3, kmax=5, fringes=(1.0, 1.0))
scale = rim_fringes_to_scale(10.0) / 1.0
forces = forces._replace(f=np.asarray(forces.f) * scale)
img = np.asarray(pj.render(shape, disks, contacts, forces, optics, supersample=3)) + 0.02 * rng.standard_normal(shape)
res = fit_forces(img, disks, contacts, optics)
err = rel_err(res, forces, np.asarray(contacts.mask))
print(f"high load: median |F| error {100 * np.median(err):.3f} %")
plt.imshow(img[: 2 * 84, : 2 * 84], cmap="gray")
plt.title("four disks at ~10 fringes near the rim")
plt.show()

# %% [markdown]
# ## Uncertainties
# Standard errors come from the parameter covariance `s^2 (J^T J)^-1` propagated through the
# null-space basis. With 2 % noise the reported stderr should match the actual error.

# %%
mask = np.asarray(contacts.mask)
z = (np.asarray(res.fn) - np.asarray(forces.f) * np.cos(np.asarray(forces.alpha)))[mask] / np.asarray(res.stderr_fn)[mask]
print(f"normalised fn errors: median |z| = {np.median(np.abs(z)):.2f} (0.67 for calibrated Gaussian errors)")
