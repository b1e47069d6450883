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
# # 01 - The forward model: contact forces -> stress -> light
#
# A disk of radius R carries K point forces on its rim. Contact k sits at angle
# `beta_k` (image coordinates: x = column, y = row, so `beta = +pi/2` is the *bottom* of
# the displayed image) and pushes on the disk along `-(cos(beta - alpha), sin(beta - alpha))`
# (PeGS conventions). The stress is a sum of Flamant fields; a dark-field circular
# polariscope shows `I = I0 sin^2(pi (sigma1 - sigma2) / f_sigma)`.

# %%
import os

import jax
import matplotlib.pyplot as plt
import numpy as np

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402

import photojax as pj  # noqa: E402
from photojax.forward.stress import fringe_force  # noqa: E402
from photojax.synthetic import grid_of_disks  # noqa: E402

SMALL = os.environ.get("PHOTOJAX_SMALL", "0") == "1"  # the test suite runs notebooks small
MPP, FS = 0.007 / 160, 140.0  # PeGS2 defaults: m per px, N/m
optics = pj.Optics(f_sigma=FS, m_per_px=MPP)

# %% [markdown]
# ## The Brazilian disk
# Two equal diametral loads F. The centre value of `sigma1 - sigma2` is `8F/(pi D)`;
# `fringe_force` is the load that puts exactly one fringe there.

# %%
R = 40.0
F1 = fringe_force(R, FS, MPP)
contacts, forces = pj.pad_contacts([[np.pi / 2, -np.pi / 2]], forces=[[(3 * F1, 0.0), (3 * F1, 0.0)]])
disks = pj.Disks(np.array([[45.0, 45.0]]), np.array([R]))
img = pj.render((91, 91), disks, contacts, forces, optics, supersample=2)
sxx, syy, sxy = pj.stress(jnp.zeros((1, 2)), R, forces.f[0], forces.alpha[0], contacts.beta[0], contacts.mask[0], MPP)
print(f"F1 = {F1:.4f} N; centre fringe order at 3 F1: {float(pj.principal_difference(sxx, syy, sxy)[0]) / FS:.6f}")
plt.imshow(np.asarray(img), cmap="gray")
plt.title("Brazilian disk, 3 fringes at the centre")
plt.show()

# %% [markdown]
# ## Stress components and the isotropic term
# With balanced forces, adding `sum f cos(alpha) / (2 pi R) I` gives the exact disk
# solution (traction-free rim). It does not change `sigma1 - sigma2`, hence not the image.

# %%
g = np.linspace(-R, R, 121)
X, Y = np.meshgrid(g, g)
inside = X**2 + Y**2 < R**2
pts = jnp.asarray(np.stack([X[inside], Y[inside]], -1))
comp = pj.stress(pts, R, forces.f[0], forces.alpha[0], contacts.beta[0], contacts.mask[0], MPP, isotropic=True)
fig, ax = plt.subplots(1, 3, figsize=(10, 3))
for a, c, name in zip(ax, comp, ["sxx", "syy", "sxy"]):
    z = np.full(X.shape, np.nan)
    z[inside] = np.clip(np.asarray(c), -3000, 3000)
    im = a.imshow(z, cmap="RdBu_r", extent=(-R, R, R, -R))
    a.set_title(f"{name} (N/m)")
    plt.colorbar(im, ax=a)
plt.show()

# %% [markdown]
# ## Conventions check
# A force at `beta = 0` with `alpha = 0` pushes the disk towards -x; positive `alpha`
# rotates it. `to_vectors` and `to_fnft` convert.

# %%
c1, f1 = pj.pad_contacts([[0.0, np.pi / 2]], forces=[[(1.0, 0.0), (1.0, 0.3)]])
print("force vectors (Fx, Fy):", np.round(np.asarray(pj.to_vectors(c1, f1))[0], 4))
print("fn, ft:", [np.round(np.asarray(x)[0], 4) for x in pj.to_fnft(f1)])

# %% [markdown]
# ## A frame of random balanced disks
# All disks and all contacts are evaluated in one compiled call; `supersample` averages
# sub-pixel samples where fringes get finer than a pixel, `blur_sigma_px` applies the
# camera's point-spread function to the whole image.

# %%
n = 9 if SMALL else 64
shape, d, c, f = grid_of_disks(np.random.default_rng(0), n, radius=40.0, fringes=(1.0, 4.0))
frame = pj.render(shape, d, c, f, optics._replace(blur_sigma_px=0.7), supersample=2)
plt.figure(figsize=(6, 6))
plt.imshow(np.asarray(frame), cmap="gray")
plt.axis("off")
plt.show()
print("net force and torque, max over disks:", float(jnp.max(jnp.abs(pj.balance_residual(d, c, f, MPP)))))
