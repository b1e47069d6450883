"""The image noise model of the force fit: each disk's noise sigma, estimated from the image
alone (never from a fit's residual).

A disk's sigma combines three parts (:func:`disk_noise`):

* **white noise** (sensor and shot noise): the low quantile :data:`NOISE_QUANTILE` of a 3x3
  quadratic-residual filter (:func:`noise_map`) over the disk's interior, made frame-wide by
  the signal law ``sigma^2 = a + b I`` (:func:`signal_law`: fitted to the background and the
  quiet disks, those whose median G^2 is at the noise level, so fringes cannot inflate it);
  a disk keeps the lower of its own estimate and the law's value at its median intensity;
* **quantisation**: an integer image's values lie on a grid of one grey level ``q`` (in the
  fit's units after normalisation), an error of std ``q / sqrt(12)`` the filter cannot see on
  smooth disks (constant plateaus read 0); it is the floor of the white part
  (:attr:`NoiseModel.step`). The filter runs on the image plus a uniform dither of the same
  std (subtracted in quadrature), so the quantile of its response is not that of a few
  discrete values;
* **JPEG block artefacts** (:attr:`NoiseModel.jpeg`): JPEG keeps the smooth part of each
  8 x 8 block and its quantised low frequencies err together, so the error is mostly at
  low spatial frequency and invisible to the 3x3 filter; it shows as the excess of the
  second difference across block boundaries over that inside the blocks
  (:func:`block_maps`), ``sigma_jpeg = JPEG_GAIN sqrt(excess)``, added in quadrature.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from scipy.special import erfinv

__all__ = ["HALF_NORMAL_Q", "JPEG_GAIN", "MIN_BACKGROUND_PIXELS", "NOISE_QUANTILE", "NoiseModel", "background_noise", "block_maps",
           "dithered", "disk_noise", "noise_map", "quad_residual_kernel", "signal_law"]

#: quantile of |noise filter response| over a disk's interior pixels that estimates its noise
#: (divided by the same quantile of |N(0, 1)|, 0.1257). Fringes add to the response, and for
#: any symmetric unimodal noise they can only raise its low quantiles (Anderson's inequality),
#: so a low quantile is a conservative estimate robust to 90 % contaminated pixels. At 8-20
#: fringe forces (R = 40 px, sigma = 0.01) the median read the fine fringes as noise (0.08-0.12);
#: the 10 % quantile stays within ~1.5x of the true sigma there and unbiased on plain noise.
NOISE_QUANTILE = 0.1
#: fewest background pixels (outside every disk) for a frame-level noise estimate
MIN_BACKGROUND_PIXELS = 500
#: largest fraction of background pixels at the image's extreme values for a background estimate
CLIPPED = 0.01
#: JPEG error std per sqrt(block-boundary excess): on synthetic disks (fringes 0.5-2, noise
#: 0-0.01, JPEG quality 50-90) the disks' JPEG error over sqrt(excess) has median 0.32-0.45
#: and 10 % quantile 0.28-0.36, so 0.3 errs low (a stricter misfit test, never a looser one)
JPEG_GAIN = 0.3
#: a quiet disk (one that enters the signal law): median G^2 (central differences) below this
#: times its white sigma^2. White noise alone gives ln 2 = 0.69; fine fringes raise both: at 12
#: fringe forces (R = 40 px, noise 0.015) the disks read 2.3-7.5 with sigma 4-6 times the true
QUIET_G2 = 1.0
#: quiet disks needed to fit the slope b of the signal law (fewer: b = 0)
MIN_QUIET = 3
#: the quantile :data:`NOISE_QUANTILE` of |N(0, 1)|
HALF_NORMAL_Q = math.sqrt(2.0) * float(erfinv(NOISE_QUANTILE))


class NoiseModel(NamedTuple):
    """What the image file says about its noise (:func:`photojax.image.io.load_frame`'s
    ``Frame.noise_step`` and ``Frame.jpeg``); pass it as ``noise=`` to
    :func:`~photojax.inverse.fit_forces`. The default (float image, not JPEG) estimates the
    white noise alone.

    Attributes:
      step: std of the quantisation error in the fit's intensity units (one grey level of the
        stored bit depth over sqrt(12), through the channel weights); 0 for a float image.
      jpeg: the image was stored as a JPEG (add the block-artefact estimate).
    """

    step: float = 0.0
    jpeg: bool = False


def quad_residual_kernel():
    o = np.array([-1.0, 0.0, 1.0])
    yy, xx = np.meshgrid(o, o, indexing="ij")
    x, y = xx.ravel(), yy.ravel()
    X = np.stack([np.ones(9), x, y, x * x, y * y, x * y], -1)
    Hm = X @ np.linalg.pinv(X)
    k = (np.eye(9) - Hm)[4]
    return (k / np.sqrt(np.sum(k * k))).reshape(3, 3)


def noise_map(img):
    """Per-pixel residual of a local 3x3 quadratic fit, normalised so its std is sigma for
    white noise (smooth fringes up to second order do not leak in)."""
    from scipy.ndimage import correlate

    return correlate(img, quad_residual_kernel(), mode="nearest")


def dithered(img, step: float):
    """``img`` plus a uniform dither of std ``step`` (fixed seed: the same image gives the same
    estimate); ``img`` itself for ``step = 0``."""
    if step <= 0:
        return img
    rng = np.random.default_rng(0)
    half = math.sqrt(3.0) * step
    return img + rng.uniform(-half, half, np.shape(img))


def background_noise(img, nz, C, R, margin: float, step: float = 0.0):
    """The frame's background: ``(level, sigma)``, its median intensity and its noise sigma
    ``1.4826 median |nz|`` over the pixels farther than ``margin`` px outside every disk
    (None with fewer than :data:`MIN_BACKGROUND_PIXELS` of them, or when more than
    :data:`CLIPPED` of them sit at the image's extreme values: a black background clipped at 0
    hides its noise).

    Inside a disk every pixel can carry fringes: at 8-20 fringe forces (R = 40 px, sigma 0.01 or
    0.02) even the 2 % quantile of the filter response reads 3-8 sigma. The background between
    the disks is fringe-free and gives sigma within 5 % on the same frames. ``img``: the image,
    ``nz``: the :func:`noise_map` of it :func:`dithered` by ``step`` (removed in quadrature);
    ``C`` (N, 2), ``R`` (N,) px."""
    out = background_mask(nz.shape, C, R, margin)
    if out is None:
        return None
    v = img[out]
    if np.mean((v <= img.min()) | (v >= img.max())) > CLIPPED:  # clipped to black or white: noise hidden
        return None
    sigma = 1.4826 * float(np.median(np.abs(nz[out])))
    return float(np.median(v)), math.sqrt(max(sigma * sigma - step * step, 0.0))


def background_mask(shape, C, R, margin: float):
    """(H, W) bool: the pixels farther than ``margin`` px outside every disk, away from the
    image border; None with fewer than :data:`MIN_BACKGROUND_PIXELS` of them."""
    H, W = shape
    out = np.ones((H, W), bool)
    for (cx, cy), r in zip(np.asarray(C, float), np.asarray(R, float) + margin):
        y0, y1 = max(int(math.floor(cy - r)), 0), min(int(math.ceil(cy + r)) + 1, H)
        x0, x1 = max(int(math.floor(cx - r)), 0), min(int(math.ceil(cx + r)) + 1, W)
        if y0 >= y1 or x0 >= x1:
            continue
        yy, xx = np.ogrid[y0:y1, x0:x1]
        out[y0:y1, x0:x1] &= (xx - cx) ** 2 + (yy - cy) ** 2 > r * r
    out[:1], out[-1:], out[:, :1], out[:, -1:] = False, False, False, False  # the filter's edge rows
    return out if int(out.sum()) >= MIN_BACKGROUND_PIXELS else None


def block_maps(img):
    """JPEG block statistics, two (H, W) float32 maps: the squared second difference across
    each 8 x 8 block boundary (``d_j - (d_{j-1} + d_{j+1}) / 2``, ``d_j = x_{j+1} - x_j``, a
    linear ramp gives 0; at the pixel left of / above the boundary, rows and columns summed)
    and the same statistic at the middle of the blocks (j = 3 mod 8). A disk's excess is the
    mean of the first minus that of the second over its pixels (:func:`disk_noise`); each
    pixel holds 0, 1 or 2 values (:func:`block_counts`)."""
    x = np.asarray(img, np.float64)
    edge, mid = np.zeros(x.shape, np.float32), np.zeros(x.shape, np.float32)
    for a in (x, x.T):
        d = np.diff(a, axis=1)
        r = d[:, 1:-1] - 0.5 * (d[:, :-2] + d[:, 2:])  # at columns j = 1 .. W - 3
        j = np.arange(1, d.shape[1] - 1)
        e, m = (edge, mid) if a is x else (edge.T, mid.T)
        for out, ph in ((e, 7), (m, 3)):
            sel = j[j % 8 == ph]
            out[:, sel] += np.square(r[:, sel - 1])
    return edge, mid


def block_counts(rows, cols, shape, ph: int):
    """How many block statistics of phase ``ph`` (:func:`block_maps`) each pixel holds."""
    H, W = shape
    c = ((cols % 8 == ph) & (cols >= 1) & (cols <= W - 3)).astype(np.int32)
    c += (rows % 8 == ph) & (rows >= 1) & (rows <= H - 3)
    return c


def signal_law(level, var, quiet, bg=None):
    """The white noise's signal law ``sigma^2 = a + b I`` (a, b >= 0) from the quiet disks'
    ``(level, var)`` (median intensity, sigma^2) and the background's ``bg = (level, var)``;
    ``b = 0`` (a constant, the background's or the quiet disks' median) with fewer than
    :data:`MIN_QUIET` quiet disks. None when neither is available."""
    I, v = np.asarray(level, float)[quiet], np.asarray(var, float)[quiet]
    if bg is not None:
        I, v = np.append(I, bg[0]), np.append(v, bg[1])
    if len(v) == 0:
        return None
    if quiet.sum() < MIN_QUIET:
        return (float(bg[1]) if bg is not None else float(np.median(v))), 0.0
    X = np.stack([np.ones_like(I), I], -1)
    a, b = np.linalg.lstsq(X, v, rcond=None)[0]
    if b < 0:
        return float(np.median(v)), 0.0
    if a < 0:
        return 0.0, float(np.sum(v * I) / max(np.sum(I * I), 1e-300))
    return float(a), float(b)


def disk_noise(white, level, g2med, jpeg_excess, model: NoiseModel, bg=None):
    """Each disk's noise sigma, (N,) (see the module docstring) and the signal law ``(a, b)``
    (or None).

    Args:
      white: (N,) the disks' own white-noise estimates (filter quantile, dither removed).
      level: (N,) their median intensity; g2med: (N,) their median G^2 (quiet disks).
      jpeg_excess: (N,) block-boundary excess (ignored unless ``model.jpeg``).
      model: the file's :class:`NoiseModel`.
      bg: optional ``(level, sigma)`` of the frame's background.
    """
    white = np.asarray(white, float)
    quiet = (np.asarray(g2med) < QUIET_G2 * np.maximum(white, model.step) ** 2) & (white > 0)
    law = signal_law(level, white ** 2, quiet, None if bg is None else (bg[0], bg[1] ** 2))
    if law is not None:
        white = np.minimum(white, np.sqrt(np.maximum(law[0] + law[1] * np.asarray(level, float), 0.0)))
    out = np.maximum(white, model.step) ** 2
    if model.jpeg:
        out = out + JPEG_GAIN ** 2 * np.maximum(np.asarray(jpeg_excess, float), 0.0)
    return np.sqrt(out), law
