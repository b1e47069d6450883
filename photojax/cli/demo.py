"""``photojax demo``: the paper's experiment end to end on built-in synthetic data."""
from __future__ import annotations

from photojax.demo import SIZES


def add_arguments(p):
    p.add_argument("--out", default="demo_out", help="output folder (default demo_out)")
    p.add_argument("--size", choices=sorted(SIZES), default="small",
                   help="small: ~100 disks, a few minutes on 2 CPU cores; large: the paper's ~1200 disks")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-progress", action="store_true")


def run(args) -> int:
    import jax

    from photojax.demo import run_demo

    jax.config.update("jax_enable_x64", True)  # the simulation needs float64; the solver uses float32
    run_demo(size=args.size, out=args.out, seed=args.seed, progress=not args.no_progress)
    return 0
