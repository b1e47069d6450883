"""``photojax solve``: photographs -> disks, contacts, forces (one folder per frame)."""
from __future__ import annotations

import sys
from pathlib import Path


def add_arguments(p):
    p.add_argument("images", nargs="+", help="image files or folders of frames (PNG/TIFF/JPEG)")
    p.add_argument("--out", required=True, help="output folder (one sub-folder per frame)")
    p.add_argument("--config", help="TOML or YAML config (defaults for everything not given)")
    p.add_argument("--force", action="store_true", help="redo frames already solved")
    p.add_argument("--centers", help="disk centres file (CSV x,y,r 0-based, or PeGS x,y,r,edge 1-based)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args) -> int:
    from tqdm import tqdm

    from photojax.image.io import find_images
    from photojax.image.pegs import read_centers
    from photojax.pipeline.config import load_config, validate_config
    from photojax.pipeline.frame import solve_image
    from photojax.pipeline.outputs import frame_dir, is_done, write_frame

    cfg = load_config(args.config) if args.config else validate_config(None)
    paths = find_images(args.images)
    if not paths:
        raise ValueError("no images given (folders contain no PNG/TIFF/JPEG files)")
    missing = [str(p) for p in paths if not Path(p).is_file()]
    if missing:
        raise FileNotFoundError(f"image file(s) not found: {', '.join(missing)}")
    centers = read_centers(args.centers) if args.centers else None
    out = Path(args.out)
    failures = []
    bar = tqdm(paths, desc="frames", unit="frame", disable=args.quiet, file=sys.stderr)
    for k, path in enumerate(bar, start=1):
        folder = frame_dir(out, path)
        if is_done(folder) and not args.force:
            bar.write(f"{path}: already solved in {folder} (use --force to redo)")
            continue
        try:
            c = centers
            if c is not None and "frame" in c:
                c = c[c.frame == k]
            res = solve_image(path, cfg, frame=k, progress=bar, centers=c)
            write_frame(res, folder, overlay=cfg.output.overlay, adjacency_name=cfg.output.adjacency_name)
            s = res.summary
            bar.write(f"{path}: {s['n_disks']} disks, {s['n_contacts']} contacts, Z = {s['Z']:.3f}, "
                      f"P = {s['P']:.4g} N/m, fit correlation {s['fit_correlation']:.3f} -> {folder}")
        except (ValueError, OSError) as e:
            failures.append(f"{path}: {e}")
            bar.write(f"photojax solve: error: {path}: {e}")
    bar.close()
    if failures:
        print(f"photojax solve: {len(failures)} of {len(paths)} frame(s) failed; nothing was written for them",
              file=sys.stderr)
        return 2
    return 0
