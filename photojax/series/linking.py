"""Re-linking broken tracks from the motion of their neighbours (the tracker's second pass).

trackpy's pass (:func:`photojax.series.track.link_disks`) links a disk only within a search
range of half a radius, which is unambiguous but breaks the track of a disk that moves more,
as in a rearrangement, where neighbouring disks slide together by a radius or more. The
second pass joins the track ends of one frame to the track starts of the next:

1. each end's displacement is predicted from the disks already linked around it (within
   ``neighbourhood`` median radii): a weighted least-squares affine fit of their
   displacements, :math:`\\mathbf d(\\mathbf x) = \\mathbf u + G(\\mathbf x - \\mathbf x_e)`,
   weights :math:`w = \\exp(-|\\mathbf x - \\mathbf x_e|^2 / (2 (1.5 \\bar r)^2))`, the
   prediction :math:`\\mathbf x_e + \\mathbf u` (their weighted mean with fewer than 4
   neighbours, or when the fit's :math:`|\\mathbf u|` exceeds every neighbour's displacement;
   the median displacement of the frame's links without any);
2. the cost of joining end ``e`` to start ``s`` is :math:`|\\mathbf x_s - \\mathbf x_e - \\mathbf u| / r_e`
   for a start whose radius is within ``radius_tolerance`` of the end's (disks keep their
   size), and only below a gate; ends and starts are paired by the least total cost
   (:func:`scipy.optimize.linear_sum_assignment`);
3. a pair is kept only when it is unambiguous: no other detection of the next frame (of the
   end's size) is within ``margin`` radii of the chosen one's cost to the end, and no other
   end is within ``margin`` of the chosen cost to the start. An ambiguous end stays an end:
   a wrong link is worse than a broken track;
4. the kept links join the linked disks, which sharpens the predictions of the ends still
   open around them; steps 1 to 3 repeat until no link is added.

The gate is ``gate`` radii; when nothing links, it widens in three steps to ``max_gate``,
but for each end only to ``gate`` plus ``motion_factor`` times the RMS displacement of its
linked neighbours (weighted as the fit): where nothing moves, a detection a radius away is more
likely a missed disk next to a spurious detection than a disk that jumped alone. A kept
link brings the gate back to ``gate``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from photojax.settings import Settings, setting

__all__ = ["LinkSettings", "relink"]


@dataclass(frozen=True)
class LinkSettings(Settings):
    """How disks are linked into tracks (:func:`photojax.series.track.link_disks`).

    trackpy links each disk within ``search_range`` median radii; with ``relink`` a second
    pass joins the tracks that break where disks move farther (a rearrangement), from the
    motion of their linked neighbours (:mod:`photojax.series.linking`).
    """

    section = "tracking"
    search_range: float = setting(0.5, "trackpy's search range: largest displacement linked from positions "
                                  "alone (unambiguous below about one radius: neighbours are two radii apart)",
                                  units="median radii", lo=0.0, hi=2.0, open_lo=True)
    relink: bool = setting(True, "second pass: join track ends to track starts of the next frame from the "
                           "displacements of the linked neighbours (off: trackpy's links alone)")
    gate: float = setting(0.5, "second pass: largest distance between a disk and its predicted position "
                          "at first", units="radii", lo=0.0, hi=2.0, open_lo=True)
    max_gate: float = setting(1.25, "second pass: when no link is added within gate, the gate widens in three "
                              "steps up to this (kept links sharpen the predictions: back to gate)",
                              units="radii", lo=0.0, hi=2.0, open_lo=True)
    margin: float = setting(0.5, "second pass: a link is refused when another candidate's distance to the "
                            "prediction is within this of the chosen one's (ambiguous)",
                            units="radii", lo=0.0, hi=2.0)
    motion_factor: float = setting(2.0, "second pass: the gate widens beyond gate only where the linked "
                                   "neighbours move, by at most this times their RMS displacement",
                                   lo=0.0, hi=100.0)
    neighbourhood: float = setting(5.0, "second pass: linked disks within this distance predict a disk's "
                                   "displacement", units="median radii", lo=1.0, hi=50.0)
    radius_tolerance: float = setting(0.08, "second pass: largest relative change of the radius along a "
                                      "link (disks keep their size; bidisperse radii differ by ~15-40 %)",
                                      lo=0.0, hi=1.0)


def _predict(xe, xl, dl, scale: float, reach: float) -> tuple[np.ndarray, np.ndarray]:
    """Predicted displacements (n_e, 2) of the ends at ``xe`` from the linked disks at ``xl``
    with displacements ``dl`` (px): weighted affine fit within ``reach`` px (see the module
    docstring); ``scale`` the weights' length (px). Also the neighbours' weighted RMS
    displacement (n_e,) px, how much the neighbourhood moves."""
    from scipy.spatial import cKDTree

    glob = np.median(dl, 0) if len(dl) else np.zeros(2)
    out = np.tile(glob, (len(xe), 1))
    motion = np.full(len(xe), np.sqrt((dl ** 2).sum(1).mean()) if len(dl) else 0.0)
    if not len(dl):
        return out, motion
    tree = cKDTree(xl)
    for n, (p, nb) in enumerate(zip(xe, tree.query_ball_point(xe, reach))):
        if not nb:
            continue
        X, D = xl[nb] - p, dl[nb]
        w = np.exp(-0.5 * (np.hypot(X[:, 0], X[:, 1]) / scale) ** 2)
        out[n] = (w[:, None] * D).sum(0) / w.sum()
        motion[n] = np.sqrt((w * (D ** 2).sum(1)).sum() / w.sum())
        if len(nb) >= 4:
            sw = np.sqrt(w)[:, None]
            A = np.c_[np.ones(len(nb)), X] * sw
            if np.linalg.matrix_rank(A) == 3:
                u = np.linalg.lstsq(A, D * sw, rcond=None)[0][0]
                if np.hypot(*u) <= np.hypot(D[:, 0], D[:, 1]).max():  # an extrapolation beyond the data: not trusted
                    out[n] = u
    return out, motion


def _costs(xe, re, xs, rs, pred, s: LinkSettings) -> np.ndarray:
    """Cost (n_e, n_s): distance of each start to each end's prediction over the end's
    radius; ``inf`` where the radii differ by more than the tolerance."""
    target = xe + pred
    c = np.hypot(target[:, None, 0] - xs[None, :, 0], target[:, None, 1] - xs[None, :, 1]) / re[:, None]
    ok = np.abs(rs[None, :] - re[:, None]) <= s.radius_tolerance * np.minimum(rs[None, :], re[:, None])
    return np.where(ok, c, np.inf)


def _unambiguous(c_open, c_all_b, s: LinkSettings, gate: np.ndarray) -> list[tuple[int, int]]:
    """Pairs (end, start) of the gated least-cost assignment that pass the ambiguity test.

    ``c_open``: costs ends x open starts; ``c_all_b``: costs ends x every detection of the
    next frame (the open starts first, in the same order)."""
    from scipy.optimize import linear_sum_assignment

    gated = np.where(c_open < gate[:, None], c_open, np.inf)
    rows = np.flatnonzero(np.isfinite(gated).any(1))
    cols = np.flatnonzero(np.isfinite(gated).any(0))
    if not len(rows):
        return []
    sub = gated[np.ix_(rows, cols)]
    i, j = linear_sum_assignment(np.where(np.isfinite(sub), sub, 1e6))
    pairs = []
    for e, t in zip(rows[i], cols[j]):
        c = c_open[e, t]
        if not c < gate[e]:
            continue
        rivals_b = np.sum(c_all_b[e] < c + s.margin) - 1  # other detections of the next frame
        rivals_e = np.sum(c_open[:, t] < c + s.margin) - 1  # other ends
        if rivals_b == 0 and rivals_e == 0:
            pairs.append((int(e), int(t)))
    return pairs


def _relink_step(xa, ra, la, xb, rb, lb, open_ab, s: LinkSettings, r_med: float) -> dict:
    """Joins for one transition: ``{end label: start label}``; ``open_ab``: which of frame a's
    detections end their track there, which of b's start theirs (see the module docstring)."""
    common = np.intersect1d(la, lb)
    ia = {v: k for k, v in enumerate(la)}
    ib = {v: k for k, v in enumerate(lb)}
    link_a = [ia[v] for v in common]
    link_b = [ib[v] for v in common]
    ends, starts = np.flatnonzero(open_ab[0]), np.flatnonzero(open_ab[1])
    joins = {}
    gates = np.linspace(s.gate, max(s.gate, s.max_gate), 3)
    while len(ends) and len(starts):
        pred, motion = _predict(xa[ends], xa[link_a], xb[link_b] - xa[link_a], 1.5 * r_med, s.neighbourhood * r_med)
        widest = np.minimum(s.gate + s.motion_factor * motion / ra[ends], s.max_gate)  # wide only where things move
        others = np.setdiff1d(np.arange(len(lb)), starts)
        order = np.r_[starts, others]
        c_all = _costs(xa[ends], ra[ends], xb[order], rb[order], pred, s)
        pairs = []
        for gate in gates:  # the narrowest gate that links anything
            pairs = _unambiguous(c_all[:, :len(starts)], c_all, s, np.minimum(gate, widest))
            if pairs:
                break
        if not pairs:
            break
        for e, t in pairs:
            joins[la[ends[e]]] = lb[starts[t]]
            link_a.append(ends[e])
            link_b.append(starts[t])
        done_e, done_s = [e for e, _ in pairs], [t for _, t in pairs]
        ends, starts = np.delete(ends, done_e), np.delete(starts, done_s)
    return joins


def relink(frame, xy, r, label, settings: LinkSettings = LinkSettings()) -> np.ndarray:
    """Join broken tracks between successive frames (the second pass, module docstring).

    Args:
      frame: (n,) int frame of each detection (successive frames: successive distinct values).
      xy: (n, 2) centres (px).
      r: (n,) radii (px).
      label: (n,) int track label of each detection from the first pass (one detection per
        label and frame).
      settings: :class:`LinkSettings`.
    Returns:
      (n,) int labels, tracks joined (a joined track keeps the earlier track's label).
    """
    import pandas as pd

    frame, label = np.asarray(frame, int), np.asarray(label, int)
    xy, r = np.asarray(xy, float), np.asarray(r, float)
    r_med = float(np.median(r)) if len(r) else 1.0
    span = pd.DataFrame({"label": label, "frame": frame}).groupby("label").frame.agg(["min", "max"])
    first, last = span["min"], span["max"]
    order = np.argsort(frame, kind="stable")
    frames, cut = np.unique(frame[order], return_index=True)
    rows = np.split(order, cut[1:])
    root = {}  # a joined start's label -> the label of the track it continues
    for fa, fb, a, b in zip(frames, frames[1:], rows, rows[1:]):
        # the first pass's labels: a track ends in fa when it has no later detection (memory may
        # bridge a gap), starts in fb when it has no earlier one
        ends = last.loc[label[a]].to_numpy() == fa
        starts = first.loc[label[b]].to_numpy() == fb
        joins = _relink_step(xy[a], r[a], label[a], xy[b], r[b], label[b], (ends, starts), settings, r_med)
        for end, start in joins.items():
            root[start] = root.get(end, end)
    return np.array([root.get(v, v) for v in label.tolist()], int)
