"""A user's bad input is refused before any work with a ValueError (CLI: exit 2) naming what to
fix, and leaves nothing on disk: oversized or undecodable images, settings out of range,
radii / blur / centres that do not fit the image, empty contact lists, unknown output
extensions; grayscale images work with the default channels."""
import os
import struct
import zlib

import cv2
import numpy as np
import pandas as pd
import pytest
import tifffile

from photojax import cli
from photojax.forward.render import render
from photojax.image import io
from photojax.image.disks import check_centers, find_disks
from photojax.inverse import SolveSettings, fit_forces
from photojax.pipeline.config import validate_config
from photojax.pipeline.frame import solve_image
from photojax.scene import Contacts, Disks, Optics
from photojax.synthetic import single_disk_scene

FAST = SolveSettings(n_scales=2, max_steps=5, rescue=0)


def _png_header(path, w, h):
    """A PNG whose header claims w x h 8-bit gray pixels (a few bytes of data)."""
    def chunk(t, data):
        return struct.pack(">I", len(data)) + t + data + struct.pack(">I", zlib.crc32(t + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64))
                     + chunk(b"IEND", b""))
    return path


def _listing(d):
    return sorted(os.listdir(d)) if d.exists() else []


# --------------------------------------------------------------------------- image size


def test_header_of_1e10_pixels_is_refused_before_decoding(tmp_path):
    p = _png_header(tmp_path / "bomb.png", 100_000, 100_000)
    assert io.header_pixels(p) == 10**10
    for f in (io.read_image, io.load_frame):
        with pytest.raises(ValueError, match=r"bomb\.png has 10000 Mpx.*250 Mpx.*image\.max_megapixels"):
            f(p)
    assert _listing(tmp_path) == ["bomb.png"]


def test_pixel_limit_comes_from_the_config(tmp_path):
    p = tmp_path / "frame.png"
    cv2.imwrite(str(p), np.zeros((1200, 1000), np.uint8))  # 1.2 Mpx
    assert io.read_image(p).shape == (1200, 1000)  # under the default limit
    with pytest.raises(ValueError, match=r"frame\.png has 1\.2 Mpx, above the limit of 1 Mpx.*image\.max_megapixels"):
        solve_image(p, {"image": {"max_megapixels": 1.0}})
    t = tmp_path / "stack.tif"  # TIFF: the header's page shape (all pages of the series)
    tifffile.imwrite(str(t), np.zeros((3, 600, 700), np.uint8), photometric="minisblack")
    assert io.header_pixels(t) == 3 * 600 * 700
    with pytest.raises(ValueError, match=r"stack\.tif has 1\.26 Mpx"):
        io.load_frame(t, max_megapixels=1.0)


def test_cli_refuses_an_oversized_image_and_writes_nothing(tmp_path, capsys):
    p = _png_header(tmp_path / "huge.png", 30_000, 30_000)
    out = tmp_path / "out"
    rc = cli.main(["solve", str(p), "--out", str(out), "--quiet"])
    cap = capsys.readouterr()
    err = cap.out + cap.err
    assert rc != 0 and "huge.png has 900 Mpx" in err and "image.max_megapixels" in err
    assert "Traceback" not in err
    # only the run's log and lock folder: no frame folder, no temporaries
    assert _listing(out) == [".locks", "run.json"]
    import json

    frames = [f for r in json.loads((out / "run.json").read_text())["runs"] for f in r["frames"].values()]
    assert [f["status"] for f in frames] == ["failed"] and "max_megapixels" in frames[0]["error"]


def test_opencv_decoding_errors_are_value_errors_naming_the_file(tmp_path):
    # 1.6 Gpx: under a raised photojax limit, above OpenCV's own (cv2.error inside imread)
    p = _png_header(tmp_path / "wide.png", 40_000, 40_000)
    with pytest.raises(ValueError, match=r"could not read image .*wide\.png"):
        io.read_image(p, max_megapixels=10_000)


# --------------------------------------------------------------------------- settings


@pytest.mark.parametrize("section, key, value", [
    ("detect", "radius_ranges", [[5.0, float("inf")]]),
    ("detect", "radius_ranges", [[5.0, 100_000.0]]),
    ("optics", "blur_sigma_px", 1e6),
    ("solver", "n_scales", 100_000),
    ("solver", "batch_size", 0),
    ("solver", "dtype", "int32"),
    ("image", "max_megapixels", float("nan")),
    ("image", "max_megapixels", 0.0),
])
def test_settings_out_of_range_are_refused_naming_the_key(section, key, value):
    with pytest.raises(ValueError, match=rf"^{section}\.{key} "):
        validate_config({section: {key: value}})


def test_solve_settings_dtype_int32():
    with pytest.raises(ValueError, match=r"solver\.dtype must be one of 'auto', 'float32', 'float64', got 'int32'"):
        SolveSettings(dtype="int32")


# --------------------------------------------------------------------------- data-dependent checks


def test_radius_ranges_beyond_the_image_are_refused():
    img = np.zeros((100, 120), np.float32)
    with pytest.raises(ValueError, match=r"detect\.radius_ranges: rmax = 500 px exceeds the image's larger side "
                                         r"\(120 px\)"):
        find_disks(img, [[5, 500]])
    with pytest.raises(ValueError, match=r"detect\.radius_ranges: rmax = 2000 px"):
        solve_image(img, {"detect": {"radius_ranges": [[10, 12], [20, 2000]]}})


def _scene(radius=14.0, k=3):
    shape, disks, contacts, forces = single_disk_scene(np.random.default_rng(0), radius=radius, k=k, fringes=1.0,
                                                       K=4)
    return np.asarray(render(shape, disks, contacts, forces, Optics())), disks, contacts


def test_blur_against_the_disks():
    img, disks, contacts = _scene()
    with pytest.raises(ValueError, match=r"blur_sigma_px = 7 px must be below half the median disk radius \(7 px\)"
                                         r".*set optics\.blur_sigma_px"):
        fit_forces(img, disks, contacts, Optics(blur_sigma_px=7.0), FAST)
    # the pipeline checks it right after detection (user centres here)
    cen = pd.DataFrame({"x": [40.0], "y": [30.0], "r": [10.0]})
    with pytest.raises(ValueError, match=r"set optics\.blur_sigma_px"):
        solve_image(np.zeros((60, 80), np.float32), {"optics": {"blur_sigma_px": 5.0}}, centers=cen)


def test_radii_beyond_the_image_are_refused():
    img, disks, contacts = _scene()
    with pytest.raises(ValueError, match=r"Disks\.radii\[0\] = 1400 px exceeds the image's larger side \(35 px\)"):
        fit_forces(img, Disks(disks.centers, disks.radii * 100), contacts, Optics(), FAST)


def test_no_contact_slots_is_a_value_error_naming_contacts():
    """K = 0 (Contacts of shape (N, 0)) is refused; a disk without contacts is written with
    mask False (pad_contacts gives K >= 1), and fits."""
    img, disks, contacts = _scene()
    empty = Contacts(np.zeros((1, 0)), np.zeros((1, 0), bool), np.zeros((1, 0), np.int32))
    with pytest.raises(ValueError, match=r"Contacts have no contact slots \(shape \(1, 0\)\): pad them to K >= 1"):
        fit_forces(img, disks, empty, Optics(), FAST)
    none = Contacts(contacts.beta, np.zeros_like(contacts.mask), contacts.partner)
    res = fit_forces(img, disks, none, Optics(), FAST)
    assert res.fn.shape == (1, 4) and np.all(res.fn == 0) and np.all(np.isfinite(res.rms))


@pytest.mark.parametrize("row, what", [
    ({"x": np.nan}, r"centres row 1 \(x = nan, y = 30, r = 10\) is not finite"),
    ({"r": -4.0}, r"centres row 1 \(x = 50, y = 30, r = -4\) has a radius <= 0 px"),
    ({"r": 0.0}, r"centres row 1 .* has a radius <= 0 px"),
    ({"x": 200.0}, r"centres row 1 \(x = 200, y = 30, r = 10\) lies outside the 80 x 60 px image"),
    ({"y": -15.0}, r"centres row 1 .* lies outside the 80 x 60 px image"),
    ({"r": 500.0}, r"centres row 1 .* has a radius above the image's larger side \(80 px\)"),
])
def test_bad_user_centres_name_the_row(row, what):
    cen = pd.DataFrame({"x": [20.0, 50.0], "y": [30.0, 30.0], "r": [10.0, 10.0]})
    for k, v in row.items():
        cen.loc[1, k] = v
    with pytest.raises(ValueError, match=what + r".*fix or remove that row"):
        solve_image(np.zeros((60, 80), np.float32), centers=cen)


def test_centres_table_shape():
    with pytest.raises(ValueError, match="lacks the column.*r"):
        check_centers(pd.DataFrame({"x": [1.0], "y": [2.0]}), (10, 10))
    with pytest.raises(ValueError, match="DataFrame with columns x, y, r"):
        check_centers(np.zeros((2, 3)), (10, 10))
    cut = check_centers(pd.DataFrame({"x": [-5.0], "y": [5.0], "r": [8.0]}), (10, 10))  # cut by the border: kept
    assert cut.shape == (1, 3)


# --------------------------------------------------------------------------- render-example


@pytest.mark.parametrize("name", ["x.xyz", "x", "x.PNG.txt"])
def test_render_example_unknown_extension(tmp_path, capsys, name):
    out = tmp_path / "new" / "sub" / name
    assert cli.main(["render-example", "--out", str(out), "--n", "1"]) == 2
    err = capsys.readouterr().err
    assert "photojax render-example: error: --out" in err and "unknown image extension" in err and ".png" in err
    assert _listing(tmp_path) == []  # no empty folders left


def test_render_example_limits(tmp_path, capsys):
    assert cli.main(["render-example", "--out", str(tmp_path / "x.png"), "--n", "1000000"]) == 2
    assert "--n must be at most 2500" in capsys.readouterr().err
    (tmp_path / "d.png").mkdir()
    assert cli.main(["render-example", "--out", str(tmp_path / "d.png"), "--n", "1"]) == 2
    assert "is a folder" in capsys.readouterr().err
    assert _listing(tmp_path) == ["d.png"] and _listing(tmp_path / "d.png") == []
    out = tmp_path / "a" / "b" / "ex.jpg"  # another image extension, folders made for it
    assert cli.main(["render-example", "--out", str(out), "--n", "1"]) == 0
    assert cv2.imread(str(out)) is not None and _listing(out.parent) == ["ex.jpg"]


# --------------------------------------------------------------------------- grayscale


def test_grayscale_image_serves_disks_and_fringes_by_default(tmp_path):
    g = np.random.default_rng(1).integers(0, 255, (30, 40), dtype=np.uint8)
    p = tmp_path / "gray.png"
    cv2.imwrite(str(p), g)
    for src in (g, p):
        fr = io.load_frame(src)  # defaults: disk 'red', fringe 'green - 0.5*red'
        np.testing.assert_allclose(fr.fringe_image, g / 255.0, atol=1e-6)
        np.testing.assert_allclose(fr.disk_image, g / 255.0, atol=1e-6)
    fr = io.load_frame(g, disk_channel="0.5*red + 0.5*green", fringe_channel="gray")
    np.testing.assert_allclose(fr.disk_image, g / 255.0, atol=1e-6)
    # a colour image still gets the combination
    rgb = np.stack([g, g // 2, g // 3], -1)
    fr = io.load_frame(rgb)
    np.testing.assert_allclose(fr.fringe_image, (g // 2 - 0.5 * g) / 255.0, atol=1e-6)


def test_grayscale_combinations_that_cannot_apply_name_the_key():
    g = np.ones((10, 12), np.uint8)
    with pytest.raises(ValueError, match=r"'green - red' does not apply to a single-channel image .*set "
                                         r"image\.fringe_channel = 'gray'"):
        io.load_frame(g, fringe_channel="green - red")
    with pytest.raises(ValueError, match=r"set image\.disk_channel = 'gray'"):
        io.load_frame(g, disk_channel="-red")
    with pytest.raises(ValueError, match=r"image\.centers_channel"):
        io.load_frame(g, centers_image=g, centers_channel="red - blue")
    with pytest.raises(ValueError, match=r"image\.fringe_channel: expected a grayscale or RGB"):
        io.frame_channel(np.ones((4, 4, 2)), "red", "image.fringe_channel")


def test_render_example_write_failure_leaves_nothing(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(cv2, "imwrite", lambda *a, **k: False)  # e.g. a full disk
    out = tmp_path / "new" / "sub" / "x.png"
    assert cli.main(["render-example", "--out", str(out), "--n", "1"]) == 2
    assert "could not write" in capsys.readouterr().err
    assert _listing(tmp_path) == []  # the folders made for it are removed again


def test_a_check_that_fails_on_the_type_is_a_value_error_naming_the_key():
    import dataclasses

    from photojax.settings import Settings, setting

    @dataclasses.dataclass(frozen=True)
    class Demo(Settings):
        section = "demo"
        sizes: tuple = setting((1, 2), "a list of sizes", check=lambda v: tuple(sorted(v)), kind="list")

    assert Demo(sizes=[3, 1]).sizes == (1, 3)
    with pytest.raises(ValueError, match=r"^demo\.sizes got 5 \(int\), not a value of its kind \(list\)"):
        Demo(sizes=5)
