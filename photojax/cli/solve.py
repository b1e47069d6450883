"""``photojax solve``: photographs or movies -> disks, contacts, forces (one folder per frame)
and the run tables.

Inputs: image files, folders, glob patterns, multi-page TIFFs, videos
(:func:`photojax.series.source.open_frames`). Each frame gets ``OUT/<folder>/``
(``disks.csv``, ``contacts.csv``, the adjacency list, ``overlay.png``, ``summary.json``),
written atomically. The folder is the file stem, or, for inputs sharing a stem, the path
relative to their common parent with ``/`` written ``__`` (``a/x.tif`` -> ``a__x.tif``); a
page or video frame gets ``<stem>-<frame:06d>``; the frame number is the last integer in the
file stem (else the position in the sorted inputs), a page's is its 1-based index; see
:mod:`photojax.pipeline.run`. ``OUT/run.json`` logs every run: image -> frame number ->
folder, and each frame's outcome. Frames already solved are skipped (``--force`` redoes
them, replacing the folder without a moment where it is missing); frames another
``photojax solve`` is working on, or has solved while this one runs, are skipped (so
concurrent runs, ``--force`` or not, solve each frame once); a frame that fails is reported
and the others are solved (exit code 2 at the end). Frames are solved in blocks
(``--block-size``), warm-started inside a block, in this process or on Dask workers
(``--workers``, ``--scheduler``), optionally several frames per batched force solve
(``--frames-per-solve``); see :mod:`photojax.series.runner`. At the end the run
tables ``OUT/tables/`` (:mod:`photojax.series.tables`) and ``OUT/time_series.png`` are
rewritten from every complete frame folder.
"""
from __future__ import annotations

import sys
from pathlib import Path

EPILOG = """\
output folders: OUT/<file stem>/ (e.g. Step09-0003.png -> OUT/Step09-0003/); inputs that share a
stem get their path relative to the common parent of those inputs, suffix kept, '/' written '__'
(a/x.tif, b/x.tif, a/x.png -> OUT/a__x.tif/, OUT/b__x.tif/, OUT/a__x.png/). Frame number: the last
integer in the file stem (Step09-0003 -> 3), else the position in the sorted list of inputs.
Pages of a multi-page TIFF and video frames: OUT/<stem>-<frame:06d>/, frame = page + 1.
OUT/run.json records every run (image -> frame -> folder, outcome, errors). Each frame is locked
(OUT/.locks/) while solved, so several runs can share one --out. Run tables of all frames:
OUT/tables/<table>/block=NNNNNN/*.parquet (photojax.read_run(OUT)); OUT/time_series.png.
Exit code 2 when any frame failed.
"""


def add_arguments(p):
    import argparse

    from photojax.series.settings import SeriesSettings

    d = SeriesSettings()
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.epilog = EPILOG
    p.add_argument("images", nargs="+", help="image files, folders of frames, glob patterns, multi-page TIFFs, "
                                             "videos")
    p.add_argument("--out", required=True, help="output folder (one sub-folder per frame, run.json, tables/)")
    p.add_argument("--config", help="TOML or YAML config (defaults for everything not given)")
    p.add_argument("--force", action="store_true", help="redo frames already solved")
    p.add_argument("--centers", help="disk centres file (CSV x,y,r 0-based, or PeGS x,y,r,edge 1-based; an "
                                     "optional frame column matches the frame numbers)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--block-size", type=int, default=None,
                   help=f"frames per block (warm starts inside a block; one task per block) "
                        f"(series.block_size, default {d.block_size})")
    p.add_argument("--frames-per-solve", type=int, default=None,
                   help=f"frames of a block fitted in one batched solve (keeps a GPU busy on small frames) "
                        f"(series.frames_per_solve, default {d.frames_per_solve})")
    p.add_argument("--workers", type=int, default=None,
                   help=f"Dask worker processes on this machine; 0 or 1: this process (series.workers, "
                        f"default {d.workers})")
    p.add_argument("--scheduler", default=None,
                   help="address of a running Dask scheduler (tcp://host:8786) to solve on (series.scheduler)")


def _series(args, cfg):
    """The config with --block-size, --frames-per-solve, --workers, --scheduler applied (checked)."""
    changes = {k: v for k, v in (("block_size", args.block_size), ("frames_per_solve", args.frames_per_solve),
                                 ("workers", args.workers), ("scheduler", args.scheduler)) if v is not None}
    if not changes:
        return cfg
    try:
        return cfg.replace(series=changes)
    except ValueError as e:  # name the option, not only the config key
        raise ValueError(f"{e} (--block-size, --frames-per-solve, --workers, --scheduler)") from None


def _inputs(args):
    from photojax.image.pegs import read_centers
    from photojax.pipeline.config import load_config, validate_config
    from photojax.series.source import open_frames

    cfg = load_config(args.config) if args.config else validate_config(None)
    plans = open_frames(args.images)
    if not plans:
        raise ValueError("no frames given (the inputs hold no images or videos)")
    centers = read_centers(args.centers) if args.centers else None
    return _series(args, cfg), plans, centers


def run(args) -> int:
    from photojax.series.runner import run_series

    cfg, plans, centers = _inputs(args)
    out = Path(args.out)
    res = run_series(plans, cfg, out, force=args.force, centers=centers, quiet=args.quiet, argv=sys.argv)
    if res.failed:
        print(f"photojax solve: {len(res.failed)} of {len(plans)} frame(s) failed: "
              f"{', '.join(str(p.path) for p in res.failed)}; nothing was written for them (see {out / 'run.json'})",
              file=sys.stderr)
    return res.exit_code
