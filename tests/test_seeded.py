"""Seeded detection: a frame's disks refined from the previous frame's, lost disks dropped,
disks entering the view found; on a synthetic packing and on the Step09 series."""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from scipy.spatial import cKDTree

from photojax.image.io import load_frame
from photojax.image.seeded import seeded_disks, size_classes
from photojax.image.settings import DetectSettings
from photojax.synthetic import Camera, PackingSpec, packing_frame


@pytest.fixture(scope="module")
def synthetic():
    pf = packing_frame(np.random.default_rng(3), 60, packing=PackingSpec(r_small=20.0, phi=0.845), fringes=0.5,
                       camera=Camera(noise=0.01, blur_sigma_px=0.8, vignetting=0.15, dtype=np.float32))
    fr = load_frame(pf.image, fringe_channel="gray", centers_image=pf.disk_image, flat_field="auto")
    truth = pd.DataFrame({"x": np.asarray(pf.disks.centers)[:, 0], "y": np.asarray(pf.disks.centers)[:, 1],
                          "r": np.asarray(pf.disks.radii)})
    return fr.disk_image, truth, pf.edge


def test_size_classes():
    np.testing.assert_allclose(size_classes([20.0, 21.0, 26.0, 27.0]), [(17.0, 24.15), (22.1, 31.05)])
    np.testing.assert_allclose(size_classes([20.0, 21.0, 22.0]), [(17.0, 25.3)])


def test_seeded_refines_drops_and_finds(synthetic):
    """Starts 3 px off converge onto the disks; a disk that is not there is dropped; the
    disks left out of ``previous`` (those cut by the image border: entering the view, and
    a few inside) are found."""
    image, truth, edge = synthetic
    rng = np.random.default_rng(0)
    out = np.flatnonzero(edge != 0)[:6].tolist() + [10, 25, 40]
    prev = truth.drop(index=out).copy()
    ang = rng.uniform(0, 2 * np.pi, len(prev))
    prev["x"] += 3.0 * np.cos(ang)
    prev["y"] += 3.0 * np.sin(ang)
    prev["r"] *= 1.05
    ghost = pd.DataFrame({"x": [float(truth.x.mean())], "y": [-12.0], "r": [21.0]})  # no disk there
    found = seeded_disks(image, pd.concat([prev, ghost], ignore_index=True), DetectSettings())
    d, k = cKDTree(truth[["x", "y"]].to_numpy()).query(found[["x", "y"]].to_numpy())
    assert len(found) == len(truth) and len(set(k)) == len(truth)  # every disk, once; the ghost dropped
    assert d.max() < 0.5
    assert np.abs(found.r.to_numpy() - truth.r.to_numpy()[k]).max() < 0.5
    # refined disks name their row in previous; the new ones are exactly those left out
    assert set(truth.index[k[found.previous.to_numpy() < 0]]) == set(out)
    refined = found[found.previous >= 0]
    np.testing.assert_array_equal(truth.index[k[found.previous >= 0]], prev.index[refined.previous.to_numpy()])
    assert (found.edge.to_numpy() != 0).sum() == (edge != 0).sum()


def test_seeded_bad_input(synthetic):
    image, truth, _ = synthetic
    with pytest.raises(ValueError, match="2-D"):
        seeded_disks(image[None], truth)
    with pytest.raises(ValueError, match="no disks"):
        seeded_disks(image, truth.iloc[:0])
    with pytest.raises(ValueError, match="row 0"):
        seeded_disks(image, truth.assign(r=-1.0))


def _step09(real_data):
    from photojax.pipeline.config import Config
    from photojax.pipeline.frame import _detect, _load

    paths = [real_data / f"step09/Step09-000{k}.tif" for k in (1, 2, 3, 4)]
    if not all(p.exists() for p in paths):
        pytest.skip("Step09 frames absent")
    cfg = Config()
    frames = [_load(p, cfg, None) for p in paths]
    return cfg, frames, [_detect(fr, cfg, None)[0] for fr in frames]


@pytest.mark.real
def test_seeded_matches_full_detection_on_step09(real_data):
    """Frames 2-4 seeded from the full detection of the frame before: the same disks as the
    full detection and as PeGS2, each refined disk linked to the same PeGS2 track.

    Centres: the rim fit itself moves a disk by up to ~1.2 px when restarted from its own
    result, so a seeded and a full detection agree to that level, not exactly."""
    from photojax.image.pegs import read_centers

    cfg, frames, full = _step09(real_data)
    ref = read_centers(real_data / "step09/particle_positions.txt")
    for k in (1, 2, 3):
        seeded = seeded_disks(frames[k].disk_image, full[k - 1], cfg.detect)
        d, j = cKDTree(full[k][["x", "y"]].to_numpy()).query(seeded[["x", "y"]].to_numpy())
        assert len(seeded) == len(full[k]) == 29 and len(set(j)) == 29
        assert np.median(d) < 0.5 and d.max() < 1.5
        assert np.abs(seeded.r.to_numpy() - full[k].r.to_numpy()[j]).max() < 2.0
        # the links seeding gives (previous row) are PeGS2's
        rt, rp = ref[ref.frame == k + 1], ref[ref.frame == k]
        dt, jt = cKDTree(rt[["x", "y"]].to_numpy()).query(seeded[["x", "y"]].to_numpy())
        assert dt.max() < 3.5 and len(set(jt)) == 29
        assert (seeded.previous >= 0).all()
        prev = full[k - 1].iloc[seeded.previous.to_numpy()]
        dp, jp = cKDTree(rp[["x", "y"]].to_numpy()).query(prev[["x", "y"]].to_numpy())
        np.testing.assert_array_equal(rt["id"].to_numpy()[jt], rp["id"].to_numpy()[jp])


@pytest.mark.real
def test_seeded_finds_disks_missing_from_previous_on_step09(real_data):
    cfg, frames, full = _step09(real_data)
    prev = full[0]
    left_out = [0, 5, 10, 20, 28]  # the wall disks among them
    seeded = seeded_disks(frames[1].disk_image, prev.drop(index=left_out), cfg.detect)
    d, j = cKDTree(full[1][["x", "y"]].to_numpy()).query(seeded[["x", "y"]].to_numpy())
    assert len(seeded) == 29 and len(set(j)) == 29 and d.max() < 1.5
    assert (seeded.previous < 0).sum() == len(left_out)
