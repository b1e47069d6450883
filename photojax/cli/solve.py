"""``photojax solve``: photographs -> disks, contacts, forces (one folder per frame).

Each image gets ``OUT/<folder>/`` (``disks.csv``, ``contacts.csv``, the adjacency list,
``overlay.png``, ``summary.json``), written atomically. The folder is the file stem, or, for
inputs sharing a stem, the path relative to their common parent with ``/`` written ``__``
(``a/x.tif`` -> ``a__x.tif``); the frame number is the last integer in the file stem (else
the position in the sorted inputs); see :mod:`photojax.pipeline.run`. ``OUT/run.json`` logs
every run: image -> frame number -> folder, and each frame's outcome. Frames already solved
are skipped (``--force`` redoes them, replacing the folder without a moment where it is
missing); frames another ``photojax solve`` is working on, or has solved while this one
runs, are skipped (so concurrent runs, ``--force`` or not, solve each frame once); a frame that
fails is reported and the others are solved (exit code 2 at the end).
"""
from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

EPILOG = """\
output folders: OUT/<file stem>/ (e.g. Step09-0003.png -> OUT/Step09-0003/); inputs that share a
stem get their path relative to the common parent of those inputs, suffix kept, '/' written '__'
(a/x.tif, b/x.tif, a/x.png -> OUT/a__x.tif/, OUT/b__x.tif/, OUT/a__x.png/). Frame number: the last
integer in the file stem (Step09-0003 -> 3), else the position in the sorted list of inputs.
OUT/run.json records every run (image -> frame -> folder, outcome, errors). Each frame is locked
(OUT/.locks/) while solved, so several runs can share one --out. Exit code 2 when any frame failed.
"""


def add_arguments(p):
    import argparse

    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.epilog = EPILOG
    p.add_argument("images", nargs="+", help="image files or folders of frames (PNG/TIFF/JPEG)")
    p.add_argument("--out", required=True, help="output folder (one sub-folder per frame, and run.json)")
    p.add_argument("--config", help="TOML or YAML config (defaults for everything not given)")
    p.add_argument("--force", action="store_true", help="redo frames already solved")
    p.add_argument("--centers", help="disk centres file (CSV x,y,r 0-based, or PeGS x,y,r,edge 1-based; an "
                                     "optional frame column matches the frame numbers)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _writable(out: Path) -> float:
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


def _inputs(args):
    from photojax.image.io import find_images
    from photojax.image.pegs import read_centers
    from photojax.pipeline.config import load_config, validate_config
    from photojax.pipeline.run import plan_frames

    cfg = load_config(args.config) if args.config else validate_config(None)
    paths = find_images(args.images)
    if not paths:
        raise ValueError("no images given (folders contain no PNG/TIFF/JPEG files)")
    missing = [str(p) for p in paths if not Path(p).is_file()]
    if missing:
        raise FileNotFoundError(f"image file(s) not found: {', '.join(missing)}")
    centers = read_centers(args.centers) if args.centers else None
    return cfg, plan_frames(paths), centers


def _counts(summary) -> str:
    """'27 converged, 2 failed' (and any other status with disks) from summary.json's counts."""
    from photojax.status import Status

    c = {int(k): v for k, v in summary["status_counts"].items()}
    shown = {Status.CONVERGED, Status.FAILED} | {k for k, v in c.items() if v}
    return ", ".join(f"{c.get(k, 0)} {Status.name(k)}" for k in sorted(shown))


def _other_image(folder: Path, path: Path) -> str | None:
    """The image a solved ``folder`` belongs to when that is an existing file other than ``path``."""
    from photojax.pipeline.outputs import done_image

    other = done_image(folder)
    if other is None or not Path(other).is_file():
        return None
    return None if os.path.samefile(other, path) else other


def _solve(plan, folder: Path, cfg, centers, bar) -> dict:
    from photojax.pipeline.frame import solve_image
    from photojax.pipeline.outputs import write_frame

    c = centers
    if c is not None and "frame" in c:
        c = c[c.frame == plan.frame]
    res = solve_image(str(plan.path), cfg, frame=plan.frame, progress=bar, centers=c)
    write_frame(res, folder, overlay=cfg.output.overlay, adjacency_name=cfg.output.adjacency_name)
    s = res.summary
    bar.write(f"{plan.path}: frame {plan.frame}, {s['n_disks']} disks ({_counts(s)}), {s['n_contacts']} contacts, "
              f"Z = {s['Z']:.3f}, P = {s['P']:.4g} N/m, fit correlation {s['fit_correlation']:.3f} -> {folder}")
    return {"status": "solved", "status_counts": s["status_counts"]}


def _skip(plan, folder: Path, force: bool, t_start: float) -> str | None:
    """Why a claimed frame is not solved again (None: solve it): done before this run (and
    no --force), or done by another run while this one was running (even with --force)."""
    from photojax.pipeline.outputs import is_done

    if not is_done(folder):
        return None
    if (folder / "summary.json").stat().st_mtime >= t_start:
        return f"solved by another run meanwhile, in {folder}"
    if force:
        return None
    other = _other_image(folder, plan.path)
    if other is not None:
        raise ValueError(f"{folder} holds the results of another image ({other}): use another --out, "
                         f"or --force to replace them")
    return f"already solved in {folder} (use --force to redo)"


def _frame(plan, out: Path, cfg, centers, args, bar, t_start: float) -> dict:
    """Claim, solve and write one frame; the run log's entry of the outcome."""
    from photojax.pipeline.run import frame_lock

    folder = out / plan.folder
    try:
        with frame_lock(out, plan.folder) as mine:
            if not mine:
                bar.write(f"{plan.path}: another run is solving it into {folder}; skipped")
                return {"status": "busy"}
            why = _skip(plan, folder, args.force, t_start)
            if why is not None:
                bar.write(f"{plan.path}: {why}")
                return {"status": "skipped"}
            return _solve(plan, folder, cfg, centers, bar)
    except Exception as e:  # any failure of one frame; the batch goes on (KeyboardInterrupt stops it)
        msg = str(e) if isinstance(e, (ValueError, OSError)) else f"{type(e).__name__}: {e}"
        bar.write(f"photojax solve: error: {plan.path}: {msg}", file=sys.stderr)
        return {"status": "failed", "error": msg}


def run(args) -> int:
    from tqdm import tqdm

    from photojax.pipeline.run import RunLog, clean_stale

    cfg, plans, centers = _inputs(args)
    out = Path(args.out)
    t_start = _writable(out)
    clean_stale(out)
    log = RunLog(out, plans, argv=sys.argv)
    failed, rc = [], 130
    bar = tqdm(plans, desc="frames", unit="frame", disable=args.quiet, file=sys.stderr)
    try:
        for plan in bar:
            entry = _frame(plan, out, cfg, centers, args, bar, t_start)
            log.update(plan.folder, **entry)
            if entry["status"] == "failed":
                failed.append(plan)
        rc = 2 if failed else 0
    finally:
        bar.close()
        log.finish(rc)
    if failed:
        print(f"photojax solve: {len(failed)} of {len(plans)} frame(s) failed: "
              f"{', '.join(str(p.path) for p in failed)}; nothing was written for them (see {out / 'run.json'})",
              file=sys.stderr)
    return rc
