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


def fringe_force(radius_px, f_sigma, m_per_px):
    """Diametral load (N) that puts one fringe at the centre of a Brazilian disk of radius
    ``radius_px``: the centre value of ``sigma1 - sigma2`` is ``8 F / (pi D)`` (N/m), so
    ``F = pi D f_sigma / 8`` with ``D = 2 R m_per_px`` (m). Scalars or arrays (NumPy)."""
    import numpy as np

    return np.pi * (2.0 * np.asarray(radius_px, float) * m_per_px) * f_sigma / 8.0


def contact_geometry(radius_px, f, alpha, beta, mask, m_per_px):
    """Per-contact constants of the Flamant sum, (..., K, 5): contact point ``(px, py)`` =
    ``R (cos beta, sin beta)`` (px), force direction ``(cx, cy) = -(cos(beta - alpha),
    sin(beta - alpha))`` and weight ``-2 f / (pi m_per_px)`` (N/m px). Masked contacts get
    weight 0 and angles 0 (double-``where``: their gradients are exactly 0).

    ``radius_px`` broadcasts against ``f[..., 0]``; f, alpha, beta, mask are (..., K).
    """
    f = jnp.where(mask, f, 0.0)
    alpha = jnp.where(mask, alpha, 0.0)
    beta = jnp.where(mask, beta, 0.0)
    R = jnp.asarray(radius_px)[..., None]
    coef = -(2.0 / (jnp.pi * m_per_px)) * f
    return jnp.stack([R * jnp.cos(beta), R * jnp.sin(beta), -jnp.cos(beta - alpha), -jnp.sin(beta - alpha),
                      coef * jnp.ones_like(R)], -1)


def stress_at(x, y, geometry, radius_px):
    """Flamant sum at points with coordinates ``x``, ``y`` (px from the centre, any two
    broadcastable arrays, e.g. a column and a row of a crop) for one disk's ``geometry``
    (K, 5) from :func:`contact_geometry`. Returns ``(sxx, syy, sxy)`` of the broadcast shape.

    The loop over the (small, static) K contacts is unrolled so every operation is
    vectorised over the points (~14x faster on CPU than a (P, K) broadcast and a reduction).
    """
    g = geometry
    # |d|^2 is clamped at (1e-6 R)^2: at a contact point d = 0 and the contribution (and its
    # gradient) is exactly 0; elsewhere the clamp is inactive.
    tiny = (1e-6 * radius_px) ** 2
    shape = jnp.broadcast_shapes(jnp.shape(x), jnp.shape(y))
    sxx = syy = sxy = jnp.zeros(shape, jnp.result_type(x, y, g))
    for k in range(g.shape[-2]):
        dx = x - g[k, 0]
        dy = y - g[k, 1]
        inv = 1.0 / jnp.maximum(dx * dx + dy * dy, tiny)
        w = g[k, 4] * (dx * g[k, 2] + dy * g[k, 3]) * (inv * inv)
        wx = w * dx
        sxx = sxx + wx * dx
        syy = syy + w * dy * dy
        sxy = sxy + wx * dy
    return sxx, syy, sxy


def isotropic_term(radius_px, f, alpha, mask, m_per_px):
    """``sum_k f_k cos(alpha_k) / (2 pi R)`` (N/m), the isotropic tension that makes the rim of
    a balanced disk traction-free. f, alpha, mask (..., K)."""
    f = jnp.where(mask, f, 0.0)
    alpha = jnp.where(mask, alpha, 0.0)
    return jnp.sum(f * jnp.cos(alpha), -1) / (2.0 * jnp.pi * radius_px * m_per_px)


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
    # Geometry in px (well scaled in float32); 1/m_per_px converts px^-1 to m^-1.
    x = jnp.asarray(points)
    geo = contact_geometry(radius_px, f, alpha, beta, mask, m_per_px)
    sxx, syy, sxy = stress_at(x[..., 0], x[..., 1], geo, radius_px)
    if isotropic:
        iso = isotropic_term(radius_px, f, alpha, mask, m_per_px)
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


def residual_halo(points, radius_px, K, p):
    """Axisymmetric residual stress of a disk: a rim halo, zero traction on the rim.

    With ``rho = r / R`` (``r`` the distance from the centre)::

        sigma_r     = K (1 - rho^p)
        sigma_theta = K (1 - (p + 1) rho^p)

    which is the form ``sigma_r = K' (R^p - r^p)``, ``sigma_theta = K' (R^p - (p + 1) r^p)``
    with ``K = K' R^p``. It satisfies equilibrium without body force,
    ``d(r sigma_r)/dr = sigma_theta``, and the free rim, ``sigma_r(R) = 0``; its principal
    difference ``sigma_r - sigma_theta = K p rho^p`` is 0 at the centre and ``K p`` at the rim
    (a bright ring of fringes near the edge, as in a disk cut or cast with residual stress).
    It is added, as a tensor, to the load stress before the polariscope law.

    Args:
      points: (..., 2) px, ``(x, y)`` relative to the disk centre.
      radius_px: disk radius R, px (broadcasts against ``points[..., 0]``).
      K: stress scale, N/m (thickness-integrated, tension positive; the centre's isotropic
        stress). K < 0: rim hoop stress ``-p K`` in tension.
      p: exponent (> 0): larger ``p`` concentrates the halo at the rim.

    Returns:
      ``(sxx, syy, sxy)``, each of shape ``points.shape[:-1]``, N/m. Differentiable in the
      points, ``K`` and ``p`` (no NaN at the centre).
    """
    x, y = points[..., 0], points[..., 1]
    R = jnp.asarray(radius_px)
    r2 = (x * x + y * y) / (R * R)
    pos = r2 > 0
    safe = jnp.where(pos, r2, 1.0)
    rho_p = jnp.where(pos, jnp.exp(0.5 * p * jnp.log(safe)), 0.0)  # rho^p
    # sigma_r - sigma_theta = K p rho^p times the angular factors (x^2 - y^2) / r^2 and 2 x y / r^2
    dev = jnp.where(pos, K * p * rho_p / safe, 0.0) / (R * R)
    mean = K * (1.0 - 0.5 * (p + 2.0) * rho_p)  # (sigma_r + sigma_theta) / 2
    half = 0.5 * dev * (x * x - y * y)
    return mean + half, mean - half, dev * x * y
