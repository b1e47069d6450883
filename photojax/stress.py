"""Stress inside a disk loaded by point forces on its rim (Flamant superposition).

For contact ``k`` at ``P_k = R (cos beta_k, sin beta_k)`` carrying a force of magnitude
``f_k`` along the unit vector ``c_k = -(cos(beta_k - alpha_k), sin(beta_k - alpha_k))``::

    sigma(x) = sum_k -(2 f_k / pi) (d_k . c_k) d_k d_k^T / |d_k|^4,   d_k = x - P_k

(thickness-integrated, N/m). For balanced forces the exact disk solution adds the
isotropic tension ``sum_k f_k cos(alpha_k) / (2 pi R) * I``, which makes the rim
traction-free; it cannot change ``sigma1 - sigma2`` and is off for images.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp


def stress(points, radius_px, f, alpha, beta, mask, m_per_px, isotropic: bool = False):
    """Stress at points of one disk.

    Args:
      points: (P, 2) px, ``(x, y)`` relative to the disk centre.
      radius_px: scalar, px.
      f, alpha, beta: (K,) force magnitude (N), force angle and contact angle (rad).
      mask: (K,) bool; masked contacts contribute exactly nothing (values and gradients).
      m_per_px: metres per pixel.
      isotropic: add the isotropic term that completes the disk solution.

    Returns:
      ``(sxx, syy, sxy)``, each (P,), N/m (tension positive). The value at a contact
      point itself (``d = 0``) is defined as that contact's contribution 0.

    Batch over disks with :func:`stress_batched`.
    """
    # Geometry in px (well scaled in float32); 1/m_per_px converts px^-1 to m^-1. The loop
    # over the (small, static) K contacts is unrolled so every operation is vectorised over
    # the P points: ~14x faster on CPU than a (P, K) broadcast with a reduction over K.
    x = jnp.asarray(points)
    R = radius_px
    f = jnp.where(mask, f, 0.0)
    alpha = jnp.where(mask, alpha, 0.0)
    beta = jnp.where(mask, beta, 0.0)
    px, py = R * jnp.cos(beta), R * jnp.sin(beta)  # contact points (K,)
    cx, cy = -jnp.cos(beta - alpha), -jnp.sin(beta - alpha)  # force directions (K,)
    coef = -(2.0 / (jnp.pi * m_per_px)) * f
    # |d|^2 is clamped at (1e-6 R)^2: at a contact point d = 0 and the contribution (and its
    # gradient) is exactly 0; elsewhere the clamp is inactive.
    tiny = (1e-6 * R) ** 2
    sxx = syy = sxy = jnp.zeros(x.shape[:-1], x.dtype)
    for k in range(f.shape[-1]):
        dx = x[..., 0] - px[k]
        dy = x[..., 1] - py[k]
        inv = 1.0 / jnp.maximum(dx * dx + dy * dy, tiny)
        w = coef[k] * (dx * cx[k] + dy * cy[k]) * (inv * inv)
        wx = w * dx
        sxx = sxx + wx * dx
        syy = syy + w * dy * dy
        sxy = sxy + wx * dy
    if isotropic:
        iso = jnp.sum(f * jnp.cos(alpha)) / (2.0 * jnp.pi * R * m_per_px)
        sxx = sxx + iso
        syy = syy + iso
    return sxx, syy, sxy


def stress_batched(points, radius_px, f, alpha, beta, mask, m_per_px, isotropic: bool = False):
    """:func:`stress` over disks: points (N, P, 2), radius (N,), f/alpha/beta/mask (N, K) ->
    three (N, P) arrays."""
    one = lambda p, r, f_, a_, b_, m_: stress(p, r, f_, a_, b_, m_, m_per_px, isotropic)
    return jax.vmap(one)(points, radius_px, f, alpha, beta, mask)


def principal_difference_sq(sxx, syy, sxy):
    """``(sigma1 - sigma2)^2 = (sxx - syy)^2 + 4 sxy^2`` (smooth; no square root)."""
    return (sxx - syy) ** 2 + 4.0 * sxy ** 2


def principal_difference(sxx, syy, sxy):
    """``sigma1 - sigma2 >= 0`` with a NaN-free gradient at ``sigma1 = sigma2`` (where it is 0)."""
    u = principal_difference_sq(sxx, syy, sxy)
    ok = u > 0
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, u, 1.0)), 0.0)
