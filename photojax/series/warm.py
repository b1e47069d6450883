"""Warm starts: a frame's force fit starts from the previous frame's forces.

In a slowly evolving series most disks keep their contacts from one frame to the next and
their forces change by a few per cent, so the previous answer is a better start than the
guess stage's search (:func:`photojax.inverse.fit_forces`, ``warm=``). :func:`warm_start`
carries the previous frame's forces over:

* disks are matched by position: current disk ``i`` and previous disk ``p`` match when each
  is the other's nearest centre (:class:`scipy.spatial.cKDTree`) and they lie within
  ``max_shift`` radii of each other; mutual nearest neighbours are one-to-one;
* a contact persists when the matched disk had a contact with the matched partner (a wall
  contact: with the same wall, the nearest quarter turn of the contact angle: 0 right,
  1 bottom, 2 left, 3 top); its start is the previous force, magnitude and direction
  relative to the contact normal (``f``, ``alpha``);
* a disk is warm when it matched a previous disk whose fit ``converged`` and every one of
  its current contacts persisted. New contacts, new disks and disks whose previous fit was
  not trusted are fitted cold.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pandas as pd

from photojax.scene import Contacts, Disks, Forces
from photojax.status import Status

__all__ = ["MAX_SHIFT", "WarmStart", "warm_start"]

#: largest centre displacement between frames for a disk match, in radii
MAX_SHIFT = 0.3


class WarmStart(NamedTuple):
    """What a frame's solve takes from the previous frame.

    Attributes:
      disks: DataFrame, one row per previous disk in id order: ``x, y, r`` (px) and
        optionally ``status`` (:class:`photojax.status.Status`; without it every fit counts
        as converged).
      contacts: DataFrame, one row per disk side of each previous contact: ``id1`` (the disk),
        ``id2`` (partner disk, -1 for a wall), ``beta`` (rad), ``f`` (N) and ``alpha`` (rad).
    """

    disks: pd.DataFrame
    contacts: pd.DataFrame

    @classmethod
    def from_frame(cls, result) -> "WarmStart":
        """The warm start of a :class:`photojax.pipeline.frame.FrameResult` (or a WarmStart)."""
        if isinstance(result, cls):
            return result
        return cls(result.disks, result.contacts)


def match_disks(prev_xy, prev_r, xy, r, max_shift: float = MAX_SHIFT):
    """Previous disk of each current disk (N,) int, -1 where none: mutual nearest centres
    within ``max_shift`` times the smaller radius."""
    from scipy.spatial import cKDTree

    xy, prev_xy = np.asarray(xy, float).reshape(-1, 2), np.asarray(prev_xy, float).reshape(-1, 2)
    out = np.full(len(xy), -1, np.int64)
    if not len(xy) or not len(prev_xy):
        return out
    d, p = cKDTree(prev_xy).query(xy)
    _, back = cKDTree(xy).query(prev_xy)
    ok = (back[p] == np.arange(len(xy))) & (d <= max_shift * np.minimum(np.asarray(r, float),
                                                                         np.asarray(prev_r, float)[p]))
    out[ok] = p[ok]
    return out


def _wall_side(beta):
    """The wall of a wall contact: the nearest quarter turn of its angle (0 right, 1 bottom,
    2 left, 3 top)."""
    return np.round(np.asarray(beta, float) / (np.pi / 2)).astype(np.int64) % 4


def warm_start(previous, disks_now: Disks, contacts_now: Contacts, *, max_shift: float = MAX_SHIFT):
    """The start of the current frame's fit from the previous frame's forces.

    Args:
      previous: a :class:`WarmStart` or the previous frame's
        :class:`~photojax.pipeline.frame.FrameResult`.
      disks_now: the current frame's disks (px).
      contacts_now: its contacts, padded to K (``partner``: disk index, ``WALL`` or ``NONE``).
      max_shift: largest centre displacement of a matched disk, in radii.

    Returns:
      ``(init, warm)``: :class:`~photojax.scene.Forces` (N, K), the previous force on each
      persisting contact (0 elsewhere), and the (N,) bool mask of the warm disks (module
      docstring); the arguments ``init=`` and ``warm=`` of
      :func:`photojax.inverse.fit_forces`.
    """
    prev = WarmStart.from_frame(previous)
    pd_, pc = prev.disks, prev.contacts
    xy, r = np.asarray(disks_now.centers, float), np.asarray(disks_now.radii, float)
    mask, partner = np.asarray(contacts_now.mask, bool), np.asarray(contacts_now.partner)
    n, K = mask.shape
    match = match_disks(pd_[["x", "y"]].to_numpy(float), pd_["r"].to_numpy(float), xy, r, max_shift)
    ii, kk = np.nonzero(mask)
    j = partner[ii, kk]
    wall = j < 0
    now = pd.DataFrame({"i": ii, "k": kk, "id1": match[ii], "id2": np.where(wall, -1, match[np.maximum(j, 0)]),
                        "side": np.where(wall, _wall_side(np.asarray(contacts_now.beta)[ii, kk]), -1)})
    # a partner disk that did not match cannot have persisted: no previous id is -2
    now.loc[~wall & (now.id2 < 0), "id2"] = -2
    old = pd.DataFrame({"id1": pc["id1"].to_numpy(np.int64), "id2": pc["id2"].to_numpy(np.int64),
                        "side": np.where(pc["id2"].to_numpy() < 0, _wall_side(pc["beta"].to_numpy(float)), -1),
                        "f": pc["f"].to_numpy(float), "alpha": pc["alpha"].to_numpy(float)})
    old = old[np.isfinite(old.f) & np.isfinite(old.alpha)].drop_duplicates(["id1", "id2", "side"], keep=False)
    hit = now[now.id1 >= 0].merge(old, on=["id1", "id2", "side"], how="inner")
    f, alpha, found = np.zeros((n, K)), np.zeros((n, K)), np.zeros((n, K), bool)
    f[hit.i, hit.k], alpha[hit.i, hit.k], found[hit.i, hit.k] = hit.f, hit.alpha, True
    trusted = np.ones(len(pd_), bool) if "status" not in pd_ else pd_["status"].to_numpy() == Status.CONVERGED
    # match -1 (no previous disk) reads the appended False
    warm = np.append(trusted, False)[match] & ~np.any(mask & ~found, 1)
    dt = np.asarray(contacts_now.beta).dtype
    return Forces(f.astype(dt), alpha.astype(dt)), warm
