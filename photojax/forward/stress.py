"""Stress inside a disk loaded by point forces on its rim (Flamant superposition).

For contact ``k`` at ``P_k = R (cos beta_k, sin beta_k)`` carrying a force of magnitude
``f_k`` along the unit vector ``c_k = -(cos(beta_k - alpha_k), sin(beta_k - alpha_k))``::

    sigma(x) = sum_k -(2 f_k / pi) (d_k . c_k) d_k d_k^T / |d_k|^4,   d_k = x - P_k

(thickness-integrated, N/m). For balanced forces the exact disk solution adds the
isotropic tension ``sum_k f_k cos(alpha_k) / (2 pi R) * I``, which makes the rim
traction-free; it cannot change ``sigma1 - sigma2`` and is off for images.
"""
from __future__ import annotations

from typing import NamedTuple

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


# --------------------------------------------------------------------------- finite contact width
#: pressure profiles of a contact spread over an arc (see :func:`arc_nodes`)
PROFILES = ("hertz", "uniform")


def arc_nodes(n: int, profile: str = "hertz"):
    """Quadrature of a contact's load profile over ``s / a`` in [-1, 1]: nodes ``u`` (n,) and
    weights ``w`` (n,) summing to 1 (NumPy, float64), symmetric about 0.

    ``"hertz"``: ``p(s) ~ sqrt(1 - (s/a)^2)``, Gauss-Chebyshev of the second kind
    (``u_i = cos(i pi / (n + 1))``, ``w_i ~ sin^2(i pi / (n + 1))``, exact for polynomials of
    degree ``2n - 1`` times the square-root weight, so the profile's endpoints need no
    special care); ``"uniform"``: ``p = const``, Gauss-Legendre."""
    import numpy as np

    if profile not in PROFILES:
        raise ValueError(f"contact profile must be one of {PROFILES}, got {profile!r}")
    if int(n) < 1:
        raise ValueError(f"the arc quadrature needs n >= 1 nodes, got {n}")
    n = int(n)
    if profile == "hertz":
        t = np.arange(1, n + 1) * np.pi / (n + 1)
        u, w = np.cos(t), np.sin(t) ** 2
    else:
        u, w = np.polynomial.legendre.leggauss(n)
    u = 0.5 * (u - u[::-1])  # exactly antisymmetric nodes
    w = 0.5 * (w + w[::-1])
    return u, w / w.sum()


def arc_geometry(radius_px, f, alpha, beta, mask, m_per_px, half_width, nodes):
    """Per-element constants (..., K n, 5) of contacts spread over rim arcs, in the layout of
    :func:`contact_geometry` (contact-major: rows ``k n .. k n + n - 1`` belong to contact k),
    so :func:`stress_at` / :func:`stress_elements` sum the Flamant fields of the elements.

    Contact k (force ``F = -(fn n0 + ft t0)``, ``fn = f cos alpha``, ``ft = f sin alpha``,
    ``n0 = (cos beta, sin beta)``, ``t0 = (sin beta, -cos beta)``) becomes n point loads at
    ``beta_j = beta + u_j a / R`` (a: arc half-length, px) carrying
    ``g_j = -w_j [fn / c n_j + ft / (1 + c) (t_j + t0)]`` with ``c = sum_j w_j cos(u_j a / R)``:
    the normal pressure along the local normals, the tangential traction (nearly) along the
    local tangents, scaled so that both the resultant (``F``) and the moment about the centre
    (``R ft``) equal the point load's. A balanced set of contacts therefore stays balanced and
    the Flamant sum plus :func:`arc_isotropic_term` is the exact disk solution; at ``a = 0``
    every element sits at the contact point and the sum is the point load's.

    Args:
      radius_px: broadcasts against ``f[..., 0]``, px.
      f, alpha, beta, mask: (..., K) as in :func:`contact_geometry`.
      m_per_px: metres per pixel.
      half_width: (..., K) (or broadcastable) arc half-length ``a >= 0``, px.
      nodes: ``(u, w)`` of :func:`arc_nodes`.

    Returns:
      (..., K n, 5): element point ``(px, py)``, force vector ``(gx, gy)`` (N per unit f) in
      the direction columns and the weight ``-2 / (pi m_per_px)``; masked contacts give
      zero elements (values and gradients exactly 0).
    """
    dt = jnp.result_type(f, 1.0)
    u, w = (jnp.asarray(v, dt) for v in nodes)
    f = jnp.where(mask, f, 0.0)
    alpha = jnp.where(mask, alpha, 0.0)
    beta = jnp.where(mask, beta, 0.0)
    R = jnp.asarray(radius_px)[..., None]
    a = jnp.where(mask, jnp.broadcast_to(half_width, f.shape), 0.0)
    phi = (a / R)[..., None] * u  # (..., K, n) angular offsets
    c = jnp.sum(w * jnp.cos(phi), -1, keepdims=True)
    fn, ft = (f * jnp.cos(alpha))[..., None], (f * jnp.sin(alpha))[..., None]
    bj = beta[..., None] + phi
    cj, sj = jnp.cos(bj), jnp.sin(bj)
    c0, s0 = jnp.cos(beta)[..., None], jnp.sin(beta)[..., None]
    gx = -w * (fn / c * cj + ft / (1.0 + c) * (sj + s0))
    gy = -w * (fn / c * sj - ft / (1.0 + c) * (cj + c0))
    Rn = R[..., None]
    coef = jnp.full(gx.shape, -2.0 / (jnp.pi * m_per_px), gx.dtype)
    geo = jnp.stack([Rn * cj, Rn * sj, gx, gy, coef], -1)  # (..., K, n, 5)
    return geo.reshape(geo.shape[:-3] + (-1, 5))


def stress_elements(x, y, geometry, radius_px):
    """:func:`stress_at` vectorised over the rows of ``geometry`` (..., E, 5) instead of a loop:
    for the many elements of :func:`arc_geometry` an unrolled loop makes reverse-mode
    gradients compile ~20x slower (one slice and one scatter per element and column).
    ``x``, ``y`` broadcast against each other; returns ``(sxx, syy, sxy)`` of their shape."""
    tiny = (1e-6 * radius_px) ** 2
    px, py, cx, cy, coef = (geometry[..., i] for i in range(5))
    dx = jnp.asarray(x)[..., None] - px
    dy = jnp.asarray(y)[..., None] - py
    inv = 1.0 / jnp.maximum(dx * dx + dy * dy, tiny)
    w = coef * (dx * cx + dy * cy) * (inv * inv)
    wx = w * dx
    return jnp.sum(wx * dx, -1), jnp.sum(w * dy * dy, -1), jnp.sum(wx * dy, -1)


def arc_isotropic_term(radius_px, f, alpha, mask, m_per_px, half_width, nodes):
    """The isotropic tension completing the disk solution of :func:`arc_geometry`'s loads:
    ``sum_k fn_k / c_k / (2 pi R)`` (N/m), the elements' inward normal components summed
    (the tangential parts cancel by symmetry); at ``a = 0`` :func:`isotropic_term`."""
    dt = jnp.result_type(f, 1.0)
    u, w = (jnp.asarray(v, dt) for v in nodes)
    f = jnp.where(mask, f, 0.0)
    alpha = jnp.where(mask, alpha, 0.0)
    a = jnp.where(mask, jnp.broadcast_to(half_width, f.shape), 0.0)
    R = jnp.asarray(radius_px)[..., None]
    c = jnp.sum(w * jnp.cos((a / R)[..., None] * u), -1)
    return jnp.sum(f * jnp.cos(alpha) / c, -1) / (2.0 * jnp.pi * jnp.asarray(radius_px) * m_per_px)


class ArcLoad(NamedTuple):
    """A finite contact width: arc half-length ``half_width`` (px; scalar, (K,) or (N, K)),
    the pressure ``profile`` (:data:`PROFILES`) and the number of quadrature ``nodes``."""

    half_width: object
    profile: str = "hertz"
    nodes: int = 12


def stress_arc(points, radius_px, f, alpha, beta, mask, m_per_px, arc: ArcLoad, isotropic: bool = False):
    """:func:`stress` with every contact spread over a rim arc (:func:`arc_geometry`).

    Args:
      points, radius_px, f, alpha, beta, mask, m_per_px: as in :func:`stress`.
      arc: :class:`ArcLoad` (``half_width`` broadcasts against (K,)).
      isotropic: add :func:`arc_isotropic_term`.

    Returns:
      ``(sxx, syy, sxy)``, each (P,), N/m; differentiable in f, alpha and the half-width
      (``a = 0`` included), equal to :func:`stress` at ``a = 0``.
    """
    x = jnp.asarray(points)
    nodes = arc_nodes(arc.nodes, arc.profile)
    geo = arc_geometry(radius_px, f, alpha, beta, mask, m_per_px, arc.half_width, nodes)
    sxx, syy, sxy = stress_elements(x[..., 0], x[..., 1], geo, radius_px)
    if isotropic:
        iso = arc_isotropic_term(radius_px, f, alpha, mask, m_per_px, arc.half_width, nodes)
        sxx = sxx + iso
        syy = syy + iso
    return sxx, syy, sxy


def hertz_half_width(f, r_eff_m, e_eff_pa, thickness_m):
    """Half-width (m) of the contact strip of two parallel cylinders (2-D Hertz):
    ``a = sqrt(4 F R* / (pi E* t))``.

    Args:
      f: normal force (N), any shape; ``f <= 0`` gives 0 (NaN-free gradient: double-where).
      r_eff_m: effective radius ``R* = R1 R2 / (R1 + R2)`` (m; a wall: ``R* = R``).
      e_eff_pa: effective modulus ``E* = E / (2 (1 - nu^2))`` for two disks of one material,
        ``E / (1 - nu^2)`` against a rigid wall (Pa).
      thickness_m: disk thickness t (m).
    """
    ok = f > 0
    return jnp.where(ok, jnp.sqrt(4.0 * jnp.where(ok, f, 1.0) * r_eff_m / (jnp.pi * e_eff_pa * thickness_m)), 0.0)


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
