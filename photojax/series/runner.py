"""Solve a series of frames into one output folder: blocks, warm starts, resume, Dask.

:func:`run_series` cuts the planned frames (in their order) into contiguous blocks of
``series.block_size`` frames. A block is solved frame after frame, each frame warm-started
from the previous frame of its block (``previous=`` of
:func:`~photojax.pipeline.frame.solve_image`); the first frame of a block, and a frame after
one that was skipped or failed, starts cold. Blocks run

* in this process, one after another (``workers`` 0 or 1, no ``scheduler``);
* on a Dask ``LocalCluster`` of ``workers`` processes with one thread each;
* on the workers of a running Dask scheduler (``scheduler`` address).

Every frame follows the rules of :mod:`photojax.pipeline.run`: it is claimed with its lock
(``OUT/.locks/<folder>.lock``), written atomically (:func:`~photojax.pipeline.outputs.write_frame`),
skipped when already complete (``force`` redoes frames finished before this run started),
and its outcome is logged in ``OUT/run.json``. A worker that dies mid-block (killed, out of
memory) loses its claims with its process; Dask runs the block again elsewhere, and the
frames that the dead worker completed are found complete and kept (``summary.json`` records
the run that solved a frame), so every frame is solved once. At the end, temporaries of dead
workers are removed, and the run tables (:mod:`photojax.series.tables`) and
``OUT/time_series.png`` are rewritten from all complete frame folders.

Results do not depend on where a block runs: the same blocks, the same warm starts.
"""
from __future__ import annotations

import contextlib
import json
import os
import sys
import tempfile
from pathlib import Path
from typing import NamedTuple

from photojax.pipeline.config import Config
from photojax.series.settings import SeriesSettings

__all__ = ["Job", "SeriesRun", "Outcome", "blocks", "run_series", "solve_block", "writable"]

#: the time-series figure of a run
TIME_SERIES = "time_series.png"


class Job(NamedTuple):
    """What every block of one run needs (sent to each worker)."""

    out: Path
    cfg: Config
    centers: object  # DataFrame x, y, r (and frame) of user centres, or None
    force: bool
    t_start: float  # the file system's clock at the start of the run
    run: str  # this run's id in run.json
    x64: bool  # JAX float64 mode of the run (set on every worker)


class Outcome(NamedTuple):
    """One frame's result as the run log records it, and the lines to show the user
    (``(text, is_error)``)."""

    folder: str
    entry: dict
    messages: list


class SeriesRun(NamedTuple):
    """What :func:`run_series` did: the exit code (0; 2 when a frame failed), the plans of
    the failed frames, the run tables written (None when no frame is complete)."""

    exit_code: int
    failed: list
    tables: object


def writable(out: Path) -> float:
    """Create ``out``, write and remove a probe file in it; the probe's modification time
    (the file system's clock at the start of the run)."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".~probe", dir=out)
        try:
            os.write(fd, b"photojax")
            return os.fstat(fd).st_mtime
        finally:
            os.close(fd)
            os.unlink(probe)
    except OSError as e:
        raise OSError(f"--out {out} is not a writable folder ({e.strerror or e}): choose another --out") from None


def blocks(plans: list, block_size: int) -> list[list]:
    """Contiguous blocks of ``block_size`` plans (the last one shorter)."""
    return [list(plans[k:k + block_size]) for k in range(0, len(plans), block_size)]


def _counts(summary) -> str:
    """'27 converged, 2 failed' (and any other status with disks) from summary.json's counts."""
    from photojax.status import Status

    c = {int(k): v for k, v in summary["status_counts"].items()}
    shown = {Status.CONVERGED, Status.FAILED} | {k for k, v in c.items() if v}
    return ", ".join(f"{c.get(k, 0)} {Status.name(k)}" for k in sorted(shown))


def _summary(folder: Path) -> dict:
    with contextlib.suppress(OSError, ValueError):
        return json.loads((folder / "summary.json").read_text())
    return {}


def _other_image(summary: dict, path: Path) -> str | None:
    """The image a solved folder belongs to when that is an existing file other than ``path``."""
    other = summary.get("image")
    if other is None or not Path(other).is_file():
        return None
    return None if os.path.samefile(other, path) else other


def _skip(plan, folder: Path, job: Job) -> tuple[str, str] | None:
    """``(status, why)`` when a claimed frame is not solved again (None: solve it): done by
    an earlier attempt of this run (a block retried after its worker died), done before this
    run (and no force), or done by another run while this one was running (even with force)."""
    from photojax.pipeline.outputs import is_done

    if not is_done(folder):
        return None
    summary = _summary(folder)
    if summary.get("run") == job.run:
        return "solved", f"solved in {folder} by this run (a retried block)"
    if (folder / "summary.json").stat().st_mtime >= job.t_start:
        return "skipped", f"solved by another run meanwhile, in {folder}"
    if job.force:
        return None
    other = _other_image(summary, plan.path)
    if other is not None:
        raise ValueError(f"{folder} holds the results of another image ({other}): use another --out, "
                         f"or --force to replace them")
    return "skipped", f"already solved in {folder} (use --force to redo)"


def _warm_capable(fn) -> bool:
    import inspect

    return "previous" in inspect.signature(fn).parameters or any(
        p.kind is p.VAR_KEYWORD and p.name != "overrides" for p in inspect.signature(fn).parameters.values())


def _solve(plan, folder: Path, job: Job, previous, bar):
    """Solve and write one frame; its run-log entry, message and result."""
    from photojax.pipeline import frame as frame_module
    from photojax.pipeline.outputs import write_frame
    from photojax.series.source import read_frame

    c = job.centers
    if c is not None and "frame" in c:
        c = c[c.frame == plan.frame]
    warm = {} if previous is None or not _warm_capable(frame_module.solve_image) else {"previous": previous}
    res = frame_module.solve_image(read_frame(plan), job.cfg, frame=plan.frame, progress=bar, centers=c, **warm)
    s = dict(res.summary, image=str(plan.path), page=plan.page, timestamp=plan.timestamp, run=job.run,
             warm_start=previous is not None)
    res = res._replace(summary=s)
    write_frame(res, folder, overlay=job.cfg.output.overlay, adjacency_name=job.cfg.output.adjacency_name)
    where = plan.path if plan.page is None else f"{plan.path}[{plan.page}]"
    text = (f"{where}: frame {plan.frame}, {s['n_disks']} disks ({_counts(s)}), {s['n_contacts']} contacts, "
            f"Z = {s['Z']:.3f}, P = {s['P']:.4g} N/m, fit correlation {s['fit_correlation']:.3f} -> {folder}")
    return {"status": "solved", "status_counts": s["status_counts"]}, text, res


def solve_frame(plan, job: Job, previous=None, bar=None) -> tuple[Outcome, object]:
    """Claim, solve and write one frame (warm-started from ``previous``, a FrameResult or
    None); its outcome and result (None unless solved now)."""
    from photojax.pipeline.run import frame_lock

    folder = job.out / plan.folder
    try:
        with frame_lock(job.out, plan.folder) as mine:
            if not mine:
                return Outcome(plan.folder, {"status": "busy"},
                               [(f"{plan.path}: another run is solving it into {folder}; skipped", False)]), None
            why = _skip(plan, folder, job)
            if why is not None:
                return Outcome(plan.folder, {"status": why[0]}, [(f"{plan.path}: {why[1]}", False)]), None
            entry, text, res = _solve(plan, folder, job, previous, bar)
            return Outcome(plan.folder, entry, [(text, False)]), res
    except Exception as e:  # any failure of one frame; the batch goes on (KeyboardInterrupt stops it)
        msg = str(e) if isinstance(e, (ValueError, OSError)) else f"{type(e).__name__}: {e}"
        return Outcome(plan.folder, {"status": "failed", "error": msg},
                       [(f"photojax solve: error: {plan.path}: {msg}", True)]), None


def solve_block(plans: list, job: Job, report=None, bar=None) -> list[Outcome]:
    """Solve a block of frames in order, each warm-started from the one before it.

    Args:
      plans: the block's :class:`~photojax.pipeline.run.FramePlan` list.
      job: the run's :class:`Job`.
      report: optional callable given each :class:`Outcome` as soon as it is known.
      bar: optional tqdm bar (stage names).

    Returns:
      The outcomes, in the block's order.
    """
    outcomes, previous = [], None
    for plan in plans:
        outcome, previous = solve_frame(plan, job, previous, bar)
        outcomes.append(outcome)
        if report is not None:
            report(outcome)
    return outcomes


def _block_task(plans: list, job: Job) -> list[Outcome]:
    """A block as a Dask task: the run's float64 mode, then :func:`solve_block`."""
    import jax

    if bool(jax.config.jax_enable_x64) != job.x64:
        jax.config.update("jax_enable_x64", job.x64)
    return solve_block(plans, job)


@contextlib.contextmanager
def dask_client(settings: SeriesSettings):
    """A ``distributed.Client`` on ``settings.scheduler``, or on a new ``LocalCluster`` of
    ``settings.workers`` processes (one thread each); closed (cluster included) on exit."""
    from distributed import Client, LocalCluster

    with contextlib.ExitStack() as stack:
        if settings.scheduler:
            client = stack.enter_context(Client(settings.scheduler))
        else:
            cluster = stack.enter_context(LocalCluster(n_workers=settings.workers, threads_per_worker=1,
                                                       processes=True, dashboard_address=None))
            client = stack.enter_context(Client(cluster))
        yield client


def _run_dask(parts: list, job: Job, settings: SeriesSettings, report):
    """Run the blocks as Dask tasks; ``report`` each outcome as its block completes."""
    from distributed import as_completed

    with dask_client(settings) as client:
        futures = {client.submit(_block_task, part, job, pure=False, key=f"photojax-block-{k}-{job.run}"): part
                   for k, part in enumerate(parts)}
        for fut in as_completed(futures):
            try:
                outcomes = fut.result()
            except Exception as e:  # the block was lost (e.g. its workers kept dying)
                msg = f"{type(e).__name__}: {e}"
                outcomes = [Outcome(p.folder, {"status": "failed", "error": msg},
                                    [(f"photojax solve: error: {p.path}: {msg}", True)]) for p in futures[fut]]
            for o in outcomes:
                report(o)


def _finish(out: Path, block_size: int):
    """Temporaries of dead workers removed, the run tables and the time-series figure
    rewritten from the complete frame folders; the tables (None when no frame is done)."""
    from photojax.pipeline.run import clean_stale
    from photojax.plot import time_series
    from photojax.series.tables import write_tables

    clean_stale(out)
    tables = write_tables(out, block_size)
    if tables is not None:
        time_series(tables.frames, out / TIME_SERIES)
    return tables


class _Reporter:
    """Logs each outcome in run.json, shows its lines and advances the progress bar."""

    def __init__(self, log, bar):
        self.log, self.bar, self.failed = log, bar, []

    def __call__(self, outcome: Outcome):
        self.log.update(outcome.folder, **outcome.entry)
        for text, err in outcome.messages:
            self.bar.write(text, file=sys.stderr if err else sys.stdout)
        if outcome.entry["status"] == "failed":
            self.failed.append(outcome.folder)
        self.bar.update(1)


def run_series(plans: list, cfg: Config, out, *, settings: SeriesSettings | None = None, force: bool = False,
               centers=None, quiet: bool = False, argv=None) -> SeriesRun:
    """Solve every planned frame into ``out`` and write the run tables (module docstring).

    Args:
      plans: :class:`~photojax.pipeline.run.FramePlan` list (e.g. from
        :func:`photojax.series.source.open_frames`).
      cfg: the :class:`~photojax.pipeline.config.Config` every frame is solved with.
      out: the output folder.
      settings: blocks and workers (default ``cfg.series``).
      force: redo frames solved before this run.
      centers: optional DataFrame of user centres (x, y, r; a ``frame`` column matches the
        frame numbers).
      quiet: no progress bar.
      argv: the command line, for run.json.

    Returns:
      :class:`SeriesRun`. A ``KeyboardInterrupt`` stops the run (exit code 130 in run.json).
    """
    import jax
    from tqdm import tqdm

    from photojax.pipeline.run import RunLog, clean_stale

    settings = cfg.series if settings is None else settings
    out = Path(out)
    t_start = writable(out)
    clean_stale(out)
    log = RunLog(out, plans, argv=argv)
    job = Job(out, cfg, centers, bool(force), t_start, log.record["run"], bool(jax.config.jax_enable_x64))
    parts = blocks(plans, settings.block_size)
    rc, tables = 130, None
    bar = tqdm(total=len(plans), desc="frames", unit="frame", disable=quiet, file=sys.stderr)
    report = _Reporter(log, bar)
    try:
        if settings.scheduler or settings.workers > 1:
            _run_dask(parts, job, settings, report)
        else:
            for part in parts:
                solve_block(part, job, report, bar)
        rc = 2 if report.failed else 0
        try:
            tables = _finish(out, settings.block_size)
        except Exception:
            rc = 2
            raise
    finally:
        bar.close()
        log.finish(rc)
    failed = [p for p in plans if p.folder in set(report.failed)]
    return SeriesRun(rc, failed, tables)
