"""The run tables: every frame of an output folder as one dataset (Parquet), with tracks.

``photojax solve`` writes, beside the frame folders (which stay the record of each frame),
``OUT/tables/``::

    OUT/tables/manifest.json                      frames (in order), block size, columns
    OUT/tables/<table>/block=NNNNNN/part-0.parquet

for the tables ``disks``, ``contacts``, ``frames`` and ``events`` (see :class:`RunTables`).
The frames are ordered by (frame number, folder); block ``NNNNNN`` (zero-padded) holds the
frames at positions ``NNNNNN * block_size`` to ``(NNNNNN + 1) * block_size - 1`` of that
order (an event belongs to the block of its frame). Any Parquet reader reads them, e.g.
``pandas.read_parquet("OUT/tables/disks")`` (the ``block`` column comes from the folder
names); :func:`read_run` returns them as pandas DataFrames.

Crash safety: the tables are a deterministic function of the complete frame folders
(:func:`~photojax.pipeline.outputs.is_done`): :func:`write_tables` reads every one, links
the disks into tracks over the whole run, writes the whole dataset into a hidden temporary
folder ``OUT/.tables~<random>.tmp`` and then swaps it in place of ``OUT/tables`` in one step
(:func:`~photojax.pipeline.outputs.replace_dir`). So ``OUT/tables`` is at every moment
absent, or complete for the frames done when it was written, each frame exactly once; a
temporary left by a killed run is removed by the next run
(:func:`~photojax.pipeline.run.clean_stale`). Rewriting the whole dataset costs one read of
every frame folder (seconds for thousands of frames).
"""
from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pandas as pd

__all__ = ["RunTables", "TABLES", "frames_table", "read_run", "write_tables"]

#: the run tables' folder inside ``OUT``
TABLES = "tables"
_NAMES = ("disks", "contacts", "frames", "events")
_MANIFEST = "manifest.json"


class RunTables(NamedTuple):
    """A run's tables (pandas DataFrames, rows in frame order; ids 0-based, pixels).

    Attributes:
      disks: one row per disk and frame: ``frame``, ``folder``, the frame's ``disks.csv``
        columns (id, x, y, r, edge, cut, Z, rattler, sxx, syy, sxy, pressure, rms, noise,
        chi2_red, I0, background, status), ``track`` (the disk's id over the run), ``block``.
      contacts: one row per disk and contact as seen from ``id1`` (both directions of a
        shared contact, as in ``contacts.csv``): the ``contacts.csv`` columns, ``folder``,
        ``track1`` and ``track2`` (the tracks of ``id1`` and ``id2``; -1 for walls),
        ``block``.
      frames: one row per frame: frame, folder, image, page, timestamp (s, where the input
        gives one), n_disks, n_contacts, Z, P (N/m), mean_force (N, mean of ``f`` over the
        contacts table's rows), ``n_<status>`` per status code, fit_correlation,
        ``t_<stage>`` timings (s), run (the run that solved it), warm_from (the folder of the
        frame its solve was warm-started from, None: cold), block.
      events: contact openings and closings between tracked disks (see
        :func:`photojax.series.track.contact_events`), ``block``.
    """

    disks: pd.DataFrame
    contacts: pd.DataFrame
    frames: pd.DataFrame
    events: pd.DataFrame


def _done_frames(out: Path) -> list[tuple[dict, Path]]:
    """(summary, folder) of every complete frame folder of ``out``, in (frame, folder) order."""
    from photojax.pipeline.outputs import is_done
    from photojax.pipeline.run import RUN_OUTPUTS

    found = []
    for name in sorted(os.listdir(out)):
        folder = out / name
        if name.startswith(".") or name in RUN_OUTPUTS or not folder.is_dir() or not is_done(folder):
            continue
        found.append((json.loads((folder / "summary.json").read_text()), folder))
    return sorted(found, key=lambda sf: (int(sf[0].get("frame", 0)), sf[1].name))


def frames_table(summaries: list[dict], folders: list[str], contacts: pd.DataFrame) -> pd.DataFrame:
    """The per-frame table from the frames' ``summary.json`` and the run's contacts table
    (see :class:`RunTables`)."""
    from photojax.status import Status

    codes = sorted(set(Status.NAMES) | {int(k) for s in summaries for k in s.get("status_counts", {})})
    stages = sorted({k for s in summaries for k in s.get("timings_s", {})})
    f = pd.to_numeric(contacts["f"], errors="coerce") if len(contacts) else pd.Series(dtype=float)
    mean_f = f.groupby(contacts["folder"]).mean() if len(contacts) else pd.Series(dtype=float)
    rows = []
    for s, name in zip(summaries, folders):
        counts = {int(k): int(v) for k, v in s.get("status_counts", {}).items()}
        row = {"frame": int(s["frame"]), "folder": name, "image": s.get("image"), "page": s.get("page"),
               "timestamp": s.get("timestamp"), "n_disks": int(s["n_disks"]), "n_contacts": int(s["n_contacts"]),
               "Z": s.get("Z"), "P": s.get("P"), "mean_force": mean_f.get(name, np.nan)}
        row.update({f"n_{Status.name(c)}": counts.get(c, 0) for c in codes})
        row["fit_correlation"] = s.get("fit_correlation")
        row.update({f"t_{k}": s.get("timings_s", {}).get(k) for k in stages})
        row["run"], row["warm_from"] = s.get("run"), s.get("warm_from")
        rows.append(row)
    df = pd.DataFrame(rows)
    for c in ("Z", "P", "mean_force", "fit_correlation", "timestamp", *(f"t_{k}" for k in stages)):
        df[c] = pd.to_numeric(df[c], errors="coerce").astype(float)
    df["page"] = pd.array(df["page"].tolist(), dtype="Int64")
    return df


def _gather(found) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The disks and contacts of every frame (``frame`` and ``folder`` columns added)."""
    disks, contacts = [], []
    for s, folder in found:
        d = pd.read_csv(folder / "disks.csv")
        d.insert(0, "folder", folder.name)
        d.insert(0, "frame", int(s["frame"]))
        c = pd.read_csv(folder / "contacts.csv")
        c.insert(1, "folder", folder.name)
        disks.append(d)
        contacts.append(c)
    return pd.concat(disks, ignore_index=True), pd.concat(contacts, ignore_index=True)


def _tracked(disks: pd.DataFrame, contacts: pd.DataFrame, position: dict):
    """Disks with ``track``, contacts with ``track1``/``track2``, and the contact events,
    linked over the run's frame order (``position``: folder -> index in that order)."""
    from photojax.series.track import contact_events, link_disks, track_contacts

    # link on the frames' positions (frame numbers may repeat across folders, or skip)
    d = disks.assign(frame=disks.folder.map(position))
    c = contacts.assign(frame=contacts.folder.map(position))
    d = link_disks(d)
    c = track_contacts(c, d)
    ev = contact_events(c, frames=sorted(position.values()))
    frame_of = {position[f]: n for f, n in zip(disks.folder, disks.frame)}
    folder_of = {p: f for f, p in position.items()}
    ev = ev.assign(folder=ev.frame.map(folder_of), frame=ev.frame.map(frame_of))
    return (disks.assign(track=d.track.to_numpy()), contacts.assign(track1=c.track1.to_numpy(),
                                                                     track2=c.track2.to_numpy()), ev)


def _block_column(df: pd.DataFrame, position: dict, block_size: int) -> pd.DataFrame:
    pos = df.folder.map(position).to_numpy(int) if len(df) else np.zeros(0, int)
    out = df.assign(block=[f"{b:06d}" for b in pos // block_size])
    return out.iloc[np.argsort(pos, kind="stable")].reset_index(drop=True)


def _write_dataset(df: pd.DataFrame, path: Path):
    """``df`` as a hive-partitioned Parquet dataset (one folder per ``block``, rows in order)."""
    import pyarrow as pa
    import pyarrow.dataset as ds

    table = pa.Table.from_pandas(df, preserve_index=False)
    path.mkdir(parents=True)
    if len(df) == 0:  # no partition to write: an empty file keeps the schema
        import pyarrow.parquet as pq

        pq.write_table(table.drop_columns(["block"]), path / "empty.parquet")
        return
    ds.write_dataset(table, path, format="parquet", partitioning=["block"], partitioning_flavor="hive",
                     basename_template="part-{i}.parquet", use_threads=False, existing_data_behavior="error")


@contextlib.contextmanager
def _tables_lock(out: Path):
    """Hold ``OUT``'s tables lock, waiting while another run writes its tables."""
    from photojax.pipeline.run import frame_lock

    while True:
        with frame_lock(out, TABLES) as mine:
            if mine:
                yield
                return
        time.sleep(0.2)


def write_tables(out, block_size: int = 16) -> RunTables | None:
    """(Re)write ``OUT/tables`` from the complete frame folders of ``out`` (see the module
    docstring); None (nothing written) when no frame is complete.

    Args:
      out: a ``photojax solve`` output folder.
      block_size: frames per partition (``series.block_size``).

    Returns:
      The tables as :func:`read_run` reads them back.
    """
    from photojax.files import current_umask
    from photojax.pipeline.outputs import replace_dir

    out = Path(out)
    with _tables_lock(out):
        found = _done_frames(out)
        if not found:
            return None
        position = {folder.name: k for k, (_, folder) in enumerate(found)}
        disks, contacts = _gather(found)
        disks, contacts, events = _tracked(disks, contacts, position)
        frames = frames_table([s for s, _ in found], [f.name for _, f in found], contacts)
        tables = RunTables(disks, contacts, frames, events)
        tmp = Path(tempfile.mkdtemp(prefix=f".{TABLES}~", suffix=".tmp", dir=out))
        try:
            os.chmod(tmp, 0o777 & ~current_umask())
            for name, df in zip(_NAMES, tables):
                _write_dataset(_block_column(df, position, block_size), tmp / name)
            manifest = {"layout": f"{TABLES}/<table>/block=NNNNNN/part-0.parquet", "block_size": int(block_size),
                        "frames": [f.name for _, f in found],
                        "columns": {n: list(df.columns) for n, df in zip(_NAMES, tables)}}
            (tmp / _MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
            replace_dir(tmp, out / TABLES)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    return read_run(out)


def _read_table(path: Path) -> pd.DataFrame:
    import pyarrow as pa
    import pyarrow.dataset as ds

    part = ds.partitioning(pa.schema([("block", pa.int32())]), flavor="hive")
    df = ds.dataset(path, format="parquet", partitioning=part).to_table().to_pandas()
    if "block" in df:
        df["block"] = df["block"].astype(int)  # the pandas metadata stored with the files say str
        df = df.iloc[np.argsort(df.block.to_numpy(), kind="stable")].reset_index(drop=True)
    return df


def read_run(out) -> RunTables:
    """The run tables of a ``photojax solve`` output folder (see :class:`RunTables`).

    Args:
      out: the ``--out`` folder.

    Raises:
      FileNotFoundError: ``out`` has no run tables (``OUT/tables/manifest.json``).
    """
    root = Path(out) / TABLES
    if not (root / _MANIFEST).is_file():
        raise FileNotFoundError(f"no run tables in {out} ({root / _MANIFEST} is missing): run photojax solve "
                                f"with --out {out} (it writes them at the end), or "
                                f"photojax.series.tables.write_tables({str(out)!r})")
    return RunTables(*(_read_table(root / name) for name in _NAMES))
