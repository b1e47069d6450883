"""Solve a series of frames into one output folder: blocks, warm starts, resume, Dask.

:func:`run_series` cuts the planned frames (in their order) into contiguous blocks of
``series.block_size`` frames. A block is solved frame after frame, each frame warm-started
(``previous=`` of :func:`~photojax.pipeline.frame.solve_image`) from the frame before it in
its block as that frame's folder holds it (``disks.csv``, ``contacts.csv``), when both come
from one sequence: pages or video frames of one file, or image files of one folder. The
first frame of a block or of a sequence, and a frame whose predecessor has no complete
folder (it failed, or another run holds it), start cold. With ``series.frames_per_solve``
m > 1, a block is solved in groups of m frames (:func:`solve_group`): the first independent
force fits of a group's frames run as one batched solve (:mod:`photojax.inverse.batch`; each
frame's result is the one it gets alone), and frame k is warm-started from frame k - m (the
same place in the group before), since the frames of a group are solved together. Blocks run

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

Results do not depend on where or how often a block runs: the same blocks, and warm starts
read from the same folders, whether the frame before was solved just now, by a worker that
died since, or by an earlier run that was killed.
"""
from __future__ import annotations

import contextlib
import json
import logging
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import NamedTuple

from photojax.pipeline.config import Config
from photojax.series.settings import SeriesSettings

__all__ = ["Job", "Outcome", "SeriesRun", "blocks", "dask_client", "run_series", "solve_block", "solve_frame",
           "solve_group", "warm_sources", "writable"]

#: the time-series figure of a run
TIME_SERIES = "time_series.png"


class Job(NamedTuple):
    """What every block of one run needs (sent to each worker)."""

    out: Path  # absolute: workers may run in another working directory
    cfg: Config
    centers: object  # DataFrame x, y, r (and frame) of user centres, or None
    force: bool
    t_start: float  # the file system's clock at the start of the run
    run: str  # this run's id in run.json
    x64: bool  # JAX float64 mode of the run (set on every worker)
    cache: bool  # whether the run uses the persistent compilation cache (then so do the workers)
    frames_per_solve: int = 1  # frames whose first fits share one batched solve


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


def _warm_start(folder: Path):
    """The warm start a complete frame folder gives the next frame (its ``disks.csv`` and
    ``contacts.csv``), None when the folder is not complete."""
    import pandas as pd

    from photojax.pipeline.outputs import is_done
    from photojax.series.warm import WarmStart

    if not is_done(folder):
        return None
    try:
        return WarmStart(pd.read_csv(folder / "disks.csv"), pd.read_csv(folder / "contacts.csv"))
    except (OSError, ValueError):  # unreadable: start cold
        return None


def _prepare(plan, job: Job, previous, bar):
    """The stages of one frame before its solve (:func:`~photojax.pipeline.frame.prepare_image`),
    warm-started from the folder ``previous`` when that is complete; also whether it was."""
    from photojax.pipeline import frame as frame_module
    from photojax.series.source import read_frame

    c = job.centers
    if c is not None and "frame" in c:
        c = c[c.frame == plan.frame]
    start = _warm_start(job.out / previous) if previous is not None else None
    prep = frame_module.prepare_image(read_frame(plan), job.cfg, frame=plan.frame, progress=bar, centers=c,
                                      previous=start)
    return prep, start is not None


def _write(plan, folder: Path, job: Job, res, warm_from: str | None, extra: dict | None = None):
    """Write one solved frame atomically; its run-log entry and message (``extra``: more
    summary entries)."""
    from photojax.pipeline.outputs import write_frame

    s = dict(res.summary, image=str(plan.path), page=plan.page, timestamp=plan.timestamp, run=job.run,
             warm_from=warm_from, **(extra or {}))
    write_frame(res._replace(summary=s), folder, overlay=job.cfg.output.overlay,
                adjacency_name=job.cfg.output.adjacency_name)
    where = plan.path if plan.page is None else f"{plan.path}[{plan.page}]"
    text = (f"{where}: frame {plan.frame}, {s['n_disks']} disks ({_counts(s)}), {s['n_contacts']} contacts, "
            f"Z = {s['Z']:.3f}, P = {s['P']:.4g} N/m, fit correlation {s['fit_correlation']:.3f} -> {folder}")
    return {"status": "solved", "status_counts": s["status_counts"]}, text


def _failed(plan, e: Exception) -> Outcome:
    """The outcome of a frame whose solve raised ``e``."""
    msg = str(e) if isinstance(e, (ValueError, OSError)) else f"{type(e).__name__}: {e}"
    return Outcome(plan.folder, {"status": "failed", "error": msg}, [(f"photojax solve: error: {plan.path}: {msg}", True)])


def _claim(stack: contextlib.ExitStack, plan, job: Job) -> Outcome | None:
    """Claim a frame with its lock (held until ``stack`` closes): None when this run solves
    it, else its outcome (busy: another run holds it; skipped or solved before)."""
    from photojax.pipeline.run import frame_lock

    folder = job.out / plan.folder
    if not stack.enter_context(frame_lock(job.out, plan.folder)):
        return Outcome(plan.folder, {"status": "busy"},
                       [(f"{plan.path}: another run is solving it into {folder}; skipped", False)])
    why = _skip(plan, folder, job)
    if why is not None:
        return Outcome(plan.folder, {"status": why[0]}, [(f"{plan.path}: {why[1]}", False)])
    return None


def solve_frame(plan, job: Job, previous: str | None = None, bar=None) -> Outcome:
    """Claim, solve and write one frame, warm-started from the folder ``previous`` of ``job.out``
    (the frame before it in its block) when that folder is complete; its outcome."""
    from photojax.pipeline.frame import finish_image

    try:
        with contextlib.ExitStack() as stack:
            done = _claim(stack, plan, job)
            if done is not None:
                return done
            prep, warm = _prepare(plan, job, previous, bar)
            entry, text = _write(plan, job.out / plan.folder, job, finish_image(prep), previous if warm else None)
            return Outcome(plan.folder, entry, [(text, False)])
    except Exception as e:  # any failure of one frame; the batch goes on (KeyboardInterrupt stops it)
        return _failed(plan, e)


def _first_fits(preps: list) -> tuple[list, float, str | None]:
    """The first (independent) fits of the prepared frames in one batched solve
    (:func:`photojax.inverse.batch.fit_frames`), its time (s) and None; Nones (each frame then
    fits on its own in its solve stage) when fewer than two frames, or the batched solve
    failed (then the reason: frames that cannot share a solve, one frame's bad input, memory)."""
    from photojax.inverse.batch import fit_frames
    from photojax.pipeline.frame import fit_problem

    if len(preps) < 2:
        return [None] * len(preps), 0.0, None
    if len({p.cfg_fit.optics.polariscope for p in preps}) > 1:  # optics.polariscope = "auto" chose differently
        return [None] * len(preps), 0.0, "the frames' polariscopes differ"
    t = time.perf_counter()
    try:
        fits = fit_frames([fit_problem(p) for p in preps], preps[0].cfg_fit.optics.optics(),
                          preps[0].cfg_fit.solver.replace(newton3=False))
    except Exception as e:  # not batchable, one frame's bad input (it then fails on its own), out of memory
        return [None] * len(preps), 0.0, str(e) if isinstance(e, ValueError) else f"{type(e).__name__}: {e}"
    return fits, time.perf_counter() - t, None


def solve_group(plans: list, job: Job, previous: list, bar=None) -> list[Outcome]:
    """Claim every frame of a group, prepare them, fit their first independent fits in one
    batched solve (:func:`_first_fits`), then finish and write each frame atomically; frame
    ``k`` warm-started from the folder ``previous[k]`` (or None) when that is complete. The
    locks are held until the whole group is written; a frame that fails fails alone.
    ``summary.json`` records ``solved_with`` (the folders whose first fits shared the solve),
    ``timings_s.batched_fit`` and, where the frames could not share one, ``not_batched`` (why)."""
    from photojax.pipeline.frame import finish_image

    outcomes: dict = {}
    with contextlib.ExitStack() as stack:
        preps = {}
        for plan, prev in zip(plans, previous):
            try:
                outcomes[plan.folder] = _claim(stack, plan, job)
                if outcomes[plan.folder] is None:
                    preps[plan.folder] = (*_prepare(plan, job, prev, bar), prev)
            except Exception as e:  # this frame fails; the group goes on
                outcomes[plan.folder] = _failed(plan, e)
        fits, t_fit, why = _first_fits([p[0] for p in preps.values()])
        firsts = dict(zip(preps, fits))
        together = [f for f, fit in firsts.items() if fit is not None]
        for plan in plans:
            if plan.folder not in preps:
                continue
            prep, warm, prev = preps[plan.folder]
            first = firsts[plan.folder]
            try:
                prep.stage.t = time.perf_counter()  # the solve stage's time: this frame's own
                res = finish_image(prep, first)
                extra = {"solved_with": together if first is not None else [plan.folder]}
                if why is not None:
                    extra["not_batched"] = why
                if first is not None:
                    res.summary["timings_s"]["batched_fit"] = t_fit
                entry, text = _write(plan, job.out / plan.folder, job, res, prev if warm else None, extra)
                outcomes[plan.folder] = Outcome(plan.folder, entry, [(text, False)])
            except Exception as e:
                outcomes[plan.folder] = _failed(plan, e)
    return [outcomes[p.folder] for p in plans]


def _sequence(plan) -> str:
    """The sequence a frame belongs to: its file for a page or video frame, else the folder of
    its image file (a frame is warm-started only from the frame before it in its sequence)."""
    return str(plan.path) if plan.page is not None else str(Path(plan.path).parent)


def warm_sources(plans: list, m: int = 1) -> list:
    """The folder each frame of a block is warm-started from: that of the frame ``m`` before
    it (``m = frames_per_solve``: the same place in the group before; the frames of one group
    are solved together) when both come from the same file or folder, else None (cold)."""
    return [plans[k - m].folder if k >= m and _sequence(plans[k - m]) == _sequence(plans[k]) else None
            for k in range(len(plans))]


def solve_block(plans: list, job: Job, report=None, bar=None) -> list[Outcome]:
    """Solve a block of frames in order, each warm-started from the one ``m =
    job.frames_per_solve`` frames before it when both come from the same file or folder (read
    from its output folder, so a block redone after a crash or on another worker starts from
    the same data). With ``m`` > 1 the block is solved in groups of ``m`` frames
    (:func:`solve_group`), frame ``k`` of a group warm-started from frame ``k`` of the group
    before.

    Args:
      plans: the block's :class:`~photojax.pipeline.run.FramePlan` list.
      job: the run's :class:`Job`.
      report: optional callable given each :class:`Outcome` as soon as it is known.
      bar: optional tqdm bar (stage names).

    Returns:
      The outcomes, in the block's order.
    """
    m = job.frames_per_solve
    prev = warm_sources(plans, m)
    outcomes = []
    for g in range(0, len(plans), m):
        group = solve_group(plans[g:g + m], job, prev[g:g + m], bar) if m > 1 else [
            solve_frame(plans[g], job, prev[g], bar)]
        for outcome in group:
            outcomes.append(outcome)
            if report is not None:
                report(outcome)
    return outcomes


def _block_task(plans: list, job: Job) -> list[Outcome]:
    """A block as a Dask task: the run's float64 mode and compilation cache, then
    :func:`solve_block`."""
    import jax

    from photojax import runtime

    if bool(jax.config.jax_enable_x64) != job.x64:
        jax.config.update("jax_enable_x64", job.x64)
    if job.cache and not jax.config.jax_compilation_cache_dir:
        runtime.enable_compilation_cache()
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
                                                       processes=True, dashboard_address=None,
                                                       silence_logs=logging.ERROR))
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
    job = Job(out.absolute(), cfg, centers, bool(force), t_start, log.record["run"], bool(jax.config.jax_enable_x64),
              bool(jax.config.jax_compilation_cache_dir), settings.frames_per_solve)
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
