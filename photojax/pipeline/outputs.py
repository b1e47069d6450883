"""A frame's output folder: written atomically, found again by the next run."""
from __future__ import annotations

import os
import shutil
import tempfile
import time
from pathlib import Path

from photojax.pipeline.config import OUTPUT_FILES

__all__ = ["OUTPUT_FILES", "frame_dir", "is_done", "write_frame"]


def frame_dir(out, image_path) -> Path:
    """Output folder of one frame: ``OUT/<image stem>``."""
    return Path(out) / Path(image_path).stem


def write_frame(result, folder, *, overlay: bool = True, adjacency_name: str = "adjacency.txt",
                extra_timings: dict | None = None) -> Path:
    """Write one frame's outputs into ``folder`` atomically: everything is written into a
    temporary sibling folder that then replaces ``folder`` in one rename, so a crash never
    leaves a half-written frame (``summary.json`` present means the frame is complete)."""
    from photojax.files import current_umask, write_csv_atomic, write_json_atomic
    from photojax.image.pegs import write_adjacency

    folder = Path(folder)
    folder.parent.mkdir(parents=True, exist_ok=True)
    t = time.perf_counter()
    tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", suffix=".tmp", dir=folder.parent))
    try:
        write_csv_atomic(tmp / "contacts.csv", result.contacts, float_format="%.10g")
        write_csv_atomic(tmp / "disks.csv", result.disks, float_format="%.10g")
        write_adjacency(tmp / adjacency_name, result.contacts)
        if overlay:
            from photojax.plot import frame_overlay

            frame_overlay(result.observed, result.fitted, result.disks, result.contacts, tmp / "overlay.png",
                          title=f"{Path(str(result.summary.get('image') or 'frame')).name}: "
                                f"{result.summary['n_disks']} disks, {result.summary['n_contacts']} contacts, "
                                f"Z = {result.summary['Z']:.2f}", walls=result.walls)
        os.chmod(tmp, 0o777 & ~current_umask())  # mkdtemp creates 0700: use the usual mode
        summary = dict(result.summary)
        summary["timings_s"] = dict(summary["timings_s"], write=time.perf_counter() - t, **(extra_timings or {}))
        write_json_atomic(tmp / "summary.json", summary)
        old = None
        if folder.exists():
            old = folder.with_name(f".{folder.name}.old.{os.getpid()}")
            os.replace(folder, old)
        os.replace(tmp, folder)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return folder


def is_done(folder) -> bool:
    return (Path(folder) / "summary.json").is_file()
