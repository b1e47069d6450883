"""Light through a circular polariscope.

Dark field: ``I = I0 sin^2(pi (s1 - s2) / f_sigma) + background``; bright field uses
``cos^2``. We evaluate ``sin^2(pi d / fs) = (1 - cos(2 pi d / fs)) / 2`` with
``cos(2 pi d / fs) = C(u)``, ``u = d^2 = (sxx - syy)^2 + 4 sxy^2``, where
``C(u) = cos(sqrt(k^2 u))`` is an entire function of ``u``: values and derivatives of every
order are finite at ``sigma1 = sigma2``, unlike a naive ``sqrt``.
"""
from __future__ import annotations

import math

import jax.numpy as jnp

from photojax.forward.stress import principal_difference_sq


_COS_TAYLOR = [(-1) ** n / math.factorial(2 * n) for n in range(12)]


def fast_cos(t):
    """``cos(t)``: range reduction to [-pi/2, pi/2] + a Taylor polynomial of degree 22
    (|error| < 1e-16 on the reduced range) for float64 and of degree 14 for float32
    (|error| < 1e-10, below float32's round-off). Vectorises on CPU, where XLA's ``cos``
    costs ~18 ns per element; exact derivative ``-sin`` up to the same error."""
    r = t - (2 * math.pi) * jnp.round(t * (1 / (2 * math.pi)))
    a = jnp.abs(r)
    flip = a > math.pi / 2
    y = jnp.where(flip, math.pi - a, r)
    y2 = y * y
    coef = _COS_TAYLOR if jnp.result_type(t) == jnp.float64 else _COS_TAYLOR[:8]
    p = coef[-1]
    for c in coef[-2::-1]:
        p = p * y2 + c
    return jnp.where(flip, -p, p)


def cos_sqrt(x):
    """``cos(sqrt(x))`` for ``x >= 0``, smooth at 0 (Taylor branch below x = 1e-2, double-where)."""
    small = x < 1e-2  # x >= 0 by construction; tiny negative round-off also takes the series
    xs = jnp.where(small, x, 0.0)
    series = 1.0 - xs / 2.0 * (1.0 - xs / 12.0 * (1.0 - xs / 30.0 * (1.0 - xs / 56.0 * (1.0 - xs / 90.0))))
    xl = jnp.where(small, 1.0, x)
    return jnp.where(small, series, fast_cos(jnp.sqrt(xl)))


def fringe_phase_cos(u, f_sigma):
    """``cos(2 pi sqrt(u) / f_sigma)`` for ``u = (sigma1 - sigma2)^2`` in (N/m)^2."""
    k2 = (2.0 * jnp.pi / f_sigma) ** 2
    return cos_sqrt(k2 * u)


def photoelastic_intensity(sxx, syy, sxy, f_sigma, I0=1.0, background=0.0, polariscope: str = "dark"):
    """Intensity from the stress (N/m), any shape. ``polariscope`` is static."""
    c = fringe_phase_cos(principal_difference_sq(sxx, syy, sxy), f_sigma)
    s2 = 0.5 * (1.0 - c) if polariscope == "dark" else 0.5 * (1.0 + c)
    return I0 * s2 + background


def fringe_order(sxx, syy, sxy, f_sigma):
    """Fringe order ``N = (sigma1 - sigma2) / f_sigma`` (dimensionless)."""
    from photojax.forward.stress import principal_difference

    return principal_difference(sxx, syy, sxy) / f_sigma
