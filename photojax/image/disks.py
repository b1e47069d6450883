"""Disks in a disk image: Hough candidates per size class refined on the rim, duplicates
resolved, size classes estimated, user centres, walls and PeGS edge codes.

OpenCV Hough circles (one pass per size class, on a downscaled copy) are refined to
sub-pixel precision by fitting a circle to the rim (:func:`photojax.image.rim.refine_circles`).
Duplicates / overlapping detections are resolved by the rim-fit score; foreground the
detections leave uncovered seeds a second pass; disks cut by the image border are kept and
get PeGS edge codes (-1/+1 left/right, -2/+2 top/bottom).
"""
from __future__ import annotations

import math
from typing import NamedTuple, Sequence

import numpy as np
import pandas as pd

from photojax.image.pixels import image_levels, image_noise, to_uint8
from photojax.image.rim import RimSpec, refine_circles
from photojax.image.settings import DetectSettings

__all__ = ["EDGE_BOTTOM", "EDGE_LEFT", "EDGE_RIGHT", "EDGE_TOP", "Acceptance", "FoundDisks", "centre_inside",
           "edge_codes", "empty_disks", "estimate_radius_ranges", "hough_candidates", "rim_quality", "second_pass",
           "check_centers", "check_radius_ranges", "class_radii", "find_disks", "hough_circles", "image_levels", "radius_classes",
           "radius_survey", "resolve_overlaps", "rim_inside", "sort_disks", "user_disks", "wall_sides", "walls_from_disks"]

EDGE_LEFT, EDGE_RIGHT, EDGE_TOP, EDGE_BOTTOM = -1, 1, -2, 2


def hough_circles(image, radius_range: tuple[float, float], *, scale: float | None = None, sensitivity: float = 10.0,
                  min_dist: float | None = None, method: str = "std", levels=None) -> np.ndarray:
    """Hough circle candidates ``(M, 3)`` = ``x, y, r`` (px, full resolution) for radii in
    ``radius_range``. The image is padded (so disks cut by the border can be found) and
    downscaled so that the smallest radius is ~16 px (speed)."""
    import cv2

    rmin, rmax = float(radius_range[0]), float(radius_range[1])
    if not (0 < rmin <= rmax):
        raise ValueError(f"radius range must satisfy 0 < rmin <= rmax, got {radius_range}")
    s = scale if scale is not None else min(1.0, 16.0 / rmin)
    bg, fg = levels if levels is not None else image_levels(image)
    u8 = to_uint8(image, bg - 0.1 * (fg - bg), fg + 0.3 * (fg - bg))
    pad = int(math.ceil(rmax * 0.6)) + 2
    u8 = cv2.copyMakeBorder(u8, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=int(to_uint8(
        np.array([bg]), bg - 0.1 * (fg - bg), fg + 0.3 * (fg - bg))[0]))
    if s != 1.0:
        u8 = cv2.resize(u8, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
    md = (min_dist if min_dist is not None else 1.4 * rmin) * s
    lo_r = max(int(math.floor(rmin * s * 0.93)), 3)
    hi_r = int(math.ceil(rmax * s * 1.07)) + 1
    if method == "alt":
        c = cv2.HoughCircles(cv2.GaussianBlur(u8, (0, 0), 1.0), cv2.HOUGH_GRADIENT_ALT, dp=1.5, minDist=md,
                             param1=120, param2=sensitivity, minRadius=lo_r, maxRadius=hi_r)
    else:
        c = cv2.HoughCircles(cv2.GaussianBlur(u8, (0, 0), 1.5), cv2.HOUGH_GRADIENT, dp=1.0, minDist=md,
                             param1=100, param2=max(10.0, sensitivity), minRadius=lo_r, maxRadius=hi_r)
    if c is None:
        return np.zeros((0, 3))
    c = np.asarray(c, float).reshape(-1, 3) / s
    c[:, :2] -= pad
    return c


def edge_codes(x, y, r, bounds, tol: float = 1.0) -> np.ndarray:
    """PeGS edge codes: -1/+1 left/right, -2/+2 top/bottom for disks within ``tol`` px of
    (or cut by) the bounds ``(xmin, ymin, xmax, ymax)``; the largest penetration wins."""
    x, y, r = (np.asarray(v, float) for v in (x, y, r))
    xmin, ymin, xmax, ymax = bounds
    pen = np.stack([xmin - (x - r), (x + r) - xmax, ymin - (y - r), (y + r) - ymax], -1)
    codes = np.array([EDGE_LEFT, EDGE_RIGHT, EDGE_TOP, EDGE_BOTTOM])
    if pen.size == 0:
        return np.zeros(0, int)
    k = np.argmax(pen, 1)
    return np.where(pen.max(1) > -tol, codes[k], 0).astype(int)


def resolve_overlaps(x, y, r, score, max_overlap: float = 0.15) -> np.ndarray:
    """Indices kept after removing duplicates: of two circles overlapping by more than
    ``max_overlap`` of the smaller diameter, the one with the lower score goes."""
    from scipy.spatial import cKDTree

    n = len(x)
    if n == 0:
        return np.zeros(0, int)
    c = np.stack([x, y], -1)
    order = np.argsort(-np.asarray(score), kind="stable")
    tree = cKDTree(c)
    keep = np.ones(n, bool)
    rmax = float(np.max(r))
    for i in order:
        if not keep[i]:
            continue
        for j in tree.query_ball_point(c[i], r[i] + rmax):
            if j == i or not keep[j]:
                continue
            d = np.hypot(*(c[i] - c[j]))
            ov = r[i] + r[j] - d
            if ov > max_overlap * 2 * min(r[i], r[j]):
                keep[j] = False
    return np.flatnonzero(keep)


class FoundDisks(NamedTuple):
    """Detections: centre, radius (px), rim-fit score, rim rms (px) and rim rays, (M,) each."""

    x: np.ndarray
    y: np.ndarray
    r: np.ndarray
    score: np.ndarray
    rms: np.ndarray
    rays: np.ndarray


class Acceptance(NamedTuple):
    """What a rim fit must meet to be a disk."""

    min_fraction: float  #: rays with a rim / rays inside the image
    min_contrast: float  #: rim-to-outside contrast / image contrast
    lo: float  #: smallest radius, px
    hi: float  #: largest radius, px


def find_disks(disk_image, radius_ranges: Sequence[Sequence[float]], settings: DetectSettings = DetectSettings(),
               *, levels=None, bounds=None) -> pd.DataFrame:
    """Detect disks: Hough per size class, sub-pixel rim fit, duplicates resolved.

    Args:
      disk_image: (H, W) float, bright disks on a darker background.
      radius_ranges: list of ``(rmin, rmax)`` px, one per size class (bidisperse: two);
        ``settings.radius_ranges`` is not read (``"auto"``: :func:`estimate_radius_ranges`).
      settings: Hough sensitivity and method, ``hough_px`` (the Hough transform runs on a
        copy downscaled so that the smallest radius is about this many pixels), the rim
        acceptance (``min_valid_fraction``, ``min_contrast``: a disk's rim-outside level
        difference must exceed this fraction of the image's contrast and 8 noise sigmas;
        where one channel carries the disks and the fringes the bright fringes set the
        image's contrast and the rim of a dark, unloaded disk is ~0.25 of it, the PeGS
        hopper image), ``max_overlap``, ``edge_tol`` (:class:`DetectSettings`).
      levels: ``(background, foreground)`` of the image if already known
        (:func:`image_levels`).
      bounds: ``(xmin, ymin, xmax, ymax)`` for edge codes (default the image frame).
    Returns:
      DataFrame ``x, y, r, edge, rim_rms, rim_rays, score`` sorted by (y, x), index = id.
    """
    a = np.asarray(disk_image, np.float32)
    if a.ndim != 2:
        raise ValueError(f"disk image must be 2-D (one channel), got shape {a.shape}")
    if a.size == 0:
        raise ValueError("disk image is empty")
    ranges = check_radius_ranges(radius_ranges, a.shape)
    levels = image_levels(a) if levels is None else tuple(map(float, levels))
    noise = image_noise(a)
    s = settings
    cand = hough_candidates(a, ranges, s, levels)
    if len(cand) == 0:
        return empty_disks()
    rb = (min(rr[0] for rr in ranges), max(rr[1] for rr in ranges))
    acc = Acceptance(s.min_valid_fraction, max(s.min_contrast, 8.0 * noise / max(levels[1] - levels[0], 1e-12)),
                  rb[0] * 0.85, rb[1] * 1.15)
    if s.refine_rims:
        fit = refine_circles(a, cand, levels=levels, radius_bounds=rb, noise=noise)
        good, score = rim_quality(fit, acc)
        det = FoundDisks(fit.x, fit.y, fit.r, score, fit.rms, fit.n_valid)
    else:
        x, y, r = cand.T
        good = np.ones(len(x), bool)
        det = FoundDisks(x, y, r, np.ones(len(x)), np.zeros(len(x)), np.zeros(len(x), int))
    # centre inside the image (disks may be cut by the border)
    good &= centre_inside(det.x, det.y, det.r, a.shape)
    idx = np.flatnonzero(good)
    keep = idx[resolve_overlaps(det.x[idx], det.y[idx], det.r[idx], det.score[idx], s.max_overlap)]
    det = FoundDisks(*(v[keep] for v in det))
    if s.refine_rims and s.second_pass:
        det = second_pass(a, det, levels, noise, rb, acc, s.max_overlap)
    if s.refine_rims:
        det = _class_radius_for_cut(a, det, ranges, levels, noise)
    H, W = a.shape
    b = bounds if bounds is not None else (0.0, 0.0, W - 1.0, H - 1.0)
    df = pd.DataFrame({"x": det.x, "y": det.y, "r": det.r})
    df["edge"] = edge_codes(df.x, df.y, df.r, b, s.edge_tol)
    df["rim_rms"] = det.rms
    df["rim_rays"] = det.rays
    df["score"] = det.score
    return sort_disks(df)


def check_radius_ranges(radius_ranges, shape) -> list[tuple[float, float]]:
    """``[(rmin, rmax), ...]`` checked against an image of ``shape`` (H, W): finite,
    ``0 < rmin <= rmax <= max(H, W)`` (``ValueError`` naming ``detect.radius_ranges``)."""
    side = max(int(shape[0]), int(shape[1]))
    try:
        ranges = [(float(a), float(b)) for a, b in radius_ranges]
    except (TypeError, ValueError):
        raise ValueError(f"detect.radius_ranges must be a list of [rmin, rmax] pairs, got {radius_ranges!r}") from None
    if not ranges:
        raise ValueError("detect.radius_ranges must hold at least one [rmin, rmax] pair")
    for a, b in ranges:
        if not (math.isfinite(a) and math.isfinite(b) and 0 < a <= b):
            raise ValueError(f"detect.radius_ranges: [{a:g}, {b:g}] must satisfy 0 < rmin <= rmax (finite, px)")
        if b > side:
            raise ValueError(f"detect.radius_ranges: rmax = {b:g} px exceeds the image's larger side ({side} px); "
                             f"set radius ranges of the disks in this image")
    return ranges


def check_centers(centers: pd.DataFrame, shape) -> pd.DataFrame:
    """User centres ``x, y, r`` (0-based px) checked against an image of ``shape`` (H, W):
    finite, ``0 < r <= max(H, W)`` and each disk at least partly inside the image
    (``ValueError`` naming the row); returns the float table ``x, y, r``."""
    if not isinstance(centers, pd.DataFrame):
        raise ValueError(f"centres must be a DataFrame with columns x, y, r (px), got {type(centers).__name__}")
    missing = [c for c in ("x", "y", "r") if c not in centers]
    if missing:
        raise ValueError(f"centres table lacks the column(s) {', '.join(missing)} (needs x, y, r in px)")
    try:
        df = centers[["x", "y", "r"]].astype(float).reset_index(drop=True)
    except (TypeError, ValueError) as e:
        raise ValueError(f"centres x, y, r must be numbers: {e}") from None
    H, W = int(shape[0]), int(shape[1])
    x, y, r = (df[c].to_numpy() for c in ("x", "y", "r"))
    checks = ((~(np.isfinite(x) & np.isfinite(y) & np.isfinite(r)), "is not finite (NaN or inf)"),
              (~(r > 0), "has a radius <= 0 px"),
              (~(r <= max(H, W)), f"has a radius above the image's larger side ({max(H, W)} px)"),
              (~((x + r >= 0) & (x - r <= W - 1) & (y + r >= 0) & (y - r <= H - 1)),
               f"lies outside the {W} x {H} px image"))
    for bad, what in checks:
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ValueError(f"centres row {i} (x = {x[i]:g}, y = {y[i]:g}, r = {r[i]:g}) {what}; "
                             f"fix or remove that row of the centres ({int(bad.sum())} such row(s))")
    return df


def hough_candidates(a, ranges, settings: DetectSettings, levels) -> np.ndarray:
    """Hough circles ``(M, 3)`` of every size class, radii clipped to the class's range."""
    cand = []
    for rr in ranges:
        c = hough_circles(a, rr, sensitivity=settings.sensitivity, method=settings.hough_method,
                          scale=min(1.0, settings.hough_px / rr[0]), levels=levels)
        c[:, 2] = np.clip(c[:, 2], rr[0], rr[1])  # a radius at the Hough's search bound is no estimate
        cand.append(c)
    return np.concatenate(cand) if cand else np.zeros((0, 3))


def rim_quality(fit, acc: Acceptance):
    """``(good, score)`` of rim fits: enough rays, contrast and a radius in range; score
    ``rays fraction * contrast / (1 + rms)``."""
    frac = fit.n_valid / np.maximum(fit.n_inside, 1)
    good = (frac >= acc.min_fraction) & (fit.contrast > acc.min_contrast) & (fit.r >= acc.lo) & (fit.r <= acc.hi)
    return good, frac * fit.contrast / (1.0 + fit.rms)


def class_radii(r, inside, ranges) -> np.ndarray:
    """The typical radius of each size class ``ranges`` (K,): the median radius of the
    disks ``r`` whose rim is whole (``inside`` >= 0.95, :func:`rim_inside`) in its range,
    NaN for a class without one."""
    r, inside = np.asarray(r, float), np.asarray(inside, float)
    out = []
    for lo, hi in ranges:
        m = (r >= lo) & (r <= hi) & (inside >= 0.95)
        out.append(float(np.median(r[m])) if m.any() else math.nan)
    return np.asarray(out)


def _class_radius_for_cut(a, det: FoundDisks, ranges, levels, noise) -> FoundDisks:
    """Disks cut by the image border keep the radius of their class: a short rim arc (or a
    rim partly lost in the dark) fixes a centre better than a radius. A disk with under 3/4
    of its rim inside the image, or cut and with a radius outside every class, gets the
    nearest class's typical radius (:func:`class_radii`; a class without a whole disk: its
    range's bound nearest the fit, and a disk in range keeps its fitted radius); its centre
    moves by the radius change towards the image (the rim it was fitted to stays), then a
    centre-only rim fit (:class:`~photojax.image.rim.RimSpec` ``fix_radius``)."""
    if len(det.x) == 0:
        return det
    ins = rim_inside(det.x, det.y, det.r, a.shape)
    in_class = np.zeros(len(det.r), bool)
    for lo, hi in ranges:
        in_class |= (det.r >= lo) & (det.r <= hi)
    snap = (ins < 0.75) | ((ins < 1.0) & ~in_class)
    if not snap.any():
        return det
    typ = class_radii(det.r, ins, ranges)
    lo, hi = np.asarray(ranges, float).T
    ref = np.where(np.isfinite(typ)[None], typ[None], np.clip(det.r[:, None], lo[None], hi[None]))  # (M, K)
    best = np.argmin(np.abs(np.log(det.r[:, None] / ref)), 1)
    rc_all = ref[np.arange(len(det.r)), best]
    snap &= np.abs(rc_all - det.r) > 1e-9  # a radius in a class without a whole disk stays
    if not snap.any():
        return det
    i = np.flatnonzero(snap)
    rc = rc_all[i]
    t = np.linspace(0, 2 * np.pi, 90, endpoint=False)
    x, y, r = det.x[i, None], det.y[i, None], det.r[i, None]
    px, py = x + r * np.cos(t), y + r * np.sin(t)
    H, W = a.shape
    w = ((px >= 0) & (px <= W - 1) & (py >= 0) & (py <= H - 1)).astype(float)
    ux, uy = (w * np.cos(t)).sum(1), (w * np.sin(t)).sum(1)
    n = np.maximum(np.hypot(ux, uy), 1e-12)
    x0, y0 = det.x[i] + (det.r[i] - rc) * ux / n, det.y[i] + (det.r[i] - rc) * uy / n
    fit = refine_circles(a, np.stack([x0, y0, rc], -1), levels=levels, noise=noise,
                         spec=RimSpec(capture=False, fix_radius=True))
    ok = fit.n_valid >= 6
    out = [v.astype(float).copy() for v in det]
    out[0][i], out[1][i], out[2][i] = np.where(ok, fit.x, x0), np.where(ok, fit.y, y0), rc
    out[4][i] = np.where(ok, fit.rms, det.rms[i])
    return FoundDisks(*out[:5], det.rays)


def centre_inside(x, y, r, shape):
    """Centres inside the image, or at most half a radius outside (disks cut by the border)."""
    H, W = shape
    return (x >= -0.5 * r) & (x <= W - 1 + 0.5 * r) & (y >= -0.5 * r) & (y <= H - 1 + 0.5 * r)


def second_pass(a, det: FoundDisks, levels, noise, rb, acc: Acceptance, max_overlap: float) -> FoundDisks:
    """Disks Hough missed: uncovered foreground blobs, seeded at their distance-transform
    maxima, refined and merged with ``det`` (the first pass's disks win ties: score + 1)."""
    seeds = _uncovered_seeds(a, levels, det.x, det.y, det.r, acc.lo, acc.hi)
    if not len(seeds):
        return det
    f2 = refine_circles(a, seeds, levels=levels, radius_bounds=rb, noise=noise)
    good2, score2 = rim_quality(f2, acc)
    good2 &= centre_inside(f2.x, f2.y, f2.r, a.shape)
    new = FoundDisks(f2.x, f2.y, f2.r, score2, f2.rms, f2.n_valid)
    det = FoundDisks(*(np.concatenate([v, w[good2]]) for v, w in zip(det._replace(score=det.score + 1.0), new)))
    keep = resolve_overlaps(det.x, det.y, det.r, det.score, max_overlap)
    return FoundDisks(*(v[keep] for v in det))


def _uncovered_seeds(a, levels, x, y, r, rmin, rmax):
    """Circle seeds (M, 3) for bright blobs not covered by the disks found so far."""
    import cv2

    bg, fg = levels
    fgm = (a > 0.5 * (bg + fg)).astype(np.uint8)
    cover = np.zeros_like(fgm)
    for xi, yi, ri in zip(x, y, r):
        cv2.circle(cover, (int(round(xi * 16)), int(round(yi * 16))), int(round((ri + 1.5) * 16)), 1, -1,
                   lineType=cv2.LINE_8, shift=4)
    rest = fgm & (1 - cover)
    rest = cv2.morphologyEx(rest, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5)))
    rest = cv2.copyMakeBorder(rest, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=1)  # border-cut disks
    dt = cv2.distanceTransform(rest, cv2.DIST_L2, 5)[1:-1, 1:-1]
    n, lab, stats, _ = cv2.connectedComponentsWithStats(rest[1:-1, 1:-1], connectivity=8)
    out = []
    for k in range(1, n):
        if stats[k, cv2.CC_STAT_AREA] < 0.25 * np.pi * rmin ** 2:
            continue
        m = lab == k
        d = np.where(m, dt, 0)
        while True:  # several disks in one blob: peel off one DT maximum at a time
            iy, ix = np.unravel_index(np.argmax(d), d.shape)
            v = float(d[iy, ix])
            if v < 0.6 * rmin:
                break
            rr = float(np.clip(v + 1.0, rmin, rmax))
            out.append((ix, iy, rr))
            yy, xx = np.ogrid[:d.shape[0], :d.shape[1]]
            d[(xx - ix) ** 2 + (yy - iy) ** 2 <= (1.2 * rr) ** 2] = 0
    return np.asarray(out, float).reshape(-1, 3)


def empty_disks():
    return pd.DataFrame({k: pd.Series(dtype=t) for k, t in
                         (("x", float), ("y", float), ("r", float), ("edge", int), ("rim_rms", float),
                          ("rim_rays", int), ("score", float))})


def sort_disks(df: pd.DataFrame) -> pd.DataFrame:
    """Stable reading order (rows of disks top to bottom, then left to right)."""
    if df.empty:
        return df.reset_index(drop=True)
    band = np.floor(df["y"].to_numpy() / max(float(df["r"].median()), 1.0))
    order = np.lexsort((df["x"].to_numpy(), band))
    return df.iloc[order].reset_index(drop=True)


def user_disks(centers: pd.DataFrame, disk_image=None, *, refine: bool = False, bounds=None, shape=None,
               edge_tol: float = 2.0) -> pd.DataFrame:
    """Disks from a user table ``x, y, r`` (0-based px), optionally refined on the image.

    The rows are checked first (:func:`check_centers`) against the image (``disk_image`` or
    ``shape``): ``ValueError`` naming the first bad row.
    """
    image_shape = shape if shape is not None else (np.asarray(disk_image).shape[:2] if disk_image is not None else None)
    df = check_centers(centers, image_shape) if image_shape is not None else \
        centers[["x", "y", "r"]].astype(float).reset_index(drop=True)
    if refine and disk_image is not None and len(df):
        fit = refine_circles(disk_image, df.to_numpy())
        ok = fit.n_valid >= 6
        df.loc[ok, "x"], df.loc[ok, "y"], df.loc[ok, "r"] = fit.x[ok], fit.y[ok], fit.r[ok]
    if bounds is None and shape is not None:
        bounds = (0.0, 0.0, shape[1] - 1.0, shape[0] - 1.0)
    df["edge"] = edge_codes(df.x, df.y, df.r, bounds, edge_tol) if bounds is not None else \
        (centers["edge"].astype(int).to_numpy() if "edge" in centers else 0)
    return df


def wall_line(rim, r, outer: float, tol: float = 0.1) -> float:
    """A wall's position from the rims that face it (px): the median rim of the disks whose rim
    lies within ``tol r`` of it, iterated from the outermost rim (``outer`` +1: the largest rim,
    a right or bottom wall; -1: the smallest) and kept within ``tol r`` of the outermost rim for
    every disk whose rim lies that close to it.

    Soft disks pressed into a wall overlap it by different amounts (a few px in a dense
    packing), so the outermost rim alone puts the wall outside every disk that touches it more
    lightly, and their wall contacts (within ``tol r`` of the wall) are missed. Every disk
    within ``tol r`` of the outermost rim is still within ``tol r`` of the wall."""
    rim, r = np.asarray(rim, float), np.asarray(r, float)
    ext = float(outer * np.max(outer * rim))
    reach = tol * float(r[np.abs(rim - ext) <= tol * r].min())  # kept within every outermost disk's reach
    lo, hi = sorted((ext, ext - outer * reach))
    w = ext
    for _ in range(3):
        w = float(np.clip(np.median(rim[np.abs(rim - w) <= tol * r]), lo, hi))
    return w


def walls_from_disks(df: pd.DataFrame, margin: float = 0.0, *, shape=None, fringe_image=None,
                     tol: float = 0.1) -> tuple[float, float, float, float]:
    """Wall rectangle ``(xmin, ymin, xmax, ymax)`` from the rims that face each side of the disk
    cloud (:func:`wall_line`: the median of the rims within ``tol r`` of the side), with the
    sides where there is no wall at ``-inf`` / ``+inf`` (:func:`wall_sides`; with neither
    ``shape`` nor ``fringe_image`` every side is a wall)."""
    x, y, r = df.x.to_numpy(), df.y.to_numpy(), df.r.to_numpy()
    box = (wall_line(x - r, r, -1, tol) - margin, wall_line(y - r, r, -1, tol) - margin,
           wall_line(x + r, r, 1, tol) + margin, wall_line(y + r, r, 1, tol) + margin)
    sides = wall_sides(df, box, shape=shape, fringe_image=fringe_image, tol=tol)
    inf = (-math.inf, -math.inf, math.inf, math.inf)
    return tuple(b if w else f for b, w, f in zip(box, sides, inf))


def wall_sides(df: pd.DataFrame, box, *, shape=None, fringe_image=None, tol: float = 0.1) -> tuple[bool, ...]:
    """Which sides ``(left, top, right, bottom)`` of the disk cloud's box are walls.

    A side beyond the image border (``shape`` (H, W) given: the box side more than 1 px
    outside the image, i.e. the disks there are cut by the border) is none: no wall is
    seen there. A side that fewer than two disks touch (rim within ``tol r``; a lone disk
    touches all four sides of its box) is a wall only where the photoelastic image shows a
    load there (``fringe_image`` given): the mean ``G^2 = |grad I|^2`` in the contact
    patch (:func:`photojax.image.contacts.patch_g2`) at least 0.3 of the largest of the
    patches at 24 points around that disk's rim. A lone disk between two loaded platens
    has two walls."""
    x, y, r = df.x.to_numpy(float), df.y.to_numpy(float), df.r.to_numpy(float)
    dist = (x - r - box[0], y - r - box[1], box[2] - x - r, box[3] - y - r)
    beta = (np.pi, -np.pi / 2, 0.0, np.pi / 2)
    sides = [True] * 4
    if shape is not None:
        H, W = shape
        sides = [box[0] >= -1.0, box[1] >= -1.0, box[2] <= W, box[3] <= H]
    if fringe_image is None or not len(x):
        return tuple(sides)
    from photojax.image.contacts import g2_image, patch_g2

    g2 = g2_image(fringe_image)
    for k in range(4):
        touch = np.flatnonzero(np.abs(dist[k]) <= tol * r)
        if not sides[k] or len(touch) >= 2:
            continue
        ring = np.linspace(-np.pi, np.pi, 24, endpoint=False)
        sig = []
        for i in touch:
            around = patch_g2(g2, np.full(24, x[i]), np.full(24, y[i]), np.full(24, r[i]), ring)
            at = patch_g2(g2, x[i:i + 1], y[i:i + 1], r[i:i + 1], np.array([beta[k]]))[0]
            sig.append(bool(at >= 0.3 * np.nanmax(around)) if np.isfinite(around).any() and np.isfinite(at)
                       else False)
        sides[k] = bool(sig) and all(sig)
    return tuple(sides)


def radius_survey(disk_image, *, min_radius: float = 12.0, max_radius: float | None = None, levels=None,
                  settings: DetectSettings = DetectSettings()) -> pd.DataFrame:
    """Disks of every size, found without knowing their sizes, coarse to fine: for bands of
    radii ``[r0, 1.6 r0]`` (``r0 = min_radius 1.4^k`` up to ``max_radius``, default 0.525 of
    the image's smaller side, a disk filling the view: overlapping bands), largest first, :func:`find_disks` runs on
    a copy downscaled so that ``r0`` is ~24 px, and the disks it finds (radius inside the
    band, rim residual under 0.4 px there: a fringe or a patch of background fits worse;
    at least half the rim inside the image: a short arc fits any circle)
    are painted over with the background level before the smaller bands run, so that
    bright patches between the fringes inside a disk are never taken for small disks.
    Circles larger than 0.3 of the image's smaller side are not painted over, and are
    dropped when they hold smaller ones covering 30 % of their area (the lit circle of a
    light source around the packing, not a disk).

    Returns:
      DataFrame ``x, y, r, score, inside`` (full-resolution px; ``inside``: the fraction of
      the rim inside the image, :func:`rim_inside`).
    """
    import cv2

    a = np.array(disk_image, np.float32)
    H, W = a.shape
    bg, fg = image_levels(a) if levels is None else levels
    # a disk fits in the view (a lit circle of the light source larger than that is no disk)
    rmax_all = float(max_radius) if max_radius is not None else 0.525 * min(H, W)
    bands = [float(min_radius) * 1.4 ** k for k in range(64) if float(min_radius) * 1.4 ** k < rmax_all]
    cfg = settings.replace(hough_px=24.0)
    rows = []
    for r0 in reversed(bands):
        s = min(1.0, 24.0 / r0)
        small = cv2.resize(a, None, fx=s, fy=s, interpolation=cv2.INTER_AREA) if s < 1.0 else a
        rr = (r0 * s, min(1.6 * r0, rmax_all) * s)
        if max(small.shape) < 2 * rr[0] or max(small.shape) < 8:
            continue
        # the second pass (uncovered foreground) on the downscaled copies only: at full
        # resolution the small bands' blobs are many and the pass slow
        det = find_disks(small, [rr], cfg.replace(second_pass=s < 0.5), levels=(bg, fg))
        det = det[(det.r >= 0.97 * rr[0]) & (det.r <= 1.03 * rr[1]) & (det.rim_rms < 0.4) &
                  (rim_inside(det.x, det.y, det.r, small.shape) >= 0.5)]
        for x, y, r, q in zip(det.x / s, det.y / s, det.r / s, det.score):
            rows.append((x, y, r, q))
            if r < 0.3 * min(H, W):  # a larger circle may be the lit area: judged below
                cv2.circle(a, (int(round(x * 16)), int(round(y * 16))), int(round((r + 3.0) * 16)), float(bg), -1,
                           lineType=cv2.LINE_8, shift=4)
    df = pd.DataFrame(rows, columns=["x", "y", "r", "score"]) if rows else \
        pd.DataFrame({k: pd.Series(dtype=float) for k in ("x", "y", "r", "score")})
    df = df[~_holds_disks(df.x.to_numpy(), df.y.to_numpy(), df.r.to_numpy())]
    if len(df):  # of overlapping circles the larger stays (coarse to fine, as the painting)
        keep = resolve_overlaps(df.x.to_numpy(), df.y.to_numpy(), df.r.to_numpy(), df.r.to_numpy(), 0.15)
        df = df.iloc[np.sort(keep)].reset_index(drop=True)
    df["inside"] = rim_inside(df.x, df.y, df.r, (H, W))
    return df


def rim_inside(x, y, r, shape, n: int = 90) -> np.ndarray:
    """Fraction of each circle's rim (``n`` points) inside an image of ``shape`` (H, W)."""
    x, y, r = (np.asarray(v, float)[:, None] for v in (x, y, r))
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)[None]
    px, py = x + r * np.cos(t), y + r * np.sin(t)
    return ((px >= 0) & (px <= shape[1] - 1) & (py >= 0) & (py <= shape[0] - 1)).mean(1)


def _holds_disks(x, y, r) -> np.ndarray:
    """Circles that hold other circles covering 30 % of their area or more: no disk (disks
    do not overlap) but the lit area of a light source, seen as a huge bright disk."""
    out = np.zeros(len(x), bool)
    for i in np.flatnonzero(r >= 2.0 * np.median(r)) if len(r) > 1 else []:
        inner = (r < r[i]) & (np.hypot(x - x[i], y - y[i]) + r <= 1.05 * r[i])
        out[i] = np.sum(r[inner] ** 2) >= 0.3 * r[i] ** 2
    return out


def radius_classes(radii, weights=None, *, gap: float = 1.1, min_area: float = 0.04) -> list[list[float]]:
    """Size classes of a list of disk radii: sorted radii split where one is more than
    ``gap`` times the previous (neighbouring groups whose medians differ by less than 12 %
    merged); a class whose disks cover less than ``min_area`` of the
    area of all (each disk's area times its weight, e.g. its rim score: default 1) is
    dropped (stray detections: bright patches inside disks, fringes). Each class
    ``[lo, hi]`` spans its radii widened to at least its median -12 % / +12 %."""
    r = np.asarray(radii, float)
    o = np.argsort(r)
    r = r[o]
    w = np.ones_like(r) if weights is None else np.asarray(weights, float)[o]
    if r.size == 0:
        return []
    cuts = list(np.flatnonzero(r[1:] > gap * r[:-1]) + 1)
    # neighbouring groups whose medians differ by less than 12 % are one class (a gap in
    # the scatter of one size)
    while True:
        gs = np.split(r, cuts)
        med = [float(np.median(g)) for g in gs]
        close = [k for k in range(len(gs) - 1) if med[k + 1] < 1.12 * med[k]]
        if not close:
            break
        cuts.pop(close[0])
    total = float(np.sum(w * r ** 2))
    out = []
    for g, wg in zip(np.split(r, cuts), np.split(w, cuts)):
        if np.sum(wg * g ** 2) < min_area * total:
            continue
        m = float(np.median(g))
        out.append([min(0.88 * m, 0.97 * float(g.min())), max(1.12 * m, 1.03 * float(g.max()))])
    return out


def estimate_radius_ranges(disk_image, *, min_radius: float = 12.0, levels=None,
                           settings: DetectSettings = DetectSettings()) -> list[list[float]]:
    """Size classes from the image itself: the radii of the disks :func:`radius_survey`
    finds (those with at least 3/4 of their rim inside the image, unless none has), grouped by
    :func:`radius_classes` (one class per group of similar radii: mono-, bi-, tridisperse).
    ``levels``: the image's ``(background, foreground)`` if known (:func:`image_levels`).

    Raises ``ValueError`` when no disk is found."""
    sv = radius_survey(disk_image, min_radius=min_radius, levels=levels, settings=settings)
    whole = sv[sv.inside >= 0.75]
    use = whole if len(whole) else sv
    classes = radius_classes(use.r.to_numpy(), use.score.to_numpy())
    if not classes:
        raise ValueError("could not estimate disk sizes (no disks found in the disk image); set "
                         "detect.radius_ranges = [[rmin, rmax], ...] in the config, and check "
                         "image.disk_channel (the disks must be brighter than the background)")
    return classes
