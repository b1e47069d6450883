"""PeGS / PeGS2 table formats: disk-centre files and adjacency (contact-force) lists.

PeGS/PeGS2 (MATLAB) files are 1-based: the readers subtract 1 from coordinates and ids,
the writers add 1 back, so photojax works in 0-based pixel centres throughout.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pandas as pd

from photojax.files import write_csv_atomic

__all__ = ["read_adjacency", "read_centers", "write_adjacency", "write_centers"]


def _read_numeric_table(path, ncols_ok) -> tuple[np.ndarray, list[str] | None]:
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"file not found: {path}")
    text = path.read_text().strip()
    if not text:
        raise ValueError(f"{path} is empty")
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    header = None
    first = re.split(r"[,\s;]+", lines[0].strip())
    try:
        [float(v) for v in first]
    except ValueError:
        header = [h.strip().strip("'\"").lower() for h in first]
        lines = lines[1:]
    rows = [[float(v) for v in re.split(r"[,\s;]+", ln.strip()) if v != ""] for ln in lines]
    if not rows:
        raise ValueError(f"{path} has no data rows")
    n = {len(r) for r in rows}
    if len(n) != 1 or n.pop() not in ncols_ok:
        raise ValueError(f"{path}: expected rows of {ncols_ok} numbers, got lengths {sorted({len(r) for r in rows})}")
    return np.asarray(rows, float), header


def read_centers(path, *, one_based: bool | None = None, frame: int | None = None) -> pd.DataFrame:
    """Read disk centres: PeGS ``x, y, r, edge`` files, tracked ``frame, id, x, y, r, edge``
    files (PeGS2 particle_positions / centers_tracked), or a user CSV ``x, y, r`` (with or
    without a header).

    ``one_based``: subtract 1 from x, y (MATLAB). Default: True for PeGS files (4 or 6
    columns) and False for a 3-column user CSV. ``frame``: pick one frame of a tracked file.
    Returns a DataFrame with columns ``x, y, r, edge`` (+ ``frame, id`` for tracked files;
    ids converted to 0-based).
    """
    a, header = _read_numeric_table(path, (3, 4, 6))
    if a.shape[1] == 6:
        df = pd.DataFrame(a, columns=["frame", "id", "x", "y", "r", "edge"])
        df["frame"] = df["frame"].astype(int)
        df["id"] = df["id"].astype(int) - 1
        if frame is not None:
            df = df[df.frame == int(frame)].reset_index(drop=True)
            if df.empty:
                raise ValueError(f"{path} has no rows for frame {frame}")
        ob = True if one_based is None else one_based
    elif a.shape[1] == 4:
        df = pd.DataFrame(a, columns=["x", "y", "r", "edge"])
        ob = True if one_based is None else one_based
    else:
        cols = header if header and set(header) >= {"x", "y", "r"} else ["x", "y", "r"]
        df = pd.DataFrame(a, columns=cols)[["x", "y", "r"]]
        df["edge"] = 0
        ob = False if one_based is None else one_based
    if ob:
        df["x"] -= 1.0
        df["y"] -= 1.0
    df["edge"] = df["edge"].astype(int)
    if (df["r"] <= 0).any() or not np.isfinite(df[["x", "y", "r"]].to_numpy()).all():
        raise ValueError(f"{path}: radii must be > 0 and coordinates finite")
    return df


def write_centers(path, df: pd.DataFrame) -> Path:
    """Write a PeGS-style ``x, y, r, edge`` file (1-based coordinates), atomically."""
    out = pd.DataFrame({"x": df["x"] + 1.0, "y": df["y"] + 1.0, "r": df["r"],
                        "edge": df["edge"] if "edge" in df else 0})
    return write_csv_atomic(path, out, header=False)


def read_adjacency(path) -> pd.DataFrame:
    """PeGS2 adjacency list ``frame, id1, id2, Ft, Fn`` -> DataFrame ``frame, id1, id2,
    ft, fn`` with 0-based ids (walls stay -1)."""
    a, _ = _read_numeric_table(path, (5,))
    df = pd.DataFrame(a, columns=["frame", "id1", "id2", "ft", "fn"])
    for k in ("frame", "id1", "id2"):
        df[k] = df[k].astype(int)
    for k in ("id1", "id2"):
        df[k] = np.where(df[k] > 0, df[k] - 1, df[k])
    return df


def write_adjacency(path, contacts: pd.DataFrame, frame: int | None = None) -> Path:
    """Write a PeGS2-style adjacency file ``frame, id1, id2, Ft, Fn`` (1-based ids, walls
    -1; no header) from a contacts table with 0-based ``id1, id2, ft, fn``, atomically."""
    fr = contacts["frame"].to_numpy() if frame is None and "frame" in contacts else np.full(len(contacts), frame or 1)
    id1 = contacts["id1"].to_numpy().astype(int)
    id2 = contacts["id2"].to_numpy().astype(int)
    out = pd.DataFrame({"frame": np.asarray(fr, int), "id1": np.where(id1 >= 0, id1 + 1, id1),
                        "id2": np.where(id2 >= 0, id2 + 1, id2), "Ft": contacts["ft"].to_numpy(),
                        "Fn": contacts["fn"].to_numpy()})
    return write_csv_atomic(path, out, header=False, float_format="%.10g")
