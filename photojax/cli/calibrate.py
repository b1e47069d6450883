"""``photojax calibrate``: fit f_sigma (and I0, background, blur) from disks under a known load,
and write a config ``photojax solve`` reads."""
from __future__ import annotations

import math


def add_arguments(p):
    p.add_argument("image", help="image of disk(s) under a known diametral load")
    p.add_argument("--load", type=float, required=True, help="diametral load on each disk, N")
    p.add_argument("--angle", type=float, default=90.0,
                   help="load axis in degrees (image coordinates: 0 = horizontal, 90 = vertical; default 90)")
    p.add_argument("--config", help="config to start from (TOML/YAML); its optics are the starting values")
    p.add_argument("--out", required=True, help="config file to write (TOML) with the calibrated optics")
    p.add_argument("--centers", help="disk centres file (x, y, r) instead of detection")
    p.add_argument("--fix", default="", help="comma-separated parameters to keep fixed (e.g. blur_sigma_px)")


def run(args) -> int:
    from photojax.files import write_text_atomic
    from photojax.image.calibration import PARAMS, calibrate, diametral_load
    from photojax.image.disks import estimate_radius_ranges, find_disks, user_disks
    from photojax.image.io import load_frame
    from photojax.image.pegs import read_centers
    from photojax.pipeline.config import dump_config, load_config, validate_config
    from photojax.scene import Disks
    from photojax.status import Status

    cfg = load_config(args.config) if args.config else validate_config(None)
    if not math.isfinite(args.load) or args.load <= 0:
        raise ValueError(f"--load must be a positive force in N, got {args.load}")
    fix = {s.strip() for s in args.fix.split(",") if s.strip()}
    if fix - set(PARAMS):
        raise ValueError(f"--fix: unknown parameters {sorted(fix - set(PARAMS))}; choose from {PARAMS}")
    ic = cfg.image
    fr = load_frame(args.image, disk_channel=ic.disk_channel, fringe_channel=ic.fringe_channel,
                    flat_field=ic.flat_field or None, normalise_mode=ic.normalise,
                    max_megapixels=ic.max_megapixels)
    if args.centers:
        df = user_disks(read_centers(args.centers), fr.disk_image, refine=True)
    else:
        rr = cfg.detect.radius_ranges
        df = find_disks(fr.disk_image, estimate_radius_ranges(fr.disk_image) if rr == "auto" else rr)
    if len(df) == 0:
        raise ValueError(f"no disks found in {args.image}")
    disks = Disks(df[["x", "y"]].to_numpy(float), df["r"].to_numpy(float))
    print(f"{len(df)} disk(s) used (x, y, r in px): "
          + "; ".join(f"({x:.1f}, {y:.1f}, {r:.1f})" for x, y, r in df[["x", "y", "r"]].to_numpy(float)))
    contacts, forces = diametral_load(len(df), args.load, math.radians(args.angle))
    cal = calibrate(fr.fringe_image, disks, contacts, forces, cfg.optics.optics(),
                    cfg.calibrate.replace(fit=tuple(p for p in PARAMS if p not in fix)))
    print(f"fit status: {Status.name(cal.status)} ({cal.n_pixels} pixels, rms {cal.rms:.3g}); fixed: "
          f"{', '.join(sorted(fix)) or 'none'}")
    for k in PARAMS:
        lo, hi = cal.interval[k]
        print(f"{k:>14s} = {cal.values[k]:.6g}  +- {cal.stderr[k]:.3g}  ({int(cal.level * 100)}% [{lo:.6g}, {hi:.6g}])")
    cfg = cfg.replace(optics={"f_sigma": float(cal.values["f_sigma"]),
                              "blur_sigma_px": float(cal.optics.blur_sigma_px)})
    text = (f"# photojax calibrate {args.image} --load {args.load} --angle {args.angle}\n"
            f"# f_sigma = {cal.values['f_sigma']:.6g} N/m, {int(cal.level * 100)}% interval "
            f"[{cal.interval['f_sigma'][0]:.6g}, {cal.interval['f_sigma'][1]:.6g}], rms {cal.rms:.3g}\n"
            + dump_config(cfg))
    write_text_atomic(args.out, text)
    print(f"wrote {args.out}")
    return 0
