"""Identity through time: disks linked into tracks (trackpy), contacts named by their tracks,
contacts opening and closing.

A detector numbers the disks of each frame afresh (reading order), so disk ``id`` 7 of one
frame need not be disk 7 of the next. :func:`link_disks` links the detections of successive
frames into tracks in two passes. First trackpy (minimum total displacement, no disk used
twice) within a search range of half the median radius: between two photographs of a
quasi-static packing a disk mostly moves far less than a radius, while two distinct disks'
centres are at least about two radii apart, so every detection has at most one candidate and
the link is unambiguous. Then, for the disks that moved farther (a rearrangement: disks
sliding together by a radius or more), :func:`photojax.series.linking.relink` joins the
tracks broken between two frames, each predicted from the displacements of its linked
neighbours, and refuses the joins it cannot tell apart (see that module). A detection with
no predecessor starts a new track (a disk entering the view); a track with no successor
ends (a disk leaving), unless it reappears within ``memory`` frames.

Track ids are ``0 .. n_tracks - 1`` in order of first appearance (first frame, then the
first position in reading order: rows of one radius, top to bottom, then left to right),
so they do not depend on the order of the table's rows nor on the detector's ids.

:func:`track_contacts` names each contact by the tracks of its two disks (``track1``,
``track2``; a wall keeps its negative code, ``-1``); :func:`contact_events` lists the
frames where a pair of tracks comes into contact (``open``) or parts (``close``). All
walls share the code ``-1``, so a disk's wall contacts count as one pair ``(track, -1)``
(touching some wall or not).
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from photojax.series.linking import LinkSettings, relink

__all__ = ["contact_events", "default_search_range", "link_disks", "track_contacts"]


def _check_columns(df, needed, what: str) -> pd.DataFrame:
    if not isinstance(df, pd.DataFrame):
        raise ValueError(f"{what} must be a DataFrame with columns {', '.join(needed)}, got {type(df).__name__}")
    missing = [c for c in needed if c not in df]
    if missing:
        raise ValueError(f"{what} lacks the column(s) {', '.join(missing)} (needs {', '.join(needed)})")
    return df


def _check_disks(disks) -> pd.DataFrame:
    df = _check_columns(disks, ("frame", "id", "x", "y", "r"), "disks table")
    xyr = df[["x", "y", "r"]].to_numpy(float)
    if not np.isfinite(xyr).all() or (xyr[:, 2] <= 0).any():
        bad = int(np.flatnonzero(~np.isfinite(xyr).all(1) | ~(xyr[:, 2] > 0))[0])
        raise ValueError(f"disks table row {bad}: x, y must be finite and r > 0 (px); fix or drop that row")
    if df.duplicated(["frame", "id"]).any():
        f, i = df.loc[df.duplicated(["frame", "id"]), ["frame", "id"]].iloc[0]
        raise ValueError(f"disks table has disk id {i} twice in frame {f}; ids must be unique within a frame")
    return df


def default_search_range(r, settings: LinkSettings = LinkSettings()) -> float:
    """Default linking range (px): ``settings.search_range`` (half) times the median radius; see
    the module docstring."""
    return settings.search_range * float(np.median(np.asarray(r, float)))


def _first_appearance_order(frame, x, y, r, particle) -> np.ndarray:
    """Track ids 0..n-1 for trackpy's particle labels, by first frame then reading order."""
    first = pd.DataFrame({"p": particle, "frame": frame, "x": x, "y": y}).sort_values(
        ["frame", "y", "x"], kind="stable").drop_duplicates("p")
    band = np.floor(first["y"].to_numpy() / max(float(np.median(r)), 1.0))
    order = np.lexsort((first["x"].to_numpy(), band, first["frame"].to_numpy()))
    new = dict(zip(first["p"].to_numpy()[order], range(len(order))))
    return np.array([new[p] for p in particle], int)


def link_disks(disks: pd.DataFrame, search_range: float | None = None, memory: int = 0,
               settings: LinkSettings = LinkSettings()) -> pd.DataFrame:
    """Link per-frame disk detections into tracks (trackpy, then the second pass of
    :mod:`photojax.series.linking` for displacements beyond the search range).

    Args:
      disks: DataFrame with at least ``frame, id, x, y, r`` (one row per disk per frame;
        0-based px, ``id`` unique within a frame); other columns are kept.
      search_range: trackpy's largest displacement between two frames (px); default
        :func:`default_search_range` (``settings.search_range`` median radii).
      memory: frames a disk may be missing (undetected) and still keep its track.
      settings: :class:`~photojax.series.linking.LinkSettings` (the search range in radii,
        the second pass on or off and its gates).
    Returns:
      a copy of ``disks`` (same rows, same order) with an int column ``track``
      (``0 .. n_tracks - 1`` by first appearance, see the module docstring).
    Raises:
      ValueError: missing columns, non-finite values, duplicate ids in a frame, a
        non-positive search range, negative memory or settings of another type.
    """
    import trackpy

    if not isinstance(settings, LinkSettings):
        raise ValueError(f"settings must be a photojax.series.LinkSettings, got {type(settings).__name__}")
    df = _check_disks(disks)
    out = df.copy()
    if len(df) == 0:
        out["track"] = pd.Series(dtype=int)
        return out
    sr = default_search_range(df["r"], settings) if search_range is None else float(search_range)
    if not np.isfinite(sr) or sr <= 0:
        raise ValueError(f"search_range = {search_range!r} must be a positive number of px")
    if int(memory) != memory or memory < 0:
        raise ValueError(f"memory = {memory!r} must be an integer >= 0 (frames)")
    feats = pd.DataFrame({"frame": df["frame"].to_numpy(int), "x": df["x"].to_numpy(float),
                          "y": df["y"].to_numpy(float), "row": np.arange(len(df))})
    trackpy.quiet()
    linked = trackpy.link(feats, sr, pos_columns=["x", "y"], t_column="frame", memory=int(memory))
    particle = np.empty(len(df), int)
    particle[linked["row"].to_numpy()] = linked["particle"].to_numpy()
    if settings.relink:
        particle = relink(feats["frame"].to_numpy(), feats[["x", "y"]].to_numpy(), df["r"].to_numpy(float), particle,
                          settings)
    out["track"] = _first_appearance_order(feats["frame"].to_numpy(), feats["x"].to_numpy(), feats["y"].to_numpy(),
                                           df["r"].to_numpy(float), particle)
    return out


def track_contacts(contacts: pd.DataFrame, disks_tracked: pd.DataFrame) -> pd.DataFrame:
    """Name each contact by the tracks of its disks.

    Args:
      contacts: DataFrame with at least ``frame, id1, id2`` (``id2 < 0``: a wall, -1);
        other columns are kept.
      disks_tracked: :func:`link_disks`'s output (``frame, id, track``).
    Returns:
      a copy of ``contacts`` with int columns ``track1, track2`` (``track2`` = ``id2``
      for walls).
    Raises:
      ValueError: a contact names a disk the disks table does not have in that frame.
    """
    c = _check_columns(contacts, ("frame", "id1", "id2"), "contacts table")
    d = _check_columns(disks_tracked, ("frame", "id", "track"), "tracked disks table")
    key = pd.MultiIndex.from_arrays([d["frame"].to_numpy(int), d["id"].to_numpy(int)])
    tracks = pd.Series(d["track"].to_numpy(int), index=key)
    out = c.copy()
    frame = c["frame"].to_numpy(int)
    for side in ("1", "2"):
        ids = c["id" + side].to_numpy(int)
        disk = ids >= 0
        pos = tracks.index.get_indexer(pd.MultiIndex.from_arrays([frame[disk], ids[disk]]))
        if (pos < 0).any():
            k = int(np.flatnonzero(pos < 0)[0])
            raise ValueError(f"contact with disk id {ids[disk][k]} in frame {frame[disk][k]}: no such disk in the "
                             f"tracked disks table; link the same frames' disks table (link_disks) first")
        t = ids.copy()
        t[disk] = tracks.to_numpy()[pos]
        out["track" + side] = t
    return out


def _pairs(contacts_tracked: pd.DataFrame) -> pd.DataFrame:
    """Unique unordered ``(frame, track1, track2)``: disk pairs as (smaller, larger) track,
    walls as (track, wall code)."""
    c = _check_columns(contacts_tracked, ("frame", "track1", "track2"), "tracked contacts table")
    t1, t2 = c["track1"].to_numpy(int), c["track2"].to_numpy(int)
    wall = (t1 < 0) | (t2 < 0)
    a = np.where(wall, np.maximum(t1, t2), np.minimum(t1, t2))
    b = np.where(wall, np.minimum(t1, t2), np.maximum(t1, t2))
    return pd.DataFrame({"frame": c["frame"].to_numpy(int), "track1": a, "track2": b}).drop_duplicates()


def contact_events(contacts_tracked: pd.DataFrame, frames=None) -> pd.DataFrame:
    """Contacts opening and closing between successive frames.

    A pair present in frame ``t`` and not in the previous frame opens at ``t``; a pair
    present in the previous frame and not in ``t`` closes at ``t``. Each unordered pair
    counts once (a contact listed from both disks is one contact); the first frame has no
    previous frame and no events.

    Args:
      contacts_tracked: :func:`track_contacts`'s output (``frame, track1, track2``).
      frames: all frame numbers of the series, in order (default: the table's frames,
        sorted); give them when a frame may have no contacts at all.
    Returns:
      DataFrame ``track1, track2, frame, event`` (``"open"`` / ``"close"``; disk pairs
      with ``track1 < track2``, walls as ``(track, -1)``), sorted by frame then pair.
    """
    pairs = _pairs(contacts_tracked)
    frames = np.unique(pairs["frame"]) if frames is None else np.asarray(list(frames), int)
    step = pd.Series(np.arange(len(frames)), index=frames)
    unknown = ~pairs["frame"].isin(step.index)
    if unknown.any():
        raise ValueError(f"contacts in frame {int(pairs['frame'][unknown].iloc[0])}, which is not in frames; "
                         f"give all frames of the series")
    pairs["k"] = step.loc[pairs["frame"]].to_numpy()
    before = pairs.assign(k=pairs["k"] + 1)
    both = pairs[["k", "track1", "track2"]].merge(before[["k", "track1", "track2"]], how="outer", indicator=True)
    both = both[(both["k"] >= 1) & (both["k"] < len(frames)) & (both["_merge"] != "both")]
    ev = pd.DataFrame({"track1": both["track1"].to_numpy(int), "track2": both["track2"].to_numpy(int),
                       "frame": frames[both["k"].to_numpy(int)] if len(both) else np.zeros(0, int),
                       "event": np.where(both["_merge"] == "left_only", "open", "close")})
    return ev.sort_values(["frame", "track1", "track2", "event"], kind="stable").reset_index(drop=True)
