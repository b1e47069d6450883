"""A frame's output folder: written atomically, replaced without a gap, found again by the
next run.

A frame is written into a hidden temporary sibling ``.<folder>~<random>.tmp`` that then takes
the folder's place in one step: a plain rename when the folder is new, else an atomic
exchange of the two folders (Linux ``renameat2(RENAME_EXCHANGE)``; two renames where the
system lacks it), after which the old results, now under the temporary name, are deleted. So
a crash at any moment leaves the frame folder either absent, complete and old, or complete
and new, plus possibly a hidden ``.<folder>~<random>.tmp`` / ``.old`` folder that
:func:`clean_stale` removes (``photojax solve`` calls it at start). ``summary.json`` present
means the frame is complete.
"""
from __future__ import annotations

import ctypes
import errno
import os
import shutil
import tempfile
import time
from pathlib import Path

from photojax.pipeline.config import OUTPUT_FILES

__all__ = ["OUTPUT_FILES", "exchange_dirs", "frame_dir", "is_done", "replace_dir", "stale_owner", "write_frame"]

_RENAME_EXCHANGE = 2  # linux/fs.h
_AT_FDCWD = -100


def frame_dir(out, image_path) -> Path:
    """Output folder of one image on its own: ``OUT/<image stem>`` (``photojax solve`` names
    the folders of a batch with :func:`photojax.pipeline.run.plan_frames`, which keeps the
    stem where it is unique)."""
    return Path(out) / Path(image_path).stem


def _renameat2(a, b, flags: int) -> bool:
    """``renameat2(a, b, flags)``; False where the system or file system lacks it."""
    try:
        fn = ctypes.CDLL(None, use_errno=True).renameat2
    except (AttributeError, OSError):
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    if fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), flags) == 0:
        return True
    e = ctypes.get_errno()
    if e in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EPERM):
        return False
    raise OSError(e, os.strerror(e), str(a), None, str(b))


def exchange_dirs(a, b) -> bool:
    """Swap two existing directories atomically (both paths exist at every moment).

    Returns:
      True when swapped in one step; False (nothing changed) where the system has no atomic
      exchange.
    """
    return _renameat2(a, b, _RENAME_EXCHANGE)


def _side_name(folder: Path, kind: str) -> Path:
    return folder.with_name(f".{folder.name}~{os.getpid()}x{time.monotonic_ns()}.{kind}")


def stale_owner(name: str) -> str | None:
    """The frame folder a hidden ``.<folder>~<random>.tmp`` / ``.old`` entry belongs to, or None."""
    if not name.startswith(".") or "~" not in name or not name.endswith((".tmp", ".old")):
        return None
    return name[1:].rsplit("~", 1)[0] or None


def replace_dir(new, folder) -> None:
    """Put the complete directory ``new`` in place of ``folder`` and delete the old one;
    ``folder`` (when it existed) is never missing meanwhile, where the system has an atomic
    exchange."""
    new, folder = Path(new), Path(folder)
    if not folder.exists():
        os.rename(new, folder)
    elif exchange_dirs(new, folder):  # the old results are now at `new`
        shutil.rmtree(new, ignore_errors=True)
    else:
        old = _side_name(folder, "old")
        os.rename(folder, old)
        os.rename(new, folder)
        shutil.rmtree(old, ignore_errors=True)


def _write_tables(result, tmp: Path, overlay: bool, adjacency_name: str):
    from photojax.files import write_csv_atomic
    from photojax.image.pegs import write_adjacency

    write_csv_atomic(tmp / "contacts.csv", result.contacts, float_format="%.10g")
    write_csv_atomic(tmp / "disks.csv", result.disks, float_format="%.10g")
    write_adjacency(tmp / adjacency_name, result.contacts)
    if overlay:
        from photojax.plot import frame_overlay

        s = result.summary
        frame_overlay(result.observed, result.fitted, result.disks, result.contacts, tmp / "overlay.png",
                      title=f"{Path(str(s.get('image') or 'frame')).name}: {s['n_disks']} disks, "
                            f"{s['n_contacts']} contacts, Z = {s['Z']:.2f}", walls=result.walls)


def write_frame(result, folder, *, overlay: bool = True, adjacency_name: str = "adjacency.txt",
                extra_timings: dict | None = None) -> Path:
    """Write one frame's outputs into ``folder`` atomically (see the module docstring).

    Args:
      result: a :class:`~photojax.pipeline.frame.FrameResult`.
      folder: the frame folder (created, or replaced when it exists).
      overlay: also write ``overlay.png``.
      adjacency_name: the PeGS2 adjacency file's name: a plain file name other than the
        frame's other outputs (``output.adjacency_name``; ``ValueError`` otherwise).
      extra_timings: more entries for ``summary.json``'s ``timings_s``.

    Returns:
      ``folder``.
    """
    from photojax.files import current_umask, write_json_atomic
    from photojax.pipeline.config import OutputSettings

    adjacency_name = OutputSettings(adjacency_name=adjacency_name).adjacency_name  # checked
    folder = Path(folder)
    folder.parent.mkdir(parents=True, exist_ok=True)
    t = time.perf_counter()
    tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}~", suffix=".tmp", dir=folder.parent))
    try:
        _write_tables(result, tmp, overlay, adjacency_name)
        os.chmod(tmp, 0o777 & ~current_umask())  # mkdtemp creates 0700: use the usual mode
        summary = dict(result.summary)
        summary["timings_s"] = dict(summary["timings_s"], write=time.perf_counter() - t, **(extra_timings or {}))
        write_json_atomic(tmp / "summary.json", summary)
        replace_dir(tmp, folder)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return folder


def is_done(folder) -> bool:
    """Whether ``folder`` holds a complete frame (its ``summary.json``)."""
    return (Path(folder) / "summary.json").is_file()
