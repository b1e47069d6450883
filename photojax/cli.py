"""The ``photojax`` console script. Each subcommand lives with its concept and is imported
lazily, so ``photojax --help`` stays fast."""
from __future__ import annotations

import argparse
import importlib
import sys

# name -> (module, one-line help). Each module defines ``cli_arguments_<name>(parser)`` and
# ``cli_<name>(args) -> int`` (name with '-' replaced by '_').
SUBCOMMANDS = {
    "demo": ("photojax.demo", "end-to-end demo on built-in synthetic data (the paper's experiment)"),
    "render-example": ("photojax.examples", "render a synthetic photoelastic packing to a PNG"),
    "solve": ("photojax.pipeline", "photographs -> disks, contacts, forces (CSV, JSON, overlays)"),
    "calibrate": ("photojax.calibration", "fit f_sigma (and I0, background, blur) from a known load"),
    "jamming": ("photojax.jamming", "frictionless jamming simulation (jax-md) and analysis"),
}


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    p = argparse.ArgumentParser(prog="photojax", description=(
        "Photoelastic force inversion for granular packings, and the jamming transition, in JAX."))
    p.add_argument("--version", action="version", version=f"photojax {__version__}")
    p.add_argument("--x64", action="store_true", help="compute in float64 (default float32)")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for name, (mod, help_) in SUBCOMMANDS.items():
        sp = sub.add_parser(name, help=help_, description=help_)
        fn = name.replace("-", "_")
        try:
            m = importlib.import_module(mod)
            getattr(m, f"cli_arguments_{fn}")(sp)
        except (ImportError, AttributeError) as e:  # pragma: no cover - development only
            sp.set_defaults(_unavailable=f"{name} is unavailable: {e}")
        sp.set_defaults(_module=mod, _func=f"cli_{fn}")
    return p


def enable_compilation_cache() -> str | None:
    """Persistent XLA compilation cache for the command line (compiled solvers are reused
    by the next ``photojax`` run: the first frame of a session no longer pays ~10-20 s of
    compilation). Directory: ``$PHOTOJAX_CACHE_DIR``, default ``~/.cache/photojax/jax``;
    ``PHOTOJAX_CACHE_DIR=none`` disables it."""
    import os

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
    except Exception:  # noqa: BLE001 - a cache is an optimisation, never an error
        return None
    return path


def tune_malloc() -> bool:
    """Keep freed memory for reuse instead of returning it to the OS (glibc only).

    XLA:CPU and NumPy allocate and free the solver's large buffers (tens of MB each) for
    every chunk of disks. glibc serves blocks above 32 MB with ``mmap`` and gives them back
    with ``munmap``, and threads get their own arenas whose heaps shrink, so every chunk
    faults its buffers in again page by page: ~0.5 M page faults and ~3 s of system time per
    1200-disk frame on a 2-core VM (measured). With one arena, no ``mmap`` for large blocks
    and no trimming (``mallopt``), freed blocks are reused: the resident size stays at the
    run's peak. Call it before the first JAX computation (the command line does, first
    thing); ``PHOTOJAX_MALLOC=default`` leaves glibc's settings alone. Returns whether the
    settings were applied."""
    import ctypes
    import ctypes.util
    import os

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


def main(argv=None) -> int:
    tune_malloc()
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    if getattr(args, "_unavailable", None):
        print(f"photojax: {args._unavailable}", file=sys.stderr)
        return 2
    import jax

    if args.x64:
        jax.config.update("jax_enable_x64", True)
    enable_compilation_cache()
    func = getattr(importlib.import_module(args._module), args._func)
    try:
        return int(func(args) or 0)
    except (ValueError, FileNotFoundError, OSError) as e:
        print(f"photojax {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
