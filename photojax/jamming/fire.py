"""The compiled jax-md kernels of a jamming system: energy, force and the FIRE minimiser.

The pair energy is ``jax_md.energy.soft_sphere_neighbor_list`` (the neighbour-list form of
``soft_sphere_pair``) on an OrderedSparse list, per-particle diameters passed as the dynamic
``sigma`` (pair value ``(d_i + d_j) / 2``); forces by autodiff. (A hand-written Dense force
kernel was measured 2-4x slower on a CPU.) Walls add :func:`wall_energy`.

FIRE (``jax_md.minimize.fire_descent``) runs inside one jitted ``lax.while_loop``
(neighbour-list updates inside the loop, overflow checked afterwards by the caller) on
``(FORCE_SCALE F, FORCE_SCALE m)``: identical dynamics, and jax-md's ``+1e-6`` regularisation
of ``|F|`` stays negligible at tiny forces. It stops when the largest net force on a disk is
below ``ftol`` or the energy per disk below ``e_floor`` (evaluated every 64 steps).
"""
from __future__ import annotations

import functools
import math
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from photojax.jamming.extra import require_jax_md

jax_md = require_jax_md()

__all__ = ["FORCE_SCALE", "Kernels", "kernels", "wall_energy"]

FORCE_SCALE = 1e8  #: FIRE runs on (c F, c m): same dynamics, keeps jax-md's |F| floor (1e-3) irrelevant
DT_START = 0.05  #: FIRE's initial time step


class Kernels(NamedTuple):
    """The compiled functions of one (N, potential, box type, cutoff, dtype) key.

    Attributes:
      neighbor_fn: jax-md neighbour-list function (``allocate``, ``update``).
      relax: jitted ``(R, nbrs, diam, max_steps, ftol, e_floor) -> (R, nbrs, steps, fmax, energy)``.
      energy: jitted ``(R, nbrs, diam) -> E``.
      box: box side ``L = sqrt(N)``.
      cutoff: neighbour cutoff.
      force: jitted ``(R, nbrs, diam) -> (N, 2)``.
      relax_batch: jitted, leading batch axis on R, nbrs, diam (+ active mask).
    """

    neighbor_fn: object
    relax: object
    energy: object
    box: float
    cutoff: float
    force: object
    relax_batch: object


class _Model(NamedTuple):
    """The pieces a FIRE loop is built from."""

    energy: Callable  #: (R, nbrs, diam) -> E
    force: Callable  #: (R, nbrs, diam) -> (N, 2)
    shift: Callable
    displacement: Callable
    n: int
    dt_max: float
    dr_threshold: float


def wall_energy(R, diam, L, alpha, epsilon=1.0):
    """External wall potential of a square box ``[0, L]^2``: ``U = eps / a sum (delta_w / d_i)^a``
    over each disk's overlaps ``delta_w`` with the four walls (the pair law with the disk
    diameter as the length scale). R: (N, 2); diam: (N,)."""
    r = diam[:, None] / 2
    d = jnp.concatenate([r - R, R + r - L], -1)  # overlaps with x=0, y=0, x=L, y=L
    d = jnp.maximum(d, 0.0) / diam[:, None]
    return epsilon / alpha * jnp.sum(d ** alpha)


def _fire(m: _Model):
    return jax_md.minimize.fire_descent(lambda R, neighbor, sigma: FORCE_SCALE * m.force(R, neighbor, sigma),
                                        m.shift, dt_start=DT_START, dt_max=m.dt_max)


def _relax_fn(m: _Model):
    """One sample: FIRE until ``max force <= ftol``, ``E <= e_floor N``, ``max_steps``, a
    non-finite force or a neighbour-list overflow."""

    def relax(R, nbrs, diam, max_steps, ftol, e_floor):
        init_fn, apply_fn = _fire(m)
        st = init_fn(R, mass=jnp.asarray(FORCE_SCALE, R.dtype), neighbor=nbrs, sigma=diam)

        def fmax_of(F):
            return jnp.sqrt(jnp.max(jnp.sum(F * F, -1))) / FORCE_SCALE

        def cond(c):
            st, nb, i, fm, e = c
            ok = jnp.isfinite(fm) & ~jnp.asarray(nb.did_buffer_overflow, bool)
            return ok & (i < max_steps) & (fm > ftol) & (e > e_floor * m.n)

        def body(c):
            st, nb, i, _, e = c
            st = apply_fn(st, neighbor=nb, sigma=diam)
            nb = nb.update(st.position)
            # every 64 steps evaluate the energy for the unjammed early exit
            e = jax.lax.cond(i % 64 == 63, lambda: m.energy(st.position, nb, diam), lambda: e)
            return st, nb, i + 1, fmax_of(st.force), e

        c = (st, nbrs, jnp.asarray(0), fmax_of(st.force), jnp.asarray(jnp.inf, R.dtype))
        st, nb, i, _, _ = jax.lax.while_loop(cond, body, c)
        F = m.force(st.position, nb, diam)
        return st.position, nb, i, jnp.sqrt(jnp.max(jnp.sum(F * F, -1))), m.energy(st.position, nb, diam)

    return relax


def _relax_batch_fn(m: _Model):
    """B samples at once (leading axis); per-sample convergence, frozen once done. The
    neighbour lists are rebuilt (all of them, inside one scalar ``cond``) only on the steps
    where some sample moved more than ``dr_threshold / 2``."""
    threshold_sq = (m.dr_threshold / 2.0) ** 2
    dmetric = jax.vmap(m.displacement)

    def fmax_b(F):
        return jnp.sqrt(jnp.max(jnp.sum(F * F, -1), -1)) / FORCE_SCALE

    def overflow_b(nb):
        return jnp.asarray(jax.vmap(lambda x: x.did_buffer_overflow)(nb), bool)

    def relax_batch(R, nbrs, diam, active, max_steps, ftol, e_floor):
        init_fn, apply_fn = _fire(m)
        st = jax.vmap(lambda r, nb, d: init_fn(r, mass=jnp.asarray(FORCE_SCALE, R.dtype), neighbor=nb, sigma=d))(
            R, nbrs, diam)

        def act_of(fm, e, nb, i):
            return active & jnp.isfinite(fm) & ~overflow_b(nb) & (fm > ftol) & (e > e_floor * m.n) & (i < max_steps)

        def cond(c):
            st, nb, i, fm, e, k = c
            return jnp.any(act_of(fm, e, nb, i))

        def body(c):
            st, nb, i, fm, e, k = c
            act = act_of(fm, e, nb, i)
            new = jax.vmap(lambda x, b, d: apply_fn(x, neighbor=b, sigma=d))(st, nb, diam)
            st = jax.tree_util.tree_map(
                lambda a, b: jnp.where(act.reshape(act.shape + (1,) * (a.ndim - 1)), a, b), new, st)
            moved = jax.vmap(lambda p, q: jnp.max(jnp.sum(dmetric(p, q) ** 2, -1)))(st.position, nb.reference_position)
            nb = jax.lax.cond(jnp.any(moved > threshold_sq),
                              lambda: jax.vmap(lambda p, b: b.update(p))(st.position, nb), lambda: nb)
            e = jax.lax.cond(i % 64 == 63, lambda: jax.vmap(m.energy)(st.position, nb, diam), lambda: e)
            return st, nb, i + 1, fmax_b(st.force), e, k + act.astype(k.dtype)

        B = R.shape[0]
        c = (st, nbrs, jnp.asarray(0), fmax_b(st.force), jnp.full((B,), jnp.inf, R.dtype), jnp.zeros((B,), jnp.int32))
        st, nb, i, _, _, k = jax.lax.while_loop(cond, body, c)
        F = jax.vmap(m.force)(st.position, nb, diam)
        return (st.position, nb, k, jnp.sqrt(jnp.max(jnp.sum(F * F, -1), -1)), jax.vmap(m.energy)(st.position, nb, diam))

    return relax_batch


@functools.lru_cache(maxsize=32)
def kernels(n: int, alpha: float, periodic: bool, cutoff: float, dr_threshold: float, dtype_name: str,
            dt_max: float) -> Kernels:
    """Build (once per shape/physics key) the jax-md space, neighbour list, energy and the
    jitted FIRE loops; seeds and phi steps of the same N share these compiled functions.

    Args:
      n: disks; alpha: potential exponent; periodic: periodic box (else walls);
      cutoff, dr_threshold: neighbour-list cutoff and skin (internal units, box side sqrt(n));
      dtype_name: ``"float32"`` or ``"float64"``; dt_max: largest FIRE time step.
    """
    space, energy, partition = jax_md.space, jax_md.energy, jax_md.partition
    dtype = jnp.dtype(dtype_name)
    L = float(math.sqrt(n))
    if periodic:
        displacement, shift = space.periodic(jnp.asarray(L, dtype))
    else:
        displacement, shift = space.free()
    neighbor_fn = partition.neighbor_list(displacement, jnp.asarray(L, dtype), cutoff, dr_threshold,
                                          capacity_multiplier=1.3, format=partition.OrderedSparse)
    _, nl_energy = energy.soft_sphere_neighbor_list(displacement, jnp.asarray(L, dtype), sigma=jnp.ones((n,), dtype),
                                                    alpha=jnp.asarray(alpha, dtype), dr_threshold=dr_threshold,
                                                    format=partition.OrderedSparse)

    def total_energy(R, neighbor, sigma):
        e = nl_energy(R, neighbor=neighbor, sigma=sigma)
        if not periodic:
            e = e + wall_energy(R, sigma, L, alpha)
        return e

    total_force = jax_md.quantity.force(total_energy)
    m = _Model(total_energy, total_force, shift, displacement, n, dt_max, dr_threshold)
    return Kernels(neighbor_fn, jax.jit(_relax_fn(m)), jax.jit(total_energy), L, cutoff, jax.jit(total_force),
                   jax.jit(_relax_batch_fn(m)))
