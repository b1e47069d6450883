"""A batch of frames into one output folder: frame numbers, folder names, locks, the run log.

Folder names (``OUT/<folder>``): the image's file stem (``Step09-0003.png`` ->
``Step09-0003``) where no other input has the same stem; inputs that share a stem are named
by their path relative to the common parent of those inputs, the suffix kept and ``/``
written ``__`` (``a/x.tif``, ``b/x.tif``, ``a/x.png`` -> ``a__x.tif``, ``b__x.tif``,
``a__x.png``). Names that would be hidden or clash with the run-level outputs (``run.json``,
``tables``, ``time_series.png``) get a leading ``_``.

Frame numbers (the contacts table's ``frame`` column, a centres file's ``frame`` column):
the last integer in the file stem (``Step09-0003`` -> 3), so a file has the same number
whether given alone or with others; a stem without digits gets its position (from 1) in the
sorted list of all inputs.

Concurrency and crashes: each frame is claimed with an exclusive ``fcntl.flock`` on
``OUT/.locks/<folder>.lock`` while it is solved and written; a frame locked by another run
is skipped. Stale temporaries (``.<folder>~*.tmp`` / ``.old``, left by a killed run) of
unlocked frames are removed by :func:`clean_stale`.

The run log ``OUT/run.json`` (written atomically, under ``OUT/.locks/.run.lock``) holds one
record per run: process id, start and end time, exit code, and per frame the image, frame
number, folder, outcome (``pending``, ``solved``, ``skipped``, ``busy``: locked by another
run, ``failed``) and the error message.
"""
from __future__ import annotations

import contextlib
import datetime
import fcntl
import json
import os
import re
import shutil
import uuid
from pathlib import Path
from typing import NamedTuple

__all__ = ["FramePlan", "RunLog", "clean_stale", "frame_lock", "frame_number", "plan_frames"]

RUN_LOG = "run.json"
LOCKS = ".locks"
#: names of the run-level outputs beside the frame folders (the run log, the run tables, the
#: time-series figure): no frame folder takes them
RUN_OUTPUTS = (RUN_LOG, "tables", "time_series.png")


class FramePlan(NamedTuple):
    """One input of a batch: its image, frame number and output folder name; for a frame
    inside a multi-page TIFF or a video (:func:`photojax.series.source.open_frames`) also
    its 0-based ``page`` in that file, and a ``timestamp`` (s) where the file gives one."""

    path: Path
    frame: int
    folder: str
    page: int | None = None
    timestamp: float | None = None


def frame_number(path, position: int) -> int:
    """The last integer in the file stem of ``path``, else ``position``."""
    digits = re.findall(r"\d+", Path(path).stem)
    return int(digits[-1]) if digits else int(position)


def _safe(name: str) -> str:
    return "_" + name if name.startswith(".") or name in RUN_OUTPUTS else name


def _folder_names(paths: list[Path]) -> list[str]:
    stems: dict[str, list[Path]] = {}
    for p in paths:
        stems.setdefault(p.stem, []).append(p)
    names = []
    for p in paths:
        group = stems[p.stem]
        if len(group) == 1:
            names.append(_safe(p.stem))
            continue
        base = Path(os.path.commonpath([str(q.parent) for q in group]))
        names.append(_safe("__".join(p.relative_to(base).parts)))
    return names


def plan_frames(paths) -> list[FramePlan]:
    """Frame numbers and distinct folder names of a batch (see the module docstring); a file
    given twice is solved once.

    Raises:
      ValueError: two inputs would share a folder (a name the rule cannot separate).
    """
    seen, uniq = set(), []
    for p in map(Path, paths):
        key = p.resolve()
        if key not in seen:
            seen.add(key)
            uniq.append(key)
    position = {p: k for k, p in enumerate(sorted(uniq, key=str), start=1)}
    names = _folder_names(uniq)
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        clash = [str(p) for p, n in zip(uniq, names) if n == dup]
        raise ValueError(f"images {', '.join(clash)} would share the output folder {dup}: rename one")
    return [FramePlan(p, frame_number(p, position[p]), n) for p, n in zip(uniq, names)]


@contextlib.contextmanager
def _flock(path: Path, blocking: bool):
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | (0 if blocking else fcntl.LOCK_NB))
            got = True
        except BlockingIOError:
            got = False
        yield got
    finally:
        os.close(fd)  # releases the lock


def frame_lock(out, folder: str):
    """Context manager claiming frame ``folder`` of ``out``: yields True when this process
    holds the lock (until the block ends), False when another process holds it."""
    return _flock(Path(out) / LOCKS / f"{folder}.lock", blocking=False)


def clean_stale(out) -> list[str]:
    """Remove the temporaries a killed run left in ``out`` (those of frames no running
    process holds); returns the names removed."""
    from photojax.pipeline.outputs import stale_owner

    removed = []
    for entry in sorted(os.listdir(out)):
        owner = stale_owner(entry)
        if owner is None:
            continue
        with frame_lock(out, owner) as mine:
            if mine:
                p = Path(out) / entry
                shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
                removed.append(entry)
    return removed


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


class RunLog:
    """This run's record in ``OUT/run.json``, rewritten after each frame."""

    def __init__(self, out, plans: list[FramePlan], argv=None):
        self.out = Path(out)
        # unique even for two runs of one process within a second (the run id tells a retried
        # block's own frames from another run's)
        self.record = {"run": f"{os.getpid()}-{_now()}-{uuid.uuid4().hex[:8]}", "pid": os.getpid(), "started": _now(),
                       "argv": list(argv) if argv is not None else None, "finished": None, "exit_code": None,
                       "frames": {p.folder: {"image": str(p.path), "frame": p.frame, "folder": p.folder,
                                             "status": "pending", "error": None} for p in plans}}
        self.save()

    def update(self, folder: str, **entry):
        self.record["frames"][folder].update(entry)
        self.save()

    def finish(self, exit_code: int):
        self.record.update(finished=_now(), exit_code=int(exit_code))
        self.save()

    def save(self):
        """Merge this record into ``run.json`` (other runs' records kept)."""
        from photojax.files import write_json_atomic

        path = self.out / RUN_LOG
        with _flock(self.out / LOCKS / ".run.lock", blocking=True):
            for p in self.out.glob(".run.*.tmp.json"):  # a killed writer's temporary
                p.unlink(missing_ok=True)
            try:
                runs = json.loads(path.read_text())["runs"]
                runs = [r for r in runs if isinstance(r, dict) and r.get("run") != self.record["run"]]
            except (OSError, ValueError, KeyError, TypeError):
                runs = []
            write_json_atomic(path, {"runs": runs + [self.record]})
