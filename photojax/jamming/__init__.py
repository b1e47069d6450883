"""Frictionless soft-disk jamming with jax-md: samples, protocols, observables, photographs.

Model (O'Hern et al. 2003 conventions, as in ``jax_md.energy.soft_sphere``)::

    U_ij = eps / a * (1 - r_ij / s_ij)^a   for r_ij < s_ij = (d_i + d_j) / 2

with ``a = 2`` (``"harmonic"``: linear force law) or ``a = 5/2`` (``"hertz"``). The normal
force is ``f = eps / s (delta / s)^(a - 1)``, ``delta = s - r`` the overlap. Walls
(``periodic=False``: a square box ``[0, L]^2``) are an external potential of the same form on
each disk, ``U = eps / a (delta_w / d_i)^a`` with ``delta_w`` the disk's overlap with the wall.

Units of every returned :class:`JammingState`: lengths in units of the distribution's mean
diameter (``mean(d) = 1``), energies in ``eps``, forces in ``eps / d``, pressure (trace of the
stress, compressive positive) in ``eps / d^2``.

Minimisation (:mod:`photojax.jamming.fire`): FIRE inside one jitted loop, stopped when the
largest net force on a disk is below ``ftol`` (absolute, ``eps / d``) or the energy per disk
below ``e_floor`` (an unjammed state). States that hit ``max_steps`` or diverge are returned
with ``converged = False`` and a :class:`RelaxStatus` code, never silently.

Modules: :mod:`~photojax.jamming.settings` (:class:`ProtocolSettings`, constants; no jax),
:mod:`~photojax.jamming.state` (:class:`JammingState`, :func:`make_state`, npz i/o; numpy),
:mod:`~photojax.jamming.fire` (compiled jax-md kernels), :mod:`~photojax.jamming.system`
(:class:`JammingSystem`), :mod:`~photojax.jamming.protocols` (:func:`sweep` ...),
:mod:`~photojax.jamming.observables`, :mod:`~photojax.jamming.photographs`.

jax-md is the optional ``jamming`` extra. The names below are loaded on first use, so the
settings, the states and their analysis work without it; the simulation names raise
:class:`photojax.jamming.extra.MissingExtraError` (an ``ImportError``) when it is missing.
"""
from __future__ import annotations

import importlib

_MODULES = {
    "settings": ("DISTRIBUTIONS", "PHI_CAP", "POTENTIALS", "PROTOCOLS", "ProtocolSettings"),
    "state": ("JammingState", "Relaxation", "RelaxStatus", "load_state", "make_state", "save_state"),
    "fire": ("FORCE_SCALE", "Kernels", "wall_energy"),
    "system": ("JammingSystem", "minimize_batch", "sample_diameters"),
    "protocols": ("Sweep", "default_offsets", "find_jamming", "run_ensemble", "sweep", "sweep_batch"),
    "observables": ("fit_summary", "observables", "observables_table"),
    "photographs": ("render_state",),
}
_WHERE = {name: mod for mod, names in _MODULES.items() for name in names}

__all__ = sorted(_WHERE)


def __getattr__(name):
    mod = _WHERE.get(name)
    if mod is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{mod}"), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
