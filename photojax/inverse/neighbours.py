"""Starting a failed disk's fit from its neighbours' fits (Newton's third law).

A disk whose fit from the automatic guess lands in a wrong minimum usually shares most of
its contacts with disks whose fits converged, and each of those fits measured the shared
force too: by the sign conventions of :mod:`photojax.scene`, equal and opposite forces have the
same ``(fn, ft)`` on both sides. Started from its neighbours' values on the shared contacts
(its own elsewhere), Levenberg-Marquardt is near the right basin from the first step; the
chunk scheduler keeps the lower cost of the two fits, so the rescue can only improve a disk.
"""
from __future__ import annotations

import numpy as np

__all__ = ["neighbour_start"]


def neighbour_start(x, partner, kmask, F1, trusted):
    """Starts ``x`` for the untrusted disks from their trusted partners' forces.

    ``x_i[k] = x_j[l] F1_j / F1_i`` for slot ``k`` of an untrusted disk ``i`` whose partner
    ``j`` is trusted and holds the contact in slot ``l`` (both ``fn`` and ``ft``; ``x`` is in
    each disk's fringe units ``F1``); every other slot keeps ``x``.

    Args:
      x: (N, 2K) per-disk parameters ``[fn / F1, ft / F1]``.
      partner: (N, K) int partner disk (``< 0``: wall or padding).
      kmask: (N, K) bool active slots.
      F1: (N,) fringe force of each disk (N).
      trusted: (N,) bool, the disks whose fit is a measurement.

    Returns:
      ``(x_start, seeded)``: (N, 2K) float array and (N,) bool, the untrusted disks with at
      least one slot taken from a trusted partner.
    """
    x = np.array(x, float)
    partner, kmask = np.asarray(partner), np.asarray(kmask, bool)
    trusted = np.asarray(trusted, bool)
    n, K = kmask.shape
    i, k = np.nonzero(kmask & (partner >= 0))
    j = partner[i, k]
    use = ~trusted[i] & trusted[j]
    i, k, j = i[use], k[use], j[use]
    back = (partner[j] == i[:, None]) & kmask[j]  # (M, K): the partner's slot of the contact
    has = back.any(1)
    i, k, j, l = i[has], k[has], j[has], np.argmax(back[has], 1)
    scale = np.asarray(F1, float)[j] / np.asarray(F1, float)[i]
    out = x.copy()
    out[i, k] = x[j, l] * scale
    out[i, K + k] = x[j, K + l] * scale
    seeded = np.zeros(n, bool)
    seeded[i] = True
    return out, seeded
