"""The image noise model (photojax.inverse.noise): the quantisation step of the stored file,
JPEG detection, the signal law, and synthetic frames stored as 8-bit PNG and JPEG solved from
the file as a user does (the noise estimate against the true error, chi2_red)."""
import math

import cv2
import numpy as np
import pytest

from photojax.image.io import is_jpeg, load_frame, quantisation_noise
from photojax.inverse.noise import MIN_QUIET, NoiseModel, block_maps, disk_noise, signal_law
from photojax.pipeline.frame import solve_image
from photojax.synthetic import Camera, PackingSpec, packing_frame

Q8 = 1.0 / 255.0 / math.sqrt(12.0)


def test_quantisation_step_and_jpeg_detection(tmp_path):
    u8 = np.full((8, 8, 3), 100, np.uint8)
    assert quantisation_noise(u8[..., 0], "gray") == pytest.approx(Q8)
    assert quantisation_noise(u8, "green - 0.5*red") == pytest.approx(Q8 * math.sqrt(1.25))
    assert quantisation_noise(u8, "gray") == pytest.approx(Q8 / math.sqrt(3.0))  # the mean of three channels
    assert quantisation_noise(u8.astype(np.uint16), "green") == pytest.approx(1 / 65535 / math.sqrt(12.0))
    assert quantisation_noise(u8.astype(np.float32) / 255, "green") == 0.0
    cv2.imwrite(str(tmp_path / "a.png"), u8)
    cv2.imwrite(str(tmp_path / "a.jpg"), u8)
    (tmp_path / "b.png").write_bytes((tmp_path / "a.jpg").read_bytes())  # a JPEG under another suffix
    assert not is_jpeg(tmp_path / "a.png") and is_jpeg(tmp_path / "a.jpg") and is_jpeg(tmp_path / "b.png")
    fr = load_frame(tmp_path / "a.jpg", fringe_channel="green")
    assert fr.jpeg and fr.noise_step == pytest.approx(Q8)
    arr = load_frame(u8.astype(np.float32) / 255, fringe_channel="green")
    assert not arr.jpeg and arr.noise_step == 0.0


def test_signal_law_and_its_fallbacks():
    level = np.linspace(0.1, 0.9, 12)
    var = 1e-5 + 4e-5 * level
    a, b = signal_law(level, var, np.ones(12, bool), bg=(0.02, 1e-5 + 4e-5 * 0.02))
    assert a == pytest.approx(1e-5, rel=1e-6) and b == pytest.approx(4e-5, rel=1e-6)
    few = np.zeros(12, bool)
    few[: MIN_QUIET - 1] = True
    assert signal_law(level, var, few, bg=(0.02, 2e-5)) == (2e-5, 0.0)  # the background's constant
    assert signal_law(level, var, np.zeros(12, bool)) is None
    # a disk keeps the lower of its own estimate and the law's value, at least the step; fringes
    # (median G^2 far above sigma^2) keep a disk out of the law
    white = np.sqrt(var)
    white[0] = 10 * white[0]  # fringe-contaminated: loud G^2
    g2 = 0.69 * var
    g2[0] = 100 * white[0] ** 2
    sig, law = disk_noise(white, level, g2, None, NoiseModel(step=0.004), bg=(0.02, math.sqrt(1e-5)))
    assert law[1] > 0 and sig[0] < 2 * math.sqrt(var[0]) and np.all(sig >= 0.004)


def test_block_maps_see_jpeg_blocks():
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:128, 0:128]
    img = 0.5 + 0.3 * np.sin(xx / 9.0) * np.cos(yy / 13.0) + 0.01 * rng.standard_normal((128, 128))
    u8 = np.clip(np.rint(img * 255), 0, 255).astype(np.uint8)
    jpg = cv2.imdecode(cv2.imencode(".jpg", u8, [cv2.IMWRITE_JPEG_QUALITY, 60])[1], 0) / 255.0
    excess = lambda x: (lambda e, m: e[e > 0].mean() - m[m > 0].mean())(*block_maps(x))
    assert excess(jpg) > 10 * abs(excess(u8 / 255.0))


@pytest.fixture(scope="module")
def packing():
    pf = packing_frame(np.random.default_rng(11), 100, packing=PackingSpec(r_small=20.0, phi=0.845), fringes=0.5,
                       camera=Camera(noise=0.0, blur_sigma_px=0.8, vignetting=0.15, dtype=np.float32))
    cfg = {"image": {"fringe_channel": "gray"},
           "detect": {"walls": list(pf.walls), "radius_ranges": [[17, 23], [23, 31]]},
           "optics": {"f_sigma": pf.optics.f_sigma, "m_per_px": pf.optics.m_per_px,
                      "blur_sigma_px": pf.optics.blur_sigma_px}, "solver": {"subsample": 8}}
    return pf, cfg


@pytest.mark.parametrize("storage, sigma, ratio, chi2", [
    ("png", 0.01, (0.8, 1.2), (0.8, 1.25)),   # 8-bit: the exact model, chi2 near 1
    ("png", 0.0, (0.8, 2.0), (1.0, 1e3)),     # noise-free 8-bit: the floor (fringe curvature adds ~0.6 q)
    ("jpg", 0.01, (0.6, 1.1), (0.8, 3.0)),    # JPEG 75: block artefacts estimated, erring low
])
def test_stored_frames_noise_and_chi2(packing, tmp_path, storage, sigma, ratio, chi2):
    pf, cfg = packing
    clean = pf.image.astype(np.float64)
    noisy = clean + sigma * np.random.default_rng(1).standard_normal(clean.shape)
    path = tmp_path / f"f.{storage}"
    cv2.imwrite(str(path), np.clip(np.rint(noisy * 255), 0, 255).astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 75])
    stored = load_frame(path, fringe_channel="gray").fringe_image
    fr = solve_image(path, cfg, disk_image=pf.disk_image)
    d = fr.disks
    H, W = clean.shape
    yy, xx = np.mgrid[0:H, 0:W]
    true = np.array([np.sqrt(np.mean((stored - clean)[(xx - x) ** 2 + (yy - y) ** 2 < (r - 3) ** 2] ** 2))
                     for x, y, r in zip(d.x, d.y, d.r)])
    ok = d.status.to_numpy() == 0
    r = np.median(d.noise / true)
    c = d.chi2_red[ok].median()
    print(f"\n{storage} sigma {sigma}: noise median {d.noise.median():.5f}, true {np.median(true):.5f} "
          f"(ratio {r:.3f}); chi2_red of {ok.sum()} converged disks median {c:.3f}; "
          f"summary noise_model {fr.summary['noise_model']}")
    assert np.all(np.isfinite(d.noise)) and d.noise.min() >= Q8 * (1 - 1e-6)
    assert np.all(np.isfinite(d.chi2_red))
    assert fr.summary["noise_model"]["jpeg"] == (storage == "jpg")
    assert ratio[0] < r < ratio[1]
    assert ok.sum() >= 0.8 * len(d) and chi2[0] < c < chi2[1]


@pytest.mark.real
def test_real_jpeg_noise_and_chi2_finite(real_data, tmp_path):
    # Step06 (8-bit JPEG) as a user solves it, the polariscope chosen by the fit comparison:
    # every disk's noise at least the quantisation floor of 'green - 0.5*red' (the estimate
    # read 1e-15 on smooth JPEGs before the floor), every chi2_red finite
    import json

    import pandas as pd

    from photojax import cli

    cfg = tmp_path / "c.toml"
    cfg.write_text('[optics]\npolariscope = "auto"\n[solver]\nsubsample = 8\nn_scales = 6\nmax_steps = 25\n'
                   'newton3 = false\n[output]\noverlay = false\n')
    img = real_data / "step06" / "Step06-0011.jpg"
    assert cli.main(["solve", str(img), "--out", str(tmp_path / "o"), "--config", str(cfg), "--quiet"]) == 0
    d = pd.read_csv(tmp_path / "o" / img.stem / "disks.csv")
    s = json.loads((tmp_path / "o" / img.stem / "summary.json").read_text())
    print(f"\nStep06-0011: noise median {d.noise.median():.5f} (floor {Q8 * math.sqrt(1.25):.5f}), chi2_red median "
          f"{d.chi2_red.median():.3g} max {d.chi2_red.max():.3g}; {s['noise_model']}; {s['polariscope']}")
    assert s["noise_model"]["jpeg"] and s["noise_model"]["quantisation_sigma"] == pytest.approx(Q8 * math.sqrt(1.25))
    assert d.noise.min() >= Q8 * math.sqrt(1.25) * (1 - 1e-6) and np.all(np.isfinite(d.chi2_red))
    assert d.chi2_red.max() < 1e5
    p = s["polariscope"]
    assert p["setting"] == "auto" and p["chosen"] == "dark" and p["clear"] and p["cost_bright"] > 2 * p["cost_dark"]
    assert s["settings"]["optics"]["polariscope"] == "auto"
