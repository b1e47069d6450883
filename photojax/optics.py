"""Light through a circular polariscope.

Dark field: ``I = I0 sin^2(pi (s1 - s2) / f_sigma) + background``; bright field uses
``cos^2``. We evaluate ``sin^2(pi d / fs) = (1 - cos(2 pi d / fs)) / 2`` with
``cos(2 pi d / fs) = C(u)``, ``u = d^2 = (sxx - syy)^2 + 4 sxy^2``, where
``C(u) = cos(sqrt(k^2 u))`` is an entire function of ``u``: values and derivatives of every
order are finite at ``sigma1 = sigma2``, unlike a naive ``sqrt``.
"""
from __future__ import annotations

import jax.numpy as jnp

from .stress import principal_difference_sq


def cos_sqrt(x):
    """``cos(sqrt(x))`` for ``x >= 0``, smooth at 0 (Taylor branch below x = 1e-2, double-where)."""
    small = x < 1e-2  # x >= 0 by construction; tiny negative round-off also takes the series
    xs = jnp.where(small, x, 0.0)
    series = 1.0 - xs / 2.0 * (1.0 - xs / 12.0 * (1.0 - xs / 30.0 * (1.0 - xs / 56.0 * (1.0 - xs / 90.0))))
    xl = jnp.where(small, 1.0, x)
    return jnp.where(small, series, jnp.cos(jnp.sqrt(xl)))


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
    from .stress import principal_difference

    return principal_difference(sxx, syy, sxy) / f_sigma
