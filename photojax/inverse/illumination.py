"""Refit of a frame with each disk's brightness a plane over the disk (uneven lighting, vignetting).

The force fit's model has one brightness ``I0`` per disk; under vignetting or uneven light the
fringe brightness changes across a disk, and a scalar ``I0`` trades the change off against the
forces. The illumination term replaces it by the plane

    I = I0 (1 + gx x / R + gy y / R) s2(phi) + bg

(``(x, y)`` the pixel offset from the disk centre, px; optionally, ``illumination_background``,
the background also a plane ``bg + bx x / R + by y / R``): two (four) more parameters per disk
(:class:`~photojax.inverse.model.ModelSpec` ``illum``). As the finite-width refit
(:mod:`photojax.inverse.width`), it is a Levenberg-Marquardt refit of every disk from the
independent fit's answer (the planes started at 0) on the same pixels, with the contact arcs
where the width term is used; the same refit without the planes, with the same LM budget, gives
the cost the evidence compares with (:func:`photojax.inverse.selection.evidence`: the BIC with
two or four parameters per disk with data). ``"auto"`` keeps the planes when
``delta_BIC < -illumination_evidence n_disks`` (the disks with data): a threshold per disk,
since the residual is mostly smooth model error, correlated over many pixels, which the BIC's
``ln n`` per parameter undercounts. Measured on evenly lit frames (the default 200 is above
them all): point-load frames of 4 disks (2 x 2 sub-pixel rendering, noise 0.01), largest drop
per disk 23 at 1.5-4 rim fringes and 11 at 5-10 (20 frames each); synthetic packings
(:func:`photojax.synthetic.packing_frame`, 12-16 disks, blur 0.8 px, per-disk brightness and
background spreads, no vignetting, 1 fringe force), 131 (11 frames: a few disks, next to
brighter neighbours, gain most). Under lighting gradients: a plane of 0.04 per R lowered it by
530 per disk at 1.5-3 fringes; the packings under the camera's vignetting 0.7 by 9000.
Where the frame's blur is modelled exactly (``blur_model``), ``"auto"`` leaves the planes off:
the refit's local blur model is the less accurate there (measured at blur 1 px, R 30-36 px:
median force error 0.23 % against 0.016 %); ``"plane"`` refits anyway. A disk whose plane
refit ends above its plain refit keeps the plain one (the models are nested: that is the LM's
path, not the data), as does one whose brightness runs away (:data:`I0_LIMIT`).

Both refits model blur with the local plane-wave model (:func:`photojax.inverse.model.blur_contrast`)
and add the pixels' own area to the camera blur (:data:`PIXEL_SIGMA`, in quadrature): a camera
pixel averages the fringes over its area, a loss of contrast where the fringes are dense which,
unmodelled, the plane partly absorbs (measured on point-load frames rendered with 2 x 2
sub-pixel samples, 1.5-4 and 5-10 rim fringes: without the pixel area the plane was selected on
18 of 20 and 12 of 12 frames (BIC alone), median fitted gradient 0.012 and 0.077 per R; with
it 0.002 and 0.004).
"""
from __future__ import annotations

import time

import numpy as np

from photojax.inverse.model import plane_gradient, plane_parameters
from photojax.inverse.result import FitResult, finalize

#: sigma (px) of a pixel's area (a 1-px box: 1 / sqrt(12)), added in quadrature to the camera blur in the refit
PIXEL_SIGMA = 12.0 ** -0.5
#: a disk's plane refit is discarded (the plain one kept) where its I0 exceeds this many times the
#: plain refit's or the image's estimate (measured: one disk of a frame fitted in the wrong
#: polariscope ran to I0 = 2e5, the others 0.01-0.15)
I0_LIMIT = 4.0

__all__ = ["I0_LIMIT", "PIXEL_SIGMA", "carry_planes", "illuminated", "n_params", "pixel_area", "refit_planes",
           "select_illumination"]


def n_params(settings) -> int:
    """Illumination parameters per disk: 2 (brightness plane), 4 with ``illumination_background``."""
    return 4 if settings.illumination_background else 2


def pixel_area(prob):
    """The width problem ``prob`` with the pixels' own area added to its blur
    (:data:`PIXEL_SIGMA` in quadrature): the blur every refit with planes models."""
    b = float(np.hypot(prob.plan.blur, PIXEL_SIGMA))
    return prob._replace(plan=prob.plan._replace(blur=b), spec=prob.spec._replace(blur=b))


def carry_planes(prob, planes, settings):
    """The width problem ``prob`` (:class:`~photojax.inverse.width.WidthProblem`) refitted
    with a fit's illumination ``planes`` (N, 2 or 4) as the start of its plane parameters
    (``gx, gy`` through :func:`~photojax.inverse.model.plane_parameters`), with
    :func:`pixel_area`: a later term's refit keeps the planes the frame selected."""
    q = np.array(planes, float)
    q[:, :2] = plane_parameters(q[:, :2], float(settings.illumination_max_gradient))
    return pixel_area(prob)._replace(p0=np.concatenate([prob.p0, q], -1))


def plane_values(rec, M: int, settings) -> np.ndarray:
    """The planes (N, 2 or 4) ``gx, gy(, bx, by)`` of a refit record's parameters after the
    ``M`` force coordinates, ``I0`` and ``bg``."""
    q = rec["params"][:, M + 2:].astype(float)
    q[:, :2] = np.asarray(plane_gradient(q[:, :2], float(settings.illumination_max_gradient)))
    return q


def refit_planes(prob, a, settings, illum: int):
    """Refit every disk of the width problem ``prob``
    (:class:`~photojax.inverse.width.WidthProblem`) at arc half-lengths ``a`` (N, K) px with
    and without ``illum`` plane parameters, ``settings.max_steps`` LM steps each from its start.

    Returns ``(result, planes, cost, cost0, npix)``: the plane refit's :class:`FitResult`
    (disks whose plane refit ends above their plain one, or whose I0 runs away, take the plain
    one, planes 0),
    ``planes`` (N, illum) ``gx, gy(, bx, by)`` (relative brightness change, and background
    change in image units, from the centre to the rim), the plane and plain costs (N,) and
    the fitted pixels (N,)."""
    from photojax.inverse.width import frame_fit, solve_variants

    rec, rec0 = solve_variants(prob, a, np.arange(prob.plan.n), settings.max_steps, settings, (illum, 0))
    M = prob.B.shape[-1]
    # NaN cost, or a brightness run away (I0 against a near-zero phase): the plain refit
    I0, I0_plain = np.abs(rec["params"][:, M]), np.abs(rec0["params"][:, M])
    worse = ~(rec["cost"] <= rec0["cost"]) | ~(I0 <= I0_LIMIT * np.maximum(I0_plain, prob.pix.I0est))
    planes = np.where(worse[:, None], 0.0, plane_values(rec, M, settings))
    keep = {"params": rec["params"][:, :M + 2], "covariance": rec["covariance"][:, :M + 2, :M + 2]}
    keep |= {k: rec[k] for k in ("cost", "status", "iterations")}
    for k in keep:
        sel = worse.reshape((-1,) + (1,) * (np.ndim(keep[k]) - 1))
        rec0_k = rec0[k][:, :M + 2, :M + 2] if k == "covariance" else rec0[k]
        keep[k] = np.where(sel, rec0_k, keep[k])
    fit = frame_fit(prob, keep)
    res = finalize(prob.plan, prob.pix, fit, prob.A)._replace(illumination=planes)
    return res, planes, keep["cost"].astype(float), rec0["cost"].astype(float), fit.npix


def select_illumination(image, scene, settings, fit: FitResult, noise=None, arcs=None):
    """The frame's fit with or without the illumination planes, and the evidence.

    Args:
      image: (H, W) the fitted fringe image.
      scene: ``(disks, contacts, optics)`` of ``fit``.
      settings: :class:`~photojax.inverse.settings.SolveSettings` (``illumination``,
        ``illumination_background``, ``illumination_evidence``).
      fit: the independent :class:`FitResult` (point loads, or the width refit's).
      noise: image noise sigma or :class:`~photojax.inverse.noise.NoiseModel` (as the fit's).
      arcs: the contacts' :class:`~photojax.forward.stress.ArcLoad` where the width term is
        used (None: point loads).

    Returns:
      ``(result, evidence)``: ``fit`` itself unless the term is used (then the refit, its
      ``illumination`` (N, 2 or 4) the planes); ``evidence`` (for ``summary.json``): ``mode``,
      ``used``, ``parameters`` (per disk), ``delta_bic``, ``threshold``, ``rss_ratio``, ``n_pixels``,
      ``median_gradient`` (median ``sqrt(gx^2 + gy^2)`` over the disks with data), ``time_s``;
      or ``skipped`` (why "auto" did not try).
    """
    from photojax.inverse.plan import blur_plan
    from photojax.inverse.selection import evidence
    from photojax.inverse.width import width_problem

    mode = settings.illumination
    ev = {"mode": mode, "used": False}
    if mode == "off":
        return fit, ev
    R = np.asarray(scene[0].radii, float)
    if mode == "auto" and blur_plan(R, settings, float(scene[2].blur_sigma_px), len(R))[0]:
        return fit, ev | {"skipped": "exact blur model (the refit's local blur model is the less accurate there)"}
    t0 = time.perf_counter()
    illum = n_params(settings)
    prob = pixel_area(width_problem(image, scene, settings, fit, noise))  # see the module docstring
    a = np.zeros_like(prob.fk) if arcs is None else np.broadcast_to(np.asarray(arcs.half_width, float),
                                                                    prob.fk.shape)
    res, planes, cost, cost0, npix = refit_planes(prob, a, settings, illum)
    ok = npix > 0
    threshold = float(settings.illumination_evidence) * int(ok.sum())
    ev |= evidence(cost, cost0, npix, illum * int(ok.sum()), threshold, mode == "plane", disk_extra=illum,
                   disk_threshold=float(settings.illumination_evidence)) | {"threshold": threshold}
    ev |= {"parameters": illum, "median_gradient": float(np.median(np.hypot(planes[ok, 0], planes[ok, 1])))
           if ok.any() else 0.0, "time_s": time.perf_counter() - t0}
    return (res._replace(start=fit.start), ev) if ev["used"] else (fit, ev)


def illuminated(fitted, disks, background, planes):
    """The rendered fit ``fitted`` (H, W) (``I0 s2 + bg`` per disk, :func:`photojax.forward.render.render`)
    with each disk's planes (N, 2 or 4) applied inside it:
    ``(1 + g . u)(I - bg) + bg (+ b . u)``, ``u = (x, y) / R``. Exact without blur; with a camera
    blur the blurred product is approximated by the product (the planes vary over R, the blur
    over a few px). Returns a new float array."""
    from photojax.forward.render import disk_pixels

    out = np.array(fitted, dtype=float)
    planes = np.asarray(planes, float)
    pix = disk_pixels(disks, out.shape)
    c, r = np.asarray(disks.centers, float), np.asarray(disks.radii, float)
    bg = np.broadcast_to(np.asarray(background, float), r.shape)[:, None]
    v = pix.valid
    rows, cols = np.where(v, pix.rows, 0), np.where(v, pix.cols, 0)
    u, w = (cols - c[:, :1]) / r[:, None], (rows - c[:, 1:]) / r[:, None]
    new = (1.0 + planes[:, :1] * u + planes[:, 1:2] * w) * (out[rows, cols] - bg) + bg
    if planes.shape[1] == 4:
        new = new + planes[:, 2:3] * u + planes[:, 3:4] * w
    out[rows[v], cols[v]] = new[v]
    return out
