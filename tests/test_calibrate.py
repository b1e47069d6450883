"""Calibration: f_sigma (+ I0, background, blur) from a known diametral load, with
intervals; force-law fits; `photojax calibrate` writes a config that `solve` reads."""
import numpy as np
import pytest
import tifffile

from photojax import cli
from photojax.image.calibration import calibrate, diametral_load, fit_linear_law, fit_power_law
from photojax.pipeline.config import load_config
from photojax.forward.render import render
from photojax.scene import Disks, Optics
from photojax.forward.stress import fringe_force

TRUE = Optics(f_sigma=140.0, blur_sigma_px=0.9, I0=0.7, background=0.05)


def _disk_image(seed=0, R=30.0, fringes=2.5, angle=np.pi / 2 + 0.1):
    rng = np.random.default_rng(seed)
    h = int(R) + 10
    disks = Disks(np.array([[h + 0.3, h - 0.2]]), np.array([R]))
    F = fringes * fringe_force(R, TRUE.f_sigma, TRUE.m_per_px)
    c, f = diametral_load(1, F, angle)
    img = np.asarray(render((2 * h + 1, 2 * h + 1), disks, c, f, TRUE, supersample=3))
    return img + 0.01 * rng.standard_normal(img.shape), disks, c, f, F


def test_calibrate_recovers_f_sigma_with_interval():
    img, disks, c, f, _ = _disk_image()
    cal = calibrate(img, disks, c, f, Optics(f_sigma=90.0))  # start 36 % off
    fs = cal.values["f_sigma"]
    lo, hi = cal.interval["f_sigma"]
    assert abs(fs - 140.0) / 140.0 < 0.005
    assert lo < fs < hi and hi - lo < 0.02 * fs
    assert cal.values["I0"] == pytest.approx(0.7, rel=0.02)
    assert cal.values["background"] == pytest.approx(0.05, abs=0.005)
    assert cal.values["blur_sigma_px"] == pytest.approx(0.9, abs=0.2)
    assert cal.rms < 0.015 and cal.status == 0
    assert cal.optics.f_sigma == fs


def test_force_laws_with_intervals():
    rng = np.random.default_rng(1)
    d = np.linspace(0.05, 1.0, 25)
    F = 3.0 * d ** 1.5 * (1 + 0.01 * rng.standard_normal(d.size))
    p = fit_power_law(d, F)
    assert p.interval[0][0] < 3.0 < p.interval[1][0] and p.interval[0][1] < 1.5 < p.interval[1][1]
    L = fit_linear_law(d, 2.0 * (d - 0.2) + 0.005 * rng.standard_normal(d.size))
    assert L.params == pytest.approx([2.0, 0.2], rel=0.03)
    assert L.interval[0][1] < 0.2 < L.interval[1][1]
    assert set(p.as_dict()) == {"a", "b", "rmse"}
    with pytest.raises(ValueError):
        fit_power_law([1.0, 2.0], [1.0, 2.0])


def test_cli_calibrate_writes_config_solve_reads(tmp_path):
    img, disks, c, f, F = _disk_image(seed=2, angle=np.pi / 2)
    disk = np.zeros_like(img)
    yy, xx = np.mgrid[0:img.shape[0], 0:img.shape[1]]
    x0, y0 = np.asarray(disks.centers)[0]
    disk[(xx - x0) ** 2 + (yy - y0) ** 2 <= 30.0 ** 2] = 0.8
    rgb = np.stack([disk, img, np.zeros_like(img)], -1)
    p = tmp_path / "load.tif"
    tifffile.imwrite(str(p), np.clip(rgb * 65535, 0, 65535).astype(np.uint16))
    start = tmp_path / "start.toml"
    start.write_text('[image]\nfringe_channel = "green"\n[detect]\nradius_ranges = [[25, 35]]\n'
                     '[optics]\nf_sigma = 100.0\n')
    out = tmp_path / "calibrated.toml"
    assert cli.main(["calibrate", str(p), "--load", str(F), "--angle", "90", "--config", str(start),
                     "--out", str(out)]) == 0
    cfg = load_config(out)  # solve reads it
    assert cfg.optics.f_sigma == pytest.approx(140.0, rel=0.01)
    assert cfg.detect.radius_ranges == ((25.0, 35.0),)
    assert cli.main(["calibrate", str(p), "--load", "-1", "--out", str(tmp_path / "x.toml")]) == 2
    assert not (tmp_path / "x.toml").exists()
