"""Calibration: the material fringe value from known loads, and force laws.

Only ``f / (f_sigma * m_per_px)`` is visible in an image, so absolute forces need a
calibration. :func:`calibrate_loads` fits ``f_sigma`` jointly to one or several photographs of
disks under known loads (diametral, between platens), with the terms a real scene needs: the
fringe brightness ``I0`` as a plane over the disks (illumination), a background, the camera
blur and, when selected, a residual-stress halo (:func:`photojax.forward.stress.residual_halo`).
It scans ``f_sigma`` over decades on a log grid, refines the best decade, then runs the shared
least squares (:func:`photojax.inverse.lsq.least_squares`) with intervals, fits every load on
its own (``f_sigma`` free, the shared terms held) and tests the per-load estimates for
consistency. :func:`calibrate` is the one-photograph form. The ``photojax calibrate``
subcommand writes the result into a config file ``photojax solve`` reads.

Force laws (the supplement's Fig. S1): :func:`fit_power_law` (``F = a delta^b``) and
:func:`fit_linear_law` (``F = c (delta - delta0)``), with intervals, via
:func:`photojax.inverse.lsq.fit_curve`.
"""
from __future__ import annotations

import math
from functools import lru_cache, partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from photojax.forward.blur import gaussian_blur
from photojax.forward.optics import photoelastic_intensity
from photojax.forward.stress import ArcLoad, residual_halo, stress, stress_arc
from photojax.image.settings import CALIBRATION_PARAMS, CalibrationSettings
from photojax.inverse.lsq import confidence_interval, fit_curve, least_squares
from photojax.inverse.noise import noise_map
from photojax.scene import Contacts, Disks, Forces, Optics, validate_scene

PARAMS = CALIBRATION_PARAMS
#: the values a calibration reports (the fit names ``illumination`` and ``halo`` each stand for two)
VALUES = ("f_sigma", "I0", "background", "blur_sigma_px", "illum_x", "illum_y", "halo_K", "halo_p", "contact_width")
_OF_FIT = {"f_sigma": ("f_sigma",), "I0": ("I0",), "background": ("background",),
           "blur_sigma_px": ("blur_sigma_px",), "illumination": ("illum_x", "illum_y"), "halo": ("halo_K", "halo_p"),
           "contact_width": ("contact_width",)}
_MIN_BLUR = 0.05  # px: the blur width is held above this (the kernel stays finite)
_N_SHARED = 5  # theta = [log f_sigma, blur, halo k (K / f_sigma), halo p, width] + [I0, bg, ax, ay] per load
_ARC_NODES = 8  # quadrature nodes of a contact spread over an arc
_N_LOCAL = 4


class LoadImage(NamedTuple):
    """One photograph of disks under known loads.

    Attributes:
      image: (H, W) photoelastic intensity.
      disks: the loaded disks (centres and radii in px).
      contacts, forces: their contacts and known contact forces (N), e.g. from
        :func:`diametral_load`.
    """

    image: object
    disks: Disks
    contacts: Contacts
    forces: Forces


class Calibration(NamedTuple):
    """Result of :func:`calibrate` / :func:`calibrate_loads`.

    Attributes:
      values: dict name -> fitted value (:data:`VALUES`: ``f_sigma`` N/m, ``I0``,
        ``background`` (of the first photograph), ``blur_sigma_px``, ``illum_x``, ``illum_y``
        (relative brightness gradient per disk radius along x and y), ``halo_K`` (N/m) and
        ``halo_p``); fixed parameters keep their input values.
      stderr: dict name -> one-sigma standard error (0 for fixed ones).
      interval: dict name -> (lo, hi) at ``level``.
      level: confidence level of the intervals.
      rms: rms intensity residual; n_pixels: pixels fitted; status: fit status code.
      optics: the input optics with the fitted ``f_sigma`` and ``blur_sigma_px``.
      per_load: one dict per photograph: ``load`` (largest force, N), ``f_sigma``, ``stderr``,
        ``interval``, ``status`` of its own fit (shared terms held), and its ``I0``,
        ``background``, ``rms``, ``n_pixels``.
      consistency: ``chi2``, ``dof``, ``p_value`` of the per-load estimates around the joint
        value (standard errors widened by ``settings.consistency`` of f_sigma), ``spread``
        (max / min - 1) and ``consistent`` (bool; True for one photograph).
      noise: the photographs' noise (rms over them), from a 3x3 quadratic-residual filter
        (:func:`photojax.inverse.noise.noise_map`) on the disks' fitted pixels; a converged
        fit whose ``rms`` exceeds ``fail_factor sqrt(noise^2 + (model_error I0)^2)`` is
        ``failed``.
      binning: the factor the photographs were binned by before the fit (``settings.bin``);
        blur and contact width are reported in the input's pixels.
      scan: ``lo``, ``hi`` (N/m) of the coarse scan, ``best`` (its best value) and
        ``at_bound`` (the best lies at an end of the scan).
    """

    values: dict
    stderr: dict
    interval: dict
    level: float
    rms: float
    n_pixels: int
    status: int
    optics: Optics
    per_load: tuple = ()
    consistency: dict = {}
    scan: dict = {}
    noise: float = float("nan")
    binning: int = 1


class _Cfg(NamedTuple):
    """The static part of the model (hashable: the compiled residual is cached on it)."""

    polariscope: str
    use_blur: bool
    halo: bool
    width: bool
    m_per_px: float
    kernel: int


def _image_model(shared, local, a, cfg: _Cfg):
    """The model image (P,) of one photograph's crop: ``(I0 + ax xn + ay yn) s + bg`` blurred,
    ``s`` the polariscope law of the load stress (plus the halo) at every crop pixel."""
    fs = jnp.exp(shared[0])
    K, p = shared[2] * fs, jnp.maximum(shared[3], 0.1)

    def one(pt, r, f_, a_, b_, m_, w_):
        if cfg.width:  # half-width a = width sqrt(F / F_max) (Hertz)
            sxx, syy, sxy = stress_arc(pt, r, f_, a_, b_, m_, cfg.m_per_px, ArcLoad(jnp.abs(shared[4]) * w_, "hertz",
                                                                                         _ARC_NODES))
        else:
            sxx, syy, sxy = stress(pt, r, f_, a_, b_, m_, cfg.m_per_px)
        if cfg.halo:
            hxx, hyy, hxy = residual_halo(pt, r, K, p)
            sxx, syy, sxy = sxx + hxx, syy + hyy, sxy + hxy
        return photoelastic_intensity(sxx, syy, sxy, fs, 1.0, 0.0, cfg.polariscope)

    s2 = jax.vmap(one)(a["pts"], a["R"], a["f"], a["alpha"], a["beta"], a["mask"], a["wscale"])  # (N, P)
    owner = a["owner"]
    s = jnp.where(owner >= 0, jnp.take_along_axis(s2, jnp.maximum(owner, 0)[None], 0)[0], 0.0)
    img = (local[0] + local[2] * a["xn"] + local[3] * a["yn"]) * s + local[1]
    if cfg.use_blur:
        sig = jnp.clip(shared[1], _MIN_BLUR, cfg.kernel / 2.0)
        img = gaussian_blur(img.reshape(a["shape"].shape), sig, cfg.kernel).reshape(-1)
    return img


def _residual(cfg: _Cfg, theta, args):
    """Residuals of the joint fit: every photograph's fitted pixels, concatenated; ``args``
    stacked over the L photographs (padded to one crop shape), ``theta`` (4 + 4 L,)."""
    L = args["y"].shape[0]
    local = theta[_N_SHARED:].reshape(L, _N_LOCAL)
    m = jax.vmap(lambda lo, a: _image_model(theta[:_N_SHARED], lo, a, cfg))(local, args)
    return jnp.where(args["use"], m - args["y"], 0.0).reshape(-1), args["use"].reshape(-1)


@partial(jax.jit, static_argnums=2)
def _columns(shared, a, cfg: _Cfg):
    """The model is linear in ``[I0, bg, ax, ay]``: its four columns (4, P) at ``shared``."""
    return jax.vmap(lambda e: _image_model(shared, e, a, cfg))(jnp.eye(_N_LOCAL, dtype=a["y"].dtype))


def calibrate(image, disks: Disks, contacts: Contacts, forces: Forces, optics: Optics | None = None,
              settings: CalibrationSettings = CalibrationSettings()) -> Calibration:
    """Fit ``f_sigma`` (and ``I0``, background, blur, illumination) to one photograph of disks
    under known loads: :func:`calibrate_loads` with one :class:`LoadImage`.

    Args:
      image: (H, W) photoelastic intensity.
      disks, contacts, forces: the loaded disks and their known contact forces (N).
      optics: starting values, ``m_per_px`` and polariscope.
      settings: :class:`CalibrationSettings`.

    Returns:
      :class:`Calibration`.
    """
    return calibrate_loads([LoadImage(image, disks, contacts, forces)], optics, settings)


def calibrate_loads(loads, optics: Optics | None = None,
                    settings: CalibrationSettings = CalibrationSettings()) -> Calibration:
    """Fit one ``f_sigma`` jointly to photographs of disks under known loads.

    The model of each photograph, on a crop around its disks, is
    ``I = (I0 + ax xn + ay yn) s(x; f_sigma) + background`` blurred by a Gaussian of width
    ``blur_sigma_px``, with ``s`` the photoelastic intensity
    (:func:`photojax.forward.optics.photoelastic_intensity`) of the Flamant stress of the known
    loads plus, with ``halo`` fitted, the residual stress
    :func:`~photojax.forward.stress.residual_halo` ``(K, p)``; ``xn, yn`` are the pixel offsets
    from the crop centre in disk radii. ``f_sigma``, blur and halo are shared by all
    photographs (one disk, one camera); ``I0``, background and illumination are per photograph.
    Pixels near the rims and the contacts are left out.

    The start: ``f_sigma`` is scanned on a log grid (``settings.grid`` per decade) from where the
    largest load puts ``scan_fringes`` fringes at a disk centre down ``scan_decades`` decades
    (clipped to ``f_sigma_range``), with I0, background and illumination solved linearly; the
    best grid cell is refined twice; the halo (if fitted) starts from a small grid over ``K``
    and ``p``. Then Levenberg-Marquardt on all parameters, and each photograph on its own with
    the shared terms held (the per-load estimates and their consistency test).

    Args:
      loads: sequence of :class:`LoadImage` (one or several photographs; each of the same
        material).
      optics: starting values, ``m_per_px`` and polariscope (a fixed ``f_sigma`` skips the
        scan; a fitted blur starts at ``max(blur_sigma_px, 0.5)`` px).
      settings: :class:`CalibrationSettings`; with ``check`` (the default) the result goes
        through :func:`check_calibration`.

    Returns:
      :class:`Calibration`.

    Raises:
      ValueError: bad inputs, no start with a positive ``I0``, a scan range that is empty, or
        (``check``) a fit refused by :func:`check_calibration`.
    """
    optics = optics or Optics()
    loads = list(loads)
    if not loads:
        raise ValueError("calibrate_loads needs at least one photograph (LoadImage)")
    b = _bin_factor(loads, settings)
    if b > 1:  # fit the binned photographs, report in the input's pixels
        binned = [_binned(ld, b) for ld in loads]
        sub = settings.replace(contact_width=settings.contact_width / b,
                               exclusion_px=settings.exclusion_px if settings.exclusion_px == "auto" else
                               settings.exclusion_px / b)
        opt_b = optics._replace(m_per_px=optics.m_per_px * b, blur_sigma_px=optics.blur_sigma_px / b)
        cal = calibrate_loads(binned, opt_b, sub.replace(bin=1, check=False))
        return _unbinned(cal, b, optics, settings, loads)
    fit = settings.fit
    blur0 = _blur_start(optics, fit)
    width = "contact_width" in fit or settings.contact_width > 0
    cfg = _Cfg(optics.polariscope, blur0 > 0, "halo" in fit, width, float(optics.m_per_px),
               max(10, int(math.ceil(12 * max(blur0, 0.5)))))
    fmax = max(_largest_load(ld) for ld in loads)
    args = _padded([_problem(ld, optics, settings, cfg.kernel, fmax) for ld in loads])
    stacked = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *args)
    shared0 = np.array([math.log(optics.f_sigma), blur0, 0.0, settings.halo_p, settings.contact_width])
    scan = {"lo": optics.f_sigma, "hi": optics.f_sigma, "best": optics.f_sigma, "at_bound": False}
    if "f_sigma" in fit:
        scan = _scan(shared0, args, loads, optics, settings, cfg)
        shared0[0] = math.log(scan["best"])
    if cfg.halo or "contact_width" in fit:
        shared0 = _halo_start(shared0, args, [ld.disks for ld in loads], optics, settings, cfg)
    local0 = [_linear_start(np.asarray(_columns(jnp.asarray(shared0, a["y"].dtype), a, cfg)), a, optics, fit)[1]
              for a in args]
    theta0 = np.concatenate([shared0] + [np.asarray(l_) for l_ in local0])
    pm = _param_mask(fit, cfg, len(loads))
    res = _lsq(cfg, theta0[None], pm[None], jax.tree_util.tree_map(lambda a: a[None], stacked), settings.max_steps)
    noise = float(np.sqrt(np.mean(np.square(np.asarray(stacked["noise"], float)))))
    cal = _calibration(res, int(sum(int(np.sum(a["use"])) for a in args)), noise, optics, settings, cfg)
    per = _per_load(cfg, np.asarray(res.params[0], float), pm, stacked, settings, loads)
    cal = cal._replace(per_load=per, consistency=_consistency(cal, per, settings), scan=scan)
    if settings.check:
        check_calibration(cal, [ld.disks for ld in loads], fit, settings)
    return cal


def _bin_factor(loads, settings: CalibrationSettings) -> int:
    """The binning factor: ``settings.bin``, or (``"auto"``) the largest keeping every disk
    radius at 60 px or more."""
    if settings.bin != "auto":
        return max(int(settings.bin), 1)
    r_min = min(float(np.min(np.asarray(ld.disks.radii, float))) for ld in loads)
    return max(int(r_min // 60), 1)


def _binned(ld: LoadImage, b: int) -> LoadImage:
    """A photograph binned by ``b`` (pixel means, cv2's area interpolation on the whole blocks),
    its disks in binned pixels."""
    import cv2

    img = np.asarray(ld.image, np.float64)
    H, W = (img.shape[0] // b) * b, (img.shape[1] // b) * b
    out = cv2.resize(img[:H, :W], (W // b, H // b), interpolation=cv2.INTER_AREA)
    c = (np.asarray(ld.disks.centers, float) + 0.5) / b - 0.5
    return LoadImage(out, Disks(c, np.asarray(ld.disks.radii, float) / b), ld.contacts, ld.forces)


def _unbinned(cal: Calibration, b: int, optics: Optics, settings: CalibrationSettings, loads) -> Calibration:
    """A calibration of binned photographs in the input's pixels (blur and contact width times
    ``b``), checked against the input disks."""
    scale = {"blur_sigma_px": b, "contact_width": b}
    vals = {k: v * scale.get(k, 1) for k, v in cal.values.items()}
    se = {k: v * scale.get(k, 1) for k, v in cal.stderr.items()}
    iv = {k: (lo * scale.get(k, 1), hi * scale.get(k, 1)) for k, (lo, hi) in cal.interval.items()}
    for k, v in (("blur_sigma_px", optics.blur_sigma_px), ("contact_width", settings.contact_width)):
        if se[k] == 0.0:  # held: the input value exactly
            vals[k], iv[k] = float(v), (float(v), float(v))
    out = cal._replace(values=vals, stderr=se, interval=iv, binning=b,
                       optics=optics._replace(f_sigma=vals["f_sigma"], blur_sigma_px=vals["blur_sigma_px"]))
    if settings.check:
        check_calibration(out, [ld.disks for ld in loads], settings.fit, settings)
    return out


def _blur_start(optics: Optics, fit) -> float:
    """The blur the fit starts from: a fitted one at least 0.5 px (a zero start has a zero
    gradient), a fixed one its value (0: no blur in the model)."""
    if "blur_sigma_px" in fit:
        return max(float(optics.blur_sigma_px), 0.5)
    return float(optics.blur_sigma_px)


def _param_mask(fit, cfg: _Cfg, n_loads: int) -> np.ndarray:
    """Which entries of theta are fitted."""
    shared = ["f_sigma" in fit, "blur_sigma_px" in fit and cfg.use_blur, cfg.halo, cfg.halo, "contact_width" in fit]
    local = ["I0" in fit, "background" in fit, "illumination" in fit, "illumination" in fit]
    return np.array(shared + local * n_loads)


@lru_cache(maxsize=32)
def _residual_fn(cfg: _Cfg):
    """One residual callable per model configuration (the solver's compile cache is keyed on it)."""
    return partial(_residual, cfg)


def _lsq(cfg: _Cfg, theta0, pm, args, max_steps: int):
    """The batched least squares: theta0, pm (B, n); args with leading axes (B, L)."""
    return least_squares(_residual_fn(cfg), jnp.asarray(theta0, args["y"].dtype), args,
                         param_mask=jnp.asarray(pm), max_steps=max_steps)


def _largest_load(ld: LoadImage) -> float:
    """The largest contact force of a photograph (N)."""
    return float(np.max(np.where(np.asarray(ld.contacts.mask, bool), np.abs(np.asarray(ld.forces.f, float)), 0.0)))


def _problem(ld: LoadImage, optics: Optics, settings: CalibrationSettings, kernel: int, fmax: float):
    """The model's arguments for one photograph (its crop) and the crop's intensities."""
    validate_scene(ld.disks, ld.contacts, ld.forces, optics)
    img = np.asarray(ld.image, np.float64)
    if img.ndim != 2 or img.size == 0:
        raise ValueError(f"image must be a non-empty 2-D array, got shape {img.shape}")
    if not np.isfinite(img).all():
        raise ValueError("image contains non-finite values; mask or repair them before calibrating")
    dt = jnp.float64 if jax.dtypes.canonicalize_dtype(np.float64) == jnp.float64 else jnp.float32
    exclusion = None if settings.exclusion_px == "auto" else settings.exclusion_px
    args, crop = _crop_problem(img, ld, exclusion, dt, kernel + 2)
    f = np.where(np.asarray(ld.contacts.mask, bool), np.abs(np.asarray(ld.forces.f, float)), 0.0)
    args["wscale"] = jnp.asarray(np.sqrt(f / fmax) if fmax > 0 else f, dt)
    return args, crop


def _padded(problems):
    """The photographs' problems padded to one crop shape and one disk and contact count (so
    they stack and share compiled kernels): padded pixels are not fitted and belong to no
    disk; padded disks and contacts carry nothing."""
    H = max(a["shape"].shape[0] for a, _ in problems)
    W = max(a["shape"].shape[1] for a, _ in problems)
    N = max(a["R"].shape[0] for a, _ in problems)
    K = max(a["f"].shape[1] for a, _ in problems)
    out = []
    for a, _ in problems:
        h, w = a["shape"].shape
        n, k = a["f"].shape
        img = lambda v, fill=0: jnp.pad(v.reshape(v.shape[:-1] + (h, w)), [(0, 0)] * (v.ndim - 1) + [(0, H - h), (0, W - w)],
                                        constant_values=fill).reshape(v.shape[:-1] + (H * W,))
        disk = lambda v, fill=0: jnp.pad(v, [(0, N - n)] + [(0, K - k)] * (v.ndim - 1), constant_values=fill)
        pts = jnp.moveaxis(img(jnp.moveaxis(a["pts"], -1, 0)), 0, -1)
        out.append({"pts": jnp.pad(pts, [(0, N - n), (0, 0), (0, 0)]), "R": disk(a["R"], 1.0),
                    "f": disk(a["f"]), "alpha": disk(a["alpha"]), "beta": disk(a["beta"]), "wscale": disk(a["wscale"]),
                    "mask": disk(a["mask"], False), "owner": img(a["owner"], -1),
                    "shape": jnp.zeros((H, W), a["shape"].dtype), "xn": img(a["xn"]), "yn": img(a["yn"]),
                    "y": img(a["y"]), "use": img(a["use"], False), "noise": a["noise"]})
    return out


def _crop_problem(img, ld: LoadImage, exclusion_px, dt, pad: int):
    """The fit's data on a crop around the disks: the model's arguments (pixel offsets from
    each centre, loads, pixel owners, observed intensities, the fitted pixels ``use``: inside a
    disk away from its rim and contacts, plus a background ring) and the crop's intensities
    (P,) float64."""
    disks, contacts, forces = ld.disks, ld.contacts, ld.forces
    c = np.asarray(disks.centers, float)
    R = np.asarray(disks.radii, float)
    H, W = img.shape
    x0 = max(int(np.floor((c[:, 0] - R).min())) - pad, 0)
    x1 = min(int(np.ceil((c[:, 0] + R).max())) + pad + 1, W)
    y0 = max(int(np.floor((c[:, 1] - R).min())) - pad, 0)
    y1 = min(int(np.ceil((c[:, 1] + R).max())) + pad + 1, H)
    if x1 <= x0 or y1 <= y0:
        raise ValueError("the disks lie outside the image")
    crop = img[y0:y1, x0:x1]
    yy, xx = np.mgrid[y0:y1, x0:x1]
    xx, yy = xx.ravel().astype(float), yy.ravel().astype(float)
    dx = xx[None] - c[:, 0, None]
    dy = yy[None] - c[:, 1, None]
    rr = np.hypot(dx, dy)
    ins = rr < R[:, None]
    owner = np.where(ins.any(0), np.argmax(ins, 0), -1)
    near = _near_contacts(xx, yy, c, R, contacts, exclusion_px)
    rim_ok = np.min(np.abs(rr - R[:, None]), 0) > 2.0
    use = rim_ok & ~near & (owner >= 0)
    use |= (owner < 0) & (np.min(rr - R[:, None], 0) < 8.0) & rim_ok
    nz = np.abs(noise_map(crop).ravel()[use & (owner >= 0)])
    scale = float(R.mean())
    args = {"pts": jnp.asarray(np.stack([dx, dy], -1), dt), "R": jnp.asarray(R, dt),
            "f": jnp.asarray(forces.f, dt), "alpha": jnp.asarray(forces.alpha, dt),
            "beta": jnp.asarray(contacts.beta, dt), "mask": jnp.asarray(contacts.mask),
            "owner": jnp.asarray(owner), "shape": jnp.zeros(crop.shape, dt),
            "xn": jnp.asarray((xx - 0.5 * (x0 + x1 - 1)) / scale, dt),
            "yn": jnp.asarray((yy - 0.5 * (y0 + y1 - 1)) / scale, dt),
            "y": jnp.asarray(crop.ravel(), dt), "use": jnp.asarray(use),
            "noise": jnp.asarray(1.4826 * float(np.median(nz)) if nz.size else 0.0, dt)}
    return args, crop.ravel()


def _near_contacts(xx, yy, c, R, contacts: Contacts, exclusion_px):
    """Pixels within the exclusion radius (+2 px) of a contact point (P,) bool."""
    beta = np.asarray(contacts.beta, float)
    mask = np.asarray(contacts.mask, bool)
    ex = np.maximum(3.0, 0.12 * R) if exclusion_px is None else np.full(len(R), float(exclusion_px))
    near = np.zeros(xx.shape, bool)
    for i in range(len(R)):
        for k in np.flatnonzero(mask[i]):
            px = c[i, 0] + R[i] * np.cos(beta[i, k])
            py = c[i, 1] + R[i] * np.sin(beta[i, k])
            near |= np.hypot(xx - px, yy - py) < ex[i] + 2.0
    return near


def scan_range(loads, optics: Optics, settings: CalibrationSettings = CalibrationSettings()):
    """``(lo, hi)`` N/m: the ``f_sigma`` interval the coarse scan covers.

    The largest ``f_sigma`` is where the largest load puts ``scan_fringes`` fringes at the
    centre of its disk (a diametral load ``F`` gives ``8 F / (pi D f_sigma)`` fringes there,
    ``D = 2 R m_per_px``); the scan goes ``scan_decades`` decades below; both are clipped to
    ``f_sigma_range``.

    Raises:
      ValueError: the clipped range is empty (the loads cannot make resolvable fringes in any
        plausible material: a load in the wrong unit).
    """
    fmax, d = 0.0, np.inf
    for ld in loads:
        f = np.where(np.asarray(ld.contacts.mask, bool), np.abs(np.asarray(ld.forces.f, float)), 0.0)
        i = int(np.argmax(f.max(1)))
        if f[i].max() > fmax:
            fmax, d = float(f[i].max()), 2.0 * float(np.asarray(ld.disks.radii, float)[i]) * optics.m_per_px
    hi = 8.0 * fmax / (math.pi * d * settings.scan_fringes) if fmax > 0 else 0.0
    lo = hi * 10.0 ** -settings.scan_decades
    plo, phi = settings.f_sigma_range
    lo, hi = max(lo, plo), min(hi, phi)
    if not lo < hi:
        raise ValueError(
            f"calibration: the loads (largest {fmax:.4g} N) make resolvable fringes only for f_sigma in "
            f"[{8.0 * fmax / (math.pi * d * settings.scan_fringes) * 10.0 ** -settings.scan_decades:.4g}, "
            f"{8.0 * fmax / (math.pi * d * settings.scan_fringes):.4g}] N/m, outside the plausible "
            f"calibrate.f_sigma_range [{plo:.4g}, {phi:.4g}]; check the load (--load, N) and optics.m_per_px")
    return lo, hi


def _scan_cost(shared, args, optics: Optics, fit, cfg: _Cfg):
    """Summed cost over the photographs with I0, background, illumination solved linearly;
    inf when a photograph's I0 is not positive."""
    total = 0.0
    for a in args:
        cost, local = _linear_start(np.asarray(_columns(jnp.asarray(shared, a["y"].dtype), a, cfg)), a, optics, fit)
        if not local[0] > 0:
            return np.inf
        total += cost
    return total


def _scan(shared0, args, loads, optics: Optics, settings: CalibrationSettings, cfg: _Cfg) -> dict:
    """The coarse log scan of ``f_sigma`` and two refinements around its best cell.

    Raises:
      ValueError: no scanned value gives a positive I0 in every photograph."""
    lo, hi = scan_range(loads, optics, settings)
    n = max(int(math.ceil(math.log10(hi / lo) * settings.grid)) + 1, 3)
    grid = np.geomspace(lo, hi, n)
    cost = lambda fs: _scan_cost(np.r_[math.log(fs), shared0[1:]], args, optics, settings.fit, cfg)
    costs = np.array([cost(fs) for fs in grid])
    if not np.isfinite(costs).any():
        raise ValueError(
            f"calibration: no f_sigma in [{lo:.4g}, {hi:.4g}] N/m gives a model with a positive I0 in every "
            "photograph (the model image is flat or anti-correlated with the photograph); check the load "
            "(--load, N) and its axis (--angle), and the disks used (--centers)")
    i = int(np.argmin(costs))
    at_bound = i in (0, n - 1)
    best, step = grid[i], (hi / lo) ** (1.0 / (n - 1))
    for _ in range(2):  # refine: 11 points across the neighbouring cells, twice
        fine = best * step ** np.linspace(-1.0, 1.0, 11)
        fc = np.array([cost(fs) for fs in fine])
        if np.isfinite(fc).any():
            best = float(fine[int(np.argmin(fc))])
        step = step ** 0.2
    return {"lo": float(lo), "hi": float(hi), "best": float(best), "at_bound": bool(at_bound)}


def _halo_start(shared0, args, disks, optics: Optics, settings: CalibrationSettings, cfg: _Cfg):
    """The start of the halo and the contact width: the best of a small grid of the halo's
    ``k = K / f_sigma`` (fringes) and ``p`` and of widths (a fraction of the mean radius;
    the given one when held), then ``f_sigma`` re-refined around the scan's best."""
    fit = settings.fit
    r_mean = float(np.mean([np.mean(np.asarray(d.radii, float)) for d in disks]))
    ks = (-1.0, -0.5, -0.25, -0.1, 0.05, 0.1, 0.25, 0.5, 1.0) if cfg.halo else (shared0[2],)
    ps = sorted({2.0, settings.halo_p, 8.0}) if cfg.halo else (shared0[3],)
    ws = ((settings.contact_width,) if settings.contact_width > 0 else (0.02 * r_mean, 0.05 * r_mean, 0.1 * r_mean)) \
        if "contact_width" in fit else (shared0[4],)
    best = (np.inf, shared0)
    for k in ks:
        for p in ps:
            for w in ws:
                t = np.r_[shared0[:2], k, p, w]
                c = _scan_cost(t, args, optics, fit, cfg)
                if c < best[0]:
                    best = (c, t)
    out = best[1]
    if "f_sigma" in fit:
        fine = math.exp(shared0[0]) * np.geomspace(0.8, 1.25, 21)
        fc = np.array([_scan_cost(np.r_[math.log(fs), out[1:]], args, optics, fit, cfg) for fs in fine])
        if np.isfinite(fc).any():
            out[0] = math.log(fine[int(np.argmin(fc))])
    return out


def _linear_start(cols, a, optics: Optics, fit):
    """``(cost, [I0, bg, ax, ay])`` minimising the squared residual over the fitted ones of the
    four linear parameters (the others at their ``optics`` values: I0, background, no
    illumination gradient); ``cols`` (4, P) the model's columns."""
    use = np.asarray(a["use"], bool)
    y = np.asarray(a["y"], float)[use]
    C = np.asarray(cols, float)[:, use]
    val = np.array([optics.I0, optics.background, 0.0, 0.0])
    on = np.array(["I0" in fit, "background" in fit, "illumination" in fit, "illumination" in fit])
    rhs = y - val[~on] @ C[~on]
    if on.any():
        sol, *_ = np.linalg.lstsq(C[on].T, rhs, rcond=None)
        val[on] = sol
    r = val @ C - y
    return float(r @ r), val


def _named(theta, se, lo, hi):
    """The reported values from theta's entries ``[log fs, blur, k, p, width, I0, bg, ax, ay]``
    (one load): dicts value, stderr and interval (illumination relative to I0, halo K in N/m)."""
    fs = math.exp(theta[0])
    I0 = theta[5]
    rel = 1.0 / abs(I0) if I0 else 0.0
    vals = {"f_sigma": fs, "I0": I0, "background": theta[6], "blur_sigma_px": abs(theta[1]),
            "illum_x": theta[7] * rel, "illum_y": theta[8] * rel, "halo_K": theta[2] * fs, "halo_p": theta[3],
            "contact_width": abs(theta[4])}
    stderr = {"f_sigma": fs * se[0], "I0": se[5], "background": se[6], "blur_sigma_px": se[1],
              "illum_x": se[7] * rel, "illum_y": se[8] * rel, "halo_K": se[2] * fs, "halo_p": se[3],
              "contact_width": se[4]}
    interval = {"f_sigma": (math.exp(lo[0]), math.exp(hi[0])), "I0": (lo[5], hi[5]),
                "background": (lo[6], hi[6]), "blur_sigma_px": (lo[1], hi[1]),
                "illum_x": (lo[7] * rel, hi[7] * rel), "illum_y": (lo[8] * rel, hi[8] * rel),
                "halo_K": (lo[2] * fs, hi[2] * fs), "halo_p": (lo[3], hi[3]), "contact_width": (lo[4], hi[4])}
    return vals, stderr, interval


def _calibration(res, npx: int, noise: float, optics: Optics, settings: CalibrationSettings, cfg: _Cfg) -> Calibration:
    """:class:`Calibration` from the joint least-squares result (the first photograph's I0,
    background and illumination)."""
    p = np.asarray(res.params[0], float)
    se = np.asarray(res.stderr[0], float)
    lo, hi = (np.asarray(x[0], float) for x in confidence_interval(res, settings.level))
    take = lambda v: v[:_N_SHARED + _N_LOCAL]
    vals, stderr, interval = _named(take(p), take(se), take(lo), take(hi))
    start = {"f_sigma": optics.f_sigma, "I0": optics.I0, "background": optics.background,
             "blur_sigma_px": optics.blur_sigma_px, "illum_x": 0.0, "illum_y": 0.0, "halo_K": 0.0,
             "halo_p": settings.halo_p, "contact_width": settings.contact_width}
    for name, keys in _OF_FIT.items():
        if name not in settings.fit or (name == "blur_sigma_px" and not cfg.use_blur):
            for k in keys:  # held fixed: the input value exactly (not its float32 round trip)
                vals[k] = float(start[k])
                stderr[k] = 0.0
                interval[k] = (vals[k], vals[k])
    rms = float(np.sqrt(2 * float(res.cost[0]) / max(npx, 1)))
    new = optics._replace(f_sigma=vals["f_sigma"], blur_sigma_px=vals["blur_sigma_px"])
    status = _misfit_status(int(res.status[0]), rms, noise, vals["I0"], settings)
    return Calibration(vals, stderr, interval, settings.level, rms, npx, status, new, noise=noise)


def _misfit_status(status: int, rms: float, noise: float, I0: float, settings: CalibrationSettings) -> int:
    """``failed`` when a converged fit leaves more residual than the photograph's noise and the
    model's error explain: ``rms > fail_factor sqrt(noise^2 + (model_error I0)^2)``."""
    from photojax.status import Status

    limit = settings.fail_factor * math.hypot(noise, settings.model_error * abs(I0))
    return int(Status.FAILED) if status == Status.CONVERGED and not rms <= limit else status


def _per_load(cfg: _Cfg, theta, pm, stacked, settings: CalibrationSettings, loads) -> tuple:
    """Every photograph fitted on its own (one batched solve): ``f_sigma`` and its linear
    terms free, the shared blur and halo held at the joint values; one dict per photograph."""
    L = len(loads)
    loc = theta[_N_SHARED:].reshape(L, _N_LOCAL)
    t0 = np.concatenate([np.broadcast_to(theta[:_N_SHARED], (L, _N_SHARED)), loc], 1)
    m = np.concatenate([np.broadcast_to([pm[0]] + [False] * (_N_SHARED - 1), (L, _N_SHARED)),
                        pm[_N_SHARED:].reshape(L, _N_LOCAL)], 1)
    res = _lsq(cfg, t0, m, jax.tree_util.tree_map(lambda a: a[:, None], stacked), settings.max_steps)
    p = np.asarray(res.params, float)
    se = np.asarray(res.stderr, float)
    lo, hi = (np.asarray(x, float) for x in confidence_interval(res, settings.level))
    out = []
    for j, ld in enumerate(loads):
        f = np.where(np.asarray(ld.contacts.mask, bool), np.abs(np.asarray(ld.forces.f, float)), 0.0)
        npx = int(np.sum(stacked["use"][j]))
        rms = float(np.sqrt(2 * float(res.cost[j]) / max(npx, 1)))
        fs = math.exp(p[j, 0])
        out.append({"load": float(f.max()), "f_sigma": fs, "stderr": fs * se[j, 0] if m[j, 0] else 0.0,
                    "interval": (math.exp(lo[j, 0]), math.exp(hi[j, 0])),
                    "status": _misfit_status(int(res.status[j]), rms, float(stacked["noise"][j]),
                                             float(p[j, _N_SHARED]), settings),
                    "I0": float(p[j, _N_SHARED]), "background": float(p[j, _N_SHARED + 1]), "rms": rms,
                    "n_pixels": npx})
    return tuple(out)


def _consistency(cal: Calibration, per, settings: CalibrationSettings) -> dict:
    """Chi-square test of the per-load ``f_sigma`` around the joint value, each standard error
    widened by the tolerated model scatter ``settings.consistency * f_sigma``."""
    from scipy import stats

    fs = np.array([d["f_sigma"] for d in per])
    se = np.array([d["stderr"] for d in per])
    f0 = cal.values["f_sigma"]
    dof = len(per) - 1
    if dof < 1:
        return {"chi2": 0.0, "dof": 0, "p_value": 1.0, "spread": 0.0, "consistent": True}
    chi2 = float(np.sum((fs - f0) ** 2 / (se ** 2 + (settings.consistency * f0) ** 2)))
    pv = float(stats.chi2.sf(chi2, dof))
    return {"chi2": chi2, "dof": dof, "p_value": pv, "spread": float(fs.max() / fs.min() - 1.0),
            "consistent": bool(pv > 1.0 - settings.level)}


def calibration_problem(cal: Calibration, disks, fit=None, settings: CalibrationSettings | None = None):
    """Why a calibration cannot be trusted (a message naming the cause and the fix), or None.

    A calibration is refused when the fit did not converge, when a value is not finite, when
    ``I0 <= 0``, when the blur width exceeds a quarter of the smallest disk radius ``R_min``,
    when a fitted parameter's standard error is zero or not finite, or absurdly large
    (``f_sigma``'s above ``f_sigma``, the blur's above ``R_min / 4``): the data do not
    constrain it; when the ``f_sigma`` interval does not contain the estimate; when the scan's
    best ``f_sigma`` lies at an end of the scanned range; or (``require_consistent``) when the
    per-load estimates are inconsistent.

    Args:
      cal: the result of :func:`calibrate` / :func:`calibrate_loads`.
      disks: the :class:`Disks` it was fitted to, or a list of them (radii in px).
      fit: the names of the fitted parameters (the others were held fixed; default
        ``settings.fit``).
      settings: the settings it ran with (default: the defaults).
    """
    from photojax.status import Status

    settings = settings or CalibrationSettings()
    fit = settings.fit if fit is None else fit
    hint = ("check the load (--load, N) and its axis (--angle), the disks used (--centers), and the "
            "starting optics")
    v, se = cal.values, cal.stderr
    if cal.status == Status.FAILED:
        return (f"the model does not reproduce the photographs (rms {cal.rms:.3g} against noise {cal.noise:.3g} and "
                f"I0 = {v['I0']:.3g}: above calibrate.fail_factor sqrt(noise^2 + (model_error I0)^2)); {hint}, fit "
                f"the residual-stress halo (--halo), or raise calibrate.model_error")
    if cal.status != Status.CONVERGED:
        return (f"the fit did not converge (status {Status.name(cal.status)}); raise calibrate.max_steps or "
                f"{hint}")
    bad = [k for k in VALUES if not math.isfinite(v.get(k, 0.0))]
    if bad:
        return f"non-finite fitted values {bad}; {hint}"
    if v["I0"] <= 0:
        return f"the fitted I0 = {v['I0']:.4g} is not positive; {hint}"
    r_min = min(float(np.min(np.asarray(d.radii, float))) for d in (disks if isinstance(disks, list) else [disks]))
    if v["blur_sigma_px"] > r_min / 4:
        return (f"the fitted blur_sigma_px = {v['blur_sigma_px']:.4g} px exceeds a quarter of the smallest disk "
                f"radius ({r_min:.4g} px / 4): the model does not match the photograph; {hint}, or hold the blur "
                f"fixed (--fix blur_sigma_px)")
    keys = [k for name in fit for k in _OF_FIT.get(name, ())]
    bad = [k for k in keys if not (math.isfinite(se.get(k, 0.0)) and se.get(k, 0.0) > 0)]
    too_big = {"f_sigma": se["f_sigma"] > v["f_sigma"], "blur_sigma_px": se["blur_sigma_px"] > r_min / 4}
    bad += [k for k, big in too_big.items() if k in keys and k not in bad and big]
    if bad:
        return (f"the data do not constrain {bad} (standard error {', '.join(f'{se[k]:.3g}' for k in bad)}); "
                f"{hint}, or hold them fixed (--fix)")
    lo, hi = cal.interval["f_sigma"]
    if "f_sigma" in fit and not lo < v["f_sigma"] < hi:
        return f"the f_sigma interval [{lo:.6g}, {hi:.6g}] does not contain the estimate {v['f_sigma']:.6g}; {hint}"
    return _scan_and_consistency_problem(cal, fit, settings, hint)


def _scan_and_consistency_problem(cal: Calibration, fit, settings: CalibrationSettings, hint: str):
    sc, co = cal.scan, cal.consistency
    if "f_sigma" in fit and sc and (sc.get("at_bound") or not sc["lo"] <= cal.values["f_sigma"] <= sc["hi"]):
        return (f"f_sigma = {cal.values['f_sigma']:.6g} N/m lies at a bound of the scan [{sc['lo']:.4g}, "
                f"{sc['hi']:.4g}] N/m: the photograph shows no fringe pattern of these loads; {hint}, or widen "
                f"calibrate.scan_decades / calibrate.f_sigma_range")
    if co and not co["consistent"] and settings.require_consistent:
        per = ", ".join(f"{d['load']:.4g} N: {d['f_sigma']:.5g} +- {d['stderr']:.2g}" for d in cal.per_load)
        return (f"the loads give inconsistent f_sigma (per load {per}; joint {cal.values['f_sigma']:.5g}; spread "
                f"{100 * co['spread']:.3g} %, chi2 {co['chi2']:.3g} on {co['dof']} dof, p = {co['p_value']:.2g}): "
                f"the model misses part of the photographs; fit the residual-stress halo (--halo), check the "
                f"loads and the disk radius, or set calibrate.require_consistent = false to keep the joint value")
    return None


def check_calibration(cal: Calibration, disks, fit=None, settings: CalibrationSettings | None = None) -> None:
    """Refuse a calibration that cannot be trusted (:func:`calibration_problem`). Settings
    ``calibrate.check = false`` turns the check off in :func:`calibrate_loads`.

    Raises:
      ValueError: ``"calibration refused: ..."`` naming the cause and what to change.
    """
    msg = calibration_problem(cal, disks, fit, settings)
    if msg:
        raise ValueError(f"calibration refused: {msg}")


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

