"""Settings of the image stages: loading a photograph, finding disks, finding contacts,
calibrating the material (each one immutable and checked; see :mod:`photojax.settings`)."""
from __future__ import annotations

import math
from dataclasses import dataclass

from photojax.settings import Settings, setting

__all__ = ["CalibrationSettings", "ContactSettings", "DetectSettings", "ImageSettings", "MAX_RADIUS_PX"]

#: the largest disk radius photojax accepts (px): a disk filling a 4000-px view
MAX_RADIUS_PX = 2000.0


def _channel(v, *, allow_empty: bool = False, allow_auto: bool = False):
    from photojax.image.io import channel_weights

    if allow_empty and v == "" or allow_auto and v == "auto":
        return v
    if isinstance(v, list):
        v = tuple(v)
    channel_weights(list(v) if isinstance(v, tuple) else v)
    return v


def _radius_ranges(v):
    """``"auto"`` or ((rmin, rmax), ...) with 0 < rmin <= rmax <= MAX_RADIUS_PX."""
    if v == "auto":
        return v
    msg = (f"must be 'auto' or a list of [rmin, rmax] pairs with 0 < rmin <= rmax <= {MAX_RADIUS_PX:g} px, "
           f"got {v!r}")
    try:
        rr = tuple((float(a), float(b)) for a, b in v)
    except (TypeError, ValueError):
        raise ValueError(msg) from None
    if not rr or not all(math.isfinite(a) and math.isfinite(b) and 0 < a <= b <= MAX_RADIUS_PX for a, b in rr):
        raise ValueError(msg)
    return rr


def _walls(v):
    """``"auto"``, ``"none"`` or (xmin, ymin, xmax, ymax) px."""
    if v in ("auto", "none", ""):
        return v or "none"
    msg = f"must be 'auto', 'none' or [xmin, ymin, xmax, ymax] px (finite, xmax > xmin, ymax > ymin), got {v!r}"
    try:
        w = tuple(float(a) for a in v)
    except (TypeError, ValueError):
        raise ValueError(msg) from None
    if len(w) != 4 or not all(math.isfinite(a) for a in w) or not (w[2] > w[0] and w[3] > w[1]):
        raise ValueError(msg)
    return w


@dataclass(frozen=True)
class ImageSettings(Settings):
    """How a photograph becomes the disk image and the fringe image (config ``[image]``)."""

    section = "image"
    disk_channel: str = setting("red", "channel the disks are found in: red, green, blue, gray, a combination "
                                "such as 'green - 0.5*red', or 'auto' (the colour the disks stand out in most)",
                                check=lambda v: _channel(v, allow_auto=True), kind="channel")
    fringe_channel: str = setting("green - 0.5*red", "channel holding the photoelastic fringes (PeGS's "
                                  "'green - 0.5 red')", check=_channel, kind="channel")
    centers_image: str = setting("", "optional separate unpolarised image of the same view for the disks (path)")
    centers_channel: str = setting("", "its channel (default: disk_channel)",
                                   check=lambda v: _channel(v, allow_empty=True, allow_auto=True), kind="channel")
    flat_field: str = setting("", "'' (none), 'auto' (lighting estimated from the disk image) or a flat-field "
                              "image path")
    normalise: str = setting("dtype", "integer images to [0, 1] by their dtype's range, or by percentiles",
                             choices=("dtype", "percentile"))
    max_megapixels: float = setting(250.0, "largest image accepted (decoded pixels); refused before decoding",
                                    units="Mpx", lo=0.0, hi=10000.0, open_lo=True)


@dataclass(frozen=True)
class DetectSettings(Settings):
    """Disk detection: Hough candidates refined on the rim (config ``[detect]``)."""

    section = "detect"
    radius_ranges: object = setting("auto", "[[rmin, rmax], ...] per size class, or 'auto' (estimated from the "
                                    "image)", units="px", check=_radius_ranges, kind="ranges")
    centers: str = setting("", "user centres file (CSV x,y,r 0-based, or a PeGS x,y,r,edge file) instead of "
                           "detection")
    refine_centers: bool = setting(True, "sub-pixel rim fit of user centres")
    sensitivity: float = setting(10.0, "Hough accumulator threshold (lower finds more candidates)", lo=1.0,
                                 hi=1000.0)
    walls: object = setting("auto", "'auto' (the disk cloud's extent), 'none', or [xmin, ymin, xmax, ymax]",
                            units="px", check=_walls, kind="walls")
    edge_tol: float = setting(2.0, "disks this close to a wall or the image border get edge codes", units="px",
                              lo=0.0, hi=100.0)
    max_overlap: float = setting(0.15, "detections overlapping by more than this fraction of the smaller "
                                 "diameter are duplicates", lo=0.0, hi=1.0, open_lo=True)
    hough_px: float = setting(24.0, "the Hough transform runs downscaled so the smallest radius is about this",
                              units="px", lo=4.0, hi=200.0)
    min_contrast: float = setting(0.2, "smallest rim-to-outside contrast, as a fraction of the image's",
                                  lo=0.0, hi=1.0, open_lo=True)
    min_valid_fraction: float = setting(0.25, "smallest fraction of a disk's rays (inside the image) that "
                                        "find its rim", lo=0.0, hi=1.0)
    hough_method: str = setting("std", "OpenCV Hough variant: 'std' (HOUGH_GRADIENT) or 'alt' "
                                "(HOUGH_GRADIENT_ALT)", choices=("std", "alt"))
    refine_rims: bool = setting(True, "sub-pixel rim fit of the Hough circles (off: the raw Hough circles)")
    second_pass: bool = setting(True, "look for disks the Hough pass missed in the foreground left uncovered")


@dataclass(frozen=True)
class ContactSettings(Settings):
    """Contact detection and the checks after the fit (config ``[contacts]``)."""

    section = "contacts"
    tol: float = setting(0.1, "candidates: centre distance within (r1 + r2)(1 +- tol)", lo=0.0, hi=0.5,
                         open_lo=True)
    k_sigma: float = setting(5.0, "G^2 noise threshold: mean + k_sigma std of the background patch G^2",
                             lo=0.0, hi=100.0, open_lo=True)
    min_force_fringes: float = setting(0.01, "smallest force considered, in fringe forces (forward model)",
                                       lo=0.0, hi=10.0)
    significance: float = setting(3.0, "model-based check: keep contacts with fn > significance * stderr",
                                  lo=0.0, hi=100.0)
    recheck: bool = setting(True, "run the model-based check (drop contacts whose force is zero within stderr)")
    walls: bool = setting(True, "look for wall contacts")
    keep_touching: bool = setting(True, "keep every candidate the geometry says touches (rims within touch_px "
                                  "after the gap correction) with its fitted force and standard error, whatever "
                                  "its G^2 or the model check: a force consistent with zero is a measurement; "
                                  "Z counts contacts above analysis.z_force_threshold")
    touch_px: float = setting(1.0, "largest rim gap (after the gap correction) at which two disks, or a disk and "
                              "a wall, touch", units="px", lo=0.0, hi=20.0)
    gap_correction: bool = setting(True, "put contact points where touching disks meet (radii grown by half "
                                   "the median contact gap)")


@dataclass(frozen=True)
class CalibrationSettings(Settings):
    """Fitting the material fringe value from disks under known loads (config ``[calibrate]``)."""

    section = "calibrate"
    fit: tuple = setting(("f_sigma", "I0", "background", "blur_sigma_px", "illumination"), "parameters fitted "
                         "(the others are held at their start values): f_sigma, I0, background, blur_sigma_px, "
                         "illumination (a plane of fringe brightness over the disks), halo (residual stress "
                         "K, p), contact_width (the half-width of the platen contacts, Hertz: scaling as "
                         "sqrt(F))", check=lambda v: _params(v), kind="list")
    exclusion_px: object = setting("auto", "radius excluded around each contact ('auto': max(3, 0.12 R))",
                                   units="px", lo=0.0, hi=1000.0, choices=("auto",))
    level: float = setting(0.95, "confidence level of the intervals", lo=0.5, hi=0.9999)
    max_steps: int = setting(100, "Levenberg-Marquardt iterations", lo=1, hi=2000, integer=True)
    grid: int = setting(12, "f_sigma values per decade of the coarse log-spaced scan", lo=3, hi=200, integer=True)
    scan_fringes: float = setting(0.05, "the scan starts where the largest load puts this many fringes at a disk "
                                  "centre (the largest f_sigma scanned)", lo=1e-4, hi=10.0)
    scan_decades: float = setting(4.0, "decades of f_sigma scanned below the largest (more fringes)",
                                  lo=0.5, hi=10.0)
    f_sigma_range: tuple = setting((1.0, 1e8), "plausible material fringe values (N/m): the scan stays inside",
                                   units="N/m", check=lambda v: _range(v), kind="list")
    contact_width: float = setting(0.0, "half-width of the contacts at the largest load (held, or the start "
                                   "when contact_width is fitted; 0: a start from a small grid), scaling as "
                                   "sqrt(F) over the loads", units="px", lo=0.0, hi=1000.0)
    bin: object = setting("auto", "bin the photographs by this integer factor before fitting (pixel means; the "
                          "radii, scale, blur and contact width follow); 'auto': the largest factor keeping the "
                          "smallest disk radius at 60 px or more", lo=1.0, hi=64.0, choices=("auto",))
    halo_p: float = setting(4.0, "starting exponent p of the residual-stress halo", lo=0.5, hi=40.0)
    fail_factor: float = setting(2.5, "the fit is failed (refused) when its rms exceeds fail_factor sqrt(noise^2 + "
                                 "(model_error I0)^2), noise estimated from the photograph", lo=1.0, hi=100.0)
    model_error: float = setting(0.03, "the model's own error, relative to I0, tolerated in the misfit test",
                                 lo=0.0, hi=1.0)
    consistency: float = setting(0.02, "relative scatter of the per-load f_sigma tolerated beyond their "
                                 "standard errors (model error) before the loads are reported inconsistent",
                                 lo=0.0, hi=1.0)
    require_consistent: bool = setting(True, "refuse (with check) a joint fit whose per-load estimates are "
                                       "inconsistent; false: report them and keep the joint value")
    check: bool = setting(True, "refuse a fit that did not converge or whose values are absurd (blur over R / 4, "
                          "I0 <= 0, a fitted parameter with zero or non-finite stderr, f_sigma at a scan bound, "
                          "inconsistent loads)")


CALIBRATION_PARAMS = ("f_sigma", "I0", "background", "blur_sigma_px", "illumination", "halo", "contact_width")


def _range(v):
    try:
        lo, hi = (float(a) for a in v)
    except (TypeError, ValueError):
        raise ValueError(f"must be [lo, hi] with 0 < lo < hi, got {v!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi):
        raise ValueError(f"must be [lo, hi] with 0 < lo < hi, got {v!r}")
    return (lo, hi)


def _params(v):
    if isinstance(v, str):
        v = tuple(s.strip() for s in v.split(",") if s.strip())
    elif isinstance(v, (list, tuple)):
        v = tuple(v)
    else:
        raise ValueError(f"must be a list of parameters among {', '.join(CALIBRATION_PARAMS)}, got {v!r}")
    bad = [p for p in v if not isinstance(p, str) or p not in CALIBRATION_PARAMS]
    if bad:
        raise ValueError(f"must name parameters among {', '.join(CALIBRATION_PARAMS)}, got {bad}")
    return v
