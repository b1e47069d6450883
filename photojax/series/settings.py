"""How a series of frames is run (config ``[series]``): blocks of frames, workers, a cluster."""
from __future__ import annotations

from dataclasses import dataclass

from photojax.settings import Settings, setting

__all__ = ["SeriesSettings"]


@dataclass(frozen=True)
class SeriesSettings(Settings):
    """Blocks of frames and where they run (config ``[series]``; ``photojax solve
    --block-size``, ``--workers``, ``--scheduler``).

    A run is cut into contiguous blocks of ``block_size`` frames (in the order of the
    inputs); each frame of a block is warm-started from the frame before it in the same
    block, and a block is one task of the scale-out. The run tables are partitioned by
    blocks of the same size.
    """

    section = "series"
    block_size: int = setting(16, "frames per block: warm starts hold inside a block, a block is one task "
                              "(larger: more warm starts; smaller: better load balance over workers)",
                              lo=1, hi=1_000_000, integer=True)
    workers: int = setting(0, "Dask worker processes on this machine (a LocalCluster, one thread each); "
                           "0 or 1: solve in this process", lo=0, hi=4096, integer=True)
    scheduler: str = setting("", "address of a running Dask scheduler (e.g. tcp://10.0.0.1:8786) whose "
                             "workers solve the blocks; empty: none (workers decides)")
