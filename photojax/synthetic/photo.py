"""A synthetic photograph of a dense packing, with its ground truth."""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from photojax.forward.stress import fringe_force
from photojax.scene import PEGS2_F_SIGMA, PEGS2_M_PER_PX, Contacts, Disks, Forces, pad_contacts
from photojax.synthetic.camera import Camera, PackingSpec
from photojax.synthetic.forces import network_forces
from photojax.synthetic.packing import packing_contacts, soft_disk_packing


class PackingFrame(NamedTuple):
    """A synthetic photograph of a dense packing with its ground truth (0-based pixels).

    Attributes:
      image: (H, W) fringe image (noise, blur, vignetting applied).
      disk_image: (H, W) unpolarised disk image (same lighting, blur and noise).
      disks, contacts, forces: the truth (per-disk padded contacts, partners filled in).
      pairs: (C, 2) contact list ``(i, j)``, ``j = WALL`` for walls; ``fn, ft``: (C,) N.
      walls: (xmin, ymin, xmax, ymax) px (may lie outside the image).
      edge: (N,) PeGS edge codes of disks cut by the image border (0 inside).
      optics: the optics used; I0, background: (N,) per-disk values before lighting.
      lighting: (H, W) the vignetting field.
    """

    image: np.ndarray
    disk_image: np.ndarray
    disks: Disks
    contacts: Contacts
    forces: Forces
    pairs: np.ndarray
    fn: np.ndarray
    ft: np.ndarray
    walls: tuple
    edge: np.ndarray
    optics: object
    I0: np.ndarray
    background: np.ndarray
    lighting: np.ndarray


def disk_coverage(shape, centers, radii, ss: int = 4) -> np.ndarray:
    """Anti-aliased disk coverage (H, W) float32 in [0, 1]: the fraction of each pixel's
    ``ss x ss`` sub-samples inside a disk (the largest over overlapping disks).

    Args:
      shape: ``(H, W)`` of the image.
      centers: (N, 2) ``(x, y)`` px, 0-based pixel centres.
      radii: (N,) px.
      ss: sub-samples per pixel axis.
    """
    H, W = shape
    cov = np.zeros(shape, np.float32)
    o = (np.arange(ss) + 0.5) / ss - 0.5
    for (x, y), r in zip(np.asarray(centers), np.asarray(radii)):
        x0, x1 = max(int(np.floor(x - r)) - 1, 0), min(int(np.ceil(x + r)) + 2, W)
        y0, y1 = max(int(np.floor(y - r)) - 1, 0), min(int(np.ceil(y + r)) + 2, H)
        if x0 >= x1 or y0 >= y1:
            continue
        xx = np.arange(x0, x1)[None, :, None, None] + o[None, None, None, :] - x
        yy = np.arange(y0, y1)[:, None, None, None] + o[None, None, :, None] - y
        inside = (xx * xx + yy * yy <= r * r).mean((2, 3))
        cov[y0:y1, x0:x1] = np.maximum(cov[y0:y1, x0:x1], inside)
    return cov


def _bidisperse_packing(rng: np.random.Generator, n: int, spec: PackingSpec):
    """Radii (N,) px (shuffled), the box ``(Lx, Ly)`` px at packing fraction ``spec.phi`` and
    the energy-minimised centres (N, 2) in it."""
    r_large = spec.r_small / spec.size_ratio
    ns = int(round(spec.frac_small * n))
    radii = np.concatenate([np.full(ns, spec.r_small), np.full(n - ns, r_large)])
    rng.shuffle(radii)
    area = np.sum(np.pi * radii ** 2) / spec.phi
    Ly = np.sqrt(area / spec.aspect)
    box = (spec.aspect * Ly, Ly)
    return radii, box, soft_disk_packing(rng, radii, box)


def _per_disk_lists(pairs, normals, fn, ft, n: int):
    """The contact list as per-disk lists: contact angles, partners and ``(f, alpha)``; a
    disk-disk contact appears on both disks (the partner's angle turned by pi, the same
    ``fn, ft``)."""
    betas = [[] for _ in range(n)]
    partners = [[] for _ in range(n)]
    fl = [[] for _ in range(n)]
    for c, ((i, j), v) in enumerate(zip(pairs, normals)):
        f = np.hypot(fn[c], ft[c])
        a = np.arctan2(ft[c], fn[c])
        betas[i].append(np.arctan2(v[1], v[0]))
        partners[i].append(j)
        fl[i].append((f, a))
        if j >= 0:
            betas[j].append(np.arctan2(-v[1], -v[0]))
            partners[j].append(i)
            fl[j].append((f, a))
    return betas, partners, fl


def _edge_codes(centers, radii, shape) -> np.ndarray:
    """PeGS edge codes (N,) of disks cut by the image border: -1 left, 1 right, -2 top,
    2 bottom (the side it crosses most), 0 inside."""
    H, W = shape
    x, y, r = centers[:, 0], centers[:, 1], radii
    pen = np.stack([r - x, x + r - (W - 1), r - y, y + r - (H - 1)], -1)
    codes = np.array([-1, 1, -2, 2])
    k = np.argmax(pen, 1)
    return np.where(pen.max(1) > 0, codes[k], 0)


def packing_frame(rng: np.random.Generator, n: int = 250, *, packing: PackingSpec | None = None,
                  camera: Camera | None = None, fringes: float = 1.5, mu: float = 0.5, f_sigma: float = PEGS2_F_SIGMA,
                  m_per_px: float = PEGS2_M_PER_PX, K: int | None = None) -> PackingFrame:
    """Render a dense bidisperse packing the way a camera would see it.

    ``n`` disks (``frac_small`` of radius ``r_small``, the rest ``r_small / size_ratio``) are
    packed by energy minimisation in a walled box at packing fraction ``phi`` (a little above
    jamming); contacts are the overlapping pairs and wall contacts; forces come from
    :func:`network_forces` (Newton's third law, exact balance, Coulomb cone, mean ~ ``fringes``
    fringe forces of a small disk). The box's left and top walls lie ``camera.cut_px`` outside
    the image (default 0.3 r_small), so the disks along them are cut by the image border.
    Lighting, polariscope, blur, noise and JPEG compression: :class:`Camera`.

    Args:
      rng: random generator (positions, forces, per-disk brightness, noise).
      n: number of disks.
      packing: the mixture and box (:class:`PackingSpec`, default ``PackingSpec()``).
      camera: framing and image formation (:class:`Camera`, default ``Camera()``).
      fringes: mean contact force in :func:`fringe_force` units of a small disk.
      mu: friction coefficient of the Coulomb cone of the forces.
      f_sigma: photoelastic stress constant (N/m per fringe); m_per_px: image scale (m/px).
      K: contact slots per disk (default the largest contact count).

    Returns:
      :class:`PackingFrame`.
    """
    import jax.numpy as jnp

    from photojax.forward.render import render
    from photojax.scene import Optics

    spec = PackingSpec() if packing is None else packing
    cam = Camera() if camera is None else camera
    dtype = cam.dtype
    radii, box, cen = _bidisperse_packing(rng, n, spec)
    pairs, nrm = packing_contacts(cen, radii, box)
    scale = fringes * fringe_force(spec.r_small, f_sigma, m_per_px)
    fn, ft = network_forces(rng, pairs, nrm, n, scale=scale, mu=mu)
    cut = cam.cut(spec.r_small)
    centers = cen - cut
    walls = (-cut, -cut, box[0] - cut, box[1] - cut)
    W = int(np.ceil(box[0] - cut + cam.margin_px))
    H = int(np.ceil(box[1] - cut + cam.margin_px))
    contacts, forces = pad_contacts(*_per_disk_lists(pairs, nrm, fn, ft, n), K=K, dtype=dtype)
    disks = Disks(centers.astype(dtype), radii.astype(dtype))
    I0s = cam.I0 * (1 + cam.I0_spread * rng.standard_normal(n))
    bgs = cam.background * (1 + cam.background_spread * rng.standard_normal(n)).clip(0.2)
    optics = Optics(f_sigma=f_sigma, m_per_px=m_per_px, I0=cam.I0, background=cam.background * 0.5, blur_sigma_px=0.0,
                    polariscope=cam.polariscope)
    img = np.asarray(render((H, W), disks, contacts, forces, optics, I0=jnp.asarray(I0s), background=jnp.asarray(bgs),
                            supersample=cam.supersample, dtype=jnp.float64 if dtype == np.float64 else jnp.float32))
    light = cam.lighting((H, W))
    dimg = 0.1 + (cam.disk_level - 0.1) * disk_coverage((H, W), centers, radii)
    out = [cam.expose(rng, a, light) for a in (img, dimg)]
    edge = _edge_codes(centers, radii, (H, W))
    return PackingFrame(out[0], out[1], disks, contacts, forces, pairs, fn, ft, walls, edge, optics._replace(
        blur_sigma_px=cam.blur_sigma_px), I0s, bgs, light.astype(np.float32))
