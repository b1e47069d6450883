"""The ``photojax`` console script. Each subcommand lives with its concept and is imported
lazily, so ``photojax --help`` stays fast."""
from __future__ import annotations

import argparse
import importlib
import sys

from photojax.runtime import enable_compilation_cache, tune_malloc

# name -> one-line help. Each subcommand is the module photojax.cli.<name> ('-' -> '_'), which
# defines ``add_arguments(parser)`` and ``run(args) -> int``.
SUBCOMMANDS = {
    "demo": "end-to-end demo on built-in synthetic data (the paper's experiment)",
    "render-example": "render a synthetic photoelastic packing to a PNG",
    "solve": "photographs -> disks, contacts, forces (CSV, JSON, overlays)",
    "calibrate": "fit f_sigma (and I0, background, blur, illumination, halo) from known loads",
    "jamming": "frictionless jamming simulation (jax-md) and analysis",
}


def build_parser() -> argparse.ArgumentParser:
    from photojax import __version__

    p = argparse.ArgumentParser(prog="photojax", description=(
        "Photoelastic force inversion for granular packings, and the jamming transition, in JAX."))
    p.add_argument("--version", action="version", version=f"photojax {__version__}")
    p.add_argument("--x64", action="store_true", help="compute in float64 (default float32)")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for name, help_ in SUBCOMMANDS.items():
        sp = sub.add_parser(name, help=help_, description=help_)
        mod = f"photojax.cli.{name.replace('-', '_')}"
        try:
            importlib.import_module(mod).add_arguments(sp)
        except ImportError as e:  # an optional extra that is not installed
            sp.set_defaults(_unavailable=f"{name} is unavailable: {e}")
        sp.set_defaults(_module=mod)
    return p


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
    func = importlib.import_module(args._module).run
    try:
        return int(func(args) or 0)
    except (ValueError, FileNotFoundError, OSError) as e:
        print(f"photojax {args.command}: error: {e}", file=sys.stderr)
        return 2

