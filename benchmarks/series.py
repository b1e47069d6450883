"""Series benchmark: a simulated compression through phi_c as a movie of photographs.

The movie (:mod:`photojax.jamming.movie`): one sample of the jamming simulation compressed
quasi-statically through phi_c, every state rendered as a photograph (noise, blur,
vignetting and a lighting gradient), the same disks throughout. By default 320 disks of
28 px, ``phi - phi_c`` from 5e-3 to 5e-2 (92 frames above phi_c, 15 below), the most loaded
disk of the densest frame at 6 fringes, so that the weakest frame's forces are still resolved.
Every frame is solved from its photographs alone (:func:`photojax.solve_image`: detect,
contacts, forces), as a series run solves it: ``--chain warm`` (default) starts each frame
from the frame solved before it, ``--chain cold`` solves each from scratch. Compared with the
simulation:

* frames/s of the measured chain, and on ``--speed-frames`` contiguous frames warm vs cold
  (the same frames, one process) and with 2 Dask workers (``photojax.series.run_series``);
* per frame: the median force error of the true contacts above the Z threshold, Z and P
  recovered vs the truth (Z counted with ``analysis.z_force_threshold`` in both, by the
  threshold alone: ``--significance 0``), and ``threshold_se``, the median standard error of
  the recovered contacts near the threshold in units of it (from the fit alone);
* tracking: the recovered disks linked across frames (``photojax.series.link_disks``)
  against the particle ids (wrong links and broken tracks; zero required);
* the jamming laws fitted the paper's way, phi_c fixed at the simulation's
  (:func:`photojax.analysis.fit_contact_number`, :func:`photojax.analysis.fit_pressure`),
  from the images and from the simulation, on the same frames: those above phi_c whose
  photographs resolve the threshold (``threshold_se <= 1/3``; the fits over every frame
  above phi_c are reported too): beta, Zc (rattlers removed) and psi.

Usage: ``python benchmarks/series.py [--quick] [--stride S] [--first K] [--out FILE]``.
``--only-tracking``: detection alone on every frame (no force solve), linked and checked
against the particle ids, unjammed steps and quasi-static sequence apart; writes
``benchmarks/results/series_tracking.json``.
``--quick``: a small smoke-test movie (60 disks of 14 px, 12 frames above phi_c). Writes
``benchmarks/results/series.json`` (``series_quick.json``) and a figure next to it; the
simulated path is cached (``--cache``, default under the system's temporary folder) and can
be photographed with another camera (``--radius``, ``--fringes``) without simulating again.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"


def movie(spec, cache):
    """The movie of ``spec``, from ``cache`` when it holds its simulated path (photographed
    with ``spec``'s camera), else simulated and saved."""
    import hashlib

    from photojax.jamming.movie import load_movie, make_movie, save_movie, simulated_path

    key = hashlib.sha1(json.dumps(simulated_path(spec), sort_keys=True).encode()).hexdigest()[:10]  # not the camera
    folder = Path(cache) / f"movie_n{spec.n}_a{spec.n_above}_s{spec.seed}_{key}"
    mv = load_movie(folder, spec)
    for other in sorted(Path(cache).glob(f"movie_n{spec.n}_a{spec.n_above}_s{spec.seed}_*")):
        mv = mv or load_movie(other, spec)  # a movie cached under another name, same spec
    if mv is None:
        mv = make_movie(spec)
        save_movie(folder, mv)
    return mv


def frame_config(mf, args) -> dict:
    """The pipeline config of a movie frame: its optics, gray channels, the Z threshold."""
    o = mf.optics
    return {"image": {"disk_channel": "gray", "fringe_channel": "gray", "flat_field": "auto"},
            "optics": {"f_sigma": float(o.f_sigma), "m_per_px": float(o.m_per_px),
                       "blur_sigma_px": float(o.blur_sigma_px)},
            "solver": {"newton3": False, "subsample": args.subsample},
            "analysis": {"rattler_min_contacts": 3, "z_force_threshold": args.threshold,
                         "z_significance": args.significance}}


def compare(mf, res) -> dict:
    """Recovered vs true disks, contacts and forces of one frame (truth ids by nearest centre)."""
    from scipy.spatial import cKDTree

    t, d = mf.disks, res.disks
    dist, idx = cKDTree(t[["x", "y"]].to_numpy()).query(d[["x", "y"]].to_numpy())
    ok = dist < 0.5 * t.r.to_numpy()[idx]
    rec2true = np.where(ok, idx, -1)
    c = res.contacts
    a = rec2true[c.id1.to_numpy()]
    b = np.where(c.id2.to_numpy() >= 0, rec2true[np.maximum(c.id2.to_numpy(), 0)], -1)
    good = (a >= 0) & ((c.id2.to_numpy() < 0) | (b >= 0))
    key = lambda i, j: (min(i, j), max(i, j)) if j >= 0 else (i, -1)
    rec = pd.DataFrame({"key": [key(i, j) for i, j in zip(a[good], b[good])], "f": c.f.to_numpy()[good],
                        "se": c.stderr_fn.to_numpy()[good]}).groupby("key").agg(f=("f", "mean"), se=("se", "mean"))
    tc = mf.contacts
    tr = pd.DataFrame({"key": [key(i, j) for i, j in zip(tc.id1, tc.id2)], "f_true": tc.f.to_numpy()})
    m = tr.merge(rec, left_on="key", right_index=True, how="left")
    thr = mf.truth["threshold_N"]
    strong = m[m.f_true > thr]
    err = (strong.f - strong.f_true).abs() / strong.f_true
    mean_f = float(tc.f.mean()) if len(tc) else float("nan")
    s = res.summary
    t_rec = s["z_force_threshold"]["force_N"]
    near = ((c.f > t_rec) & (c.f < 3 * t_rec)).to_numpy()
    return {"n_true": len(t), "n_found": int(ok.sum()), "n_detected": len(d), "contacts_true": len(tr),
            "contacts_true_found": int(m.f.notna().sum()), "contacts_counted_true": int(len(strong)),
            "contacts_counted_true_found": int(strong.f.notna().sum()),
            "median_force_err": float(err.median()) if err.notna().any() else float("nan"),
            "median_abs_force_err_over_mean": float(((m.f - m.f_true).abs() / mean_f).median())
            if m.f.notna().any() else float("nan"),
            "weak_within_3se": float(((m.f - m.f_true).abs() <= 3 * m.se)[m.f_true <= thr].mean())
            if (m.f_true <= thr).any() else float("nan"),
            "Z_true": mf.truth["Z"], "Z_rec": s["Z"], "Z_nr_true": mf.truth["Z_nr"], "Z_nr_rec": s["Z_no_rattlers"],
            "Z_all_true": mf.truth["Z_all"], "Z_nr_all_true": mf.truth["Z_nr_all"],
            "P_true": mf.truth["P"], "P_rec": s["P"], "threshold_N_true": thr,
            "threshold_N_rec": t_rec, "_rec2true": rec2true,
            "threshold_se": float(np.nanmedian(c.stderr_fn.to_numpy()[near]) / t_rec) if near.any() and t_rec > 0
            else float("inf")}


THRESHOLDS = (0.05, 0.1, 0.2, 0.3)


def z_by_threshold(mf, res, significance: float, thresholds=THRESHOLDS) -> dict:
    """Z without rattlers (fewer than 3 contacts) at other force thresholds (fractions of the
    counted contacts' mean force), recovered and true: the same counting as the pipeline's."""
    from photojax import analysis as A
    from photojax.jamming.movie import truth_observables
    from photojax.pipeline.frame import counted_forces

    contacts = res.geometry[1]
    fc = counted_forces(contacts, res.fit, significance)
    out = {}
    for t in thresholds:
        tn = A.force_threshold(contacts, fc, t)
        out[f"Z_nr_rec@{t}"] = A.coordination(contacts, exclude_rattlers=True, min_contacts=3, forces=fc, min_force=tn)
        out[f"Z_nr_true@{t}"] = truth_observables(mf.render, mf.walls, threshold=t, min_contacts=3)["Z_nr"]
    return out


def solve_frames(mv, frames, args, warm: bool = False, record: bool = True):
    """Solve the frames in order, each from scratch or (``warm``) started from the frame solved
    before it, as a series run does; returns (rows, per-frame detections with truth ids, seconds)."""
    from photojax.jamming.movie import movie_frame
    from photojax.pipeline.frame import solve_image

    rows, dets, total, prev = [], [], 0.0, None
    for k in frames:
        mf = movie_frame(mv, k, threshold=args.threshold, min_contacts=3)
        t0 = time.perf_counter()
        res = solve_image(mf.fringe, frame_config(mf, args), frame=k, disk_image=mf.disk_image,
                          **({"previous": prev} if warm else {}))
        dt = time.perf_counter() - t0
        total += dt
        prev = res
        row = {"frame": k, "phi": mf.phi, "dphi": mf.dphi, "tag": mv.tags[k], **compare(mf, res),
               **z_by_threshold(mf, res, args.significance), "time_s": dt,
               "status_counts": res.summary["status_counts"]}
        r2t = row.pop("_rec2true")
        dets.append(res.disks[["id", "x", "y", "r"]].assign(frame=k, true_id=r2t))
        rows.append(row)
        if args.rows and record:  # one JSON line per frame of the measured chain as it is solved
            with open(args.rows, "a") as fh:
                fh.write(json.dumps(row, default=float) + "\n")
        print(f"frame {k:3d} phi {mf.phi:.5f} Znr {row['Z_nr_true']:.2f}/{row['Z_nr_rec']:.2f} P "
              f"{row['P_true']:.3g}/{row['P_rec']:.3g} err {row['median_force_err']:.3f} {dt:.1f}s", flush=True)
    return rows, pd.concat(dets, ignore_index=True), total


def solve_warm(mv, frames, args):
    """The frames as one warm chain (:func:`solve_frames`): seconds, frames/s, median force error."""
    rows, _, total = solve_frames(mv, frames, args, warm=True, record=False)
    return {"seconds": total, "frames_per_s": len(frames) / total,
            "median_force_err": float(np.nanmedian([r["median_force_err"] for r in rows]))}


def solve_dask(mv, frames, args, workdir):
    """The frames written as 16-bit RGB TIFFs (red: disks, green: fringes) and solved by
    ``run_series`` on a Dask LocalCluster of 2 workers (one block of contiguous frames each,
    warm-started inside the block); None when this checkout has no ``photojax.series.runner``."""
    try:
        from photojax.series.runner import run_series
        from photojax.series.settings import SeriesSettings
        from photojax.series.source import open_frames
    except ImportError:
        return None
    import tifffile

    from photojax.jamming.movie import movie_frame
    from photojax.pipeline.config import validate_config

    src = Path(workdir) / "frames"
    src.mkdir(parents=True, exist_ok=True)
    cfg = None
    for k in frames:
        mf = movie_frame(mv, k, threshold=args.threshold, min_contacts=3)
        rgb = np.stack([mf.disk_image, mf.fringe, np.zeros_like(mf.fringe)], -1)
        tifffile.imwrite(src / f"frame_{k:04d}.tif", np.round(np.clip(rgb, 0, 1) * 65535).astype(np.uint16))
        cfg = cfg or frame_config(mf, args)
    cfg["image"] = dict(cfg["image"], disk_channel="red", fringe_channel="green")
    settings = SeriesSettings(workers=2, block_size=max(1, -(-len(frames) // 2)))
    t0 = time.perf_counter()
    run = run_series(open_frames(str(src)), validate_config(cfg), Path(workdir) / "out", settings=settings, quiet=True)
    dt = time.perf_counter() - t0
    return {"seconds": dt, "frames_per_s": len(frames) / dt, "workers": 2, "block_size": settings.block_size,
            "note": "includes starting the cluster and each worker's compilation", "exit_code": run.exit_code,
            "failed_frames": len(run.failed)}


def tracking(dets) -> dict:
    """Link the recovered disks across frames (``link_disks``) and count the errors against the
    particle ids: links joining two different particles, and particles split over tracks."""
    try:
        from photojax.series.track import link_disks
    except ImportError:
        return {"available": False}
    d = dets[dets.true_id >= 0]
    step = d.frame.rank(method="dense").astype(int) - 1  # consecutive steps (a --stride leaves gaps)
    linked = link_disks(d[["id", "x", "y", "r"]].assign(frame=step.to_numpy(), true_id=d.true_id.to_numpy()))
    linked = linked.sort_values(["track", "frame"])
    same = linked.groupby("track").true_id.transform(lambda s: s.ne(s.shift()).cumsum())
    wrong_links = int((same > 1).groupby(linked.track).any().sum())
    split = int((linked.groupby("true_id").track.nunique() > 1).sum())
    return {"available": True, "detections": int(len(linked)), "tracks": int(linked.track.nunique()),
            "particles": int(d.true_id.nunique()), "tracks_with_wrong_links": wrong_links,
            "particles_split_over_tracks": split, "errors": wrong_links + split}


def detect_all(mv, args):
    """Disks of every frame, detected as ``solve_image`` detects them (its ``_load`` and
    ``_detect``, the benchmark's frame config; no force solve), each with its particle id
    (nearest true centre within half its radius, else -1), and the true centres (px) by
    particle id. Returns (detections, truth)."""
    from scipy.spatial import cKDTree

    from photojax.jamming.movie import movie_frame
    from photojax.pipeline.config import validate_config
    from photojax.pipeline.frame import _detect, _load

    dets, truth = [], []
    for k in range(len(mv.states)):
        mf = movie_frame(mv, k, threshold=args.threshold, min_contacts=3)
        cfg = validate_config(frame_config(mf, args))
        ddf, _, _ = _detect(_load(mf.fringe, cfg, mf.disk_image), cfg, None)
        t = mf.disks
        dist, idx = cKDTree(t[["x", "y"]].to_numpy()).query(ddf[["x", "y"]].to_numpy())
        ok = dist < 0.5 * t.r.to_numpy()[idx]
        dets.append(pd.DataFrame({"frame": k, "id": np.arange(len(ddf)), "x": ddf.x.to_numpy(), "y": ddf.y.to_numpy(),
                                  "r": ddf.r.to_numpy(), "true_id": np.where(ok, idx, -1)}))
        truth.append(t[["id", "x", "y", "r"]].assign(frame=k, P=mf.truth["P"], phi=mf.phi))
        print(f"frame {k:3d} {mv.tags[k]:6s} phi {mf.phi:.5f} detected {len(ddf)} matched {int(ok.sum())}/{len(t)}",
              flush=True)
    return pd.concat(dets, ignore_index=True), pd.concat(truth, ignore_index=True)


def _part_errors(linked, truth, steps) -> dict:
    """Tracking errors over the frame transitions ``steps`` (k -> k + 1): wrong links (one track
    joining two different particles), broken links (one particle's detections in k and k + 1
    in different tracks), the particles split (at least one broken link), missed detections in
    the part's frames, and the largest true and detected displacement per transition over the
    particle's radius (overall and per transition, keyed by k)."""
    frames = sorted({k for k in steps} | {k + 1 for k in steps})
    m = linked[linked.true_id >= 0]
    a = m.assign(frame=m.frame + 1).merge(m, on=["frame", "track"], suffixes=("_a", "_b"))  # same track, k -> k+1
    a = a[(a.frame - 1).isin(steps)]
    b = m.assign(frame=m.frame + 1).merge(m, on=["frame", "true_id"], suffixes=("_a", "_b"))  # same particle
    b = b[(b.frame - 1).isin(steps)]
    broken = b[b.track_a != b.track_b]
    t = truth.assign(frame=truth.frame + 1).merge(truth, on=["frame", "id"], suffixes=("_a", "_b"))
    t = t[(t.frame - 1).isin(steps)]
    dt = np.hypot(t.x_b - t.x_a, t.y_b - t.y_a) / t.r_b
    dd = np.hypot(b.x_b - b.x_a, b.y_b - b.y_a) / b.r_b
    sr = default_range(linked)
    ours = linked[linked.frame.isin(frames)]
    dup = ours[ours.true_id >= 0].duplicated(["frame", "true_id"]).sum()
    return {"frames": [int(frames[0]), int(frames[-1])], "transitions": len(steps),
            "wrong_links": int((a.true_id_a != a.true_id_b).sum()), "broken_links": int(len(broken)),
            "particles_split": int(broken.true_id.nunique()),
            "missed_detections": int(len(truth[truth.frame.isin(frames)]) - ours[ours.true_id >= 0]
                                     .drop_duplicates(["frame", "true_id"]).shape[0]),
            "spurious_detections": int((ours.true_id < 0).sum()), "duplicate_detections": int(dup),
            "max_true_displacement_over_r": float(dt.max()), "p99_true_displacement_over_r": float(dt.quantile(0.99)),
            "max_detected_displacement_over_r": float(dd.max()),
            "true_displacements_beyond_search_range": int((np.hypot(t.x_b - t.x_a, t.y_b - t.y_a) > sr).sum()),
            "max_true_displacement_over_r_by_transition": {int(k - 1): float(v) for k, v in dt.groupby(t.frame).max()
                                                           .items()},
            "broken_links_by_transition": {int(k - 1): int(v) for k, v in broken.groupby("frame").size().items()},
            "largest_step": _largest_step(t, dt),
            "broken_link_displacement_over_r": sorted(float(v) for v in
                                                      np.hypot(broken.x_b - broken.x_a, broken.y_b - broken.y_a)
                                                      / broken.r_b)[-10:]}


def _largest_step(t, dt) -> dict:
    """The transition with the largest true displacement: k, and the fractions of the disks
    that move more than a tenth and more than half of their radius in it."""
    k = int(t.frame.to_numpy()[int(np.argmax(dt.to_numpy()))])
    d = dt[t.frame == k]
    return {"transition": k - 1, "fraction_over_0.1r": float((d > 0.1).mean()), "fraction_over_0.5r": float((d > 0.5).mean())}


def default_range(linked) -> float:
    """The linking range ``link_disks`` used (its default: half the median radius, px)."""
    from photojax.series.track import default_search_range

    return default_search_range(linked["r"])


def _whole_errors(linked) -> dict:
    """Tracks, and the tracks holding several particles / particles over several tracks."""
    m = linked[linked.true_id >= 0]
    return {"tracks": int(linked.track.nunique()),
            "tracks_with_several_particles": int((m.groupby("track").true_id.nunique() > 1).sum()),
            "particles_over_several_tracks": int((m.groupby("true_id").track.nunique() > 1).sum())}


def only_tracking(mv, spec, args, out):
    """``--only-tracking``: detect every frame, link them all with ``link_disks`` (its default
    settings: trackpy, then the second pass of ``photojax.series.linking``) and count the
    errors against the particle ids, separately for the unjammed part (coarse compression
    steps and the bisection's trials, independent relaxations with large rearrangements
    between them: not a movie) and the quasi-static sequence (tag ``fine``); trackpy's pass
    alone (``relink=False``) is reported next to it."""
    from photojax.files import jsonable, write_json_atomic
    from photojax.series.linking import LinkSettings
    from photojax.series.track import link_disks

    t0 = time.perf_counter()
    dets, truth = detect_all(mv, args)
    t_det = time.perf_counter() - t0
    t0 = time.perf_counter()
    linked = link_disks(dets)
    t_link = time.perf_counter() - t0
    first = link_disks(dets, settings=LinkSettings(relink=False))
    fine = [k for k, tag in enumerate(mv.tags) if tag == "fine"]
    quasi = [k for k in fine[:-1] if k + 1 in fine]
    unjammed = [k for k in range(len(mv.tags) - 1) if k not in quasi]
    result = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "python": sys.version.split()[0]},
              "spec": spec.to_mapping(), "phi_c": mv.phi_c, "movie_frames": len(mv.states),
              "detection_seconds": t_det, "linking_seconds": t_link, "link_settings": LinkSettings().to_mapping(),
              "search_range_px": default_range(linked),
              "median_radius_px": float(np.median(dets.r)), "detections": int(len(linked)),
              "particles": int(truth.id.nunique()), **_whole_errors(linked),
              "unjammed_steps": {"note": "coarse compression steps and bisection trials below phi_c, then the jump "
                                         "to the first quasi-static frame: independent relaxations with large "
                                         "rearrangements between them, not a movie",
                                 **_part_errors(linked, truth, unjammed)},
              "quasi_static": {"note": "consecutive frames of the compression above phi_c (tag fine)",
                               **_part_errors(linked, truth, quasi)},
              "trackpy_pass_alone": {"note": "link_disks(relink=False): trackpy within the search range only",
                                     **_whole_errors(first),
                                     "unjammed_broken_links": _part_errors(first, truth, unjammed)["broken_links"],
                                     "quasi_static_broken_links": _part_errors(first, truth, quasi)["broken_links"]},
              "per_frame_truth": truth.groupby("frame")[["phi", "P"]].first().reset_index().to_dict("records")}
    write_json_atomic(out, jsonable(result))
    print(json.dumps(jsonable(result), indent=1))
    return result


#: a frame's Z is measured when its photograph resolves the force threshold: the median standard
#: error of the contacts near it (between 1 and 3 thresholds) at most a third of the threshold
RESOLVED_SE = 1.0 / 3.0


def resolved(df) -> np.ndarray:
    """(frames,) bool: above phi_c and ``threshold_se <= RESOLVED_SE`` (judged from the fit's
    own standard errors, never from the truth)."""
    se = df.threshold_se.to_numpy() if "threshold_se" in df else np.zeros(len(df))
    return (df.dphi > 0).to_numpy() & (se <= RESOLVED_SE)


def fits(df) -> dict:
    """beta, Zc (rattlers removed) and psi, from the images and from the simulation, phi_c fixed
    at the simulation's (the paper's Table S-I way), over the frames above phi_c whose
    photographs resolve the force threshold (:func:`resolved`; the same frames for both); the
    same fits over every frame above phi_c under ``"all_frames"``."""
    use, jam = resolved(df), (df.dphi > 0).to_numpy()
    out = _fits(df, use)
    every = out if np.array_equal(use, jam) else _fits(df, jam)
    out["all_frames"] = {k: every[k] for k in ("differences", "acceptance", "frames")}
    return out


def _fits(df, jam) -> dict:
    from photojax import analysis as A

    x = df.dphi.to_numpy()[jam]
    out = {"frames": int(jam.sum()), "dphi_range": [float(x.min()), float(x.max())] if len(x) else None,
           "rule": f"frames above phi_c with threshold_se <= {RESOLVED_SE:.3f}"}
    for name, col, fn in (("Z_rec", "Z_nr_rec", A.fit_contact_number), ("Z_true", "Z_nr_true", A.fit_contact_number),
                          ("Z_true_all", "Z_nr_all_true", A.fit_contact_number),
                          ("P_rec", "P_rec", A.fit_pressure), ("P_true", "P_true", A.fit_pressure)):
        r = fn(x, df[col].to_numpy()[jam], phi_c=0.0)
        out[name] = {"params": r.params, "ci95": {k: list(v) for k, v in r.ci.items()}, "ok": r.ok,
                     "message": r.message}
    for t in THRESHOLDS:
        for side in ("rec", "true"):
            r = A.fit_contact_number(x, df[f"Z_nr_{side}@{t}"].to_numpy()[jam], phi_c=0.0)
            out[f"Z_{side}@{t}"] = {"params": r.params, "ok": r.ok, "message": r.message}
    g = lambda k, p: out[k]["params"].get(p, float("nan"))
    out["by_threshold"] = {t: {"beta_rec": g(f"Z_rec@{t}", "beta"), "beta_true": g(f"Z_true@{t}", "beta"),
                               "Zc_rec": g(f"Z_rec@{t}", "Zc"), "Zc_true": g(f"Z_true@{t}", "Zc")}
                           for t in THRESHOLDS}
    out["differences"] = {"beta": g("Z_rec", "beta") - g("Z_true", "beta"), "Zc": g("Z_rec", "Zc") - g("Z_true", "Zc"),
                          "psi": g("P_rec", "psi") - g("P_true", "psi")}
    out["resolution"] = z_fit_resolution(x, df.Z_nr_true.to_numpy()[jam], df.Z_nr_rec.to_numpy()[jam])
    d = out["differences"]
    out["acceptance"] = {"beta_within_0.05": bool(abs(d["beta"]) <= 0.05), "Zc_within_0.1": bool(abs(d["Zc"]) <= 0.1),
                         "psi_within_0.05": bool(abs(d["psi"]) <= 0.05)}
    return out


def z_fit_resolution(x, z_true, z_rec, reps: int = 40, seed: int = 0) -> dict:
    """How far beta and Zc move when the simulation's own Z(phi) is perturbed by per-frame
    noise: the spread (std over ``reps`` replicates) of the fitted beta and Zc for Gaussian
    noise of 0.01 per frame and of the recovered Z's measured rms error per frame. The
    recovered fit cannot be expected closer to the simulation's than this spread."""
    from photojax import analysis as A

    rms = float(np.sqrt(np.nanmean(np.square(z_rec - z_true))))
    rng = np.random.default_rng(seed)
    out = {"z_rms_error_per_frame": rms, "frames": int(len(x))}
    for name, sig in (("noise_0.01", 0.01), ("noise_measured", rms)):
        p = [A.fit_contact_number(x, z_true + rng.normal(0.0, sig, len(x)), phi_c=0.0) for _ in range(reps)]
        b = np.array([r.params["beta"] for r in p if r.ok])
        zc = np.array([r.params["Zc"] for r in p if r.ok])
        out[name] = {"sigma": sig, "fits_ok": int(len(b)), "beta_std": float(np.std(b)) if len(b) else None,
                     "Zc_std": float(np.std(zc)) if len(zc) else None,
                     "beta_p90_abs_shift": float(np.percentile(np.abs(b - np.median(b)), 90)) if len(b) else None}
    return out


def figure(df, ft, path):
    """Z(phi) and P(phi), recovered vs truth, and the per-frame force error."""
    from photojax.plot import pyplot, save_figure

    plt = pyplot()
    fig, ax = plt.subplots(1, 3, figsize=(14, 4))
    ax[0].plot(df.phi, df.Z_nr_true, "o", ms=3, label="simulation (threshold)")
    ax[0].plot(df.phi, df.Z_nr_all_true, ".", ms=2, c="gray", label="simulation (every contact)")
    ax[0].plot(df.phi, df.Z_nr_rec, "x", ms=4, label="from the photographs")
    res = resolved(df)
    ax[0].plot(df.phi[~res & (df.dphi > 0)], df.Z_nr_rec[~res & (df.dphi > 0)], "s", ms=6, mfc="none", c="r",
               label="threshold not resolved (not fitted)")
    ax[0].set_xlabel("phi")
    ax[0].set_ylabel("Z (rattlers removed)")
    ax[0].legend(fontsize=7)
    jam = df.dphi > 0
    ax[1].loglog(df.dphi[jam], df.P_true[jam], "o", ms=3, label=f"simulation psi={ft['P_true']['params'].get('psi', np.nan):.3f}")
    ax[1].loglog(df.dphi[jam], df.P_rec[jam], "x", ms=4, label=f"photographs psi={ft['P_rec']['params'].get('psi', np.nan):.3f}")
    ax[1].set_xlabel("phi - phi_c")
    ax[1].set_ylabel("P (N/m)")
    ax[1].legend(fontsize=7)
    ax[2].semilogx(df.dphi[jam], 100 * df.median_force_err[jam], "o", ms=3)
    ax[2].set_xlabel("phi - phi_c")
    ax[2].set_ylabel("median |F| error, counted contacts (%)")
    return save_figure(fig, path, dpi=110).name


def parse(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="small smoke-test movie")
    ap.add_argument("--n", type=int, default=None, help="disks (default 320; quick 60)")
    ap.add_argument("--frames", type=int, default=None, help="frames above phi_c (default 92; quick 12)")
    ap.add_argument("--radius", type=float, default=28.0, help="mean disk radius (px)")
    ap.add_argument("--fringes", type=float, default=6.0,
                    help="fringes on the most loaded disk of the densest frame (the force scale)")
    ap.add_argument("--dphi-lo", type=float, default=5e-3, help="smallest phi - phi_c of the movie")
    ap.add_argument("--dphi-hi", type=float, default=5e-2, help="largest phi - phi_c of the movie")
    ap.add_argument("--subsample", type=int, default=4, help="solver.subsample")
    ap.add_argument("--threshold", type=float, default=0.1, help="analysis.z_force_threshold (fraction of the mean)")
    ap.add_argument("--significance", type=float, default=0.0,
                    help="analysis.z_significance: 0 counts a contact by the threshold alone (unbiased where the "
                         "photograph resolves the threshold; a 3-standard-error gate drops weak real contacts)")
    ap.add_argument("--chain", choices=("cold", "warm"), default="warm",
                    help="the measured run: every frame from scratch, or each from the previous frame solved")
    ap.add_argument("--stride", type=int, default=1, help="solve every stride-th frame of the movie (CPU budget)")
    ap.add_argument("--first", type=int, default=0, help="first frame solved (e.g. the first above phi_c)")
    ap.add_argument("--speed-frames", type=int, default=None,
                    help="contiguous frames (the middle of the movie) timed warm and with Dask (default all)")
    ap.add_argument("--only-speed", action="store_true",
                    help="rerun warm and Dask on the speed frames of an existing --out JSON (its cold times)")
    ap.add_argument("--only-tracking", action="store_true",
                    help="detect and link every frame (no force solve); writes results/series_tracking.json")
    ap.add_argument("--skip-warm", action="store_true")
    ap.add_argument("--skip-dask", action="store_true")
    ap.add_argument("--rows", default=None, help="append each solved frame's row to this JSON-lines file")
    ap.add_argument("--cache", default=str(Path(tempfile.gettempdir()) / "photojax_movies"))
    ap.add_argument("--out", default=None)
    return ap.parse_args(argv)


def movie_range(args) -> dict:
    """The MovieSpec's dphi range and fringes from ``--dphi-lo/--dphi-hi/--fringes`` (the quick
    movie: the MovieSpec's); the simulation runs past the last offset (phi_max = 0.83 + 2 dphi_hi,
    at most 0.93)."""
    if args.quick:
        return {}
    return {"dphi_lo": args.dphi_lo, "dphi_hi": args.dphi_hi, "fringes": args.fringes,
            "phi_max": min(0.93, 0.83 + 2 * args.dphi_hi)}


def main(argv=None):
    from photojax.files import jsonable, write_json_atomic
    from photojax.jamming.movie import MovieSpec

    args = parse(argv)
    import jax

    jax.config.update("jax_enable_x64", True)  # the simulation needs float64; the solver follows the float32 images
    spec = MovieSpec(n=args.n or (60 if args.quick else 320), n_above=args.frames or (12 if args.quick else 92),
                     radius_px=14.0 if args.quick else args.radius, **movie_range(args))
    name = "series_tracking" if args.only_tracking else "series"
    out = Path(args.out) if args.out else RESULTS / (f"{name}_quick.json" if args.quick else f"{name}.json")
    t0 = time.perf_counter()
    mv = movie(spec, args.cache)
    t_sim = time.perf_counter() - t0
    if args.only_tracking:
        return only_tracking(mv, spec, args, out)
    if args.only_speed:
        if out.is_file():
            return speed(mv, dict(json.loads(out.read_text()), simulation_seconds=mv.seconds), args, out)
        # no cold run to compare with: time the speed frames cold here first (same conditions)
        every = list(range(0, len(mv.states), max(args.stride, 1)))
        ns = min(args.speed_frames or len(every), len(every))
        rows = solve_frames(mv, every[(len(every) - ns) // 2:][:ns], args)[0]
        return speed(mv, {"spec": spec.to_mapping(), "stride": args.stride, "table": rows}, args, out)
    frames = list(range(args.first, len(mv.states), max(args.stride, 1)))
    print(f"movie: {len(mv.states)} frames (solving {len(frames)}), {spec.n} disks, phi_c {mv.phi_c:.5f} ({t_sim:.0f} s)", flush=True)
    rows, dets, t_run = solve_frames(mv, frames, args, warm=args.chain == "warm")
    df = pd.DataFrame(rows)
    ft = fits(df)
    result = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "python": sys.version.split()[0],
                          "PHOTOJAX_THREADS": os.environ.get("PHOTOJAX_THREADS")},
              "argv": sys.argv[1:] if argv is None else list(argv),
              "spec": spec.to_mapping(), "phi_c": mv.phi_c, "movie_frames": len(mv.states), "stride": args.stride,
              "frames": len(frames), "first": args.first,
              "frames_below_phi_c": int((df.dphi <= 0).sum()), "movie_seconds": t_sim,
              "simulation_seconds": mv.seconds,
              "z_force_threshold": {"value": args.threshold, "units": "mean", "significance": args.significance,
                                    "rattler_min_contacts": 3},
              "chain": args.chain, args.chain: {"seconds": t_run, "frames_per_s": len(frames) / t_run},
              "median_force_err": float(df.median_force_err.median()),
              "tracking": tracking(dets), "fits": ft, "table": rows}
    write_json_atomic(out, jsonable(result))
    result["figure"] = figure(df, ft, out.with_suffix(".png"))
    speed(mv, result, args, out)
    print({k: ft[k] for k in ("differences", "acceptance")})
    return result


def speed(mv, result, args, out):
    """Warm and Dask frames/s on ``--speed-frames`` contiguous frames, next to the cold times
    of the same frames (``result["table"]``); updates ``out``."""
    from photojax.files import jsonable, write_json_atomic

    frames = [r["frame"] for r in result["table"]]
    ns = min(args.speed_frames or len(frames), len(frames))
    sub = frames[(len(frames) - ns) // 2:][:ns]
    t_sub = float(sum(r["time_s"] for r in result["table"] if r["frame"] in sub))
    result["speed_frames"] = sub
    chain = result.get("chain", "cold")
    result[f"{chain}_on_speed_frames"] = {"seconds": t_sub, "frames_per_s": len(sub) / t_sub}
    if chain == "warm" and not args.skip_warm:  # the same frames cold, in this (warm) process
        t_cold = solve_frames(mv, sub, args, record=False)[2]
        result["cold_on_speed_frames"] = {"seconds": t_cold, "frames_per_s": len(sub) / t_cold}
    with tempfile.TemporaryDirectory() as wd:
        if chain == "cold":
            result["warm"] = None if args.skip_warm else solve_warm(mv, sub, args)
        write_json_atomic(out, jsonable(result))
        result["dask"] = None if args.skip_dask else solve_dask(mv, sub, args, wd)
    write_json_atomic(out, jsonable(result))
    print({k: result.get(k) for k in ("cold", "cold_on_speed_frames", "warm", "warm_on_speed_frames", "dask",
                                      "median_force_err", "tracking")})
    return result


if __name__ == "__main__":
    main()
