"""Photographs: reading image files, channels, lighting / flat field, the frame a stage sees.

Images are returned as numpy arrays in RGB order (OpenCV's BGR is converted), values
normalised to [0, 1] as float32/float64. Coordinates: 0-based pixel centres, ``x`` =
column, ``y`` = row. The PeGS table formats are in :mod:`photojax.image.pegs`.

A file is refused before decoding when its header claims more pixels than the limit
(``image.max_megapixels``, :func:`check_image_size`). A grayscale photograph serves as both
the disk image and the fringe image under the default channel specs (:func:`frame_channel`).
"""
from __future__ import annotations

import os
import re
import threading
from pathlib import Path
from typing import NamedTuple

import numpy as np

IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".jpg", ".jpeg", ".bmp")
CHANNELS = {"red": 0, "r": 0, "green": 1, "g": 1, "blue": 2, "b": 2}


# --------------------------------------------------------------------------- images


#: default pixel limit of :func:`read_image` (Mpx), :attr:`ImageSettings.max_megapixels`'s default
DEFAULT_MAX_MEGAPIXELS = 250.0
_PIL_LOCK = threading.Lock()


def header_pixels(path) -> int | None:
    """The pixel count an image file's header claims (all pages of a TIFF series), read
    without decoding; None when no header reader knows the format."""
    path = Path(path)
    if path.suffix.lower() in (".tif", ".tiff"):
        try:
            import tifffile

            with tifffile.TiffFile(str(path)) as tif:
                series = tif.series[0]
                samples = max(int(getattr(series.keyframe, "samplesperpixel", 1) or 1), 1)
                return int(np.prod(series.shape, dtype=np.float64) // samples)
        except Exception:  # not a TIFF tifffile reads: try PIL
            pass
    try:
        from PIL import Image
    except ImportError:  # pragma: no cover - pillow comes with matplotlib
        return None
    with _PIL_LOCK:  # PIL's own limit (a module global) is lifted while the header is read
        saved, Image.MAX_IMAGE_PIXELS = Image.MAX_IMAGE_PIXELS, None
        try:
            with Image.open(path) as im:
                w, h = im.size
                return int(w) * int(h) * max(int(getattr(im, "n_frames", 1) or 1), 1)
        except Exception:  # unknown to PIL: OpenCV decides (and has a limit of its own)
            return None
        finally:
            Image.MAX_IMAGE_PIXELS = saved


def check_image_size(path, max_megapixels: float = DEFAULT_MAX_MEGAPIXELS) -> None:
    """Refuse (``ValueError``) an image file whose header claims more than ``max_megapixels``
    million pixels, before anything is decoded."""
    n = header_pixels(path)
    if n is not None and n > float(max_megapixels) * 1e6:
        raise ValueError(f"image {path} has {n / 1e6:.6g} Mpx, above the limit of {float(max_megapixels):g} Mpx; "
                         f"raise image.max_megapixels in the config if the image is meant to be this large")


def read_image(path, max_megapixels: float = DEFAULT_MAX_MEGAPIXELS) -> np.ndarray:
    """Read a grayscale or colour image file as stored (uint8/uint16/float), RGB order.

    Args:
      path: image file (PNG, TIFF, JPEG, BMP).
      max_megapixels: largest image accepted (million pixels), checked on the file's header
        before decoding (``image.max_megapixels``).

    Raises ``FileNotFoundError`` for a missing file and ``ValueError`` for an unreadable,
    empty or too large one.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"image file not found: {path}")
    if path.is_dir():
        raise ValueError(f"{path} is a folder, not an image file")
    if path.stat().st_size == 0:
        raise ValueError(f"image file is empty (0 bytes): {path}")
    check_image_size(path, max_megapixels)
    img = None
    if path.suffix.lower() in (".tif", ".tiff"):
        try:
            import tifffile

            img = tifffile.imread(str(path))
        except Exception:  # fall back to OpenCV
            img = None
    if img is None:
        img = _read_cv2(path)
    img = np.asarray(img)
    if img.ndim == 3 and img.shape[0] in (3, 4) and img.shape[2] not in (1, 3, 4):
        img = np.moveaxis(img, 0, -1)  # planar TIFF
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    if img.size == 0 or img.ndim not in (2, 3) or min(img.shape[:2]) < 2:
        raise ValueError(f"image {path} is empty or has an unsupported shape {img.shape}")
    return img


def _read_cv2(path: Path) -> np.ndarray:
    """OpenCV's decoding, BGR(A) -> RGB(A); its errors as ``ValueError`` naming the file."""
    import cv2

    try:
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    except cv2.error as e:
        raise ValueError(f"could not read image {path}: {str(e).strip().splitlines()[-1]}") from None
    if img is None:
        raise ValueError(f"could not read image {path}: not a readable PNG/TIFF/JPEG file")
    if img.ndim == 3 and img.shape[2] in (3, 4):
        img = img[..., [2, 1, 0] + ([3] if img.shape[2] == 4 else [])]
    return img


def normalise(img, mode: str = "dtype") -> np.ndarray:
    """Integer images -> float in [0, 1] by their dtype's range (``mode='dtype'``), or
    stretch the 0.1..99.9 percentiles to [0, 1] (``mode='percentile'``)."""
    a = np.asarray(img)
    if mode == "dtype":
        if a.dtype == np.uint8:
            return a.astype(np.float32) / 255.0
        if a.dtype == np.uint16:
            return a.astype(np.float32) / 65535.0
        if a.dtype.kind in "iu":
            return a.astype(np.float32) / float(np.iinfo(a.dtype).max)
        a = a.astype(np.float32 if a.dtype != np.float64 else np.float64)
        mx = np.nanmax(a) if a.size else 1.0
        return a / mx if mx > 1.0 else a
    if mode == "percentile":
        a = a.astype(np.float32)
        lo, hi = np.percentile(a, [0.1, 99.9])
        return np.clip((a - lo) / max(hi - lo, 1e-12), 0, 1)
    raise ValueError(f"normalise mode must be 'dtype' or 'percentile', got {mode!r}")


_TERM = re.compile(r"\s*([+-]?)\s*(\d*\.?\d*(?:[eE][+-]?\d+)?)\s*\*?\s*([a-z]+)\s*")


def channel_weights(spec) -> np.ndarray | None:
    """Parse a channel spec into RGB weights (3,), or None for 'gray' on a 1-channel image.

    Accepted: ``"red" | "green" | "blue" | "gray"``, an index ``0..2``, a list of three
    weights, or a linear combination such as ``"green - 0.5*red"`` (PeGS's fringe image).
    """
    if isinstance(spec, (int, np.integer)):
        if not 0 <= int(spec) <= 2:
            raise ValueError(f"channel index must be 0, 1 or 2, got {spec}")
        w = np.zeros(3)
        w[int(spec)] = 1.0
        return w
    if isinstance(spec, (list, tuple, np.ndarray)):
        w = np.asarray(spec, float)
        if w.shape != (3,) or not np.all(np.isfinite(w)):
            raise ValueError(f"channel weights must be three finite numbers (r, g, b), got {spec!r}")
        return w
    if not isinstance(spec, str) or not spec.strip():
        raise ValueError(f"bad channel spec {spec!r}: use red, green, blue, gray or e.g. 'green - 0.5*red'")
    s = spec.strip().lower()
    if s in ("gray", "grey", "mean"):
        return None
    w = np.zeros(3)
    pos = 0
    while pos < len(s):
        m = _TERM.match(s, pos)
        if not m or m.end() == pos:
            raise ValueError(f"bad channel spec {spec!r}: use red, green, blue, gray or e.g. 'green - 0.5*red'")
        sign, num, name = m.groups()
        if name not in CHANNELS:
            raise ValueError(f"bad channel name {name!r} in {spec!r}: use red, green or blue")
        c = float(num) if num not in ("", ".") else 1.0
        w[CHANNELS[name]] += -c if sign == "-" else c
        pos = m.end()
    return w


def select_channel(img, spec) -> np.ndarray:
    """Apply a channel spec to an (H, W) or (H, W, C) float image -> (H, W).

    A grayscale (H, W) image accepts 'gray' and any single colour (the image itself); a
    combination of colours raises ``ValueError`` (:func:`load_frame` reads it as the image).
    """
    a = np.asarray(img)
    w = channel_weights(spec)
    if a.ndim == 2:
        if w is None or np.count_nonzero(w) == 1 and w.sum() == 1.0:
            return a  # any single channel of a grayscale image is the image
        raise ValueError(f"channel spec {spec!r} combines colours but the image has one channel; use 'gray'")
    if a.ndim != 3 or a.shape[2] not in (3, 4):
        raise ValueError(f"expected a grayscale or RGB(A) image, got shape {a.shape} "
                         f"({a.shape[2] if a.ndim == 3 else a.ndim} channels)")
    if w is None:
        return a[..., :3].mean(-1)
    return np.tensordot(a[..., :3], w.astype(a.dtype), axes=([2], [0]))


def auto_channel(img) -> str:
    """The colour (``'red'``, ``'green'`` or ``'blue'``) in which an RGB(A) photograph's
    disks stand out the most: the largest difference between the bright and dark Otsu
    classes' medians (:func:`photojax.image.pixels.image_levels`). Photographs taken in
    green (or red) light carry the disks in that channel alone; PeGS's dark-field images
    (the red light almost free of fringes) give red.

    Measured: PeGS Step09 red 0.33 / green 0.17, Step06 0.29 / 0.25, hopper 0.42 / 0.004;
    shoham_day4 (green light) green 0.18-0.19 / red 0.004-0.06."""
    from photojax.image.pixels import image_levels

    a = np.asarray(img)
    seps = []
    for c in range(3):
        bg, fg = image_levels(a[..., c])
        seps.append(fg - bg)
    return ("red", "green", "blue")[int(np.argmax(seps))]


def frame_channel(img, spec, key: str) -> np.ndarray:
    """The channel ``spec`` (config key ``key``) of a photograph, for :func:`load_frame`.

    On a grayscale (H, W) image every spec whose weights add up to a positive number
    (``'red'``, the default fringe spec ``'green - 0.5*red'``, ...) reads the image itself:
    a single-channel camera records one intensity, used for the disks and the fringes. A
    spec whose weights add up to zero or less (``'green - red'``) has no meaning there and
    raises ``ValueError`` naming ``key``. ``'auto'``: the colour the disks stand out in
    most (:func:`auto_channel`; a grayscale image itself).
    """
    a = np.asarray(img)
    if isinstance(spec, str) and spec.strip().lower() == "auto":
        return a if a.ndim == 2 else select_channel(a, auto_channel(a))
    try:
        w = channel_weights(spec)
        if a.ndim == 2 and w is not None:
            if not w.sum() > 0:
                raise ValueError(f"{spec!r} does not apply to a single-channel image (its weights add up to "
                                 f"{w.sum():g}); set {key} = 'gray'")
            return a
        return select_channel(a, spec)
    except ValueError as e:
        raise ValueError(f"{key}: {e}" if key not in str(e) else str(e)) from None


def estimate_lighting(disk_image, mask=None, sigma: float | None = None) -> np.ndarray:
    """Smooth lighting field from an (unpolarised) disk image: normalised convolution of
    the pixels in ``mask`` (default: brighter than the Otsu threshold) with a wide Gaussian,
    scaled to mean 1 over the mask."""
    import cv2

    a = np.asarray(disk_image, np.float32)
    if mask is None:
        u8 = np.clip(a / max(float(a.max()), 1e-12) * 255, 0, 255).astype(np.uint8)
        t, _ = cv2.threshold(u8, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
        mask = u8 > t
    m = np.asarray(mask, np.float32)
    sigma = sigma or max(a.shape) / 12.0
    # the field is smooth on the scale sigma: blur a copy downscaled so that sigma is ~8 px
    # there (area averaging), then upscale bilinearly. A direct blur of a 3264 x 2448 frame
    # with sigma = 272 px costs minutes; this costs ~50 ms.
    H, W = a.shape
    q = max(1, int(sigma // 8))
    small = (max(1, W // q), max(1, H // q))
    am = cv2.resize(a * m, small, interpolation=cv2.INTER_AREA) if q > 1 else a * m
    ms = cv2.resize(m, small, interpolation=cv2.INTER_AREA) if q > 1 else m
    num = cv2.GaussianBlur(am, (0, 0), sigma / q)
    den = cv2.GaussianBlur(ms, (0, 0), sigma / q)
    if q > 1:
        num = cv2.resize(num, (W, H), interpolation=cv2.INTER_LINEAR)
        den = cv2.resize(den, (W, H), interpolation=cv2.INTER_LINEAR)
    L = num / np.maximum(den, 1e-6)
    L = np.where(den > 1e-3, L, np.nan)
    fill = np.nanmean(L) if np.isfinite(L).any() else 1.0
    L = np.nan_to_num(L, nan=fill)
    return L / max(float(L[m > 0].mean()) if m.any() else float(L.mean()), 1e-12)


def flat_field_correct(image, flat, dark=None) -> np.ndarray:
    """``(image - dark) / (flat / mean(flat))`` for a flat-field image or lighting field."""
    f = np.asarray(flat, np.float32)
    if f.shape != np.asarray(image).shape[:2]:
        raise ValueError(f"flat field shape {f.shape} differs from the image's {np.asarray(image).shape[:2]}")
    f = f / max(float(f.mean()), 1e-12)
    d = 0.0 if dark is None else np.asarray(dark, np.float32)
    return (np.asarray(image, np.float32) - d) / np.maximum(f, 1e-3)


class Frame(NamedTuple):
    """One loaded photograph.

    Attributes:
      disk_image: (H, W) float in [0, 1], the image used to find disks (red channel, or
        the separate unpolarised image).
      fringe_image: (H, W) float, the photoelastic image the forces are fitted to.
      raw: the image as read (RGB order), for overlays.
      path: source path or None.
      lighting: (H, W) lighting field used for the correction, or None.
      noise_step: std of the fringe image's quantisation error (:func:`quantisation_noise`),
        0 for a float image.
      jpeg: the file is a JPEG (:func:`is_jpeg`).
    """

    disk_image: np.ndarray
    fringe_image: np.ndarray
    raw: np.ndarray
    path: str | None = None
    lighting: np.ndarray | None = None
    noise_step: float = 0.0
    jpeg: bool = False


def is_jpeg(path) -> bool:
    """Whether the file holds a JPEG stream (its first bytes, whatever its suffix)."""
    try:
        with open(path, "rb") as f:
            return f.read(3) == b"\xff\xd8\xff"
    except OSError:
        return False


def intensity_step(raw, mode: str = "dtype") -> float:
    """One grey level of the stored values in the units :func:`normalise` gives them: 1 / the
    dtype's maximum (``'dtype'``), 1 / the stretched range (``'percentile'``); 0 for float data."""
    a = np.asarray(raw)
    if a.dtype.kind not in "iu":
        return 0.0
    if mode == "percentile":
        lo, hi = np.percentile(a, [0.1, 99.9])
        return 1.0 / max(float(hi - lo), 1e-12)
    return 1.0 / float(np.iinfo(a.dtype).max)


def quantisation_noise(raw, spec, mode: str = "dtype") -> float:
    """Std of the quantisation error of the channel ``spec`` of the image ``raw`` (as stored):
    one grey level :func:`intensity_step` over sqrt(12), times the norm of the channel weights
    (each stored channel rounds on its own; a grayscale image and ``'auto'``: one channel)."""
    step = intensity_step(raw, mode) / np.sqrt(12.0)
    if np.ndim(raw) == 2 or isinstance(spec, str) and spec.strip().lower() == "auto":
        return float(step)
    w = channel_weights(spec)
    return float(step * (np.sqrt(1.0 / 3.0) if w is None else np.linalg.norm(w)))


def load_frame(image, *, disk_channel="red", fringe_channel="green - 0.5*red", centers_image=None,
               centers_channel=None, flat_field=None, normalise_mode: str = "dtype",
               max_megapixels: float = DEFAULT_MAX_MEGAPIXELS) -> Frame:
    """Load a photograph (path or array) into disk and fringe images.

    Args:
      image: path or array (H, W) / (H, W, 3) RGB.
      disk_channel, fringe_channel: channel specs (see :func:`channel_weights`;
        ``disk_channel = 'auto'``: :func:`auto_channel`). A grayscale
        image is used as it is for both (any spec with positive total weight, the defaults
        included: :func:`frame_channel`).
      centers_image: optional separate unpolarised image (path/array) for disk detection.
      centers_channel: its channel spec (default ``disk_channel``).
      flat_field: None, ``"auto"`` (lighting estimated from the disk image and divided out
        of both images), a flat-field image path or an array.
      normalise_mode: ``"dtype"`` or ``"percentile"`` (:func:`normalise`).
      max_megapixels: largest image file accepted, checked before decoding
        (``image.max_megapixels``).
    """
    path = None
    if isinstance(image, (str, os.PathLike)):
        path = str(image)
        raw = read_image(image, max_megapixels)
    else:
        raw = np.asarray(image)
        if raw.size == 0 or raw.ndim not in (2, 3):
            raise ValueError(f"image is empty or has an unsupported shape {raw.shape}")
    a = normalise(raw, normalise_mode)
    if a.ndim == 3 and a.shape[2] not in (3, 4):
        raise ValueError(f"expected a grayscale or RGB(A) image, got {a.shape[2]} channels (shape {a.shape})")
    fringe = frame_channel(a, fringe_channel, "image.fringe_channel")
    if centers_image is not None:
        c = read_image(centers_image, max_megapixels) if isinstance(centers_image, (str, os.PathLike)) else \
            np.asarray(centers_image)
        c = normalise(c, normalise_mode)
        key = "image.centers_channel" if centers_channel else "image.disk_channel"
        disk = frame_channel(c, centers_channel or (disk_channel if c.ndim == 3 else "gray"), key)
        if disk.shape != fringe.shape:
            raise ValueError(f"centres image shape {disk.shape} differs from the image's {fringe.shape}")
    else:
        disk = frame_channel(a, disk_channel, "image.disk_channel")
    if not np.all(np.isfinite(fringe)) or not np.all(np.isfinite(disk)):
        raise ValueError(f"image {path or ''} contains non-finite values")
    L = None
    if flat_field is not None:
        if isinstance(flat_field, str) and flat_field == "auto":
            L = estimate_lighting(disk)
        else:
            ff = read_image(flat_field, max_megapixels) if isinstance(flat_field, (str, os.PathLike)) else \
                np.asarray(flat_field)
            ff = normalise(ff)
            L = ff.mean(-1) if ff.ndim == 3 else ff
        disk = flat_field_correct(disk, L)
        fringe = flat_field_correct(fringe, L)
    return Frame(np.ascontiguousarray(disk, np.float32), np.ascontiguousarray(fringe, np.float32), raw, path, L,
                 quantisation_noise(raw, fringe_channel, normalise_mode), path is not None and is_jpeg(path))


def find_images(paths) -> list[Path]:
    """Expand files and folders (sorted image files inside) into a list of image paths."""
    out = []
    for p in paths:
        p = Path(p)
        if p.is_dir():
            out += sorted(q for q in p.iterdir() if q.suffix.lower() in IMAGE_SUFFIXES)
        else:
            out.append(p)
    return out
