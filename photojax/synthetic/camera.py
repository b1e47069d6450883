"""The camera of a synthetic photograph: framing, lighting, per-disk brightness, blur and noise."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from photojax.settings import Settings, setting

__all__ = ["Camera", "PackingSpec", "jpeg_roundtrip"]


def _float_dtype(v):
    """``np.float32`` or ``np.float64`` (a dtype or its name accepted)."""
    try:
        t = np.dtype(v).type
    except TypeError:
        t = None
    if t not in (np.float32, np.float64):
        raise ValueError(f"must be float32 or float64, got {v!r}")
    return t


@dataclass(frozen=True)
class PackingSpec(Settings):
    """The packing a synthetic photograph shows: a bidisperse mixture in a walled box."""

    section = "packing"
    r_small: float = setting(28.0, "radius of the small disks", units="px", lo=2.0, hi=1000.0)
    size_ratio: float = setting(0.74, "small / large radius", lo=0.1, hi=1.0)
    frac_small: float = setting(0.5, "fraction of small disks (by number)", lo=0.0, hi=1.0)
    aspect: float = setting(4 / 3, "box width / height", lo=0.1, hi=10.0)
    phi: float = setting(0.86, "packing fraction (a little above jamming gives a connected network)",
                         lo=0.1, hi=0.95)


@dataclass(frozen=True)
class Camera(Settings):
    """How the camera sees a synthetic packing (:func:`photojax.synthetic.packing_frame`).

    Both photographs (fringe and unpolarised disk image) are lit by the radial vignetting
    ``1 - vignetting * rho^2`` (``rho`` = distance from the image centre over the half
    diagonal; ``vignetting = 0.7`` leaves 30 % of the light in the corners), then blurred
    by a Gaussian of ``blur_sigma_px`` and given Gaussian noise of std ``noise``. The
    fringe image is a dark-field (unloaded disks dark, ``I0 sin^2``) or bright-field
    (unloaded disks bright, ``I0 cos^2``) circular polariscope's, on a dark background
    either way. With ``jpeg_quality`` > 0 each photograph is stored as an 8-bit JPEG of
    that quality (values clipped to [0, 1]) and read back: quantisation and the 8 x 8 block
    artefacts of a compressed camera file.
    """

    section = "camera"
    noise: float = setting(0.01, "std of the additive Gaussian noise (in units of the image intensity)",
                           lo=0.0, hi=1.0)
    blur_sigma_px: float = setting(0.8, "std of the Gaussian blur (the camera's PSF); 0: none", units="px",
                                   lo=0.0, hi=20.0)
    vignetting: float = setting(0.15, "relative light loss at the image corners", lo=0.0, hi=1.0)
    cut_px: object = setting("auto", "how far the box's left and top walls lie outside the image (negative: "
                             "inside); 'auto': 0.3 r_small", units="px", lo=-1000.0, hi=1000.0, choices=("auto",))
    margin_px: float = setting(8.0, "image extent beyond the box's right and bottom walls", units="px",
                               lo=-1000.0, hi=1000.0)
    I0: float = setting(0.8, "mean fringe brightness of a disk", lo=0.0, hi=10.0)
    I0_spread: float = setting(0.05, "relative std of the per-disk fringe brightness", lo=0.0, hi=1.0)
    background: float = setting(0.04, "mean per-disk background of the fringe image", lo=0.0, hi=1.0)
    background_spread: float = setting(0.2, "relative std of the per-disk background (clipped at 0.2 of the "
                                       "mean)", lo=0.0, hi=1.0)
    disk_level: float = setting(0.75, "brightness of a disk in the unpolarised image (background 0.1)",
                                lo=0.0, hi=10.0)
    polariscope: str = setting("dark", "polariscope of the fringe image: 'dark' (unloaded disks dark) or "
                               "'bright' field", choices=("dark", "bright"))
    jpeg_quality: int = setting(0, "JPEG quality (1-100) the photographs are compressed with; 0: none", lo=0,
                                hi=100, integer=True)
    supersample: int = setting(2, "sub-samples per pixel axis of the fringe rendering", lo=1, hi=8, integer=True)
    dtype: object = setting(np.float64, "float type of the rendering and the truth arrays (the images are "
                            "float32)", check=_float_dtype, kind="float32 | float64")

    def cut(self, r_small: float) -> float:
        """The wall offset ``cut_px`` (px), resolving ``'auto'`` to 0.3 ``r_small``."""
        return 0.3 * r_small if self.cut_px == "auto" else self.cut_px

    def lighting(self, shape) -> np.ndarray:
        """The vignetting field (H, W), 1 at the image centre."""
        H, W = shape
        yy, xx = np.mgrid[0:H, 0:W]
        rho2 = ((xx - W / 2) ** 2 + (yy - H / 2) ** 2) / ((W / 2) ** 2 + (H / 2) ** 2)
        return 1.0 - self.vignetting * rho2

    def expose(self, rng: np.random.Generator, image, light) -> np.ndarray:
        """The photograph of ``image`` (H, W): lit by ``light``, blurred, noisy; float32."""
        import jax.numpy as jnp

        from photojax.forward.render import gaussian_blur

        a = image * light
        if self.blur_sigma_px > 0:
            a = np.asarray(gaussian_blur(jnp.asarray(a), float(self.blur_sigma_px)))
        a = (a + self.noise * rng.standard_normal(a.shape)).astype(np.float32)
        return jpeg_roundtrip(a, self.jpeg_quality) if self.jpeg_quality > 0 else a


def jpeg_roundtrip(image, quality: int) -> np.ndarray:
    """``image`` (H, W) float in [0, 1] (clipped) stored as an 8-bit JPEG of ``quality``
    (1-100) and decoded: float32 in [0, 1]."""
    import cv2

    u8 = np.clip(np.rint(np.asarray(image, np.float64) * 255.0), 0, 255).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", u8, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:  # pragma: no cover - OpenCV encodes any 8-bit image
        raise ValueError("JPEG encoding failed")
    return cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE).astype(np.float32) / 255.0
