"""Real PeGS sample images (../shared/data/real; skipped when absent): Step09 (29 disks,
PeGS2 centres and solved forces), Step06 (JPEG frames) and the hopper (detection only)."""
import json

import numpy as np
import pytest
from scipy.spatial import cKDTree

from photojax import cli
from photojax.image.disks import find_disks
from photojax.image.io import load_frame
from photojax.image.pegs import read_adjacency, read_centers
from photojax.pipeline.config import validate_config
from photojax.pipeline.compare import forces_correlation, pegs_forces
from photojax.pipeline.frame import solve_image

pytestmark = pytest.mark.real
S9 = [[45, 56], [68, 80]]


def test_step09_disks_match_pegs2(real_data):
    ref = read_centers(real_data / "step09" / "Step09-0001_centers.txt")
    pos = read_centers(real_data / "step09" / "particle_positions.txt")
    ours, theirs = {}, {}
    for f in range(1, 5):
        fr = load_frame(real_data / "step09" / f"Step09-000{f}.tif")
        df = find_disks(fr.disk_image, S9)
        assert len(df) == 29, f"frame {f}: {len(df)} disks"
        r = (ref if f == 1 else pos[pos.frame == f]).reset_index(drop=True)
        d, k = cKDTree(r[["x", "y"]].to_numpy()).query(df[["x", "y"]].to_numpy())
        assert len(set(k)) == 29
        o = np.argsort(k)
        ours[f], theirs[f] = df[["x", "y"]].to_numpy()[o], r[["x", "y"]].to_numpy()
        print(f"\nStep09 frame {f}: centre distance to PeGS2 median {np.median(d):.2f} px, max {d.max():.2f} px, "
              f"{(d < 2).sum()}/29 within 2 px")
        # PeGS2's centres (Hough, integer radii) scatter by ~0.8 px per coordinate, with a few
        # 2-3.5 px outliers: its circle is 1.5-4 px off the rim's half-max edge on one side (too
        # small on some: r = 50, 72 px where every rim definition gives > 51.3, > 73.2 px). Rim
        # definitions (plateau half-max, gradient peak) move ours < 0.7 px; 4 outliers stay > 2 px
        assert np.median(d) < 1.1 and (d < 2.0).sum() >= 27
        assert d.max() < (2.5 if f == 1 else 3.5)
        # every disk beyond 2 px, checked without either detector: the midpoint of the disk's
        # chords (half-max edges at both ends) along the disagreement is nearer ours
        for i in np.flatnonzero(d >= 2.0):
            c, q = df[["x", "y"]].to_numpy()[i], r[["x", "y"]].to_numpy()[k[i]]
            mid = _chord_midpoint_offset(fr.disk_image, c, (c - q) / d[i], df.r[i])
            assert abs(mid) < abs(mid + d[i]) - 0.3, f"frame {f} PeGS2 disk {k[i] + 1}"
    # frame-to-frame steps of the same disks: PeGS2's scatter adds to its steps, ours are smaller
    step = {w: np.median([np.median(np.hypot(*(c[f] - c[f - 1]).T)) for f in (2, 3, 4)]) for w, c in
            (("ours", ours), ("pegs2", theirs))}
    print(f"median frame-to-frame displacement: photojax {step['ours']:.2f} px, PeGS2 {step['pegs2']:.2f} px")
    assert step["ours"] < step["pegs2"]


def _chord_midpoint_offset(img, c, u, r, fan=(-10, -5, 0, 5, 10)):
    """Mean offset (px, along ``u``) of the midpoints of chords through ``c`` at ``fan``
    degrees from ``u``; each end's edge: where the red channel (smoothed, sigma 1 px) crosses
    half-way between the plateau 7-14 px inside radius ``r`` and the minimum just outside."""
    from scipy.ndimage import gaussian_filter1d, map_coordinates

    s = np.arange(r - 20, r + 15, 0.25)
    out = []
    for a in np.radians(fan):
        e = np.array([np.cos(a) * u[0] - np.sin(a) * u[1], np.sin(a) * u[0] + np.cos(a) * u[1]])
        ends = []
        for sg in (1, -1):
            p = map_coordinates(np.asarray(img, float), [c[1] + sg * s * e[1], c[0] + sg * s * e[0]], order=1)
            ps = gaussian_filter1d(p, 4)
            w = (s >= r - 2) & (s <= r + 10)
            lv = 0.5 * (np.median(p[(s >= r - 14) & (s <= r - 7)]) + ps[w].min())
            j = np.flatnonzero((s >= r - 8) & (s <= s[w][np.argmin(ps[w])]) & (ps < lv))[0]
            ends.append(s[j - 1] + (ps[j - 1] - lv) / (ps[j - 1] - ps[j]) * 0.25)
        out.append(0.5 * (ends[0] - ends[1]))
    return float(np.mean(out))


@pytest.fixture(scope="module")
def step09_frame1():
    from conftest import REAL

    if not REAL.is_dir():
        pytest.skip("../shared/data/real is absent")
    path = REAL / "step09" / "Step09-0001.tif"
    res = {n3: solve_image(path, {"detect": {"radius_ranges": S9}, "solver": {"subsample": 8, "newton3": n3}})
           for n3 in (False, True)}
    return path, res


def test_step09_fit_beats_pegs2_forces(real_data, step09_frame1):
    _, res = step09_frame1
    adj = read_adjacency(real_data / "step09" / "pegs2_reference" / "Adjacency_list.txt")
    pos = read_centers(real_data / "step09" / "particle_positions.txt")
    opt = validate_config(None).optics.optics()  # PeGS2 defaults: 0.007/160 m/px, 140 N/m
    for n3, fr in res.items():
        disks, contacts = fr.geometry
        ours = forces_correlation(fr.observed, disks, contacts, fr.fit.forces, opt)
        pc, pf, two_pegs = pegs_forces(adj, pos, fr.disks, 1)
        theirs = forces_correlation(fr.observed, disks, pc, pf, opt)
        ts = fr.summary["two_sided_disagreement"]
        print(f"\nStep09 frame 1 ({'newton3' if n3 else 'independent'}): correlation with the fringe image "
              f"photojax {ours:.3f} vs PeGS2 {theirs:.3f}; {fr.summary['n_contacts']} contacts, "
              f"Z = {fr.summary['Z']:.2f}; two-sided disagreement photojax (independent) median "
              f"{ts['median']:.3f} p90 {ts['p90']:.3f}, PeGS2 {two_pegs['median']:.3f}; magnitudes "
              f"(PeGS2's measure) {ts['magnitude_median']:.3f} vs PeGS2 {two_pegs['magnitude_median']:.3f}")
        assert fr.summary["n_disks"] == 29
        assert ours > theirs
        # the independent fit's two one-sided estimates of each shared contact: magnitudes
        # disagree by half of PeGS2's (its quoted 17-30 % is this measure: 25 % on frame 1),
        # vectors (direction included) by less than PeGS2's
        assert ts["n"] >= 25 and two_pegs["n"] >= 20
        assert ts["magnitude_median"] < min(0.6 * two_pegs["magnitude_median"], 0.17)
        assert ts["median"] < two_pegs["median"]
        if n3:
            # Newton's third law mode: shared contacts carry one force (zero disagreement)
            c = fr.contacts[fr.contacts.id2 >= 0]
            a = c.set_index(["id1", "id2"])[["fn", "ft"]]
            b = c.set_index(["id2", "id1"])[["fn", "ft"]]
            b.index.names = ["id1", "id2"]
            j = a.merge(b, left_index=True, right_index=True, how="inner", suffixes=("", "_other"))
            np.testing.assert_allclose(j.fn, j.fn_other, rtol=1e-5, atol=1e-9)
            np.testing.assert_allclose(j.ft, j.ft_other, rtol=1e-5, atol=1e-9)


def test_step09_and_step06_end_to_end(real_data, tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text('[solver]\nsubsample = 8\nn_scales = 6\nmax_steps = 25\nnewton3 = false\n'
                   '[output]\noverlay = false\n')
    s9 = [str(real_data / "step09" / f"Step09-000{f}.tif") for f in (2, 3, 4)]
    s6 = [str(p) for p in sorted((real_data / "step06").glob("*.jpg"))]
    out = tmp_path / "out"
    assert cli.main(["solve", *s9, *s6, "--out", str(out), "--config", str(cfg), "--quiet"]) == 0
    trk = read_centers(real_data / "step06" / "centers_tracked.txt")
    adj = read_adjacency(real_data / "step09" / "pegs2_reference" / "Adjacency_list.txt")
    pos = read_centers(real_data / "step09" / "particle_positions.txt")
    unloaded = []
    for p in s9 + s6:
        from pathlib import Path

        s = json.loads((out / Path(p).stem / "summary.json").read_text())
        unloaded += s["unloaded_residual"]["over_noise"]
        print(f"\n{Path(p).name}: {s['n_disks']} disks, {s['n_contacts']} contacts, Z {s['Z']:.2f}, "
              f"fit correlation {s['fit_correlation']:.3f}, radius classes {s['radius_ranges']}, "
              f"time {s['timings_s']['total']:.1f} s")
        assert s["fit_correlation"] > 0.6
        if "Step09" in p:
            assert s["n_disks"] == 29
            # two-sided disagreement of shared contacts (independent mode) vs PeGS2's on the frame
            import pandas as pd

            f = int(Path(p).stem[-1])
            two_pegs = pegs_forces(adj, pos, pd.read_csv(out / Path(p).stem / "disks.csv"), f)[2]
            ts = s["two_sided_disagreement"]
            print(f"  two-sided: magnitudes {ts['magnitude_median']:.3f} (PeGS2 {two_pegs['magnitude_median']:.3f}), "
                  f"vectors {ts['median']:.3f} (PeGS2 {two_pegs['median']:.3f}), {ts['n']} contacts")
            # below PeGS2's on the same frame and below the bottom of its quoted 17-30 %
            assert ts["magnitude_median"] < min(two_pegs["magnitude_median"], 0.17)
            assert ts["median"] < two_pegs["median"]
        else:
            assert 27 <= s["n_disks"] <= 31
    # the disks left unloaded show a frozen-in texture well above the noise (docs/status.md)
    print(f"unloaded disks' residual over noise: {np.round(unloaded, 1).tolist()}")
    assert len(unloaded) >= 2 and np.median(unloaded) > 3
    # Step06: detected centres agree with the tracked centres of the run
    import pandas as pd

    d = pd.read_csv(out / Path(s6[0]).stem / "disks.csv")
    f1 = trk[trk.frame == trk.frame.min()]
    dist, _ = cKDTree(f1[["x", "y"]].to_numpy()).query(d[["x", "y"]].to_numpy())
    print(f"Step06 first frame vs centers_tracked frame {f1.frame.min()}: median {np.median(dist):.2f} px")


def test_hopper_disks(real_data):
    ref = read_centers(real_data / "hopper" / "hopper_centers.txt")
    fr = load_frame(real_data / "hopper" / "hopper.jpg", disk_channel="red", fringe_channel="red")
    df = find_disks(fr.disk_image, [(105, 140)])  # default settings
    R, X, rr = ref[["x", "y"]].to_numpy(), df[["x", "y"]].to_numpy(), ref.r.to_numpy()
    d, k = cKDTree(X).query(R)
    d2, k2 = cKDTree(R).query(X)
    # the same disk: mutual nearest neighbours within a quarter radius
    same = (d < 0.25 * rr) & (k2[k] == np.arange(len(R)))
    extra = int((d2 >= 0.25 * rr[k2]).sum())
    # PeGS2 entries that overlap another PeGS2 disk by over half a radius duplicate it (two:
    # an r = 148 circle across three disks and a copy of a disk shifted by 0.6 r)
    ov = [max(rr[i] + rr[j] - np.hypot(*(R[i] - R[j])) for j in range(len(R)) if j != i) for i in range(len(R))]
    dup = np.asarray(ov) > 0.5 * rr
    print(f"\nhopper: {len(df)} disks detected, {int(same.sum())} of {len(ref)} PeGS2 disks found (the "
          f"{int((~same).sum())} others overlap a PeGS2 disk by > r/2: {bool(np.all(same | dup))}), "
          f"{int((d < 10).sum())} within 10 px (median {np.median(d[same]):.2f} px), {extra} detections not in "
          f"PeGS2's list; radius median {df.r.median():.1f} px")
    assert extra == 0 and len(df) == same.sum()  # no false positives, every detection a PeGS2 disk
    assert np.all(same | dup) and same.sum() >= len(ref) - 2  # every real PeGS2 disk found
    assert (d < 10).sum() >= 180 and np.median(d[same]) < 3.0
    assert 119 < df.r.median() < 126


# ---------------------------------------------------------------- another lab: shoham_day4
# Six frames of a packing photographed by another lab (github.com/shoham-b/Photoelasticity,
# BSD-3-Clause): Nikon D7200 JPEGs, green light, bright-field circular polariscope (the
# green channel carries the disks and the fringes), a lit circle that leaves the image's
# corners dark, disks cut by the top and bottom, annotation circles drawn on the images.
# No centre list exists; the expected disks below were established by inspection: every
# disk visible in the green channel (0.28x overlays of the detected circles on it, each
# circle checked to follow its rim), centres rounded to 5 px, size class by the measured
# radius. The disks come in four sizes (the data's README names three; a fourth, r ~ 374
# px, is seen whole in DSC_0022 and DSC_0024): S 213, M 267, L 321, X 374 px.
SHOHAM_R = {"S": 213.0, "M": 267.0, "L": 321.0, "X": 374.0}
# whole disks (rim inside the image, lit): must be found
SHOHAM_WHOLE = {
    19: "450 490 M, 1705 580 L, 435 1020 M, 940 845 M, 1390 1125 M, 1920 1120 M, 620 1520 M, 1660 1580 M, "
        "1135 1640 M, 350 1915 S, 830 2010 S, 1435 2035 S, 1930 1980 S",
    20: "305 510 M, 1530 590 L, 305 1040 M, 805 865 M, 1275 1120 M, 1815 1100 M, 515 1530 M, 1560 1565 M, "
        "1035 1635 M, 250 1935 S, 735 2010 S, 1345 2020 S",
    21: "1055 400 L, 1605 725 L, 910 965 M, 415 1160 M, 1355 1255 M, 1935 1205 M, 635 1645 M, 1155 1745 M, "
        "1680 1675 M, 380 2050 S, 855 2120 S, 1470 2120 S, 1975 2055 S",
    22: "780 395 X, 435 930 M, 1260 855 M, 1855 815 L, 910 1255 M, 1535 1310 M, 420 1465 M, 1195 1645 S, "
        "1865 1725 M, 340 1935 S, 820 1945 M, 1450 1980 S, 1845 2255 M",
    23: "795 615 M, 1435 580 M, 370 935 M, 1130 1030 M, 350 1470 M, 885 1505 M, 1360 1580 S, 275 1945 S, "
        "830 2035 M, 1405 2005 S, 1790 2295 M",
    24: "475 360 L, 1480 770 M, 845 820 M, 395 1110 M, 1190 1225 M, 1825 1305 X, 380 1645 M, 910 1680 M, "
        "1385 1755 S, 310 2115 S, 1880 1935 M, 870 2210 M, 1445 2180 S, 1835 2470 M",
}
# disks cut by the image border, or mostly in the dark corners (may be found; if found,
# with the radius of their class): the dark ones marked 'dim' are whole disks the detector
# misses (under a quarter of their rim is lit)
SHOHAM_OPTIONAL = {
    19: "1130 295 L, 1120 2390 M, 480 2440 L, 1750 2480 L",
    20: "960 295 L, 1035 2380 M, 1845 1955 S dim, 1650 2450 L, 410 2490 X",
    21: "1905 165 L, 1165 2480 M, 1805 2550 L, 375 600 M dim, 420 2590 X",
    22: "1945 -35 M, 1470 305 L, 505 2495 X, 1245 2525 X",
    23: "455 115 L, 1095 90 L, 1765 1125 X, 1820 1750 M dim, 400 2505 X, 1205 2550 X",
    24: "1125 305 L, 1950 410 L, 440 2685 X, 1250 2725 X",
}


def _shoham_list(text):
    rows = [s.split() for s in text.split(",")]
    return np.array([[float(a), float(b), SHOHAM_R[c]] for a, b, c, *_ in rows])


@pytest.mark.parametrize("frame", sorted(SHOHAM_WHOLE))
def test_shoham_disks_with_only_the_channel_set(real_data, frame):
    # what a user sets for these photographs: the channel (green light) and nothing else
    from photojax.image.disks import estimate_radius_ranges

    path = real_data / "shoham_day4" / f"DSC_00{frame}.jpg"
    if not path.exists():
        pytest.skip("shoham_day4 is absent")
    fr = load_frame(path, disk_channel="green", fringe_channel="green")
    rr = estimate_radius_ranges(fr.disk_image)
    df = find_disks(fr.disk_image, rr)
    whole, opt = _shoham_list(SHOHAM_WHOLE[frame]), _shoham_list(SHOHAM_OPTIONAL[frame])
    X, r = df[["x", "y"]].to_numpy(), df.r.to_numpy()
    print(f"\nDSC_00{frame}: classes {np.round(rr).tolist()}, {len(df)} disks ({len(whole)} whole expected, "
          f"{len(opt)} cut or dim)")
    # radius classes: three or four, each holding one of the sizes
    assert 3 <= len(rr) <= 4 and all(any(lo < s < hi for s in SHOHAM_R.values()) for lo, hi in rr)
    # every whole disk found once: centre within 0.05 r, radius within 2.5 % of its size
    d, k = cKDTree(X).query(whole[:, :2])
    assert np.all(d < 0.05 * whole[:, 2]), d / whole[:, 2]
    assert len(set(k)) == len(whole)
    assert np.all(np.abs(r[k] / whole[:, 2] - 1) < 0.025), r[k]
    # no spurious disk: every detection is an expected disk, its radius that of a size class
    ref = np.concatenate([whole, opt])
    d2, k2 = cKDTree(ref[:, :2]).query(X)
    assert np.all(d2 < 0.15 * ref[k2, 2]), X[d2 >= 0.15 * ref[k2, 2]]
    assert len(set(k2)) == len(df)
    assert np.all(np.abs(r / ref[k2, 2] - 1) < 0.04), r / ref[k2, 2]
