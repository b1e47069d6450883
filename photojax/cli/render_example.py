"""``photojax render-example``: render a built-in synthetic packing to a PNG."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def add_arguments(p):
    p.add_argument("--out", default="example.png", help="output PNG (default example.png)")
    p.add_argument("--n", type=int, default=16, help="number of disks (default 16)")
    p.add_argument("--seed", type=int, default=0)


def run(args) -> int:
    import cv2

    from photojax.forward.render import render
    from photojax.scene import Optics
    from photojax.synthetic import grid_of_disks

    if args.n < 1:
        raise ValueError(f"--n must be >= 1, got {args.n}")
    rng = np.random.default_rng(args.seed)
    shape, disks, contacts, forces = grid_of_disks(rng, args.n)
    img = np.asarray(render(shape, disks, contacts, forces, Optics(blur_sigma_px=0.7), supersample=2))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.stem + ".tmp" + out.suffix)
    cv2.imwrite(str(tmp), np.clip(img * 255, 0, 255).astype(np.uint8))
    tmp.replace(out)
    print(f"wrote {out} ({shape[1]}x{shape[0]} px, {args.n} disks)")
    return 0
