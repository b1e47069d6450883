"""How a series of frames is run (config ``[series]``): blocks of frames, workers, a cluster."""
from __future__ import annotations

from dataclasses import dataclass

from photojax.settings import Settings, setting

__all__ = ["SeriesSettings"]


@dataclass(frozen=True)
class SeriesSettings(Settings):
    """Blocks of frames and where they run (config ``[series]``; ``photojax solve
    --block-size``, ``--frames-per-solve``, ``--workers``, ``--scheduler``).

    A run is cut into contiguous blocks of ``block_size`` frames (in the order of the
    inputs); each frame of a block is warm-started from the frame before it in the same
    block, and a block is one task of the scale-out. The run tables are partitioned by
    blocks of the same size. With ``frames_per_solve`` m > 1 a block is solved in groups of
    m frames whose force fits share one batched solve (:mod:`photojax.inverse.batch`), and
    each frame is warm-started from the frame m before it (the same place in the group
    before).
    """

    section = "series"
    block_size: int = setting(16, "frames per block: warm starts hold inside a block, a block is one task "
                              "(larger: more warm starts; smaller: better load balance over workers)",
                              lo=1, hi=1_000_000, integer=True)
    frames_per_solve: int = setting(1, "frames of a block whose independent force fits run as one batched solve "
                                    "(more disks per compiled chunk: keeps a GPU busy on small frames); each "
                                    "frame is then warm-started from the frame this many before it; 1: one "
                                    "frame after another", lo=1, hi=4096, integer=True)
    workers: int = setting(0, "Dask worker processes on this machine (a LocalCluster, one thread each); "
                           "0 or 1: solve in this process", lo=0, hi=4096, integer=True)
    scheduler: str = setting("", "address of a running Dask scheduler (e.g. tcp://10.0.0.1:8786) whose "
                             "workers solve the blocks (workers is then ignored); empty: none")
