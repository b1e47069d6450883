"""``photojax calibrate``: fit f_sigma (and I0, background, blur, illumination, a residual-stress
halo) from one or several photographs of disks under known diametral loads, and write a config
``photojax solve`` reads."""
from __future__ import annotations

import math


def add_arguments(p):
    p.add_argument("image", nargs="+", help="photograph(s) of the disk(s) under known diametral loads")
    p.add_argument("--load", type=float, nargs="+", required=True,
                   help="diametral load on each disk, N: one value for all photographs or one per photograph")
    p.add_argument("--angle", type=float, default=90.0,
                   help="load axis in degrees (image coordinates: 0 = horizontal, 90 = vertical; default 90)")
    p.add_argument("--config", help="config to start from (TOML/YAML); its optics are the starting values")
    p.add_argument("--out", required=True, help="config file to write (TOML) with the calibrated optics")
    p.add_argument("--centers", help="disk centres file (x, y, r) instead of detection (the same for every "
                                     "photograph: a fixed camera)")
    p.add_argument("--fix", default="", help="comma-separated parameters to keep fixed (e.g. blur_sigma_px)")
    p.add_argument("--halo", action="store_true", help="also fit a residual-stress halo (K, p) shared by the "
                                                       "photographs")
    p.add_argument("--width", action="store_true", help="also fit the contact half-width at the largest load "
                                                        "(px; Hertz: as sqrt(F) over the loads)")


def _disks(path, fr, args, cfg):
    """The disks of one photograph: from --centers, else detected."""
    from photojax.image.disks import estimate_radius_ranges, find_disks, user_disks
    from photojax.image.pegs import read_centers
    from photojax.scene import Disks

    if args.centers:
        df = user_disks(read_centers(args.centers), fr.disk_image, refine=True)
    else:
        rr = cfg.detect.radius_ranges
        df = find_disks(fr.disk_image, estimate_radius_ranges(fr.disk_image) if rr == "auto" else rr)
    if len(df) == 0:
        raise ValueError(f"no disks found in {path}; give their centres (--centers) or set detect.radius_ranges")
    return Disks(df[["x", "y"]].to_numpy(float), df["r"].to_numpy(float))


def _settings(args, cfg):
    from photojax.image.calibration import PARAMS

    fix = {s.strip() for s in args.fix.split(",") if s.strip()}
    if fix - set(PARAMS):
        raise ValueError(f"--fix: unknown parameters {sorted(fix - set(PARAMS))}; choose from {PARAMS}")
    extra = [name for name, on in (("halo", args.halo), ("contact_width", args.width)) if on and name not in fix]
    fit = [p for p in cfg.calibrate.fit if p not in fix] + extra
    return cfg.calibrate.replace(fit=tuple(dict.fromkeys(fit)), check=False), fix


def _report(cal, fix) -> list:
    """The printed report: status, values with intervals, the per-load estimates, consistency."""
    from photojax.image.calibration import VALUES
    from photojax.status import Status

    lvl = int(round(cal.level * 100))
    out = [f"fit status: {Status.name(cal.status)} ({cal.n_pixels} pixels, rms {cal.rms:.3g}); fixed: "
           f"{', '.join(sorted(fix)) or 'none'}; f_sigma scanned over [{cal.scan['lo']:.4g}, {cal.scan['hi']:.4g}] N/m"
           + (f"; photographs binned by {cal.binning}" if cal.binning > 1 else "")]
    for k in VALUES:
        lo, hi = cal.interval[k]
        out.append(f"{k:>14s} = {cal.values[k]:.6g}  +- {cal.stderr[k]:.3g}  ({lvl}% [{lo:.6g}, {hi:.6g}])")
    out.append("per load (each photograph alone; blur and halo held at the joint values):")
    for j, d in enumerate(cal.per_load):
        lo, hi = d["interval"]
        out.append(f"  {j + 1}: load {d['load']:.6g} N  f_sigma = {d['f_sigma']:.6g} +- {d['stderr']:.3g} "
                   f"({lvl}% [{lo:.6g}, {hi:.6g}])  rms {d['rms']:.3g}  {Status.name(d['status'])}")
    co = cal.consistency
    if co["dof"]:
        out.append(f"consistency: chi2 = {co['chi2']:.4g} on {co['dof']} dof, p = {co['p_value']:.3g}, spread "
                   f"{100 * co['spread']:.3g} % -> {'consistent' if co['consistent'] else 'INCONSISTENT'}")
    return out


def run(args) -> int:
    from photojax.files import write_text_atomic
    from photojax.image.calibration import LoadImage, calibrate_loads, calibration_problem, diametral_load
    from photojax.image.io import load_frame
    from photojax.pipeline.config import dump_config, load_config, validate_config
    from photojax.status import Status

    cfg = load_config(args.config) if args.config else validate_config(None)
    loads = list(args.load)
    if len(loads) not in (1, len(args.image)):
        raise ValueError(f"--load: give one load for all photographs or one per photograph ({len(args.image)}), "
                         f"got {len(loads)}")
    loads = loads * len(args.image) if len(loads) == 1 else loads
    for F in loads:
        if not math.isfinite(F) or F <= 0:
            raise ValueError(f"--load must be positive forces in N, got {F}")
    if cfg.optics.polariscope == "auto":
        raise ValueError("optics.polariscope = 'auto' chooses per frame in photojax solve; calibrate needs it set: "
                         "'dark' or 'bright'")
    settings, fix = _settings(args, cfg)
    ic, views = cfg.image, []
    for path, F in zip(args.image, loads):
        fr = load_frame(path, disk_channel=ic.disk_channel, fringe_channel=ic.fringe_channel,
                        flat_field=ic.flat_field or None, normalise_mode=ic.normalise,
                        max_megapixels=ic.max_megapixels)
        disks = _disks(path, fr, args, cfg)
        n = len(disks.radii)
        print(f"{path}: load {F:.6g} N, {n} disk(s) used (x, y, r in px): "
              + "; ".join(f"({x:.1f}, {y:.1f}, {r:.1f})" for (x, y), r in zip(disks.centers, disks.radii))
              + f"; 2 platen contacts each along {args.angle:g} deg")
        views.append(LoadImage(fr.fringe_image, disks, *diametral_load(n, F, math.radians(args.angle))))
    cal = calibrate_loads(views, cfg.optics.optics(), settings)
    print("\n".join(_report(cal, fix)))
    problem = calibration_problem(cal, [v.disks for v in views], settings.fit, settings) if cfg.calibrate.check \
        else None
    if problem:
        print("status: failed (refused; no config written)")
        raise ValueError(f"calibration refused: {problem}")
    print(f"status: {Status.name(cal.status)}" + ("" if cal.consistency["consistent"] else " (loads inconsistent, kept: "
                                 "calibrate.require_consistent = false)"))
    cfg = cfg.replace(optics={"f_sigma": float(cal.values["f_sigma"]),
                              "blur_sigma_px": float(cal.optics.blur_sigma_px)})
    text = (f"# photojax calibrate {' '.join(args.image)} --load {' '.join(f'{F:g}' for F in loads)} "
            f"--angle {args.angle}\n"
            f"# f_sigma = {cal.values['f_sigma']:.6g} N/m, {int(round(cal.level * 100))}% interval "
            f"[{cal.interval['f_sigma'][0]:.6g}, {cal.interval['f_sigma'][1]:.6g}], rms {cal.rms:.3g}\n"
            + "".join(f"# {line}\n" for line in _report(cal, fix)[1:]) + dump_config(cfg))
    write_text_atomic(args.out, text)
    print(f"wrote {args.out}")
    return 0
