"""Disks of a frame seeded from the previous frame's: rim refinement of the known disks,
then a search for disks entering the view.

Between two frames of a series a disk moves much less than its radius, so the previous
frame's circles are good starts for the sub-pixel rim fit
(:func:`photojax.image.rim.refine_circles`, whose consensus capture converges from starts
~0.3 r off), and the Hough transform of the full detector
(:func:`photojax.image.disks.find_disks`) is not needed for them.

A refined disk is kept when its rim fit passes the full detector's acceptance (the fraction
of rays that find a rim, the rim's contrast against the image's contrast and 8 noise sigmas,
the radius within the size range: :class:`~photojax.image.settings.DetectSettings`), its
centre is in the image (at most half a radius outside, a disk cut by the border), it moved
at most ``max_shift`` radii from its start and its radius changed by at most 15 %; of two
kept disks that overlap (more than ``max_overlap`` of the smaller diameter) the better rim
fit stays. Disks that are not kept are dropped (left the view, or lost).

New disks (entering the view, or missed before) are looked for only where bright
foreground (above half-way between the background and foreground levels) is left uncovered
by the kept disks, the image border included. When no uncovered blob is as large as a
quarter of the smallest disk, there is nothing to look for and no Hough transform runs.
Otherwise the full detector's two searches run on what is left: its Hough transform on a
copy of the image with the kept disks painted over with the background level (so it finds
only the uncovered disks), the candidates refined on the image itself and accepted by the
same criteria, then its second pass (seeds at the distance-transform maxima of blobs still
uncovered); the kept disks win ties. The size classes are those of the previous disks: one
class, or two when the radii split at a gap into groups more than 20 % apart, each class
from 0.85 x its smallest to 1.15 x its largest radius.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

# the detector's own acceptance and second pass, so that seeded and full detection agree
from photojax.image.disks import (Acceptance, FoundDisks, centre_inside, check_centers, edge_codes, empty_disks,
                                  hough_candidates, resolve_overlaps, rim_quality, second_pass, sort_disks)
from photojax.image.pixels import image_levels, image_noise
from photojax.image.rim import refine_circles
from photojax.image.settings import DetectSettings

__all__ = ["seeded_disks", "size_classes"]

_MAX_RADIUS_CHANGE = 0.15


def _refine_previous(a, prev: pd.DataFrame, levels, noise, rb, acc: Acceptance, max_shift: float):
    """The previous disks refined on this image and those kept (a :class:`FoundDisks`, and their
    rows in ``prev``)."""
    x0, y0, r0 = (prev[c].to_numpy(float) for c in ("x", "y", "r"))
    fit = refine_circles(a, np.stack([x0, y0, r0], -1), levels=levels, radius_bounds=rb, noise=noise)
    good, score = rim_quality(fit, acc)
    good &= centre_inside(fit.x, fit.y, fit.r, a.shape)
    good &= np.hypot(fit.x - x0, fit.y - y0) <= max_shift * r0
    good &= np.abs(fit.r - r0) <= _MAX_RADIUS_CHANGE * r0
    idx = np.flatnonzero(good)
    det = FoundDisks(fit.x, fit.y, fit.r, score, fit.rms, fit.n_valid)
    return idx, det


def size_classes(r) -> list[tuple[float, float]]:
    """Radius ranges (px) of known disks: one class, or two split at the largest gap of the
    sorted radii when the groups' means differ by more than 20 %; each from 0.85 x its
    smallest to 1.15 x its largest radius."""
    r = np.sort(np.asarray(r, float))
    if len(r) > 1:
        k = int(np.argmax(np.diff(r))) + 1
        if r[k:].mean() > 1.2 * r[:k].mean():
            return [(0.85 * r[0], 1.15 * r[k - 1]), (0.85 * r[k], 1.15 * r[-1])]
    return [(0.85 * r[0], 1.15 * r[-1])]


def _cover(shape, det: FoundDisks, pad: float = 1.5) -> np.ndarray:
    """(H, W) uint8 mask of the disks ``det`` grown by ``pad`` px."""
    import cv2

    cover = np.zeros(shape, np.uint8)
    for xi, yi, ri in zip(det.x, det.y, det.r):
        cv2.circle(cover, (int(round(xi * 16)), int(round(yi * 16))), int(round((ri + pad) * 16)), 1, -1,
                   lineType=cv2.LINE_8, shift=4)
    return cover


def _uncovered(a, levels, cover, rmin: float) -> bool:
    """Whether bright foreground the kept disks leave uncovered holds a blob of at least a
    quarter of the smallest disk's area."""
    import cv2

    rest = ((a > 0.5 * (levels[0] + levels[1])) & (cover == 0)).astype(np.uint8)
    rest = cv2.morphologyEx(rest, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5)))
    n, _, stats, _ = cv2.connectedComponentsWithStats(rest, connectivity=8)
    return bool(n > 1 and stats[1:, cv2.CC_STAT_AREA].max() >= 0.25 * np.pi * rmin ** 2)


def _new_disks(a, kept: FoundDisks, levels, noise, ranges, acc: Acceptance, settings: DetectSettings) -> FoundDisks:
    """``kept`` and the disks found where it leaves bright foreground uncovered (the kept
    disks win ties: score + 1)."""
    rb = (min(lo for lo, _ in ranges), max(hi for _, hi in ranges))
    cover = _cover(a.shape, kept)
    if not _uncovered(a, levels, cover, rb[0]):
        return kept
    masked = np.where(cover > 0, np.float32(levels[0]), a)
    cand = hough_candidates(masked, ranges, settings, levels)
    if len(cand):
        cand = cand[cover[np.clip(np.round(cand[:, 1]).astype(int), 0, a.shape[0] - 1),
                          np.clip(np.round(cand[:, 0]).astype(int), 0, a.shape[1] - 1)] == 0]
    fit = refine_circles(a, cand, levels=levels, radius_bounds=rb, noise=noise)
    good, score = rim_quality(fit, acc)
    good &= centre_inside(fit.x, fit.y, fit.r, a.shape)
    new = FoundDisks(fit.x, fit.y, fit.r, score, fit.rms, fit.n_valid)
    both = FoundDisks(*(np.concatenate([v, w[good]]) for v, w in zip(kept._replace(score=kept.score + 1.0), new)))
    keep = resolve_overlaps(both.x, both.y, both.r, both.score, settings.max_overlap)
    both = FoundDisks(*(v[keep] for v in both))
    return second_pass(a, both, levels, noise, rb, acc, settings.max_overlap)


def seeded_disks(disk_image, previous: pd.DataFrame, settings: DetectSettings = DetectSettings(), *,
                 levels=None, bounds=None, max_shift: float = 0.5) -> pd.DataFrame:
    """Detect disks starting from the previous frame's (see the module docstring).

    Args:
      disk_image: (H, W) float, bright disks on a darker background.
      previous: DataFrame ``x, y, r`` (0-based px) of the previous frame's disks.
      settings: the rim acceptance (``min_valid_fraction``, ``min_contrast``),
        ``max_overlap`` and ``edge_tol`` (:class:`DetectSettings`); the Hough settings and
        ``radius_ranges`` are not read (the size range comes from ``previous``).
      levels: ``(background, foreground)`` of the image if already known.
      bounds: ``(xmin, ymin, xmax, ymax)`` for edge codes (default the image frame).
      max_shift: largest move of a disk from its previous centre, in radii.
    Returns:
      DataFrame ``x, y, r, edge, rim_rms, rim_rays, score, previous`` sorted by (y, x) as
      :func:`~photojax.image.disks.find_disks` sorts, index = id; ``previous`` is the row
      (position, 0-based) in ``previous`` a disk was refined from, -1 for a new disk.
    Raises:
      ValueError: a disk image that is not 2-D or is empty, a bad row in ``previous``
        (:func:`~photojax.image.disks.check_centers`), an empty ``previous``.
    """
    a = np.asarray(disk_image, np.float32)
    if a.ndim != 2 or a.size == 0:
        raise ValueError(f"disk image must be a non-empty 2-D array (one channel), got shape {a.shape}")
    prev = check_centers(previous, a.shape)
    if prev.empty:
        raise ValueError("previous holds no disks; detect the frame in full (find_disks) instead")
    if not max_shift > 0:
        raise ValueError(f"max_shift = {max_shift!r} must be > 0 (radii)")
    levels = image_levels(a) if levels is None else tuple(map(float, levels))
    noise = image_noise(a)
    s = settings
    ranges = size_classes(prev.r)
    rb = (min(lo for lo, _ in ranges), max(hi for _, hi in ranges))
    acc = Acceptance(s.min_valid_fraction, max(s.min_contrast, 8.0 * noise / max(levels[1] - levels[0], 1e-12)),
                  rb[0] * 0.85, rb[1] * 1.15)
    idx, det = _refine_previous(a, prev, levels, noise, rb, acc, max_shift)
    keep = idx[resolve_overlaps(det.x[idx], det.y[idx], det.r[idx], det.score[idx], s.max_overlap)]
    kept = FoundDisks(*(v[keep] for v in det))
    found = _new_disks(a, kept, levels, noise, ranges, acc, s)
    if len(found.x) == 0:
        return empty_disks().assign(previous=pd.Series(dtype=int))
    # the kept disks come out of the second pass unchanged: their rows by their exact centres
    origin = {(float(x), float(y)): int(k) for x, y, k in zip(kept.x, kept.y, keep)}
    H, W = a.shape
    b = bounds if bounds is not None else (0.0, 0.0, W - 1.0, H - 1.0)
    return sort_disks(pd.DataFrame({
        "x": found.x, "y": found.y, "r": found.r, "edge": edge_codes(found.x, found.y, found.r, b, s.edge_tol),
        "rim_rms": found.rms, "rim_rays": found.rays, "score": found.score,
        "previous": [origin.get((float(x), float(y)), -1) for x, y in zip(found.x, found.y)]}))
