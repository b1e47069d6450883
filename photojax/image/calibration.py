"""Calibration: the material fringe value from a known load, and force laws.

Only ``f / (f_sigma * m_per_px)`` is visible in an image, so absolute forces need a
calibration. :func:`calibrate` fits ``f_sigma`` (and ``I0``, ``background`` and the blur
width) to an image of one or more disks under known loads, through the same forward model
and the shared least squares (:func:`photojax.inverse.lsq.least_squares`), with intervals. The
``photojax calibrate`` subcommand writes the result into a config file ``photojax solve``
reads.

Force laws (the supplement's Fig. S1): :func:`fit_power_law` (``F = a delta^b``) and
:func:`fit_linear_law` (``F = c (delta - delta0)``), with intervals, via
:func:`photojax.inverse.lsq.fit_curve`.
"""
from __future__ import annotations

import math
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from photojax.forward.blur import gaussian_blur
from photojax.forward.optics import photoelastic_intensity
from photojax.forward.stress import stress
from photojax.image.settings import CALIBRATION_PARAMS, CalibrationSettings
from photojax.inverse.lsq import confidence_interval, fit_curve, least_squares
from photojax.scene import Contacts, Disks, Forces, Optics, validate_scene

PARAMS = CALIBRATION_PARAMS
_BLUR_RADIUS = 10  # px: kernel half-width of the differentiable blur (sigma <= ~3 px)
_MIN_BLUR = 0.05  # px: the blur width is held above this (the kernel stays finite)


class Calibration(NamedTuple):
    """Result of :func:`calibrate`.

    Attributes:
      values: dict name -> fitted value (``f_sigma`` N/m, ``I0``, ``background``,
        ``blur_sigma_px``); fixed parameters keep their input values.
      stderr: dict name -> one-sigma standard error (0 for fixed ones).
      interval: dict name -> (lo, hi) at ``level``.
      level: confidence level of the intervals.
      rms: rms intensity residual; n_pixels: pixels fitted; status: fit status code.
      optics: the input optics with the fitted ``f_sigma`` and ``blur_sigma_px``.
    """

    values: dict
    stderr: dict
    interval: dict
    level: float
    rms: float
    n_pixels: int
    status: int
    optics: Optics


def _model_image(theta, args, cfg):
    """theta = [log f_sigma, I0, background, blur]; model of the crop (h, w)."""
    polariscope, use_blur, m_per_px = cfg
    pts, R, f, alpha, beta, mask, owner, shape = (args["pts"], args["R"], args["f"], args["alpha"], args["beta"],
                                                  args["mask"], args["owner"], args["shape"])
    fs = jnp.exp(theta[0])
    I0, bg = theta[1], theta[2]

    def one(p, r, f_, a_, b_, m_):
        sxx, syy, sxy = stress(p, r, f_, a_, b_, m_, m_per_px)
        return photoelastic_intensity(sxx, syy, sxy, fs, 1.0, 0.0, polariscope)

    s2 = jax.vmap(one)(pts, R, f, alpha, beta, mask)  # (N, P) for every disk at every crop pixel
    inside = owner >= 0
    img = jnp.where(inside, jnp.take_along_axis(s2, jnp.maximum(owner, 0)[None], 0)[0], 0.0)
    img = I0 * img + bg
    img = img.reshape(shape.shape)
    if use_blur:
        img = gaussian_blur(img, jnp.maximum(theta[3], _MIN_BLUR), _BLUR_RADIUS)
    return img.reshape(-1)


def _residual(cfg, theta, args):
    m = _model_image(theta, args, cfg)
    return jnp.where(args["use"], m - args["y"], 0.0), args["use"]


def calibrate(image, disks: Disks, contacts: Contacts, forces: Forces, optics: Optics | None = None,
              settings: CalibrationSettings = CalibrationSettings()) -> Calibration:
    """Fit ``f_sigma`` (and ``I0``, ``background``, blur) to disks under known loads.

    The model, on a crop around the disks, is ``I = I0 * s(x; f_sigma) + background``
    blurred by a Gaussian of width ``blur_sigma_px``, where ``s`` is the photoelastic
    intensity (:func:`photojax.forward.optics.photoelastic_intensity`) of the Flamant stress
    of the known loads; pixels near the rims and the contacts are left out.

    Args:
      image: (H, W) photoelastic intensity.
      disks, contacts, forces: the loaded disks and their known contact forces (N).
      optics: starting values (``f_sigma`` is also the centre of the start grid),
        ``m_per_px`` and polariscope.
      settings: ``fit`` (parameters to fit, a subset of ``f_sigma, I0, background,
        blur_sigma_px``), ``exclusion_px`` (radius excluded around each contact, ``"auto"``:
        ``max(3, 0.12 R)``), ``level``, ``max_steps``, and the start: the best of ``grid``
        values of ``f_sigma`` in ``[f_sigma / span, f_sigma * span]`` (I0 and background
        solved linearly) (:class:`CalibrationSettings`). Parameters not in ``fit`` keep
        their ``optics`` values exactly (a fixed ``f_sigma`` skips the start grid; a fitted
        blur starts at ``max(blur_sigma_px, 0.5)`` px). With ``check`` (the default), the
        result goes through :func:`check_calibration`.

    Returns:
      :class:`Calibration`.

    Raises:
      ValueError: bad inputs, no start with a positive ``I0``, or (``check``) a fit that is
        refused by :func:`check_calibration`.
    """
    optics = optics or Optics()
    validate_scene(disks, contacts, forces, optics)
    fit = settings.fit
    img = np.asarray(image, np.float64)
    if img.ndim != 2 or img.size == 0:
        raise ValueError(f"image must be a non-empty 2-D array, got shape {img.shape}")
    dt = jnp.float64 if jax.dtypes.canonicalize_dtype(np.float64) == jnp.float64 else jnp.float32
    exclusion = None if settings.exclusion_px == "auto" else settings.exclusion_px
    args, use, y = _crop_problem(img, disks, contacts, forces, exclusion, dt)
    use_blur = "blur_sigma_px" in fit or optics.blur_sigma_px > 0
    cfg = (optics.polariscope, bool(use_blur), float(optics.m_per_px))
    # a fitted blur starts at 0.5 px at least (a zero start has a zero gradient); a fixed one
    # keeps its value
    blur0 = (max(optics.blur_sigma_px, 0.5) if "blur_sigma_px" in fit else optics.blur_sigma_px) if use_blur else 0.0
    best = _start_grid(jax.jit(partial(_model_image, cfg=cfg)), args, y, use, optics, settings, blur0)
    theta0 = np.array([math.log(best[1]), best[2], best[3], blur0])
    pm = np.array(["f_sigma" in fit, "I0" in fit, "background" in fit, "blur_sigma_px" in fit and use_blur])
    res = least_squares(partial(_residual, cfg), jnp.asarray(theta0, dt)[None],
                        jax.tree_util.tree_map(lambda a: a[None], args), param_mask=jnp.asarray(pm)[None],
                        max_steps=settings.max_steps)
    cal = _calibration(res, pm, int(use.sum()), optics, settings.level, use_blur)
    if settings.check:
        check_calibration(cal, disks, fit)
    return cal


def _crop_problem(img, disks: Disks, contacts: Contacts, forces: Forces, exclusion_px, dt):
    """The fit's data on a crop around the disks: the model's arguments (pixel offsets from
    each centre, loads, pixel owners, observed intensities, the fitted pixels) and the
    fitted-pixel mask ``use`` (P,): inside a disk away from its rim and contacts, plus a
    background ring; and the crop's intensities (P,) float64."""
    c = np.asarray(disks.centers, float)
    R = np.asarray(disks.radii, float)
    H, W = img.shape
    pad = _BLUR_RADIUS + 2
    x0 = max(int(np.floor((c[:, 0] - R).min())) - pad, 0)
    x1 = min(int(np.ceil((c[:, 0] + R).max())) + pad + 1, W)
    y0 = max(int(np.floor((c[:, 1] - R).min())) - pad, 0)
    y1 = min(int(np.ceil((c[:, 1] + R).max())) + pad + 1, H)
    if x1 <= x0 or y1 <= y0:
        raise ValueError("the disks lie outside the image")
    crop = img[y0:y1, x0:x1]
    yy, xx = np.mgrid[y0:y1, x0:x1]
    xx, yy = xx.ravel().astype(float), yy.ravel().astype(float)
    n = len(R)
    dx = xx[None] - c[:, 0, None]
    dy = yy[None] - c[:, 1, None]
    rr = np.hypot(dx, dy)
    ins = rr < R[:, None]
    owner = np.where(ins.any(0), np.argmax(ins, 0), -1)
    beta = np.asarray(contacts.beta, float)
    mask = np.asarray(contacts.mask, bool)
    ex = np.maximum(3.0, 0.12 * R) if exclusion_px is None else np.full(n, float(exclusion_px))
    near = np.zeros(xx.shape, bool)
    for i in range(n):
        for k in np.flatnonzero(mask[i]):
            px = c[i, 0] + R[i] * np.cos(beta[i, k])
            py = c[i, 1] + R[i] * np.sin(beta[i, k])
            near |= np.hypot(xx - px, yy - py) < ex[i] + 2.0
    rim_ok = np.min(np.abs(rr - R[:, None]), 0) > 2.0
    use = rim_ok & ~near & (owner >= 0)
    use |= (owner < 0) & (np.min(rr - R[:, None], 0) < 8.0) & rim_ok
    args = {"pts": jnp.asarray(np.stack([dx, dy], -1), dt), "R": jnp.asarray(R, dt),
            "f": jnp.asarray(forces.f, dt), "alpha": jnp.asarray(forces.alpha, dt), "beta": jnp.asarray(beta, dt),
            "mask": jnp.asarray(mask), "owner": jnp.asarray(owner), "shape": jnp.zeros(crop.shape, dt),
            "y": jnp.asarray(crop.ravel(), dt), "use": jnp.asarray(use)}
    return args, use, crop.ravel()


def _start_grid(model_fn, args, y, use, optics: Optics, settings: CalibrationSettings, blur0: float):
    """The start of the fit: ``(cost, f_sigma, I0, background)`` of the best of
    ``settings.grid`` log-spaced ``f_sigma`` values (the start value alone when ``f_sigma`` is
    held fixed), with the fitted ones of I0 and background solved linearly (the others held
    at their start values).

    Raises:
      ValueError: no start value gives a positive ``I0`` (the model shows no fringes there).
    """
    dt = args["y"].dtype
    fit = settings.fit
    fs_grid = (optics.f_sigma * np.geomspace(1 / settings.span, settings.span, settings.grid) if "f_sigma" in fit
               else [optics.f_sigma])
    best = (np.inf, optics.f_sigma, optics.I0, optics.background)
    for fs in fs_grid:
        s2 = np.asarray(model_fn(jnp.asarray([math.log(fs), 1.0, 0.0, blur0], dt), args))[use]
        I0, bg = _linear_start(s2, y[use], optics, fit)
        cost = float(np.sum((I0 * s2 + bg - y[use]) ** 2))
        if cost < best[0] and I0 > 0:
            best = (cost, fs, I0, bg)
    if not np.isfinite(best[0]):
        raise ValueError(
            f"calibration: no start f_sigma in [{fs_grid[0]:.4g}, {fs_grid[-1]:.4g}] N/m gives a model with a "
            "positive I0 (the model image is flat or anti-correlated with the photograph); check the load "
            "(--load, N) and its axis (--angle), the starting optics.f_sigma, or widen calibrate.span")
    return best


def _linear_start(s, y, optics: Optics, fit):
    """``(I0, background)`` minimising ``|I0 s + background - y|^2`` over the fitted ones of
    the two (the others at their ``optics`` values); ``s``, ``y`` (P,)."""
    I0, bg = optics.I0, optics.background
    cols = [c for c, on in ((s, "I0" in fit), (np.ones_like(s), "background" in fit)) if on]
    if not cols:
        return I0, bg
    rhs = y - (0.0 if "I0" in fit else I0 * s) - (0.0 if "background" in fit else bg)
    sol, *_ = np.linalg.lstsq(np.stack(cols, -1), rhs, rcond=None)
    sol = list(sol)
    I0 = float(sol.pop(0)) if "I0" in fit else I0
    bg = float(sol.pop(0)) if "background" in fit else bg
    return I0, bg


def _calibration(res, pm, npx: int, optics: Optics, level: float, use_blur: bool) -> Calibration:
    """:class:`Calibration` from the least-squares result ``res`` (parameters ``[log f_sigma,
    I0, background, blur]``, ``pm`` the fitted ones, ``npx`` pixels)."""
    p = np.asarray(res.params[0], float)
    se = np.asarray(res.stderr[0], float)
    lo, hi = confidence_interval(res, level)
    lo, hi = np.asarray(lo[0], float), np.asarray(hi[0], float)
    vals = {"f_sigma": math.exp(p[0]), "I0": p[1], "background": p[2], "blur_sigma_px": abs(p[3]) if use_blur else 0.0}
    stderr = {"f_sigma": math.exp(p[0]) * se[0], "I0": se[1], "background": se[2], "blur_sigma_px": se[3]}
    interval = {"f_sigma": (math.exp(lo[0]), math.exp(hi[0])), "I0": (lo[1], hi[1]), "background": (lo[2], hi[2]),
                "blur_sigma_px": (lo[3], hi[3])}
    start = {"f_sigma": optics.f_sigma, "I0": optics.I0, "background": optics.background,
             "blur_sigma_px": optics.blur_sigma_px}
    for k, on in zip(PARAMS, pm):
        if not on:  # held fixed: the input value exactly (not its float32 round trip)
            vals[k] = float(start[k])
            stderr[k] = 0.0
            interval[k] = (vals[k], vals[k])
    rms = float(np.sqrt(2 * float(res.cost[0]) / max(npx, 1)))
    new = optics._replace(f_sigma=vals["f_sigma"], blur_sigma_px=vals["blur_sigma_px"] if use_blur else
                          optics.blur_sigma_px)
    return Calibration(vals, stderr, interval, level, rms, npx, int(res.status[0]), new)


def check_calibration(cal: Calibration, disks: Disks, fit=PARAMS) -> None:
    """Refuse a calibration that cannot be trusted.

    A calibration is refused when the fit did not converge, when a value is not finite, when
    ``I0 <= 0``, when the blur width exceeds a quarter of the smallest disk radius ``R_min``,
    when a fitted parameter's standard error is zero or not finite, or absurdly large
    (``f_sigma``'s above ``f_sigma``, the blur's above ``R_min / 4``): the data do not
    constrain it; or when the ``f_sigma`` interval does not contain the estimate. Settings
    ``calibrate.check = false`` turns the check off.

    Args:
      cal: the result of :func:`calibrate`.
      disks: the disks it was fitted to (radii in px).
      fit: the names of the fitted parameters (the others were held fixed).

    Raises:
      ValueError: naming the cause and what to change.
    """
    from photojax.status import Status

    hint = ("check the load (--load, N) and its axis (--angle), the disks used (--centers), and the "
            "starting optics")
    v, se = cal.values, cal.stderr
    if cal.status != Status.CONVERGED:
        raise ValueError(f"calibration refused: the fit did not converge (status {Status.name(cal.status)}); raise "
                         f"calibrate.max_steps or {hint}")
    bad = [k for k in PARAMS if not math.isfinite(v[k])]
    if bad:
        raise ValueError(f"calibration refused: non-finite fitted values {bad}; {hint}")
    if v["I0"] <= 0:
        raise ValueError(f"calibration refused: the fitted I0 = {v['I0']:.4g} is not positive; {hint}")
    r_min = float(np.min(np.asarray(disks.radii, float)))
    if v["blur_sigma_px"] > r_min / 4:
        raise ValueError(f"calibration refused: the fitted blur_sigma_px = {v['blur_sigma_px']:.4g} px exceeds a "
                         f"quarter of the smallest disk radius ({r_min:.4g} px / 4): the model does not match the "
                         f"photograph; "
                         f"{hint}, or hold the blur fixed (--fix blur_sigma_px)")
    bad = [k for k in PARAMS if k in fit and not (math.isfinite(se[k]) and se[k] > 0)]
    too_big = {"f_sigma": se["f_sigma"] > v["f_sigma"], "blur_sigma_px": se["blur_sigma_px"] > r_min / 4}
    bad += [k for k, big in too_big.items() if k in fit and k not in bad and big]
    if bad:
        raise ValueError(f"calibration refused: the data do not constrain {bad} (standard error "
                         f"{', '.join(f'{se[k]:.3g}' for k in bad)}); {hint}, or hold them fixed (--fix)")
    lo, hi = cal.interval["f_sigma"]
    if "f_sigma" in fit and not lo < v["f_sigma"] < hi:
        raise ValueError(f"calibration refused: the f_sigma interval [{lo:.6g}, {hi:.6g}] does not contain the "
                         f"estimate {v['f_sigma']:.6g}; {hint}")


def diametral_load(n_disks: int, force, angle: float = np.pi / 2):
    """Contacts and Forces for a diametral load ``force`` (N, scalar or (N,)) along the
    axis at ``angle`` (rad, image coordinates; pi/2 = vertical) on every disk."""
    from photojax.scene import WALL, pad_contacts

    F = np.broadcast_to(np.asarray(force, float), (n_disks,))
    betas = [[angle, angle + np.pi]] * n_disks
    contacts, forces = pad_contacts(betas, [[WALL, WALL]] * n_disks, [[(f, 0.0), (f, 0.0)] for f in F])
    return contacts, forces


# --------------------------------------------------------------------------- force laws


class LawFit(NamedTuple):
    """A force-law fit: parameter values, standard errors, intervals, RMSE."""

    names: tuple
    params: np.ndarray
    stderr: np.ndarray
    interval: tuple
    rmse: float
    status: int

    def as_dict(self) -> dict:
        return {n: {"value": float(v), "stderr": float(s), "interval": [float(a), float(b)]}
                for n, v, s, a, b in zip(self.names, self.params, self.stderr, self.interval[0], self.interval[1])} | {
            "rmse": self.rmse}


def _power(x, p):
    return p[0] * jnp.power(jnp.maximum(x, 1e-300), p[1])


def _linear_offset(x, p):
    return p[0] * (x - p[1])


def _law(model, names, x, y, p0, sigma, level):
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    if x.shape != y.shape or x.ndim != 1 or len(x) < len(p0) + 1:
        raise ValueError(f"need 1-D delta and F of equal length > {len(p0)}, got {x.shape} and {y.shape}")
    res = fit_curve(model, x, y, np.asarray(p0, float), sigma=sigma, max_steps=200)
    lo, hi = confidence_interval(res, level)
    p = np.asarray(res.params[0], float)
    pred = np.asarray(model(jnp.asarray(x), jnp.asarray(p)))
    return LawFit(names, p, np.asarray(res.stderr[0], float), (lo[0], hi[0]),
                  float(np.sqrt(np.mean((pred - y) ** 2))), int(res.status[0]))


def fit_power_law(delta, F, *, sigma=None, level: float = 0.95) -> LawFit:
    """``F = a delta^b`` (delta > 0) with intervals; start from a log-log line fit."""
    d = np.asarray(delta, float)
    f = np.asarray(F, float)
    ok = (d > 0) & (f > 0)
    if ok.sum() < 3:
        raise ValueError("fit_power_law needs at least 3 points with delta > 0 and F > 0")
    b, la = np.polyfit(np.log(d[ok]), np.log(f[ok]), 1)
    return _law(_power, ("a", "b"), d, f, [math.exp(la), b], sigma, level)


def fit_linear_law(delta, F, *, sigma=None, level: float = 0.95) -> LawFit:
    """``F = c (delta - delta0)`` with intervals."""
    d = np.asarray(delta, float)
    f = np.asarray(F, float)
    c, b = np.polyfit(d, f, 1)
    return _law(_linear_offset, ("c", "delta0"), d, f, [c, -b / c if c != 0 else 0.0], sigma, level)

