"""Frames of an experiment: folders, glob patterns, image files, multi-page TIFFs, videos.

:func:`open_frames` turns the inputs into a list of
:class:`~photojax.pipeline.run.FramePlan` without decoding any pixels; :func:`read_frame`
reads one frame when it is needed.

Inputs (in the order given; a folder's and a glob's files sorted by name; a file given
twice is one input):

* a folder: the image and video files directly inside it;
* a glob pattern (``frames/*.png``, ``run/**/*.tif``): the matching image and video files;
* an image file (``.png .tif .tiff .jpg .jpeg .bmp``): one frame, planned exactly as
  :func:`photojax.pipeline.run.plan_frames` plans it (folder name from the file stem,
  frame number the last integer in the stem); :func:`read_frame` returns its path, so
  the pipeline's loader applies (channels, bit depth, size limit);
* a multi-page TIFF (tifffile's first series has more than one page and its first axis
  is not a channel or sample axis): each page is a frame;
* a video (``.mp4 .avi .mov .mkv .webm .m4v .mpg .mpeg``, read through imageio's PyAV
  plugin): each video frame is a frame, in presentation order.

Frames inside a file (pages, video frames): ``page`` is the 0-based index in the file,
the frame number is ``page + 1`` and the output folder is ``<name>-<frame:06d>`` where
``<name>`` is the folder :func:`~photojax.pipeline.run.plan_frames` would give the file
itself (its stem, e.g. ``movie.mp4`` page 0 -> folder ``movie-000001``, frame 1), so the
frame number is again the last integer of the folder name.

Timestamps (``FramePlan.timestamp``, seconds, None where the file has none):

* video: the frame's presentation time stamp times the stream's time base (the clock of
  the file, usually 0 at the first frame);
* multi-page TIFF: ``page * finterval`` where the ImageJ metadata has a frame interval
  ``finterval`` (s), else the page's TIFF ``DateTime`` tag;
* image file: EXIF ``DateTimeOriginal`` (with ``SubSecTimeOriginal`` and
  ``OffsetTimeOriginal`` where present), else the ``DateTime`` tag.

Clock dates (``YYYY:MM:DD HH:MM:SS``) become POSIX seconds; a date without a UTC offset is
read as UTC, which keeps the differences between the frames of one camera right.

Nothing is decoded by :func:`open_frames`: a TIFF's page headers, a video's packet
headers and an image's EXIF block are read, the pixels only by :func:`read_frame`. Each
thread keeps the last video it read open (:func:`close_videos` closes it), so reading a
video's frames in order decodes each frame once; a jump back decodes from the keyframe
before it.
"""
from __future__ import annotations

import datetime
import glob
import os
import threading
from pathlib import Path

import numpy as np

from photojax.image.io import IMAGE_SUFFIXES
from photojax.pipeline.run import FramePlan, plan_frames

__all__ = ["VIDEO_SUFFIXES", "close_videos", "open_frames", "read_frame"]

VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg")
_TIFF = (".tif", ".tiff")
_KNOWN = IMAGE_SUFFIXES + VIDEO_SUFFIXES
_OPEN = threading.local()  # this thread's open video: (path, mtime, imageio reader)
_EXIF_IFD, _DATETIME, _DATETIME_ORIGINAL, _SUBSEC_ORIGINAL, _OFFSET_ORIGINAL = 0x8769, 306, 36867, 37521, 36881


def _media(paths) -> list[Path]:
    return sorted((p for p in map(Path, paths) if p.is_file() and p.suffix.lower() in _KNOWN), key=str)


def _expand(item) -> list[Path]:
    """The files one input stands for."""
    p = Path(item)
    if p.is_dir():
        files = _media(p.iterdir())
        if not files:
            raise ValueError(f"folder {p} holds no image or video files ({' '.join(_KNOWN)}); give the folder "
                             f"that holds the frames, or a glob pattern such as {p / '*.png'}")
        return files
    if p.exists():
        return [p]
    if glob.has_magic(str(item)):
        files = _media(glob.glob(str(item), recursive=True))
        if not files:
            raise FileNotFoundError(f"no image or video files match the pattern {item}; check the pattern "
                                    f"(quote it so that the shell does not expand it)")
        return files
    raise FileNotFoundError(f"input not found: {p}; give an existing image, multi-page TIFF, video, folder or "
                            f"glob pattern")


def _clock(text) -> float | None:
    """POSIX seconds of an EXIF/TIFF date ``YYYY:MM:DD HH:MM:SS`` (UTC unless ``offset``)."""
    try:
        t = datetime.datetime.strptime(str(text).strip().strip("\x00"), "%Y:%m:%d %H:%M:%S")
    except ValueError:
        return None
    return t.replace(tzinfo=datetime.timezone.utc).timestamp()


def _exif_time(path: Path) -> float | None:
    """The EXIF capture time of an image file (see the module docstring), or None."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            exif = im.getexif()
    except Exception:  # not readable by PIL: the loader reports it when the frame is read
        return None
    sub = exif.get_ifd(_EXIF_IFD)
    t = _clock(sub.get(_DATETIME_ORIGINAL))
    if t is None:
        return _clock(exif.get(_DATETIME))
    frac = str(sub.get(_SUBSEC_ORIGINAL, "")).strip().strip("\x00")
    if frac.isdigit():
        t += float("0." + frac)
    off = str(sub.get(_OFFSET_ORIGINAL, "")).strip().strip("\x00")
    if len(off) == 6 and off[0] in "+-" and off[3] == ":" and (off[1:3] + off[4:]).isdigit():
        t -= (1 if off[0] == "+" else -1) * (int(off[1:3]) * 3600 + int(off[4:]) * 60)
    return t


def _tiff_pages(path: Path) -> list[float | None] | None:
    """Timestamps of the pages of a multi-page TIFF, or None for a single image."""
    import tifffile

    try:
        with tifffile.TiffFile(str(path)) as tif:
            series = tif.series[0]
            n = len(series.pages)
            if n < 2 or series.axes[:1] in ("C", "S"):
                return None
            interval = (tif.imagej_metadata or {}).get("finterval")
            if interval:
                return [k * float(interval) for k in range(n)]
            stamps = []
            for page in series.pages:
                tag = getattr(page, "tags", {}).get(_DATETIME) if page is not None else None
                stamps.append(_clock(tag.value) if tag is not None else None)
            return stamps
    except (tifffile.TiffFileError, OSError, ValueError, IndexError):
        return None  # not a TIFF tifffile reads: a plain image, read (or refused) by the loader


def _video_times(path: Path) -> list[float]:
    """Presentation times (s) of a video's frames, from the packet headers (no decoding)."""
    import av

    try:
        with av.open(str(path)) as box:
            if not box.streams.video:
                raise ValueError(f"{path} has no video stream; give a video file or the folder of its frames")
            stream = box.streams.video[0]
            pts = sorted(p.pts for p in box.demux(stream) if p.pts is not None and p.size > 0)
            base = float(stream.time_base)
    except av.error.FFmpegError as e:
        raise ValueError(f"could not read video {path}: {e}; check the file, or convert it "
                         f"(e.g. ffmpeg -i {path.name} frames-%06d.png) and give the folder of frames") from None
    if not pts:
        raise ValueError(f"video {path} has no frames; check the file")
    return [p * base for p in pts]


def _inner(path: Path) -> list[float | None] | None:
    """Timestamps of the frames inside ``path`` (pages or video frames), None for an image."""
    if path.suffix.lower() in VIDEO_SUFFIXES:
        return _video_times(path)
    if path.suffix.lower() in _TIFF and path.stat().st_size > 0:
        return _tiff_pages(path)
    return None


def open_frames(inputs) -> list[FramePlan]:
    """Plan the frames of an experiment (see the module docstring for the inputs, frame
    numbers, folder names and timestamps); nothing is decoded.

    Args:
      inputs: a path or glob pattern (str / PathLike), or a list of them.
    Returns:
      list of :class:`~photojax.pipeline.run.FramePlan`, in input order; ``page`` is None
      for an image file, else the frame's 0-based index in its file.
    Raises:
      FileNotFoundError: an input that does not exist, a pattern that matches nothing.
      ValueError: an empty folder, an unreadable video, two frames sharing a folder.
    """
    items = [inputs] if isinstance(inputs, (str, os.PathLike)) else list(inputs)
    if not items:
        raise ValueError("no inputs given; give image files, a folder, a glob pattern, a multi-page TIFF or a video")
    seen, files = set(), []
    for f in (f for item in items for f in _expand(item)):
        if f.resolve() not in seen:
            seen.add(f.resolve())
            files.append(f)
    inner = {f: _inner(f) for f in files}
    plain = {p.path: p for p in plan_frames([f for f in files if inner[f] is None])}
    boxes = {p.path: p.folder for p in plan_frames([f for f in files if inner[f] is not None])}
    plans = []
    for f in files:
        if inner[f] is None:
            plan = plain[f.resolve()]
            plans.append(plan._replace(timestamp=_exif_time(plan.path)))
            continue
        name = boxes[f.resolve()]
        plans += [FramePlan(f.resolve(), k + 1, f"{name}-{k + 1:06d}", k, t) for k, t in enumerate(inner[f])]
    folders = [p.folder for p in plans]
    if len(set(folders)) != len(folders):
        dup = next(n for n in folders if folders.count(n) > 1)
        clash = sorted({str(p.path) for p in plans if p.folder == dup})
        raise ValueError(f"inputs {', '.join(clash)} would share the output folder {dup}: rename one")
    return plans


def _planar(a: np.ndarray) -> np.ndarray:
    """A planar (3|4, H, W) page as (H, W, 3|4), a single channel as (H, W)."""
    if a.ndim == 3 and a.shape[0] in (3, 4) and a.shape[2] not in (1, 3, 4):
        a = np.moveaxis(a, 0, -1)
    return a[..., 0] if a.ndim == 3 and a.shape[2] == 1 else a


def read_frame(plan: FramePlan):
    """What :func:`photojax.pipeline.frame.solve_image` takes for one planned frame: the
    path of an image file, else the page or video frame as an array (H, W) or (H, W, 3)
    (as stored: uint8/uint16/float; RGB for video).

    Raises:
      FileNotFoundError: the file is gone; ValueError: the page or frame cannot be read.
    """
    if plan.page is None:
        return plan.path
    path = Path(plan.path)
    if not path.exists():
        raise FileNotFoundError(f"frame source not found: {path}; it moved since the frames were planned")
    try:
        if path.suffix.lower() in _TIFF:
            import tifffile

            return _planar(np.asarray(tifffile.imread(str(path), series=0, key=int(plan.page))))
        return np.asarray(_video(path).read(index=int(plan.page)))
    except (OSError, ValueError, IndexError, StopIteration, RuntimeError) as e:
        close_videos()
        raise ValueError(f"could not read frame {plan.page} (0-based) of {path}: {e}; check the file") from None


def _video(path: Path):
    """This thread's open imageio (PyAV) reader of ``path``, kept between calls: reading
    the next frame then decodes one frame, not the run from the last keyframe."""
    import imageio.v3 as iio

    key = (str(path), path.stat().st_mtime_ns)
    held = getattr(_OPEN, "video", None)
    if held is None or held[0] != key:
        close_videos()
        _OPEN.video = (key, iio.imopen(str(path), "r", plugin="pyav"))
    return _OPEN.video[1]


def close_videos() -> None:
    """Close the video this thread keeps open for :func:`read_frame` (if any)."""
    held = getattr(_OPEN, "video", None)
    _OPEN.video = None
    if held is not None:
        held[1].close()
