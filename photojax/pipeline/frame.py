"""Photograph -> disks, contacts, forces: :func:`solve_image`.

Stages (timed separately): load (channels, flat field), detect (Hough + sub-pixel rim fit,
or user centres), contacts (geometric candidates validated by G^2, thresholds from the image
and the forward model, plus every candidate the geometry says touches,
``contacts.keep_touching``; the contact points moved to where touching disks meet,
``contacts.gap_correction``), solve (:func:`photojax.pipeline.refit.solve_contacts`: the
independent fit, the model-based check, Newton's third law when asked), analysis (Z and
rattlers counting the contacts whose force exceeds ``analysis.z_force_threshold``, per-disk
stress and pressure via :mod:`photojax.analysis`, the fitted image).

With ``previous`` (the previous frame of a series), detection starts from the previous
centres and the force fit from the previous forces (:mod:`photojax.series.warm`);
``summary["warm"]`` counts the disks fitted warm, cold and warm-then-refitted-cold.

Default: independent mode (each disk fitted on its own, exactly balanced; the two-sided
disagreement of shared contacts is reported in ``summary.json``). Newton's third law mode
(``solver.newton3 = true``): the frame is then refitted jointly with one force per shared
contact (a sparse joint solve, ``solver.newton3_solver``: about 1.7x the independent fit's
time on 1200 disks).

Output tables (0-based ids and pixels, see ``docs/conventions.md``):

* ``disks``: id, x, y, r, edge, cut, Z, rattler, sxx, syy, sxy (N/m, compressive positive),
  pressure, rms, noise (the noise estimate), chi2_red (``2 cost / (noise^2 (n_pix - M))``,
  M fitted parameters: about 1 where the model explains the disk's pixels down to the noise),
  I0, background, status (where the illumination planes are used, ``solver.illumination``, also
  illum_gx, illum_gy: the relative brightness change from the centre to the rim along x and y,
  and with ``illumination_background`` illum_bx, illum_by: the background's);
* ``contacts``: one row per disk and contact, as seen from ``id1`` (a shared contact
  appears twice, once from each disk, as in PeGS2's adjacency list): frame, id1, id2
  (-1 for walls), beta, fn, ft, f, alpha, stderr_fn, stderr_ft, counted (whether Z counts it:
  the contact's force, the mean of its two sides, exceeds the Z threshold), bounds (``ok``,
  ``fn<0``, ``|ft|>mu*fn`` or ``nan``: :func:`photojax.inverse.result.bounds_codes`), physical
  (``bounds == "ok"``); ``summary.json`` counts the violations (``n_unphysical``,
  ``bounds_counts``).
"""
from __future__ import annotations

import time
from typing import Any, NamedTuple

import numpy as np
import pandas as pd

from photojax import runtime
from photojax.inverse.result import BOUNDS_CODES, bounds_codes
from photojax.pipeline.compare import contact_gap_correction, disk_interior, fit_correlation, unloaded_residual
from photojax.pipeline.config import Config, validate_config
from photojax.scene import Disks, Forces

__all__ = ["FrameResult", "Prepared", "counted_forces", "finish_image", "fit_problem", "prepare_image", "solve_image",
           "trusted_disks"]


class FrameResult(NamedTuple):
    """Everything :func:`solve_image` found in one photograph.

    Attributes:
      disks, contacts: DataFrames (see the module docstring).
      fitted: (H, W) the image rendered from the fitted forces (forward model).
      observed: (H, W) the fringe image the forces were fitted to.
      summary: dict (counts, Z, P, timings, settings, agreement measures).
      walls: (xmin, ymin, xmax, ymax) or None.
      fit: the final :class:`photojax.inverse.FitResult`; geometry: ``(Disks, Contacts)``.
    """

    disks: pd.DataFrame
    contacts: pd.DataFrame
    fitted: np.ndarray
    observed: np.ndarray
    summary: dict
    walls: tuple | None
    fit: Any
    geometry: tuple


class _Timer:
    """Stage timings, reported to an optional tqdm bar."""

    def __init__(self, progress):
        self.t0 = self.t = time.perf_counter()
        self.timings, self.progress = {}, progress

    def __call__(self, name):
        self.timings[name] = time.perf_counter() - self.t
        if self.progress is not None:
            self.progress.set_postfix_str(name)
        self.t = time.perf_counter()


def _config(config, overrides) -> Config:
    cfg = validate_config(config)
    changes: dict = {}
    for k, v in overrides.items():
        sec, _, key = k.partition("__")
        changes.setdefault(sec, {})[key] = v
    return cfg.replace(**changes) if changes else cfg


def _load(image, cfg: Config, disk_image):
    from photojax.image.io import load_frame

    ic = cfg.image
    centers_image = disk_image if disk_image is not None else (ic.centers_image or None)
    return load_frame(image, disk_channel=ic.disk_channel, fringe_channel=ic.fringe_channel,
                      centers_image=centers_image, centers_channel=ic.centers_channel or None,
                      flat_field=ic.flat_field or None, normalise_mode=ic.normalise,
                      max_megapixels=ic.max_megapixels)


def _detect(fr, cfg: Config, centers, previous=None):
    """Disks (DataFrame with edge codes and a ``cut`` flag), the radius classes used and the
    walls; without user centres, ``previous`` (a WarmStart) seeds the detection."""
    from photojax.image import disks as D
    from photojax.image.pegs import read_centers

    dc = cfg.detect
    H, W = fr.fringe_image.shape
    if centers is None and dc.centers:
        centers = read_centers(dc.centers, frame=None)
    ranges = None
    if centers is None and previous is not None and len(previous.disks):
        from photojax.image.seeded import seeded_disks

        ddf = seeded_disks(fr.disk_image, previous.disks[["x", "y", "r"]], dc)
    elif centers is not None:
        ddf = D.user_disks(centers, fr.disk_image, refine=dc.refine_centers, shape=(H, W), edge_tol=dc.edge_tol)
    else:
        levels = D.image_levels(fr.disk_image)
        ranges = D.estimate_radius_ranges(fr.disk_image, levels=levels) if dc.radius_ranges == "auto" else \
            dc.radius_ranges
        ddf = D.find_disks(fr.disk_image, ranges, dc, levels=levels)
    if len(ddf) == 0:
        raise ValueError(f"no disks found in {fr.path or 'the image'}: check detect.radius_ranges and "
                         f"image.disk_channel (the disks must be brighter than the background)")
    # "auto": the disk cloud's box, sides without a wall (beyond the image border, or not
    # loaded where a lone disk touches them) at +-inf
    walls = tuple(dc.walls) if isinstance(dc.walls, tuple) else (
        D.walls_from_disks(ddf, shape=(H, W), fringe_image=fr.fringe_image, tol=cfg.contacts.tol)
        if dc.walls == "auto" else None)
    # edge codes: against the walls when given (PeGS), else (and on sides without one) the image border
    ddf = ddf.copy()
    frame_box = (0.0, 0.0, W - 1.0, H - 1.0)
    border = D.edge_codes(ddf.x, ddf.y, ddf.r, frame_box, dc.edge_tol)
    ddf["edge"] = D.edge_codes(ddf.x, ddf.y, ddf.r, _finite_box(walls, frame_box), dc.edge_tol) \
        if walls is not None else border
    ddf["cut"] = border != 0
    return ddf, ranges, walls


def _finite_box(walls, frame_box):
    """The walls with the sides that have none (+-inf) at the image border."""
    return tuple(float(w) if np.isfinite(w) else float(b) for w, b in zip(walls, frame_box))


def _contacts(fr, ddf, cfg: Config, walls):
    """The contact list ``(ci, cj, cb)`` (candidates validated by G^2, and those that touch
    when ``contacts.keep_touching``), which of them ``(touch, G^2-valid)`` (two (C,) bool),
    the G^2 signal, the candidates and the contact-gap radius correction (px)."""
    from photojax.image import contacts as C

    cc = cfg.contacts
    cand = C.contact_candidates(ddf.x, ddf.y, ddf.r, tol=cc.tol, walls=walls if cc.walls else None)
    sig = C.validate_candidates(fr.fringe_image, ddf, cand, cfg.optics.optics(), cc)
    dr = contact_gap_correction(ddf, cand.i[sig.valid], cand.j[sig.valid]) if cc.gap_correction else 0.0
    touch = C.touching(cand, dr, cc.touch_px) if cc.keep_touching else np.zeros(len(cand.i), bool)
    keep = sig.valid | touch
    ci, cj, cb = cand.i[keep], cand.j[keep], cand.beta[keep]
    return (ci, cj, cb), (touch[keep], sig.valid[keep]), sig, cand, dr


def _tables(ddf, solved, analysis, frame: int, solver):
    """The disks and contacts tables (the disks with their reduced chi^2, the contacts with
    their physical-bounds code, friction coefficient ``solver.mu``)."""
    from photojax.inverse.result import reduced_chi2

    contacts, res = solved.contacts, solved.fit
    mu = solver.mu
    Z, rat, sigma, P = analysis[:4]
    mask = np.asarray(contacts.mask, bool)
    ddf_out = pd.DataFrame({
        "id": np.arange(len(ddf)), "x": ddf.x.to_numpy(), "y": ddf.y.to_numpy(), "r": ddf.r.to_numpy(),
        "edge": ddf.edge.to_numpy(int), "cut": ddf.cut.to_numpy(bool), "Z": Z, "rattler": rat,
        "sxx": sigma[:, 0, 0], "syy": sigma[:, 1, 1], "sxy": sigma[:, 0, 1], "pressure": P,
        "rms": res.rms, "noise": res.noise, "chi2_red": reduced_chi2(res, contacts.mask, solver.balance),
        "I0": res.I0, "background": res.background, "status": res.status})
    if res.illumination is not None:  # the illumination planes (solver.illumination), where used
        for j, name in enumerate(("illum_gx", "illum_gy", "illum_bx", "illum_by")[:res.illumination.shape[1]]):
            ddf_out.insert(ddf_out.columns.get_loc("status"), name, res.illumination[:, j])
    ii, kk = np.nonzero(mask)
    partner = np.asarray(contacts.partner)
    cdf = pd.DataFrame({
        "frame": int(frame), "id1": ii, "id2": partner[ii, kk], "beta": np.asarray(contacts.beta)[ii, kk],
        "fn": res.fn[ii, kk], "ft": res.ft[ii, kk], "f": np.asarray(res.forces.f)[ii, kk],
        "alpha": np.asarray(res.forces.alpha)[ii, kk], "stderr_fn": res.stderr_fn[ii, kk],
        "stderr_ft": res.stderr_ft[ii, kk],
        "counted": np.asarray(analysis.counted.f)[ii, kk] > analysis.threshold})
    cdf["bounds"] = bounds_codes(cdf["fn"].to_numpy(float), cdf["ft"].to_numpy(float), mu)
    cdf["physical"] = cdf["bounds"] == "ok"
    return ddf_out, cdf


class _Analysis(NamedTuple):
    """The analysis stage: per-disk Z, rattlers, stress (N, 2, 2) and pressure; the forces Z
    counts with (a shared contact: the mean of its two sides) and the threshold (N)."""

    Z: np.ndarray
    rat: np.ndarray
    sigma: np.ndarray
    P: np.ndarray
    counted: Forces
    threshold: float


def trusted_disks(fit) -> np.ndarray:
    """(N,) bool: the disks whose fitted forces are measurements (status ``converged``)."""
    from photojax.status import Status

    return np.asarray(fit.status) == Status.CONVERGED


def counted_forces(contacts, fit, z: float = 3.0, trusted=None) -> Forces:
    """The forces Z counts with, (N, K): a shared contact carries one value in both slots (one
    decision per contact), the mean of its sides whose disk is ``trusted`` (default: the
    converged fits; both finite sides where neither or both are,
    :func:`photojax.analysis.pairs.pair_mean`; a NaN side does not count), set to 0 where
    it is not ``z`` standard errors (``stderr_fn``, combined likewise) above zero, i.e. not
    resolved from no force by the photograph.

    Args:
      contacts: the fit's (N, K) :class:`~photojax.scene.Contacts` (``FrameResult.geometry[1]``).
      fit: its :class:`~photojax.inverse.FitResult` (``FrameResult.fit``).
      z: the resolution in standard errors (``analysis.z_significance``).
      trusted: optional (N,) bool (``analysis.trusted_sides = false``: every disk).
    """
    from photojax.analysis.pairs import pair_mean

    trusted = trusted_disks(fit) if trusted is None else trusted
    mask = np.asarray(contacts.mask, bool)
    f, se = pair_mean(contacts, fit.forces.f, fit.stderr_fn, trusted)
    with np.errstate(invalid="ignore"):
        f = np.where(mask & (f > z * np.nan_to_num(se, nan=np.inf)), f, 0.0)
    return Forces(f, np.asarray(fit.forces.alpha))


def _analysis(disks, solved, walls, shape, cfg: Config) -> _Analysis:
    """Z and rattlers (contacts above ``analysis.z_force_threshold`` and resolved by
    ``analysis.z_significance`` standard errors), per-disk stress
    (Voronoi areas clipped to the walls or the image; every contact) and P."""
    from photojax import analysis as A
    from photojax.analysis.pairs import repair_forces

    contacts, forces = solved.contacts, solved.fit.forces
    H, W = shape
    ac = cfg.analysis
    trusted = trusted_disks(solved.fit) if ac.trusted_sides else np.ones(len(disks.radii), bool)
    counted = counted_forces(contacts, solved.fit, ac.z_significance, trusted)
    t = A.force_threshold(contacts, counted, ac.z_force_threshold, ac.z_force_units)
    Z = A.contact_counts(contacts, forces=counted, min_force=t)
    rat = A.rattlers(contacts, min_contacts=ac.rattler_min_contacts, forces=counted, min_force=t)
    bnd = _finite_box(walls, (0.0, 0.0, W - 1.0, H - 1.0)) if walls is not None else (0.0, 0.0, W - 1.0, H - 1.0)
    cen = np.asarray(disks.centers, float)
    try:
        areas = A.voronoi_areas(np.clip(cen, np.array(bnd[:2]) + 1e-6, np.array(bnd[2:]) - 1e-6), bounds=bnd)
    except Exception:  # degenerate geometry (e.g. one disk): area of the disk
        areas = np.pi * np.asarray(disks.radii, float) ** 2
    sigma = A.disk_stress(disks, contacts, repair_forces(contacts, forces, trusted), areas, cfg.optics.m_per_px)
    return _Analysis(Z, rat, sigma, A.pressure(sigma), counted, t)


def _fitted(fr, disks, disks_det, solved, optics):
    """The image rendered from the fitted forces and its correlation with the photograph."""
    from photojax.forward.render import render, render_width
    from photojax.inverse.illumination import illuminated

    res, dtype = solved.fit, disks.radii.dtype
    shape = fr.fringe_image.shape
    bg_out = float(np.median(res.background)) if len(res.background) else 0.0
    with runtime.worker("analysis") as ex:
        interior = ex.submit(disk_interior, disks_det, shape)  # while the fit is rendered
        # disks with no data (NaN forces) render without fringes
        forces = Forces(np.nan_to_num(res.forces.f), np.nan_to_num(res.forces.alpha))
        scene = (disks, solved.contacts, forces, optics._replace(background=bg_out))
        kw = dict(I0=res.I0.astype(dtype), background=res.background.astype(dtype), dtype=dtype,
                  halo=solved.halo_stress)
        fitted = np.asarray(render(shape, *scene, **kw) if solved.arcs is None else
                            render_width(shape, *scene, solved.arcs, **kw))
        if res.illumination is not None:
            fitted = illuminated(fitted, disks, res.background, res.illumination).astype(fitted.dtype)
        return fitted, fit_correlation(fr.fringe_image, fitted, disks_det, interior=interior.result())


class _Found(NamedTuple):
    """What the stages found, for the summary."""

    ddf: pd.DataFrame
    ranges: object
    walls: object
    sig: object
    cand: object
    dr: float
    solved: object
    corr: float
    frame: int
    touch: np.ndarray  #: (C,) bool, kept contacts that touch (geometry)
    seeded: bool = False
    polariscope: dict | None = None  #: the choice of ``optics.polariscope = "auto"``
    unloaded: dict | None = None  #: :func:`~photojax.pipeline.compare.unloaded_residual`


def _bounds_summary(res, contacts, solver) -> dict:
    """The contacts (disk sides) violating the physical bounds, counted by code, and whether the
    solve imposed them (``solver.bounds``)."""
    m = np.asarray(contacts.mask, bool)
    codes = bounds_codes(res.fn[m], res.ft[m], solver.mu)
    return {"n_unphysical": int(np.isin(codes, ("fn<0", "|ft|>mu*fn")).sum()),
            "bounds_counts": {c: int((codes == c).sum()) for c in BOUNDS_CODES if (codes == c).any()},
            "bounds_imposed": bool(solver.bounds)}


def _summary(fr, cfg, parts: _Found, analysis, timings):
    """summary.json's content."""
    from photojax import __version__
    from photojax import analysis as A

    ddf, ranges, walls, sig, cand, dr, solved, corr, frame, touch, seeded, pol, unloaded = parts
    ci, cj, _ = solved.cand
    res, contacts, rat, P = solved.fit, solved.contacts, analysis.rat, analysis.P
    n = len(ddf)
    ac, zf = cfg.analysis, dict(forces=analysis.counted, min_force=analysis.threshold)
    return {
        "image": fr.path, "frame": int(frame), "shape": list(fr.fringe_image.shape), "n_disks": n,
        "n_cut_disks": int(ddf.cut.sum()), "n_contacts": int(len(ci)), "n_disk_contacts": int((cj >= 0).sum()),
        "n_wall_contacts": int((cj < 0).sum()), "n_candidates": int(len(cand.i)),
        "n_rejected_g2": int((~sig.valid).sum()), "n_dropped_model_check": solved.n_dropped,
        "Z": float(A.coordination(contacts, **zf)), "Z_no_rattlers": float(A.coordination(
            contacts, exclude_rattlers=True, min_contacts=ac.rattler_min_contacts, **zf)),
        "Z_all_contacts": float(A.coordination(contacts)), "n_touching": int(np.sum(touch)),
        "z_force_threshold": {"value": ac.z_force_threshold, "units": ac.z_force_units,
                              "force_N": float(analysis.threshold), "significance": ac.z_significance},
        "n_rattlers": int(rat.sum()), "P": float(np.nanmean(P)) if n else float("nan"),
        "fit_correlation": corr, "two_sided_disagreement": solved.two_sided, "mode": solved.mode,
        "model_terms": ["point_loads"] + (["contact_width"] if (solved.width or {}).get("used") else [])
        + (["illumination_plane"] if (solved.illumination or {}).get("used") else [])
        + (["halo"] if (solved.halo or {}).get("used") else []),
        "contact_width": solved.width, "illumination": solved.illumination, "halo": solved.halo,
        "status_counts": {str(k): int(v) for k, v in zip(*np.unique(res.status, return_counts=True))},
        "median_rms": float(np.median(res.rms)) if n else float("nan"),
        "polariscope": pol or {"setting": cfg.optics.polariscope, "chosen": cfg.optics.polariscope},
        "noise_model": {"quantisation_sigma": float(fr.noise_step), "jpeg": bool(fr.jpeg),
                        "median_noise": float(np.median(res.noise)) if n else float("nan")},
        "unloaded_residual": unloaded,
        **_bounds_summary(res, contacts, cfg.solver),
        "radius_ranges": ranges, "walls": list(walls) if walls is not None else None,
        "contact_gap_correction_px": float(dr),
        "g2_noise": sig.noise_g2, "g2_threshold_force_N": sig.f_threshold, "warm": _warm_counts(solved, seeded),
        "timings_s": timings, "settings": cfg.to_mapping(), "version": __version__,
    }


def _warm_counts(solved, seeded: bool) -> dict:
    """summary.json's ``warm`` entry: how the frame used the previous one."""
    from photojax.inverse.result import StartKind

    st = np.asarray(solved.start) if solved.start is not None else np.zeros(0, int)
    count = lambda k: int((st == k).sum())
    return {"detection_seeded": bool(seeded), "disks_warm": count(StartKind.WARM),
            "disks_cold": count(StartKind.COLD), "disks_refitted_cold": count(StartKind.REFIT),
            "disks_retried": count(StartKind.RETRY)}


class Prepared(NamedTuple):
    """A frame after the stages before the solve (:func:`prepare_image`): its config, the
    loaded frame, what detection and the contact stage found, the fit's disks (radii grown by
    the contact-gap correction) and config, the warm start and the stage timer."""

    cfg: Config
    fr: Any
    found: _Found  #: ``solved``, ``corr`` and ``touch`` still None
    cand: tuple  #: the contact list ``(ci, cj, cb)``
    touch: tuple  #: (C,) bool each: contacts that touch, contacts G^2 validated
    disks_det: Disks
    disks: Disks
    cfg_fit: Config
    warm: Any
    stage: _Timer


def prepare_image(image, config: Config | dict | None = None, *, frame: int = 1, progress=None, centers=None,
                  disk_image=None, previous=None, **overrides) -> Prepared:
    """The stages of :func:`solve_image` before the solve: load, detect, contacts (same
    arguments)."""
    from photojax.inverse.plan import check_blur

    cfg = _config(config, overrides)
    runtime.preimport()
    stage = _Timer(progress)
    fr = _load(image, cfg, disk_image)
    stage("load")
    warm = None
    if previous is not None:
        from photojax.series.warm import WarmStart

        warm = WarmStart.from_frame(previous)
    ddf, ranges, walls = _detect(fr, cfg, centers, warm)
    check_blur(ddf["r"].to_numpy(float), cfg.optics.blur_sigma_px)  # before the contacts' forward model
    stage("detect")
    cand_kept, touch, sig, cand, dr = _contacts(fr, ddf, cfg, walls)
    stage("contacts")
    # "auto": the fringe image's dtype (float32 from load_frame)
    dtype = fr.fringe_image.dtype if cfg.solver.dtype == "auto" else np.dtype(cfg.solver.dtype)
    disks_det = Disks(ddf[["x", "y"]].to_numpy(dtype), ddf["r"].to_numpy(dtype))
    # the fit's disks: radii grown by the contact-gap correction (contact points where the
    # disks touch), the fitted pixel domain unchanged (the rim band grows by the same amount)
    disks = Disks(disks_det.centers, (ddf["r"].to_numpy(float) + dr).astype(dtype))
    cfg_fit = cfg.replace(solver=cfg.solver.replace(rim_px=cfg.solver.rim_px + dr))
    seeded = warm is not None and len(warm.disks) > 0 and centers is None and not cfg.detect.centers
    pol = None
    if cfg.optics.polariscope == "auto":
        from photojax.pipeline.polariscope import choose_polariscope

        pol = choose_polariscope(fr.fringe_image.astype(dtype), disks, cand_kept, cfg_fit, noise_model(fr))
        cfg_fit = cfg_fit.replace(optics={"polariscope": pol["chosen"]})
        stage("polariscope")
    found = _Found(ddf, ranges, walls, sig, cand, dr, None, None, frame, None, seeded, pol)
    return Prepared(cfg, fr, found, cand_kept, touch, disks_det, disks, cfg_fit, warm, stage)


def _fit_args(prep: Prepared):
    """The solve stage's image (in the fit's dtype), disks, contact list and config."""
    return prep.fr.fringe_image.astype(prep.disks.radii.dtype), prep.disks, prep.cand, prep.cfg_fit


def noise_model(fr):
    """The :class:`~photojax.inverse.noise.NoiseModel` of a loaded frame: its quantisation
    step and whether the file is a JPEG."""
    from photojax.inverse.noise import NoiseModel

    return NoiseModel(float(getattr(fr, "noise_step", 0.0)), bool(getattr(fr, "jpeg", False)))


def fit_problem(prep: Prepared):
    """The solve stage's first (independent) fit of a prepared frame as a
    :class:`~photojax.inverse.batch.FrameProblem` (:func:`photojax.pipeline.refit.independent_problem`),
    e.g. for :func:`photojax.inverse.batch.fit_frames` with settings
    ``prep.cfg_fit.solver.replace(newton3=False)``."""
    from photojax.pipeline.refit import independent_problem

    img, disks, cand, cfg_fit = _fit_args(prep)
    return independent_problem(img, disks, cand, cfg_fit, prep.warm, noise_model(prep.fr))


def finish_image(prep: Prepared, first=None) -> FrameResult:
    """The solve stage (``first``: its first fit, done elsewhere, e.g. batched with other
    frames; :func:`fit_problem`), analysis and the summary of a prepared frame."""
    from photojax.pipeline.refit import solve_contacts

    cfg, fr, stage = prep.cfg, prep.fr, prep.stage
    img, disks, cand, cfg_fit = _fit_args(prep)
    touch = prep.touch
    solved = solve_contacts(img, disks, cand, cfg_fit.optics.optics(), cfg_fit, prep.warm, keep=touch[0],
                            visible=touch[1], first=first, noise=noise_model(fr))
    stage("solve")
    analysis = _analysis(disks, solved, prep.found.walls, fr.fringe_image.shape, cfg)
    ddf = prep.found.ddf
    ddf_out, cdf = _tables(ddf, solved, analysis, prep.found.frame, cfg.solver)
    fitted, corr = _fitted(fr, disks, prep.disks_det, solved, cfg_fit.optics.optics())
    unloaded = unloaded_residual(fr.fringe_image, fitted, disks, solved.fit)
    stage("analysis")
    found = prep.found._replace(solved=solved, corr=corr, touch=touch[0], unloaded=unloaded)
    summary = _summary(fr, cfg, found, analysis, stage.timings)
    stage.timings["total"] = time.perf_counter() - stage.t0
    return FrameResult(ddf_out, cdf, fitted, fr.fringe_image, summary, prep.found.walls, solved.fit,
                       (disks, solved.contacts))


def solve_image(image, config: Config | dict | None = None, *, frame: int = 1, progress=None, centers=None,
                disk_image=None, previous=None, **overrides) -> FrameResult:
    """Solve one photograph (path or array): :func:`prepare_image` then :func:`finish_image`.

    Args:
      image: path, or an array (H, W) / (H, W, 3) RGB.
      config: a :class:`~photojax.pipeline.config.Config`, or a nested dict
        ``{section: {key: value}}`` validated into one (e.g. from
        :func:`~photojax.pipeline.config.load_config`); default: the defaults.
      frame: frame number written into the contacts table.
      progress: optional tqdm bar updated by stage.
      centers: optional DataFrame ``x, y, r`` (0-based px) of user centres.
      disk_image: optional separate unpolarised image (path or array) for the centres
        (overrides ``image.centers_image``).
      previous: optional previous frame of a series (its :class:`FrameResult` or a
        :class:`photojax.series.WarmStart`): detection is seeded from its disks (unless
        ``centers`` are given) and the force fit warm-started from its forces.
      overrides: ``section__key=value`` shortcuts, e.g. ``solver__newton3=False``.
    """
    return finish_image(prepare_image(image, config, frame=frame, progress=progress, centers=centers,
                                      disk_image=disk_image, previous=previous, **overrides))
