"""Calibration: f_sigma (+ I0, background, blur) from a known diametral load, with
intervals; force-law fits; `photojax calibrate` writes a config that `solve` reads."""
import numpy as np
import pytest
import tifffile

from photojax import cli
from photojax.image.calibration import (LoadImage, calibrate, calibrate_loads, check_calibration, diametral_load,
                                        fit_linear_law, fit_power_law)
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
    ("f_sigma", "f_sigma", "[optics]\nf_sigma = 141.0\n", 141.0),  # the scan would find ~140
    ("blur_sigma_px", "blur_sigma_px", "[optics]\nf_sigma = 100.0\nblur_sigma_px = 0.85\n", 0.85),
    ("f_sigma,blur_sigma_px", "blur_sigma_px", "[optics]\nf_sigma = 139.0\nblur_sigma_px = 1.1\n", 1.1),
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


def test_cli_calibrate_refuses_a_wrong_fixed_f_sigma(tmp_path, capsys):
    p, start, F = _cli_files(tmp_path, "[optics]\nf_sigma = 100.0\n")  # 140 is true
    assert cli.main(["calibrate", str(p), "--load", str(F), "--config", str(start), "--out",
                     str(tmp_path / "c.toml"), "--fix", "f_sigma"]) == 2
    assert "status: failed" in capsys.readouterr().out and not (tmp_path / "c.toml").exists()


@pytest.mark.parametrize("args, start_toml, words", [
    (["--load", "1e-30"], "", ["--load", "f_sigma_range"]),  # no plausible material shows fringes
    (["--load", "0.3608", "--angle", "0"], "", ["does not reproduce", "--angle"]),  # the wrong load axis
    (["--load", "0.3608", "1.0"], "", ["--load", "one per photograph"]),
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
    ({"scan_at_bound": True}, ["lies at a bound of the scan", "scan_decades"]),
    ({"scan_hi": 100.0}, ["lies at a bound of the scan"]),
    ({"consistency_consistent": False}, ["inconsistent f_sigma", "--halo", "require_consistent"]),
    ({"status": Status.FAILED}, ["does not reproduce", "model_error"]),
])
def test_check_calibration_names_the_cause(good_fit, changes, words):
    cal, disks = good_fit
    check_calibration(cal, disks)  # the good fit passes
    with pytest.raises(ValueError) as e:
        check_calibration(_with(cal, **changes), disks)
    for w in words:
        assert w in str(e.value)
    assert "calibration refused" in str(e.value)


def test_inconsistent_loads_can_be_kept_but_not_hidden(good_fit):
    cal, disks = good_fit
    bad = _with(cal, consistency_consistent=False)
    check_calibration(bad, disks, settings=CalibrationSettings(require_consistent=False))  # kept on request
    assert not bad.consistency["consistent"]  # and still reported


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
    cal = calibrate(img, disks, c, f, Optics(f_sigma=139.0, blur_sigma_px=0.85),
                    CalibrationSettings(fit=("I0", "background")))
    assert len(starts) == 1  # f_sigma fixed: no scan over f_sigma
    assert cal.values["f_sigma"] == 139.0 and cal.values["blur_sigma_px"] == 0.85  # held, exactly
    assert cal.stderr["f_sigma"] == 0.0 and cal.interval["blur_sigma_px"] == (0.85, 0.85)
    assert cal.optics.f_sigma == 139.0
    c2, f2 = diametral_load(1, 0.36, 0.1)  # the load axis 90 degrees off
    with pytest.raises(ValueError, match="calibration refused"):
        calibrate(img, disks, c2, f2, Optics(f_sigma=90.0))
    cal = calibrate(img, disks, c2, f2, Optics(f_sigma=90.0), CalibrationSettings(check=False))
    with pytest.raises(ValueError, match="calibration refused"):
        check_calibration(cal, disks)


# --------------------------------------------------------------------------- residual-stress halo

def test_residual_halo_is_traction_free_and_in_equilibrium():
    import jax
    import jax.numpy as jnp

    from photojax.forward.stress import residual_halo

    R, K, p = 30.0, 2.5, 3.3

    def polar(r, th):
        x = jnp.stack([r * jnp.cos(th), r * jnp.sin(th)])
        sxx, syy, sxy = residual_halo(x, R, K, p)
        c, s = jnp.cos(th), jnp.sin(th)
        sr = sxx * c * c + syy * s * s + 2 * sxy * s * c
        st = sxx * s * s + syy * c * c - 2 * sxy * s * c
        srt = (syy - sxx) * s * c + sxy * (c * c - s * s)
        return sr, st, srt

    for th in (0.0, 0.7, 2.0, -2.9):
        sr, st, srt = polar(R, th)
        assert abs(float(sr)) < 1e-12 and abs(float(srt)) < 1e-12  # a free rim: no traction
        assert float(st) == pytest.approx(-p * K)
        for r in (3.0, 11.0, 29.0):
            # equilibrium of an axisymmetric field: d(r sigma_r)/dr = sigma_theta
            d = jax.grad(lambda q: q * polar(q, th)[0])(r)
            assert float(d) == pytest.approx(float(polar(r, th)[1]), rel=1e-10)
            assert abs(float(polar(r, th)[2])) < 1e-12  # no shear in polar coordinates
    # the centre: isotropic K, and finite gradients in the points, K and p
    assert [float(v) for v in residual_halo(jnp.zeros(2), R, K, p)] == pytest.approx([K, K, 0.0])
    g = jax.grad(lambda a: sum(jnp.sum(v) for v in residual_halo(a[:2][None] * jnp.array([[0.0, 0.0], [5, -3]]),
                                                                  R, a[2], a[3])))(jnp.array([1.0, 1.0, K, p]))
    assert np.isfinite(np.asarray(g)).all()
    # the principal difference K p rho^p
    x = jnp.array([[12.0, 5.0]])
    sxx, syy, sxy = residual_halo(x, R, K, p)
    assert float(jnp.sqrt((sxx - syy) ** 2 + 4 * sxy ** 2)[0]) == pytest.approx(K * p * (13.0 / R) ** p)


# --------------------------------------------------------------------------- several loads, a real scene

def _scene_image(F, *, halo=(0.0, 4.0), width=0.0, R=28.0, blur=0.8, illum=(0.08, -0.05), jpeg=92, seed=0, ss=3):
    """A one-disk photograph under a vertical diametral load F (N) with a residual-stress halo
    ``(K / f_sigma, p)``, contacts spread over arcs of half-width ``width`` px (Hertz profile),
    an illumination plane, a camera blur, noise, 8-bit JPEG compression; rendered on a
    ``ss x ss`` sub-pixel grid and averaged (the fit samples pixel centres)."""
    import cv2
    import jax.numpy as jnp

    from photojax.forward.blur import gaussian_blur
    from photojax.forward.optics import photoelastic_intensity
    from photojax.forward.stress import ArcLoad, residual_halo, stress_arc

    h = int(R) + 12
    cx, cy = h + 0.3, h - 0.4
    c, f = diametral_load(1, F, np.pi / 2)
    yy, xx = np.mgrid[0:2 * h + 1, 0:2 * h + 1]
    off = (np.arange(ss) + 0.5) / ss - 0.5
    acc = 0.0
    for ox in off:
        for oy in off:
            pts = jnp.asarray(np.stack([xx + ox - cx, yy + oy - cy], -1).reshape(-1, 2))
            sxx, syy, sxy = stress_arc(pts, R, f.f[0], f.alpha[0], c.beta[0], c.mask[0], TRUE.m_per_px,
                                       ArcLoad(width, "hertz", 16))
            hxx, hyy, hxy = residual_halo(pts, R, halo[0] * TRUE.f_sigma, halo[1])
            s = np.asarray(photoelastic_intensity(sxx + hxx, syy + hyy, sxy + hxy, TRUE.f_sigma))
            inside = ((xx + ox - cx) ** 2 + (yy + oy - cy) ** 2 < R * R).reshape(-1)
            acc = acc + np.where(inside, s, 0.0)
    s = (acc / ss ** 2).reshape(xx.shape)
    plane = 1.0 + illum[0] * (xx - h) / R + illum[1] * (yy - h) / R
    img = np.asarray(gaussian_blur(jnp.asarray(0.7 * plane * s + 0.05), blur))
    img = img + 0.01 * np.random.default_rng(seed).standard_normal(img.shape)
    ok, buf = cv2.imencode(".jpg", np.clip(img * 255, 0, 255).astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, jpeg])
    assert ok
    out = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE).astype(float) / 255.0
    disks = Disks(np.array([[cx, cy]]), np.array([R]))
    return LoadImage(out, disks, c, f)


LOADS_FRINGES = (0.8, 1.6, 2.6)  # centre fringe orders of the loads


@pytest.fixture(scope="module")
def halo_series():
    F1 = fringe_force(28.0, TRUE.f_sigma, TRUE.m_per_px)
    # contact half-width 3 px at the largest load, as sqrt(F) (Hertz)
    return [_scene_image(n * F1, halo=(0.6, 5.0), width=3.0 * np.sqrt(n / LOADS_FRINGES[-1]), seed=j)
            for j, n in enumerate(LOADS_FRINGES)]


def test_calibrate_loads_joint_with_halo_width_jpeg_and_illumination(halo_series):
    st = CalibrationSettings(fit=("f_sigma", "I0", "background", "blur_sigma_px", "illumination", "halo",
                                  "contact_width"))
    cal = calibrate_loads(halo_series, Optics(f_sigma=3000.0), st)  # a start 20x off: the scan ignores it
    assert cal.values["f_sigma"] == pytest.approx(140.0, rel=0.02)
    lo, hi = cal.interval["f_sigma"]
    assert lo < cal.values["f_sigma"] < hi
    assert cal.values["halo_K"] == pytest.approx(0.6 * 140.0, rel=0.15)
    assert cal.values["halo_p"] == pytest.approx(5.0, rel=0.2)
    assert cal.values["illum_x"] == pytest.approx(0.08, abs=0.03)
    assert cal.values["contact_width"] == pytest.approx(3.0, abs=1.5)
    assert cal.status == Status.CONVERGED and cal.consistency["consistent"]
    assert len(cal.per_load) == len(LOADS_FRINGES)
    for d in cal.per_load:
        assert d["f_sigma"] == pytest.approx(140.0, rel=0.02) and d["status"] == Status.CONVERGED
    assert cal.scan["lo"] < 140.0 < cal.scan["hi"] and cal.scan["hi"] / cal.scan["lo"] >= 1e3  # decades


def test_calibrate_loads_without_the_halo_reports_the_inconsistency(halo_series):
    cal = calibrate_loads(halo_series, Optics(), CalibrationSettings(check=False))
    per = np.array([d["f_sigma"] for d in cal.per_load])
    assert not cal.consistency["consistent"] or cal.status == Status.FAILED  # never a silent pass
    assert per.max() / per.min() - 1 == pytest.approx(cal.consistency["spread"])
    with pytest.raises(ValueError, match="calibration refused.*(--halo|reproduce)"):
        check_calibration(cal, [v.disks for v in halo_series], CalibrationSettings().fit)


def test_calibrate_bins_a_large_disk_and_reports_in_input_pixels():
    F = 2.0 * fringe_force(125.0, TRUE.f_sigma, TRUE.m_per_px)
    v = _scene_image(F, R=125.0, blur=1.6, illum=(0.0, 0.0), ss=2)
    cal = calibrate_loads([v], Optics(), CalibrationSettings(fit=("f_sigma", "I0", "background", "blur_sigma_px")))
    assert cal.binning == 2  # 'auto': the radius stays >= 60 px
    assert cal.values["f_sigma"] == pytest.approx(140.0, rel=0.01)
    assert cal.values["blur_sigma_px"] == pytest.approx(1.6, abs=0.5)  # in the input's pixels
    assert cal.optics.m_per_px == TRUE.m_per_px  # the input scale, not the binned one
    one = calibrate_loads([v], Optics(), CalibrationSettings(fit=("f_sigma", "I0", "background"), bin=1))
    assert one.binning == 1 and one.values["f_sigma"] == pytest.approx(cal.values["f_sigma"], rel=0.01)
