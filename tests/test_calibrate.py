"""Calibration: f_sigma (+ I0, background, blur) from a known diametral load, with
intervals; force-law fits; `photojax calibrate` writes a config that `solve` reads."""
import numpy as np
import pytest
import tifffile

from photojax import cli
from photojax.image.calibration import (calibrate, check_calibration, diametral_load, fit_linear_law,
                                        fit_power_law)
from photojax.image.settings import CalibrationSettings
from photojax.status import Status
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


def _cli_files(tmp_path, start_toml='[optics]\nf_sigma = 100.0\n'):
    """A one-disk photograph under a vertical load (disk channel red, fringes green) and a
    start config; returns (image path, start config path, load N)."""
    img, disks, c, f, F = _disk_image(seed=2, angle=np.pi / 2)
    disk = np.zeros_like(img)
    yy, xx = np.mgrid[0:img.shape[0], 0:img.shape[1]]
    x0, y0 = np.asarray(disks.centers)[0]
    disk[(xx - x0) ** 2 + (yy - y0) ** 2 <= 30.0 ** 2] = 0.8
    rgb = np.stack([disk, img, np.zeros_like(img)], -1)
    p = tmp_path / "load.tif"
    tifffile.imwrite(str(p), np.clip(rgb * 65535, 0, 65535).astype(np.uint16))
    start = tmp_path / "start.toml"
    start.write_text('[image]\nfringe_channel = "green"\n[detect]\nradius_ranges = [[25, 35]]\n' + start_toml)
    return p, start, F


def test_cli_calibrate_writes_config_solve_reads(tmp_path, capsys):
    p, start, F = _cli_files(tmp_path)
    out = tmp_path / "calibrated.toml"
    assert cli.main(["calibrate", str(p), "--load", str(F), "--angle", "90", "--config", str(start),
                     "--out", str(out)]) == 0
    cfg = load_config(out)  # solve reads it
    assert cfg.optics.f_sigma == pytest.approx(140.0, rel=0.01)
    assert cfg.detect.radius_ranges == ((25.0, 35.0),)
    printed = capsys.readouterr().out
    assert "1 disk(s) used (x, y, r in px): (40.3, 39.8, 30.0)" in printed  # the disks and their radii
    assert "fit status: converged" in printed
    assert cli.main(["calibrate", str(p), "--load", "-1", "--out", str(tmp_path / "x.toml")]) == 2
    assert not (tmp_path / "x.toml").exists()


@pytest.mark.parametrize("fixed, key, start_toml, want", [
    ("f_sigma", "f_sigma", "[optics]\nf_sigma = 100.0\n", 100.0),  # the grid would find ~140
    ("blur_sigma_px", "blur_sigma_px", "[optics]\nf_sigma = 100.0\nblur_sigma_px = 0.2\n", 0.2),
    ("f_sigma,blur_sigma_px", "blur_sigma_px", "[optics]\nf_sigma = 120.0\nblur_sigma_px = 1.5\n", 1.5),
])
def test_cli_calibrate_fix_keeps_the_start_value(tmp_path, fixed, key, start_toml, want):
    p, start, F = _cli_files(tmp_path, start_toml)
    out = tmp_path / "calibrated.toml"
    assert cli.main(["calibrate", str(p), "--load", str(F), "--config", str(start), "--out", str(out),
                     "--fix", fixed]) == 0
    cfg = load_config(out)
    assert getattr(cfg.optics, key) == want  # exactly the start value, not a grid point or 0.5
    if "f_sigma" not in fixed:
        assert cfg.optics.f_sigma == pytest.approx(140.0, rel=0.02)


@pytest.mark.parametrize("args, start_toml, words", [
    (["--load", "1e-30"], "", ["--load", "positive I0"]),  # no fringes at any start f_sigma
    (["--load", "0.01"], "", ["blur_sigma_px", "quarter of the smallest disk radius", "--fix blur_sigma_px"]),
    (["--load", "0.3608"], "[calibrate]\nmax_steps = 1\n", ["did not converge", "max_steps"]),
])
def test_cli_calibrate_refuses_an_untrustworthy_fit(tmp_path, capsys, args, start_toml, words):
    p, start, F = _cli_files(tmp_path, start_toml)
    out = tmp_path / "calibrated.toml"
    assert cli.main(["calibrate", str(p), "--config", str(start), "--out", str(out)] + args) == 2
    err = capsys.readouterr().err
    assert err.startswith("photojax calibrate: error: ") and err.count("\n") == 1
    for w in words:
        assert w in err
    assert not out.exists()
    assert sorted(q.name for q in tmp_path.iterdir()) == ["load.tif", "start.toml"]  # nothing half-written


@pytest.fixture(scope="module")
def good_fit():
    img, disks, c, f, _ = _disk_image()
    return calibrate(img, disks, c, f, Optics(f_sigma=120.0)), disks


def _with(cal, **changes):
    """``cal`` with entries of its dicts replaced: ``values_I0=-1`` sets ``values["I0"]``."""
    fields = {}
    for k, v in changes.items():
        if k == "status":
            fields["status"] = v
            continue
        field, name = k.split("_", 1)
        fields[field] = {**fields.get(field, getattr(cal, field)), name: v}
    return cal._replace(**fields)


@pytest.mark.parametrize("changes, words", [
    ({"status": Status.MAX_STEPS}, ["did not converge", "max_steps", "calibrate.max_steps"]),
    ({"status": Status.DIVERGED}, ["did not converge", "diverged"]),
    ({"values_I0": -0.2}, ["I0 = -0.2", "not positive", "--load"]),
    ({"values_I0": 0.0}, ["I0 = 0", "not positive"]),
    ({"values_f_sigma": float("nan")}, ["non-finite", "f_sigma"]),
    ({"values_blur_sigma_px": 7.6}, ["blur_sigma_px = 7.6", "30 px / 4", "--fix blur_sigma_px"]),
    ({"stderr_f_sigma": 0.0}, ["do not constrain ['f_sigma']", "--fix"]),
    ({"stderr_background": float("inf")}, ["do not constrain ['background']"]),
    ({"stderr_blur_sigma_px": 8.0}, ["do not constrain ['blur_sigma_px']"]),
    ({"stderr_f_sigma": 200.0}, ["do not constrain ['f_sigma']"]),
    ({"interval_f_sigma": (141.0, 142.0)}, ["interval [141, 142] does not contain"]),
])
def test_check_calibration_names_the_cause(good_fit, changes, words):
    cal, disks = good_fit
    check_calibration(cal, disks)  # the good fit passes
    with pytest.raises(ValueError) as e:
        check_calibration(_with(cal, **changes), disks)
    for w in words:
        assert w in str(e.value)
    assert "calibration refused" in str(e.value)


def test_check_calibration_ignores_fixed_parameters(good_fit):
    cal, disks = good_fit
    fixed = _with(cal, stderr_blur_sigma_px=0.0, stderr_f_sigma=0.0, interval_f_sigma=(140.0, 140.0))
    check_calibration(fixed, disks, fit=("I0", "background"))  # zero stderr of a fixed parameter is fine
    with pytest.raises(ValueError, match="blur_sigma_px"):
        check_calibration(fixed, disks, fit=("I0", "background", "blur_sigma_px"))


def test_calibrate_check_setting_and_fixed_values_api(monkeypatch):
    from photojax.image import calibration

    starts = []
    linear_start = calibration._linear_start
    monkeypatch.setattr(calibration, "_linear_start", lambda *a: starts.append(1) or linear_start(*a))
    img, disks, c, f, _ = _disk_image()
    cal = calibrate(img, disks, c, f, Optics(f_sigma=90.0, blur_sigma_px=0.2),
                    CalibrationSettings(fit=("I0", "background")))
    assert len(starts) == 1  # f_sigma fixed: no start grid over f_sigma
    assert cal.values["f_sigma"] == 90.0 and cal.values["blur_sigma_px"] == 0.2  # held, exactly
    assert cal.stderr["f_sigma"] == 0.0 and cal.interval["blur_sigma_px"] == (0.2, 0.2)
    assert cal.optics.f_sigma == 90.0
    c2, f2 = diametral_load(1, 0.01, np.pi / 2 + 0.1)  # ~28x too small a load
    with pytest.raises(ValueError, match="calibration refused"):
        calibrate(img, disks, c2, f2, Optics(f_sigma=90.0))
    cal = calibrate(img, disks, c2, f2, Optics(f_sigma=90.0), CalibrationSettings(check=False))
    with pytest.raises(ValueError, match="calibration refused"):
        check_calibration(cal, disks)
