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


def neighbour_start(x, pairs, F1, trusted):
    """Starts ``x`` for the untrusted disks from their trusted partners' forces.

    ``x_i[k] = x_j[l] F1_j / F1_i`` for each shared contact ``(i, k, j, l)`` (either way
    round) of an untrusted disk ``i`` whose partner ``j`` is trusted (both ``fn`` and ``ft``;
    ``x`` is in each disk's fringe units ``F1``); every other slot keeps ``x``.

    Args:
      x: (N, 2K) per-disk parameters ``[fn / F1, ft / F1]``.
      pairs: (Q, 4) int, each shared contact once
        (:func:`~photojax.inverse.newton3.pair_contacts`).
      F1: (N,) fringe force of each disk (N).
      trusted: (N,) bool, the disks whose fit is a measurement.

    Returns:
      ``(x_start, seeded)``: (N, 2K) float array and (N,) bool, the untrusted disks with at
      least one slot taken from a trusted partner.
    """
    x = np.array(x, float)
    n, K = x.shape[0], x.shape[1] // 2
    trusted, F1 = np.asarray(trusted, bool), np.asarray(F1, float)
    pairs = np.asarray(pairs, np.int64).reshape(-1, 4)
    # both directions: (untrusted disk, its slot, trusted partner, the partner's slot)
    sides = np.concatenate([pairs, pairs[:, [2, 3, 0, 1]]])
    i, k, j, l = sides[~trusted[sides[:, 0]] & trusted[sides[:, 2]]].T
    scale = F1[j] / F1[i]
    out = x.copy()
    out[i, k] = x[j, l] * scale
    out[i, K + k] = x[j, K + l] * scale
    seeded = np.zeros(n, bool)
    seeded[i] = True
    return out, seeded
