"""Pixel-level statistics and sampling of a disk image: 8-bit scaling, bilinear samples,
the (background, foreground) levels and the pixel noise."""
from __future__ import annotations

import numpy as np

__all__ = ["image_levels", "image_noise", "sample_bilinear", "to_uint8"]


def to_uint8(image, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    """``image`` scaled to uint8: ``lo -> 0``, ``hi -> 255`` (default: its 0.5 / 99.5 percentiles), clipped."""
    a = np.asarray(image, np.float32)
    if lo is None or hi is None:
        lo, hi = np.percentile(a, [0.5, 99.5])
    return np.clip((a - lo) / max(hi - lo, 1e-12) * 255.0, 0, 255).astype(np.uint8)


def sample_bilinear(image, x, y) -> np.ndarray:
    """Bilinear samples of image at (x, y) (any equal shapes), NaN outside the image."""
    import cv2

    a = np.ascontiguousarray(image, np.float32)
    shp = np.shape(x)
    mx = np.asarray(x, np.float32).reshape(-1, 1)
    my = np.asarray(y, np.float32).reshape(-1, 1)
    out = np.empty(mx.shape, np.float32)
    step = 1 << 20  # cv2.remap needs rows < 2^15 per call when 2-D; chunk a (M, 1) map
    for s in range(0, mx.shape[0], step):
        m1 = mx[s:s + step].reshape(-1, 1)
        m2 = my[s:s + step].reshape(-1, 1)
        n = m1.shape[0]
        w = 1024
        h = -(-n // w)
        pad = h * w - n
        M1 = np.pad(m1[:, 0], (0, pad)).reshape(h, w)
        M2 = np.pad(m2[:, 0], (0, pad)).reshape(h, w)
        v = cv2.remap(a, M1, M2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=float("nan"))
        out[s:s + step, 0] = v.reshape(-1)[:n]
    H, W = a.shape
    out = out.reshape(shp)
    xx = np.asarray(x).reshape(shp)
    yy = np.asarray(y).reshape(shp)
    bad = (xx < 0) | (xx > W - 1) | (yy < 0) | (yy > H - 1)
    out[bad] = np.nan
    return out


def image_levels(image) -> tuple[float, float]:
    """(background, foreground) levels of a disk image: the means of the two Otsu classes."""
    import cv2

    a = np.asarray(image, np.float32)
    lo, hi = np.percentile(a, [0.5, 99.5])
    u8 = to_uint8(a, lo, hi)
    t, _ = cv2.threshold(u8, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    thr = lo + (t + 0.5) / 255.0 * (hi - lo)
    dark = a[a <= thr]
    bright = a[a > thr]
    return float(np.median(dark)) if dark.size else float(lo), float(np.median(bright)) if bright.size else float(hi)


def image_noise(image) -> float:
    """Robust pixel-noise sigma: MAD of horizontal neighbour differences / sqrt(2)."""
    a = np.asarray(image, np.float32)
    d = (a[:, 1:] - a[:, :-1]).ravel()
    return float(1.4826 * np.median(np.abs(d - np.median(d))) / np.sqrt(2.0))
