"""A slowly evolving series of synthetic photographs: a packing drifting across the view
while its forces change by a few per cent per frame."""
from __future__ import annotations

import numpy as np

from photojax.scene import Forces, from_fnft, nullspace_basis
from photojax.synthetic.camera import Camera
from photojax.synthetic.photo import PackingFrame, disk_coverage

__all__ = ["drifting_frames"]


def drifting_frames(rng: np.random.Generator, base: PackingFrame, n_frames: int, *, camera: Camera | None = None,
                    shift=(0.2, 0.1), rate: float = 0.02):
    """Frames ``0 .. n_frames - 1`` of ``base`` moving and changing slowly.

    Frame ``t``: every centre (and the walls) translated by ``t * shift`` px (the contact
    angles unchanged), and every disk's forces ``x = [fn, ft]`` (2K,) moved along a fixed
    direction of its own,

        ``x_t = (1 + a t) x_0 + b t |x_0| d``,  ``a, b ~ U(-rate, rate)``,

    with ``d`` a random unit vector of the disk's balanced subspace
    (:func:`photojax.scene.nullspace_basis`), so that every frame is exactly balanced and each
    contact force changes by about ``rate`` of the disk's force per frame (independent disks:
    the two sides of a shared contact drift apart slowly). Lighting, per-disk brightness and
    background are those of ``base``; blur and noise are drawn anew (``camera``, default
    ``Camera()``; use the camera ``base`` was made with).

    Returns:
      list of :class:`~photojax.synthetic.photo.PackingFrame` (``pairs``, ``fn``, ``ft`` stay
      those of ``base``).
    """
    import jax.numpy as jnp

    from photojax.forward.render import render

    cam = Camera() if camera is None else camera
    beta, mask = np.asarray(base.contacts.beta, float), np.asarray(base.contacts.mask, bool)
    K = beta.shape[1]
    B, free = nullspace_basis(beta, mask)
    z = rng.standard_normal(free.shape) * free
    d = np.einsum("nkm,nm->nk", B, z / np.maximum(np.linalg.norm(z, axis=1, keepdims=True), 1e-300))
    f0, al0 = np.asarray(base.forces.f, float), np.asarray(base.forces.alpha, float)
    x0 = np.concatenate([f0 * np.cos(al0), f0 * np.sin(al0)], -1)
    a, b = (rng.uniform(-rate, rate, (len(x0), 1)) for _ in range(2))
    H, W = base.image.shape
    dtype = cam.dtype
    frames = []
    for t in range(n_frames):
        x = (1 + a * t) * x0 + b * t * np.linalg.norm(x0, axis=1, keepdims=True) * d
        f = from_fnft(np.where(mask, x[:, :K], 0.0), np.where(mask, x[:, K:], 0.0))
        forces = Forces(f.f.astype(dtype), np.where(mask, f.alpha, 0.0).astype(dtype))
        off = np.asarray(shift, float) * t
        centers = np.asarray(base.disks.centers, float) + off
        disks = base.disks._replace(centers=centers.astype(dtype))
        img = np.asarray(render((H, W), disks, base.contacts, forces, base.optics._replace(blur_sigma_px=0.0),
                                I0=jnp.asarray(base.I0), background=jnp.asarray(base.background),
                                supersample=cam.supersample, dtype=jnp.float64 if dtype == np.float64 else jnp.float32))
        dimg = 0.1 + (cam.disk_level - 0.1) * disk_coverage((H, W), centers, np.asarray(base.disks.radii))
        out = [cam.expose(rng, v, base.lighting) for v in (img, dimg)]
        wx0, wy0, wx1, wy1 = base.walls
        frames.append(base._replace(image=out[0], disk_image=out[1], disks=disks, forces=forces,
                                    walls=(wx0 + off[0], wy0 + off[1], wx1 + off[0], wy1 + off[1])))
    return frames
