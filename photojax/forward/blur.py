"""Gaussian blur of images (a camera's point-spread function), differentiable in its width.

The blur is separable: a normalised 1-D Gaussian ``k(x) = exp(-x^2 / (2 sigma^2)) / sum``
on ``x = -radius..radius`` px, applied along rows then columns, with the image edge-padded.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["gaussian_blur", "gaussian_kernel1d"]


def _concrete(v) -> float | None:
    """``v`` as a float, or None when it is traced (inside ``jit`` / ``grad``)."""
    try:
        return float(v)
    except TypeError:  # jax.errors.ConcretizationTypeError is a TypeError
        return None


def gaussian_kernel1d(sigma_px, radius_px: int | None = None, dtype=jnp.float32):
    """Normalised 1-D Gaussian ``exp(-x^2 / (2 sigma^2)) / sum`` on ``x = -radius..radius``.

    Args:
      sigma_px: width (px), a number or a traced scalar.
      radius_px: half-width of the kernel (px, static); default ``max(ceil(4 sigma), 1)``,
        which needs a concrete ``sigma_px``.
      dtype: dtype of the kernel.

    Returns:
      (2 radius + 1,) kernel. From a concrete sigma it is computed on the host in float64 and
      cast to ``dtype`` (the same numbers on every device); from a traced sigma with
      ``jax.numpy`` in ``dtype``, so it is differentiable in sigma.
    """
    s = _concrete(sigma_px)
    if radius_px is None:
        if s is None:
            raise ValueError("gaussian_kernel1d: radius_px is needed when sigma_px is traced")
        radius_px = max(int(math.ceil(4 * s)), 1)
    rad = int(radius_px)
    if s is not None:
        xp, x, sigma = np, np.arange(-rad, rad + 1).astype(np.float64), s
    else:
        xp, x, sigma = jnp, jnp.arange(-rad, rad + 1, dtype=dtype), sigma_px
    k = xp.exp(-0.5 * (x / sigma) ** 2)
    return jnp.asarray(k / k.sum(), dtype)


def gaussian_blur(image, sigma_px, radius_px: int | None = None):
    """Separable Gaussian blur of (..., H, W) with edge padding.

    Args:
      image: (..., H, W) array.
      sigma_px: width (px); a concrete ``sigma_px <= 0`` returns ``image`` unchanged.
      radius_px: kernel half-width (px, static); default ``max(ceil(4 sigma), 1)`` from a
        concrete sigma. Give it to differentiate in ``sigma_px``.

    Returns:
      (..., H, W) blurred image, ``image``'s dtype.
    """
    s = _concrete(sigma_px)
    if s is not None and s <= 0:
        return image
    k = gaussian_kernel1d(sigma_px, radius_px, image.dtype)
    rad = (k.shape[0] - 1) // 2
    pad = [(0, 0)] * (image.ndim - 2) + [(rad, rad), (rad, rad)]
    x = jnp.pad(image, pad, mode="edge")
    lead = x.shape[:-2]
    x = x.reshape((-1, 1) + x.shape[-2:])
    dn = ("NCHW", "OIHW", "NCHW")
    x = jax.lax.conv_general_dilated(x, k.reshape(1, 1, -1, 1), (1, 1), "VALID", dimension_numbers=dn)
    x = jax.lax.conv_general_dilated(x, k.reshape(1, 1, 1, -1), (1, 1), "VALID", dimension_numbers=dn)
    return x.reshape(lead + x.shape[-2:])
