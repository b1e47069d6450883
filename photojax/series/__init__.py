"""Series of frames (movies): frame sources, tracking, warm starts, run tables, scale-out.

Public names are imported lazily from their modules:

* :mod:`~photojax.series.source`: ``open_frames`` (folders, globs, multi-page TIFF, video);
* :mod:`~photojax.series.track`: ``link_disks``, ``track_contacts``, ``contact_events``;
* :mod:`~photojax.series.linking`: ``LinkSettings`` (how ``link_disks`` links);
* :mod:`~photojax.series.warm`: ``WarmStart``, ``warm_start``;
* :mod:`~photojax.series.tables`: ``read_run``, ``RunTables``;
* :mod:`~photojax.series.runner`: ``run_series``.
"""
from __future__ import annotations

import importlib

_NAMES = {
    "open_frames": "source",
    "link_disks": "track", "track_contacts": "track", "contact_events": "track", "LinkSettings": "linking",
    "WarmStart": "warm", "warm_start": "warm",
    "read_run": "tables", "RunTables": "tables",
    "run_series": "runner",
}

__all__ = sorted(_NAMES)


def __getattr__(name):
    if name in _NAMES:
        return getattr(importlib.import_module(f"photojax.series.{_NAMES[name]}"), name)
    raise AttributeError(f"module 'photojax.series' has no attribute {name!r}")
