"""``photojax render-example``: render a built-in synthetic packing to a PNG."""
from __future__ import annotations

from pathlib import Path

import numpy as np

#: the most disks rendered (the image grows with them)
MAX_DISKS = 2500


def add_arguments(p):
    p.add_argument("--out", default="example.png", help="output image: .png (default example.png), .tif, .jpg "
                   "or .bmp")
    p.add_argument("--n", type=int, default=16, help="number of disks (default 16)")
    p.add_argument("--seed", type=int, default=0)


def run(args) -> int:
    import cv2

    from photojax.forward.render import render
    from photojax.image.io import IMAGE_SUFFIXES
    from photojax.scene import Optics
    from photojax.synthetic import grid_of_disks

    if args.n < 1:
        raise ValueError(f"--n must be >= 1, got {args.n}")
    if args.n > MAX_DISKS:
        raise ValueError(f"--n must be at most {MAX_DISKS} (a {MAX_DISKS}-disk image has ~20 Mpx), got {args.n}")
    out = Path(args.out)
    if out.suffix.lower() not in IMAGE_SUFFIXES:
        raise ValueError(f"--out {out}: unknown image extension {out.suffix or '(none)'!r}; use one of "
                         f"{', '.join(IMAGE_SUFFIXES)}")
    if out.is_dir():
        raise ValueError(f"--out {out} is a folder; give an image file name")
    rng = np.random.default_rng(args.seed)
    shape, disks, contacts, forces = grid_of_disks(rng, args.n)
    img = np.asarray(render(shape, disks, contacts, forces, Optics(blur_sigma_px=0.7), supersample=2))
    created = [d for d in [out.parent, *out.parent.parents] if not d.exists()]
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.stem + ".tmp" + out.suffix)
    try:
        if not cv2.imwrite(str(tmp), np.clip(img * 255, 0, 255).astype(np.uint8)):
            raise OSError(f"could not write {out}")
        tmp.replace(out)
    except (cv2.error, OSError) as e:
        tmp.unlink(missing_ok=True)
        for d in created:  # the folders made for it, innermost first
            d.rmdir()
        raise OSError(f"could not write {out}: {e}") from None
    print(f"wrote {out} ({shape[1]}x{shape[0]} px, {args.n} disks)")
    return 0
