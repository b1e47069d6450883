"""Synthetic photoelastic photographs of simulated states."""
from __future__ import annotations

import numpy as np

from photojax.jamming.state import JammingState
from photojax.scene import Disks, Forces

__all__ = ["render_state"]


def render_state(state: JammingState, *, radius_px: float = 30.0, fringes: float = 3.0, quantile: float = 0.99,
                 optics=None, margin_px: int = 4, supersample: int = 1, diameter_m: float = 0.008,
                 render: bool = True, **render_kw) -> dict:
    """Render a simulated state as a photoelastic (dark-field) image with :func:`photojax.forward.render`.

    Scales: ``px_per_unit = 2 radius_px / (2 mean radius)`` so the mean disk radius is
    ``radius_px``; one length unit (the mean diameter) is ``diameter_m`` metres (the paper's
    disks are 0.74-0.86 cm), giving ``m_per_px``. Forces are scaled so that the ``quantile``
    of the per-disk load (half the sum of its contact forces, a diametral-load equivalent)
    puts ``fringes`` fringes at the disk centre (Brazilian disk, ``8F/(pi D) = fringes f_sigma``),
    i.e. a few fringes in the most loaded disks as in the paper's images.

    Returns a dict: ``image`` (H, W) (or None with ``render=False``), ``disks`` (px), ``contacts``,
    ``forces`` (N), ``optics``, ``px_per_unit``, ``newton_per_unit`` (N per simulation force
    unit), ``shape``, ``offset_px`` (image position of the box origin).
    """
    from photojax.forward.render import render as _render  # (photojax.forward.render the module is shadowed by the function)
    from photojax.scene import Optics
    from photojax.forward.stress import fringe_force

    R = np.asarray(state.radii, float)
    ppu = float(radius_px) / float(R.mean())
    m_per_px = diameter_m / ppu  # one unit = diameter_m
    opt = optics or Optics(m_per_px=m_per_px)
    if optics is not None and not np.isclose(optics.m_per_px, m_per_px):
        m_per_px = float(optics.m_per_px)
    centers = np.asarray(state.positions, float) * ppu + margin_px
    rpx = R * ppu
    H = int(np.ceil(state.box[1] * ppu)) + 2 * margin_px
    W = int(np.ceil(state.box[0] * ppu)) + 2 * margin_px
    f = np.asarray(state.forces.f, float)
    load = 0.5 * np.where(np.asarray(state.contacts.mask), f, 0.0).sum(1)
    ref = float(np.quantile(load, quantile)) if load.size else 0.0
    if ref > 0:
        target = fringes * fringe_force(float(np.quantile(rpx, 0.5)), opt.f_sigma, m_per_px)
        npu = target / ref
    else:
        npu = 1.0
    disks = Disks(centers, rpx)
    forces = Forces(f * npu, np.zeros_like(f))
    img = None
    if render:
        img = _render((H, W), disks, state.contacts, forces, opt, supersample=supersample, **render_kw)
    return {"image": img, "disks": disks, "contacts": state.contacts, "forces": forces, "optics": opt,
            "px_per_unit": ppu, "newton_per_unit": npu, "shape": (H, W), "offset_px": margin_px,
            "m_per_px": m_per_px}
