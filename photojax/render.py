"""Forward model: contact forces -> photoelastic image.

Layout: each disk owns a fixed-size padded list of the pixels it covers (``PixelSet``),
built once on the host from the geometry. All disks and all contacts are evaluated in one
vectorised call over (N, P, K); masked contacts and padded pixels contribute nothing. A
square per-disk crop (``layout="crop"``) is used where a local blur must be applied.
Compared with square crops the pixel list evaluates ``pi/4`` of the work for one size
class (``benchmarks/forward.py`` records the measurement).
"""
from __future__ import annotations

import math
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .optics import photoelastic_intensity
from .scene import Contacts, Disks, Forces, Optics, validate_scene
from .stress import stress


class PixelSet(NamedTuple):
    """Per-disk pixel lists, padded to P.

    Attributes:
      rows, cols: (N, P) int32 image indices (``y = row``, ``x = col``).
      valid: (N, P) bool, inside the image and within ``radius + pad`` of the centre.
      side: crop side (int) for ``layout="crop"`` (rows/cols then form an (S, S) grid
        in row-major order), else 0.
    """

    rows: np.ndarray
    cols: np.ndarray
    valid: np.ndarray
    side: int = 0


def disk_pixels(disks: Disks, shape: tuple[int, int], pad: float = 0.0, layout: str = "list",
                margin: int = 0) -> PixelSet:
    """Host-side pixel sets of every disk.

    Args:
      disks: geometry (px).
      shape: image (H, W).
      pad: include pixels whose centre is within ``r + pad`` px (negative shrinks).
      layout: ``"list"`` (compact, padded to the largest disk) or ``"crop"`` (square).
      margin: extra crop border (px) for ``layout="crop"`` (e.g. for blur).
    """
    c = np.asarray(disks.centers, float)
    r = np.asarray(disks.radii, float)
    H, W = shape
    n = len(r)
    half = int(math.ceil((r.max() if n else 1.0) + max(pad, 0.0))) + 1 + margin
    S = 2 * half + 1
    off = np.arange(-half, half + 1)
    ci = np.rint(c).astype(np.int64)
    rows = ci[:, 1, None, None] + off[None, :, None]  # (n,S,1)
    cols = ci[:, 0, None, None] + off[None, None, :]  # (n,1,S)
    rows, cols = np.broadcast_arrays(rows, cols)
    dx = cols - c[:, 0, None, None]
    dy = rows - c[:, 1, None, None]
    inside = dx * dx + dy * dy <= (r[:, None, None] + pad) ** 2
    inimg = (rows >= 0) & (rows < H) & (cols >= 0) & (cols < W)
    if layout == "crop":
        valid = inimg & (inside | (margin > 0))
        return PixelSet(rows.reshape(n, -1).astype(np.int32), cols.reshape(n, -1).astype(np.int32),
                        valid.reshape(n, -1), S)
    if layout != "list":
        raise ValueError(f"layout must be 'list' or 'crop', got {layout!r}")
    keep = (inside & inimg).reshape(n, -1)
    P = max(int(keep.sum(1).max()) if n else 1, 1)
    order = np.argsort(~keep, axis=1, kind="stable")[:, :P]
    take = lambda a: np.take_along_axis(a.reshape(n, -1), order, 1)
    return PixelSet(take(rows).astype(np.int32), take(cols).astype(np.int32), take(keep), 0)


def relative_points(disks: Disks, pix: PixelSet, dtype=None):
    """(N, P, 2) pixel-centre coordinates relative to each disk centre, px, (x, y)."""
    c = jnp.asarray(disks.centers, dtype)
    return jnp.stack([jnp.asarray(pix.cols, c.dtype) - c[:, None, 0],
                      jnp.asarray(pix.rows, c.dtype) - c[:, None, 1]], -1)


def exclusion_mask(points, radius_px, beta, mask, exclusion_px):
    """(P,) bool: True where a point lies within ``exclusion_px`` of an active contact."""
    pk = radius_px * jnp.stack([jnp.cos(beta), jnp.sin(beta)], -1)
    d2 = jnp.sum((points[:, None, :] - pk[None]) ** 2, -1)
    return jnp.any((d2 < exclusion_px ** 2) & mask[None, :], -1)


def _subsample_offsets(s: int):
    o = (np.arange(s) + 0.5) / s - 0.5
    ox, oy = np.meshgrid(o, o)
    return np.stack([ox.ravel(), oy.ravel()], -1)  # (s*s, 2)


def disk_intensity(points, radius_px, f, alpha, beta, mask, optics: Optics, I0=None, background=None,
                   supersample: int = 1, exclusion_px: float = 0.0):
    """Intensity of one disk at points (P, 2) px relative to its centre.

    Points outside the disk (``|x| >= R``) get ``background``; with ``supersample = s`` each
    point is the mean over an s x s grid of sub-pixel samples (anti-aliasing). Points
    within ``exclusion_px`` of a contact are set to ``background`` (the point-load model
    is invalid there). ``I0`` / ``background`` default to the optics' values.

    Returns:
      (P,) intensity, image units.
    """
    I0 = optics.I0 if I0 is None else I0
    bg = optics.background if background is None else background
    pts = jnp.asarray(points)
    if supersample > 1:
        off = jnp.asarray(_subsample_offsets(supersample), pts.dtype)
        sub = (pts[:, None, :] + off[None]).reshape(-1, 2)
    else:
        sub = pts
    sxx, syy, sxy = stress(sub, radius_px, f, alpha, beta, mask, optics.m_per_px)
    I = photoelastic_intensity(sxx, syy, sxy, optics.f_sigma, I0, bg, optics.polariscope)
    inside = jnp.sum(sub * sub, -1) < radius_px ** 2
    I = jnp.where(inside, I, bg)
    if supersample > 1:
        I = I.reshape(pts.shape[0], -1).mean(-1)
    if exclusion_px > 0:
        I = jnp.where(exclusion_mask(pts, radius_px, beta, mask, exclusion_px), bg, I)
    return I


def _per_disk(x, n, dtype):
    x = jnp.asarray(x, dtype)
    return jnp.broadcast_to(x, (n,))


@partial(jax.jit, static_argnames=("optics_static", "supersample", "batch_size", "exclusion_px"))
def _render_values(points, radii, f, alpha, beta, mask, f_sigma, m_per_px, I0, bg, *, optics_static,
                   supersample, batch_size, exclusion_px):
    pol = optics_static

    def one(args):
        p, r, f_, a_, b_, m_, i0, b0 = args
        opt = Optics(f_sigma, m_per_px, pol, i0, b0, 0.0)
        return disk_intensity(p, r, f_, a_, b_, m_, opt, supersample=supersample, exclusion_px=exclusion_px)

    return jax.lax.map(one, (points, radii, f, alpha, beta, mask, I0, bg), batch_size=batch_size)


def gaussian_kernel1d(sigma_px: float, dtype=jnp.float32):
    """Normalised 1-D Gaussian, radius ceil(4 sigma)."""
    rad = max(int(math.ceil(4 * sigma_px)), 1)
    x = np.arange(-rad, rad + 1)
    k = np.exp(-0.5 * (x / sigma_px) ** 2)
    return jnp.asarray(k / k.sum(), dtype)


def gaussian_blur(image, sigma_px: float):
    """Separable Gaussian blur of (..., H, W) with edge padding (a camera's PSF)."""
    if sigma_px <= 0:
        return image
    k = gaussian_kernel1d(sigma_px, image.dtype)
    rad = (k.shape[0] - 1) // 2
    pad = [(0, 0)] * (image.ndim - 2) + [(rad, rad), (rad, rad)]
    x = jnp.pad(image, pad, mode="edge")
    lead = x.shape[:-2]
    x = x.reshape((-1, 1) + x.shape[-2:])
    dn = ("NCHW", "OIHW", "NCHW")
    x = jax.lax.conv_general_dilated(x, k.reshape(1, 1, -1, 1), (1, 1), "VALID", dimension_numbers=dn)
    x = jax.lax.conv_general_dilated(x, k.reshape(1, 1, 1, -1), (1, 1), "VALID", dimension_numbers=dn)
    return x.reshape(lead + x.shape[-2:])


def render(shape, disks: Disks, contacts: Contacts, forces: Forces, optics: Optics, *, I0=None,
           background=None, supersample: int = 1, exclusion_px: float = 0.0, batch_size: int = 64,
           dtype=None):
    """Render a full photoelastic image.

    Args:
      shape: (H, W) px.
      disks, contacts, forces, optics: the scene (see :mod:`photojax.scene`).
      I0, background: optional per-disk (N,) brightness and background inside each disk;
        default ``optics.I0`` / ``optics.background``. Outside disks the image is
        ``optics.background``.
      supersample: s x s sub-pixel samples per pixel (anti-aliasing of fine fringes).
      exclusion_px: pixels within this distance of a contact are set to the background.
      batch_size: disks evaluated per vectorised step (memory vs. speed).
      dtype: computation dtype (default: JAX's default float).

    Returns:
      (H, W) image; optionally blurred by ``optics.blur_sigma_px`` (applied to the whole
      image, background included, as a camera's point-spread function does).
    """
    validate_scene(disks, contacts, forces, optics)
    H, W = int(shape[0]), int(shape[1])
    if H <= 0 or W <= 0:
        raise ValueError(f"image shape must be positive, got {shape}")
    dtype = dtype or jnp.asarray(0.0).dtype
    n = int(np.asarray(disks.radii).shape[0])
    img = jnp.full((H, W), optics.background, dtype)
    if n:
        pix = disk_pixels(disks, (H, W), pad=0.75 if supersample > 1 else 0.0)
        pts = relative_points(Disks(jnp.asarray(disks.centers, dtype), disks.radii), pix, dtype)
        vals = _render_values(
            pts, jnp.asarray(disks.radii, dtype), jnp.asarray(forces.f, dtype), jnp.asarray(forces.alpha, dtype),
            jnp.asarray(contacts.beta, dtype), jnp.asarray(contacts.mask), jnp.asarray(optics.f_sigma, dtype),
            jnp.asarray(optics.m_per_px, dtype), _per_disk(optics.I0 if I0 is None else I0, n, dtype),
            _per_disk(optics.background if background is None else background, n, dtype),
            optics_static=optics.polariscope, supersample=int(supersample), batch_size=min(batch_size, n),
            exclusion_px=float(exclusion_px))
        rows = np.where(pix.valid, pix.rows, H)  # out of range -> dropped
        img = img.at[rows, pix.cols].set(vals, mode="drop")
    return gaussian_blur(img, float(optics.blur_sigma_px))
