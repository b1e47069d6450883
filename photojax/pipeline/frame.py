"""Photograph -> disks, contacts, forces: :func:`solve_image` and ``photojax solve``.

Stages (timed separately): load (channels, flat field), detect (Hough + sub-pixel rim fit,
or user centres), contacts (geometric candidates validated by G^2, thresholds from the
image and the forward model), solve (:func:`photojax.inverse.solve.fit_forces`; the model-based
check drops contacts whose fitted force is zero within its standard error and conditions
each disk's fit on zero force there, :func:`photojax.inverse.solve.condition_on_zero`; Newton's-
third-law mode refits the frame), the fit's radii grown by half the median gap of touching
disks (``contacts.gap_correction``),
analysis (Z, rattlers, per-disk stress and pressure via :mod:`photojax.analysis`).

Default: independent mode (each disk fitted on its own, exactly balanced; the two-sided
disagreement of shared contacts is reported in ``summary.json``). Newton's third law mode
(``solver.newton3 = true``): the frame is then refitted jointly with one force per shared
contact (a dense frame-level solve: seconds for 30 disks, minutes for 1000).

Output tables (0-based ids, pixels 0-based as in DESIGN.md):

* ``disks``: id, x, y, r, edge, Z, rattler, sxx, syy, sxy (N/m, compressive positive),
  pressure, rms, I0, background, status;
* ``contacts``: one row per disk and contact, as seen from ``id1`` (a shared contact
  appears twice, once from each disk, as in PeGS2's adjacency list): frame, id1, id2
  (-1 for walls), beta, fn, ft, f, alpha, stderr_fn, stderr_ft.

Configuration: TOML (tomllib) or YAML with the sections of :data:`DEFAULTS`; every key has
a default, unknown keys and bad values raise ``ValueError`` naming the key.
"""
from __future__ import annotations

import json
import math
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pandas as pd

from photojax import runtime
from photojax.pipeline.config import Config, load_config, validate_config
from photojax.scene import WALL, Contacts, Disks, Forces, Optics

# --------------------------------------------------------------------------- results


class FrameResult(NamedTuple):
    """Everything :func:`solve_image` found in one photograph.

    Attributes:
      disks, contacts: DataFrames (see the module docstring).
      fitted: (H, W) the image rendered from the fitted forces (forward model).
      observed: (H, W) the fringe image the forces were fitted to.
      summary: dict (counts, Z, P, timings, settings, agreement measures).
      walls: (xmin, ymin, xmax, ymax) or None.
      fit: the final :class:`photojax.inverse.solve.FitResult`; geometry: ``(Disks, Contacts)``.
    """

    disks: pd.DataFrame
    contacts: pd.DataFrame
    fitted: np.ndarray
    observed: np.ndarray
    summary: dict
    walls: tuple | None
    fit: Any
    geometry: tuple


def estimate_radius_ranges(disk_image, *, min_radius: float = 6.0, levels=None) -> list[list[float]]:
    """Size classes from the image itself: maxima of the distance transform of the bright
    (disk) pixels, clustered into one or two classes (bidisperse when two clear groups).
    ``levels``: the image's ``(background, foreground)`` if known (:func:`detect.image_levels`)."""
    import cv2

    from photojax.image.pixels import image_levels

    a = np.asarray(disk_image, np.float32)
    bg, fg = image_levels(a) if levels is None else levels
    m = (a > 0.5 * (bg + fg)).astype(np.uint8)
    m = cv2.morphologyEx(m, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5)))
    dt = cv2.distanceTransform(m, cv2.DIST_L2, 5)
    k = max(int(min_radius), 3)
    mx = cv2.dilate(dt, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * k + 1, 2 * k + 1)))
    peaks = dt[(dt >= mx - 1e-6) & (dt >= min_radius)]
    if peaks.size < 3:
        raise ValueError("could not estimate disk sizes (no disks found in the disk image); set "
                         "detect.radius_ranges = [[rmin, rmax], ...] in the config")
    lo, hi = np.percentile(peaks, [5, 97])
    v = peaks[(peaks >= lo) & (peaks <= hi)]
    # two classes if a 2-means split separates them well
    t = np.median(v)
    for _ in range(20):
        a1, a2 = v[v <= t], v[v > t]
        if len(a1) == 0 or len(a2) == 0:
            break
        t = 0.5 * (a1.mean() + a2.mean())
    a1, a2 = v[v <= t], v[v > t]
    if len(a1) > 0.1 * len(v) and len(a2) > 0.1 * len(v) and a2.mean() > 1.2 * a1.mean():
        c = [np.median(a1) + 1.0, np.median(a2) + 1.0]
    else:
        c = [np.median(v) + 1.0]
    return [[0.85 * ci, 1.15 * ci] for ci in c]


def solve_image(image, config: dict | None = None, *, frame: int = 1, progress=None, centers=None,
                disk_image=None, **overrides) -> FrameResult:
    """Solve one photograph (path or array).

    Args:
      image: path, or an array (H, W) / (H, W, 3) RGB.
      config: nested dict (validated against :data:`DEFAULTS`), e.g. from
        :func:`load_config`.
      frame: frame number written into the contacts table.
      progress: optional tqdm bar updated by stage.
      centers: optional DataFrame ``x, y, r`` (0-based px) of user centres.
      disk_image: optional separate unpolarised image (path or array) for the centres
        (overrides ``image.centers_image``).
      overrides: ``section__key=value`` shortcuts, e.g. ``solver__newton3=False``.
    """
    from photojax.image import detect as D
    from photojax.image.io import load_frame
    from photojax.image.pegs import read_centers
    from photojax.inverse.solve import condition_on_zero, fit_forces

    cfg = validate_config(config)
    changes: dict = {}
    for k, v in overrides.items():
        sec, _, key = k.partition("__")
        changes.setdefault(sec, {})[key] = v
    cfg = cfg.replace(**changes) if changes else cfg
    t0 = time.perf_counter()
    runtime.preimport()
    timings = {}
    ic = cfg.image

    def stage(name, t):
        timings[name] = time.perf_counter() - t
        if progress is not None:
            progress.set_postfix_str(name)
        return time.perf_counter()

    fr = load_frame(image, disk_channel=ic.disk_channel, fringe_channel=ic.fringe_channel,
                    centers_image=disk_image if disk_image is not None else (ic.centers_image or None), centers_channel=ic.centers_channel or None,
                    flat_field=ic.flat_field or None, normalise_mode=ic.normalise)
    H, W = fr.fringe_image.shape
    t = stage("load", t0)

    # ---- disks
    dc = cfg.detect
    if centers is None and dc.centers:
        centers = read_centers(dc.centers, frame=None)
    if centers is not None:
        ddf = D.user_disks(centers, fr.disk_image, refine=dc.refine_centers, shape=(H, W), edge_tol=dc.edge_tol)
        ranges = None
    else:
        ranges = dc.radius_ranges
        levels = D.image_levels(fr.disk_image)
        if ranges == "auto":
            ranges = estimate_radius_ranges(fr.disk_image, levels=levels)
        ddf = D.find_disks(fr.disk_image, ranges, sensitivity=dc.sensitivity, edge_tol=dc.edge_tol,
                           max_overlap=dc.max_overlap, hough_px=dc.hough_px, min_contrast=dc.min_contrast,
                           levels=levels)
    if len(ddf) == 0:
        raise ValueError(f"no disks found in {fr.path or 'the image'}: check detect.radius_ranges and "
                         f"image.disk_channel (the disks must be brighter than the background)")
    walls = None
    if isinstance(dc.walls, tuple):
        walls = tuple(dc.walls)
    elif dc.walls == "auto":
        walls = D.walls_from_disks(ddf)
    # edge codes: against the walls when given (PeGS), else the image border
    ddf = ddf.copy()
    border = D.edge_codes(ddf.x, ddf.y, ddf.r, (0.0, 0.0, W - 1.0, H - 1.0), dc.edge_tol)
    ddf["edge"] = D.edge_codes(ddf.x, ddf.y, ddf.r, walls, dc.edge_tol) if walls is not None else border
    ddf["cut"] = border != 0
    t = stage("detect", t)

    # ---- contacts
    cc = cfg.contacts
    optics = cfg.optics.optics()
    n = len(ddf)
    cand = D.contact_candidates(ddf.x, ddf.y, ddf.r, tol=cc.tol, walls=walls if cc.walls else None)
    sig = D.validate_contacts(fr.fringe_image, ddf, cand, optics, k_sigma=cc.k_sigma,
                              min_force_fringes=cc.min_force_fringes)
    keep = sig.valid
    ci, cj, cb = cand.i[keep], cand.j[keep], cand.beta[keep]
    dr = contact_gap_correction(ddf, ci, cj) if cc.gap_correction else 0.0
    t = stage("contacts", t)

    # ---- solve
    sc = cfg.solver
    # "auto": the fringe image's dtype (float32 from load_frame)
    dtype = fr.fringe_image.dtype if sc.dtype == "auto" else np.dtype(sc.dtype)
    img = fr.fringe_image.astype(dtype)
    disks_det = Disks(ddf[["x", "y"]].to_numpy(dtype), ddf["r"].to_numpy(dtype))
    # the fit's disks: radii grown by the contact-gap correction (contact points where the
    # disks touch), the fitted pixel domain unchanged (the rim band grows by the same amount)
    disks = Disks(disks_det.centers, (ddf["r"].to_numpy(float) + dr).astype(dtype))
    solver = sc.replace(rim_px=sc.rim_px + dr)
    z = cc.significance
    n_dropped = 0

    def build(ci, cj, cb):
        # contact slots padded to an even number (>= 4) so frames share compiled solver shapes;
        # every padded slot costs a phase-basis column and two null-space dimensions
        cnt = np.bincount(np.concatenate([ci, cj[cj >= 0]]), minlength=n) if len(ci) else np.zeros(n, int)
        K = max(4, int(math.ceil(max(int(cnt.max()) if n else 1, 1) / 2.0)) * 2)
        return D.build_contacts(n, ci, cj, cb, K=K, dtype=dtype)

    def fit(ci, cj, cb, newton3):
        contacts, slots = build(ci, cj, cb)
        res = fit_forces(img, disks, contacts, optics, solver.replace(newton3=newton3))
        return contacts, slots, res

    contacts, slots, res_ind = fit(ci, cj, cb, False)
    if cc.recheck and len(ci):
        keep2 = _check(res_ind, slots, ci, cj, z)
        n_dropped += int((~keep2).sum())
        if not keep2.all():
            # the dropped contacts carry forces indistinguishable from zero: condition each
            # disk's fit on zero force there (a first-order refit, balanced on the remaining
            # contacts; solve.condition_on_zero) instead of fitting those disks again
            drop = np.zeros(np.asarray(contacts.mask).shape, bool)
            drop[_contact_slots(ci[~keep2], cj[~keep2], slots[~keep2])] = True
            res_ind = condition_on_zero(res_ind, contacts, drop)
            disk, old = _contact_slots(ci[keep2], cj[keep2], slots[keep2])
            ci, cj, cb = ci[keep2], cj[keep2], cb[keep2]
            contacts, slots = build(ci, cj, cb)
            res_ind = _relayout(res_ind, disk, old, _contact_slots(ci, cj, slots)[1],
                                np.asarray(contacts.mask).shape[1])
    two_sided = _two_sided(res_ind, slots, ci, cj)
    res = res_ind
    mode = "independent"
    if sc.newton3 and len(ci):
        contacts, slots, res = fit(ci, cj, cb, True)
        mode = res.mode
        if cc.recheck:
            keep3 = _check(res, slots, ci, cj, z)
            if not keep3.all():
                n_dropped += int((~keep3).sum())
                ci, cj, cb = ci[keep3], cj[keep3], cb[keep3]
                contacts, slots, res = fit(ci, cj, cb, True)
    t = stage("solve", t)

    # ---- analysis and tables
    from photojax import analysis as A
    from photojax.forward.render import render

    forces = res.forces
    mask = np.asarray(contacts.mask, bool)
    Z = A.contact_counts(contacts)
    rat = A.rattlers(contacts, min_contacts=cfg.analysis.rattler_min_contacts)
    bnd = walls if walls is not None else (0.0, 0.0, W - 1.0, H - 1.0)
    cen = np.asarray(disks.centers, float)
    lo = np.array(bnd[:2]) + 1e-6
    hi = np.array(bnd[2:]) - 1e-6
    try:
        areas = A.voronoi_areas(np.clip(cen, lo, hi), bounds=bnd)
    except Exception:  # degenerate geometry (e.g. one disk): area of the disk
        areas = np.pi * np.asarray(disks.radii, float) ** 2
    sigma = A.disk_stress(disks, contacts, forces, areas, optics.m_per_px)
    P = A.pressure(sigma)
    ddf_out = pd.DataFrame({
        "id": np.arange(n), "x": ddf.x.to_numpy(), "y": ddf.y.to_numpy(), "r": ddf.r.to_numpy(),
        "edge": ddf.edge.to_numpy(int), "cut": ddf.cut.to_numpy(bool), "Z": Z, "rattler": rat,
        "sxx": sigma[:, 0, 0], "syy": sigma[:, 1, 1], "sxy": sigma[:, 0, 1], "pressure": P,
        "rms": res.rms, "I0": res.I0, "background": res.background, "status": res.status})
    ii, kk = np.nonzero(mask)
    partner = np.asarray(contacts.partner)
    cdf = pd.DataFrame({
        "frame": int(frame), "id1": ii, "id2": partner[ii, kk], "beta": np.asarray(contacts.beta)[ii, kk],
        "fn": res.fn[ii, kk], "ft": res.ft[ii, kk], "f": np.asarray(forces.f)[ii, kk],
        "alpha": np.asarray(forces.alpha)[ii, kk], "stderr_fn": res.stderr_fn[ii, kk],
        "stderr_ft": res.stderr_ft[ii, kk]})
    bg_out = float(np.median(res.background)) if n else 0.0
    with runtime.worker("analysis") as ex:
        interior = ex.submit(_disk_interior, disks_det, (H, W))  # while the fit is rendered
        fitted = np.asarray(render((H, W), disks, contacts, forces, optics._replace(background=bg_out),
                                   I0=res.I0.astype(dtype), background=res.background.astype(dtype), dtype=dtype))
        corr = fit_correlation(fr.fringe_image, fitted, disks_det, interior=interior.result())
    t = stage("analysis", t)
    n_disk_contacts = int((cj >= 0).sum())
    summary = {
        "image": fr.path, "frame": int(frame), "shape": [H, W], "n_disks": n,
        "n_cut_disks": int(ddf.cut.sum()), "n_contacts": int(len(ci)), "n_disk_contacts": n_disk_contacts,
        "n_wall_contacts": int((cj < 0).sum()), "n_candidates": int(len(cand.i)),
        "n_rejected_g2": int((~sig.valid).sum()), "n_dropped_model_check": n_dropped,
        "Z": float(A.coordination(contacts)), "Z_no_rattlers": float(A.coordination(
            contacts, exclude_rattlers=True, min_contacts=cfg.analysis.rattler_min_contacts)),
        "n_rattlers": int(rat.sum()), "P": float(np.nanmean(P)) if n else float("nan"),
        "fit_correlation": corr, "two_sided_disagreement": two_sided, "mode": mode,
        "status_counts": {str(k): int(v) for k, v in zip(*np.unique(res.status, return_counts=True))},
        "median_rms": float(np.median(res.rms)) if n else float("nan"),
        "radius_ranges": ranges, "walls": list(walls) if walls is not None else None,
        "contact_gap_correction_px": float(dr),
        "g2_noise": sig.noise_g2, "g2_threshold_force_N": sig.f_threshold,
        "timings_s": timings, "settings": cfg.to_mapping(), "version": _version(),
    }
    timings["total"] = time.perf_counter() - t0
    return FrameResult(ddf_out, cdf, fitted, fr.fringe_image, summary, walls, res, (disks, contacts))


def _version():
    from photojax import __version__

    return __version__


def contact_gap_correction(ddf, ci, cj, *, max_frac: float = 0.05) -> float:
    """Radius correction (px) from the gaps of validated disk-disk contacts.

    Disks that carry a force touch, so the centre distance of a validated contact is
    ``r_i + r_j`` of the physical disks; the detected radius (half-way point of the blurred,
    dark rim in the disk image) is systematically smaller, leaving a gap between the rims.
    The point-load model puts each contact at the rim (``R (cos beta, sin beta)``), so that
    gap would place the two sides' loads ~gap/2 apart from the real contact point, where the
    near field (1/r) is steep. Returns half the median gap, clipped to ``[0, max_frac *
    median r]`` (overlaps, as in compressed simulations, leave the radii as detected)."""
    ci, cj = np.asarray(ci), np.asarray(cj)
    dd = cj >= 0
    if not dd.any():
        return 0.0
    x, y, r = (ddf[c].to_numpy(float) for c in ("x", "y", "r"))
    i, j = ci[dd], cj[dd]
    gap = np.hypot(x[i] - x[j], y[i] - y[j]) - r[i] - r[j]
    return float(np.clip(0.5 * np.median(gap), 0.0, max_frac * np.median(r)))


def _contact_slots(ci, cj, slots):
    """(disk, slot) index arrays of every side of the contacts ``ci, cj`` (walls: one side),
    for indexing (N, K) per-contact arrays."""
    w = cj >= 0
    return np.concatenate([ci, cj[w]]), np.concatenate([slots[:, 0], slots[w, 1]])


def _relayout(res, disk, old_slot, new_slot, K):
    """``res`` with each per-contact entry moved from ``(disk, old_slot)`` to
    ``(disk, new_slot)`` of a layout K slots wide (the other slots zero)."""
    n, Ko = np.asarray(res.fn).shape

    def mv(a):
        out = np.zeros((n, K))
        out[disk, new_slot] = np.asarray(a, float)[disk, old_slot]
        return out

    src = np.full((n, 2 * K), -1)  # new x coordinate -> old one
    src[disk, new_slot], src[disk, K + new_slot] = old_slot, Ko + old_slot
    ok = src >= 0
    s0 = np.where(ok, src, 0)
    cov = np.take_along_axis(np.take_along_axis(np.asarray(res.cov_x, float), s0[:, :, None], 1), s0[:, None, :], 2)
    return res._replace(forces=Forces(mv(res.forces.f), mv(res.forces.alpha)), fn=mv(res.fn), ft=mv(res.ft),
                        stderr_fn=mv(res.stderr_fn), stderr_ft=mv(res.stderr_ft),
                        cov_x=np.where(ok[:, :, None] & ok[:, None, :], cov, 0.0))


def _per_contact(res, slots, ci, cj):
    """(2, 4, C): [side i, side j] x [fn, ft, se_fn, se_ft]."""
    C = len(cj)
    out = np.full((2, 4, C), np.nan)
    if C == 0:
        return out
    arrs = (res.fn, res.ft, res.stderr_fn, res.stderr_ft)
    for q, a in enumerate(arrs):
        a = np.asarray(a, float)
        out[0, q] = a[ci, slots[:, 0]]
        ok = cj >= 0
        out[1, q, ok] = a[cj[ok], slots[ok, 1]]
    return out


def _check(res, slots, ci, cj, z):
    """Model-based check: keep a contact when its normal force, combined over both sides,
    is positive beyond ``z`` standard errors."""
    v = _per_contact(res, slots, ci, cj)
    fn = np.nanmean(v[:, 0], 0)
    n_sides = np.sum(np.isfinite(v[:, 0]), 0)
    se = np.sqrt(np.nansum(v[:, 2] ** 2, 0)) / np.maximum(n_sides, 1)
    return fn > z * se


def two_sided_stats(a, b) -> dict:
    """Disagreement of two one-sided estimates ``a, b`` (C, 2) = (fn, ft) of the same C
    contacts, each in its own disk's contact frame (where Newton's third law makes them equal):

    * ``median``, ``p90``: of ``|F_a - F_b| / mean(|F_a|, |F_b|)``, the force vectors
      (magnitude and direction);
    * ``magnitude_median``, ``magnitude_p90``: of ``| |F_a| - |F_b| | / max(|F_a|, |F_b|)``,
      magnitudes only: the measure behind PeGS2's quoted 17-30 % on the Step09 sample
      (its solved forces give 25 / 17 / 30 / 23 % on frames 1-4);
    * ``n``: contacts."""
    a = np.asarray(a, float).reshape(-1, 2)
    b = np.asarray(b, float).reshape(-1, 2)
    if len(a) == 0:
        nan = float("nan")
        return {"median": nan, "p90": nan, "magnitude_median": nan, "magnitude_p90": nan, "n": 0}
    fa, fb = np.linalg.norm(a, axis=1), np.linalg.norm(b, axis=1)
    d = np.linalg.norm(a - b, axis=1) / np.maximum(0.5 * (fa + fb), 1e-300)
    m = np.abs(fa - fb) / np.maximum(np.maximum(fa, fb), 1e-300)
    return {"median": float(np.median(d)), "p90": float(np.percentile(d, 90)),
            "magnitude_median": float(np.median(m)), "magnitude_p90": float(np.percentile(m, 90)), "n": int(len(a))}


def _two_sided(res, slots, ci, cj):
    """:func:`two_sided_stats` of the shared contacts of the independent fit."""
    v = _per_contact(res, slots, ci, cj)
    ok = cj >= 0
    return two_sided_stats(v[0, :2, ok], v[1, :2, ok])


def _disk_interior(disks: Disks, shape):
    """Flat indices (int64, (n_px,)) into an image of ``shape`` of the pixels 1 px inside the
    disks' rims."""
    from photojax.forward.render import disk_pixels

    pix = disk_pixels(disks, tuple(shape), pad=-1.0)
    return pix.rows[pix.valid].astype(np.int64) * int(shape[1]) + pix.cols[pix.valid]


def fit_correlation(observed, fitted, disks: Disks, *, interior=None) -> float:
    """Pearson correlation of the observed and fitted images over the disks' pixels
    (``interior``: their flat indices from :func:`_disk_interior`, if already known)."""
    idx = _disk_interior(disks, np.shape(observed)) if interior is None else interior
    # gathered first (flat takes: several times faster than 2-D fancy indexing), no
    # full-frame float64 copies
    a = np.asarray(observed).ravel().take(idx).astype(float)
    b = np.asarray(fitted).ravel().take(idx).astype(float)
    if a.size < 3 or a.std() == 0 or b.std() == 0:
        return float("nan")
    return float(np.corrcoef(a, b)[0, 1])


# --------------------------------------------------------------------------- outputs and CLI

OUTPUT_FILES = ("contacts.csv", "disks.csv", "summary.json", "overlay.png")


def frame_dir(out, image_path) -> Path:
    """Output folder of one frame: ``OUT/<image stem>``."""
    return Path(out) / Path(image_path).stem


def write_frame(result: FrameResult, folder, *, overlay: bool = True, adjacency_name: str = "adjacency.txt",
                extra_timings: dict | None = None) -> Path:
    """Write one frame's outputs into ``folder`` atomically: everything is written into a
    temporary sibling folder that then replaces ``folder`` in one rename, so a crash never
    leaves a half-written frame (``summary.json`` present means the frame is complete)."""
    from photojax.files import current_umask, write_csv_atomic, write_json_atomic
    from photojax.image.pegs import write_adjacency

    folder = Path(folder)
    folder.parent.mkdir(parents=True, exist_ok=True)
    t = time.perf_counter()
    tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", suffix=".tmp", dir=folder.parent))
    try:
        write_csv_atomic(tmp / "contacts.csv", result.contacts, float_format="%.10g")
        write_csv_atomic(tmp / "disks.csv", result.disks, float_format="%.10g")
        write_adjacency(tmp / adjacency_name, result.contacts)
        if overlay:
            from photojax.plot import frame_overlay

            frame_overlay(result.observed, result.fitted, result.disks, result.contacts, tmp / "overlay.png",
                          title=f"{Path(str(result.summary.get('image') or 'frame')).name}: "
                                f"{result.summary['n_disks']} disks, {result.summary['n_contacts']} contacts, "
                                f"Z = {result.summary['Z']:.2f}", walls=result.walls)
        os.chmod(tmp, 0o777 & ~current_umask())  # mkdtemp creates 0700: use the usual mode
        summary = dict(result.summary)
        summary["timings_s"] = dict(summary["timings_s"], write=time.perf_counter() - t, **(extra_timings or {}))
        write_json_atomic(tmp / "summary.json", summary)
        old = None
        if folder.exists():
            old = folder.with_name(f".{folder.name}.old.{os.getpid()}")
            os.replace(folder, old)
        os.replace(tmp, folder)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return folder


def is_done(folder) -> bool:
    return (Path(folder) / "summary.json").is_file()


def forces_correlation(observed, disks: Disks, contacts: Contacts, forces: Forces, optics: Optics) -> float:
    """Correlation with ``observed`` of the image rendered from given forces through the
    forward model, with each disk's brightness and background fitted linearly (the most
    favourable I0 / background for those forces): a fair score for comparing force sets
    (e.g. photojax's against PeGS2's) on the same photograph."""
    from photojax.forward.render import disk_pixels, render

    H, W = np.shape(observed)
    unit = np.asarray(render((H, W), disks, contacts, forces, optics._replace(I0=1.0, background=0.0)))
    pix = disk_pixels(disks, (H, W), pad=-1.0)
    obs = np.asarray(observed, float)
    a_all, b_all = [], []
    for i in range(len(pix.rows)):
        v = pix.valid[i]
        r, c = pix.rows[i][v], pix.cols[i][v]
        s, y = unit[r, c], obs[r, c]
        A = np.stack([s, np.ones_like(s)], -1)
        sol, *_ = np.linalg.lstsq(A, y, rcond=None)
        a_all.append(A @ sol)
        b_all.append(y)
    a = np.concatenate(a_all)
    b = np.concatenate(b_all)
    return float(np.corrcoef(a, b)[0, 1]) if a.std() > 0 and b.std() > 0 else float("nan")


def pegs_forces(adjacency: pd.DataFrame, positions: pd.DataFrame, disks_df: pd.DataFrame, frame: int):
    """PeGS2 solved forces of one frame mapped onto detected disks: ``(Contacts, Forces,
    two_sided)``, ``two_sided`` the :func:`two_sided_stats` of the contacts PeGS2 fitted from
    both sides. ``adjacency``: :func:`photojax.image.io.read_adjacency` (0-based ids);
    ``positions``: tracked centres (``frame, id, x, y, r, edge``, 0-based) whose ids the
    adjacency refers to. Wall contacts point to the wall given by the disk's edge code."""
    from scipy.spatial import cKDTree

    from photojax.scene import pad_contacts

    pos = positions[positions.frame == frame].set_index("id")
    adj = adjacency[adjacency.frame == frame]
    tree = cKDTree(disks_df[["x", "y"]].to_numpy(float))
    _, near = tree.query(pos[["x", "y"]].to_numpy(float))
    idmap = dict(zip(pos.index.to_numpy(), near))
    n = len(disks_df)
    betas = [[] for _ in range(n)]
    partners = [[] for _ in range(n)]
    fl = [[] for _ in range(n)]
    wall_beta = {-1: np.pi, 1: 0.0, -2: -np.pi / 2, 2: np.pi / 2}
    X = disks_df[["x", "y"]].to_numpy(float)
    vals = {}
    for row in adj.itertuples():
        if row.id1 not in idmap:
            continue
        i = idmap[row.id1]
        if row.id2 >= 0:
            if row.id2 not in idmap:
                continue
            j = idmap[row.id2]
            b = math.atan2(X[j, 1] - X[i, 1], X[j, 0] - X[i, 0])
            vals[(int(row.id1), int(row.id2))] = (row.fn, row.ft)
        else:
            e = int(pos.loc[row.id1, "edge"])
            if e not in wall_beta:
                continue
            j, b = WALL, wall_beta[e]
        betas[i].append(b)
        partners[i].append(j)
        fl[i].append((math.hypot(row.fn, row.ft), math.atan2(row.ft, row.fn)))
    contacts, forces = pad_contacts(betas, partners, fl)
    pairs = [(a, vals[(q, p)]) for (p, q), a in vals.items() if (q, p) in vals and p < q]
    two = two_sided_stats([a for a, _ in pairs], [b for _, b in pairs])
    return contacts, forces, two
