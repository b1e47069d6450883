"""Runtime switches: every performance setting of photojax, read in one place.

Nothing here changes a result; each switch trades memory, start-up or CPU time. The maths
modules never read the environment, start threads or set XLA options themselves: they ask
this module.

Environment variables (read once, when :mod:`photojax.runtime` is first imported, except
``PHOTOJAX_CACHE_DIR``, read by :func:`enable_compilation_cache`):

======================== ============ ==========================================================
variable                 default      effect
======================== ============ ==========================================================
``PHOTOJAX_CACHE_DIR``   ``~/.cache/  persistent XLA compilation cache of the command line (at most
                         photojax/    1 GiB, least recently used entries dropped first, shared
                         jax``        safely by parallel processes); ``none`` disables it
                                      (:func:`enable_compilation_cache`)
``PHOTOJAX_MALLOC``      (tuned)      ``default`` leaves glibc's malloc settings alone
                                      (:func:`tune_malloc`)
``PHOTOJAX_YNN``         ``0``        ``1`` keeps XLA:CPU's YNNPACK fusions in the solver kernels
                                      (:data:`JIT_OPTIONS`)
``PHOTOJAX_PRECOMPILE``  ``1``        ``0`` compiles the solver's kernels on first use instead of
                                      ahead in a worker thread (:data:`PRECOMPILE`)
``PHOTOJAX_THREADS``     CPU count    threads of the host-side block work (:func:`disk_blocks`)
``PHOTOJAX_BASIS_MB``    ``1024``     memory (MB) a frame's refits may keep their phase bases in, to
                                      reuse them across terms (:data:`BASIS_CACHE_BYTES`)
======================== ============ ==========================================================
"""
from __future__ import annotations

import concurrent.futures as cf
import os
import sys

__all__ = ["BASIS_CACHE_BYTES", "CACHE_MAX_BYTES", "JIT_OPTIONS", "JIT_OPTIONS_GUESS", "PRECOMPILE", "compile_pool",
           "disk_blocks", "enable_compilation_cache", "preimport", "threads", "tune_malloc", "worker"]


def _jit_options() -> dict:
    """XLA options for photojax's batched solver kernels (``jax.jit(compiler_options=...)``).

    jaxlib 0.10's XLA:CPU hands reduction/dot fusions to YNNPACK; on these kernels (many small
    per-disk reductions inside ``lax.map`` / ``while`` loops) that runs them about 2x slower
    with identical results. The option is ignored on GPUs; ``PHOTOJAX_YNN=1`` keeps YNNPACK."""
    import jax

    if os.environ.get("PHOTOJAX_YNN", "0") == "1" or tuple(jax.__version_info__[:2]) < (0, 10):
        return {}
    return {"xla_cpu_experimental_ynn_fusion_type": ""}


#: compiler options of the solver kernels (least squares, Newton's third law)
JIT_OPTIONS = _jit_options()
#: the guess-stage kernel also without XLA:CPU's new fusion emitters (faster to compile, as
#: fast to run; answers equal to float32 round-off)
JIT_OPTIONS_GUESS = {**JIT_OPTIONS, "xla_cpu_use_fusion_emitters": False} if JIT_OPTIONS else {}
#: compile each chunk shape's kernels in a worker thread ahead of use (results identical)
PRECOMPILE = os.environ.get("PHOTOJAX_PRECOMPILE", "1") != "0"
#: bytes of phase bases a frame's model-term refits keep for reuse
#: (:func:`photojax.inverse.width.basis_cache`; beyond it they are recomputed, results identical)
BASIS_CACHE_BYTES = int(float(os.environ.get("PHOTOJAX_BASIS_MB", "1024")) * 2 ** 20)


def threads() -> int:
    """Threads for host-side block work: ``$PHOTOJAX_THREADS`` or the CPU count."""
    v = os.environ.get("PHOTOJAX_THREADS", "")
    return max(1, int(v)) if v.isdigit() else (os.cpu_count() or 1)


def disk_blocks(n: int, size: int, workers: int | None = None, name: str = "photojax"):
    """Host-side work over blocks of disks: ``(slices of at most size, run)``, where
    ``run(f, items)`` maps ``f`` over ``items`` (the slices or their indices) in a thread pool
    of ``workers`` threads (default :func:`threads`), in order. NumPy releases the GIL in its
    array loops, so disjoint blocks run in parallel, and a block's (size, P) temporaries stay
    in cache. Results do not depend on the thread count."""
    sl = [slice(s0, min(n, s0 + size)) for s0 in range(0, n, size)]
    w = min(len(sl), int(workers) if workers else threads())
    if w <= 1:
        return sl, lambda f, it: list(map(f, it))

    def run(f, it):
        with cf.ThreadPoolExecutor(max_workers=w, thread_name_prefix=name) as ex:
            return list(ex.map(f, it))

    return sl, run


def worker(name: str) -> cf.ThreadPoolExecutor:
    """A one-thread executor for work that overlaps the main thread (a compile, a render, an
    image statistic); use it as a context manager."""
    return cf.ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"photojax-{name}")


def compile_pool() -> cf.ThreadPoolExecutor | None:
    """The executor that compiles solver kernels ahead of use, or None when
    :data:`PRECOMPILE` is off. One worker: XLA compiles one kernel at a time anyway."""
    return worker("compile") if PRECOMPILE else None


#: modules the frame pipeline imports on first use (detection, analysis, the overlay)
LAZY_IMPORTS = ("scipy.ndimage", "scipy.spatial", "matplotlib.pyplot")


def preimport(modules=LAZY_IMPORTS) -> None:
    """Import ``modules`` on a daemon thread (while an image decodes: OpenCV and NumPy release
    the GIL); ~0.5 s of a fresh process's first frame. Python's import locks make a
    concurrent import by the main thread wait for this one."""
    todo = [m for m in modules if m not in sys.modules]
    if not todo:
        return

    def run():
        import importlib

        for m in todo:
            try:
                importlib.import_module(m)
            except Exception:  # the main thread's own import reports it, where it is needed
                pass

    import threading

    threading.Thread(target=run, name="photojax-imports", daemon=True).start()


CACHE_MAX_BYTES = 1 << 30  # 1 GiB; a full Step09-to-shoham session leaves ~60 MB


def enable_compilation_cache() -> str | None:
    """Persistent XLA compilation cache (compiled solvers are reused by the next process:
    a first frame no longer pays its compilation). Directory ``$PHOTOJAX_CACHE_DIR``, default
    ``~/.cache/photojax/jax``; ``PHOTOJAX_CACHE_DIR=none`` disables it. Returns the folder."""
    import jax

    path = os.environ.get("PHOTOJAX_CACHE_DIR", os.path.join(os.path.expanduser("~"), ".cache", "photojax", "jax"))
    if path.lower() in ("", "none", "off", "0"):
        return None
    try:
        os.makedirs(path, exist_ok=True)
        jax.config.update("jax_compilation_cache_dir", path)
        # every kernel, small ones included: ~80 kernels of < 0.5 s each still cost ~4 s per
        # process when only the big ones are cached (1200-disk frame, measured)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        # a size cap turns on JAX's LRU mode, which holds a file lock around every read and
        # write: processes sharing the folder (Dask workers, parallel runs) never read an entry
        # another is still writing (without the lock one can, and XLA's loader trusts the bytes)
        jax.config.update("jax_compilation_cache_max_size", CACHE_MAX_BYTES)
    except Exception:  # noqa: BLE001 - a cache is an optimisation, never an error
        return None
    return path


def tune_malloc() -> bool:
    """Keep freed memory for reuse instead of returning it to the OS (glibc only).

    XLA:CPU and NumPy allocate and free the solver's large buffers (tens of MB) for every
    chunk of disks; glibc serves blocks above 32 MB with ``mmap`` and unmaps them on free, so
    every chunk faults its buffers in again page by page. With one arena, no ``mmap`` for
    large blocks and no trimming (``mallopt``) freed blocks are reused and the resident size
    stays at the run's peak. Call it before the first JAX computation (the command line
    does); ``PHOTOJAX_MALLOC=default`` leaves glibc's settings alone. Returns whether the
    settings were applied."""
    import ctypes
    import ctypes.util

    if os.environ.get("PHOTOJAX_MALLOC", "").lower() in ("default", "0", "off", "none") or \
            not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (musl, ...): nothing to tune
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    M_TRIM_THRESHOLD, M_MMAP_MAX, M_ARENA_MAX = -1, -4, -8
    return all(mallopt(p, v) == 1 for p, v in ((M_ARENA_MAX, 1), (M_MMAP_MAX, 0), (M_TRIM_THRESHOLD, 2 ** 31 - 1)))
