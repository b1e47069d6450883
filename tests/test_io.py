"""photojax.image.io and photojax.image.pegs: images (8/16 bit, gray/RGB, PNG/TIFF/JPEG), channels, flat field,
PeGS files, atomic writes."""
import os

import cv2
import numpy as np
import pandas as pd
import pytest
import tifffile

from photojax import files
from photojax.image import io, pegs


def _rgb(dtype=np.uint8, shape=(20, 30)):
    rng = np.random.default_rng(0)
    hi = np.iinfo(dtype).max
    return rng.integers(0, hi, shape + (3,), dtype=dtype)


@pytest.mark.parametrize("suffix", [".png", ".tif"])
@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_read_rgb_and_gray_roundtrip(tmp_path, suffix, dtype):
    a = _rgb(dtype)
    p = tmp_path / f"rgb{suffix}"
    if suffix == ".png":
        cv2.imwrite(str(p), a[..., ::-1])  # OpenCV writes BGR
    else:
        tifffile.imwrite(str(p), a)
    b = io.read_image(p)
    np.testing.assert_array_equal(b, a)  # RGB order, exact values
    f = io.normalise(b)
    assert f.dtype == np.float32 and 0 <= f.min() and f.max() <= 1
    np.testing.assert_allclose(f, a / float(np.iinfo(dtype).max), atol=1e-6)
    g = a[..., 0]
    q = tmp_path / f"gray{suffix}"
    cv2.imwrite(str(q), g)
    np.testing.assert_array_equal(io.read_image(q), g)


def test_read_jpeg(tmp_path):
    a = np.full((16, 16, 3), (200, 100, 50), np.uint8)
    p = tmp_path / "x.jpg"
    cv2.imwrite(str(p), a[..., ::-1])
    b = io.read_image(p)
    assert b.shape == a.shape
    assert abs(int(b[..., 0].mean()) - 200) <= 3 and abs(int(b[..., 2].mean()) - 50) <= 3


def test_channels():
    img = np.zeros((4, 4, 3), np.float32)
    img[..., 0], img[..., 1], img[..., 2] = 0.2, 0.6, 0.9
    np.testing.assert_allclose(io.select_channel(img, "red"), 0.2)
    np.testing.assert_allclose(io.select_channel(img, "green - 0.5*red"), 0.5, rtol=1e-6)
    np.testing.assert_allclose(io.select_channel(img, "g-0.5r"), 0.5, rtol=1e-6)
    np.testing.assert_allclose(io.select_channel(img, 2), 0.9)
    np.testing.assert_allclose(io.select_channel(img, [0, 0, 2]), 1.8)
    np.testing.assert_allclose(io.select_channel(img, "gray"), (0.2 + 0.6 + 0.9) / 3, rtol=1e-6)
    gray = np.ones((4, 4), np.float32)
    np.testing.assert_allclose(io.select_channel(gray, "red"), 1.0)  # one channel serves both
    with pytest.raises(ValueError, match="one channel"):
        io.select_channel(gray, "green - 0.5*red")
    with pytest.raises(ValueError, match="channel"):
        io.select_channel(img, "purple")
    with pytest.raises(ValueError, match="channels"):
        io.select_channel(np.zeros((4, 4, 2)), "red")


def test_load_frame_pegs_channels_and_flat_field():
    H, W = 60, 80
    yy, xx = np.mgrid[0:H, 0:W]
    light = 1.0 - 0.3 * ((xx - W / 2) ** 2 + (yy - H / 2) ** 2) / (W * W / 4 + H * H / 4)
    disk = ((xx - 40) ** 2 + (yy - 30) ** 2 < 20 ** 2).astype(float)
    rgb = np.stack([0.8 * disk * light, (0.4 + 0.4 * disk) * light, 0 * disk], -1)
    u8 = np.round(rgb * 255).astype(np.uint8)
    fr = io.load_frame(u8)
    np.testing.assert_allclose(fr.disk_image, u8[..., 0] / 255, atol=1e-6)
    np.testing.assert_allclose(fr.fringe_image, u8[..., 1] / 255 - 0.5 * u8[..., 0] / 255, atol=1e-6)
    fc = io.load_frame(u8, flat_field="auto")
    inside = disk > 0
    # the lighting gradient inside the disk is (mostly) removed
    cv = lambda a: np.std(a[inside]) / np.mean(a[inside])
    assert cv(fc.disk_image) < 0.75 * cv(fr.disk_image)
    ff = io.load_frame(u8, flat_field=np.round(light * 255).astype(np.uint8))  # a measured flat field
    assert cv(ff.disk_image) < 0.25 * cv(fr.disk_image)
    sep = io.load_frame(u8, centers_image=np.round(disk * 200).astype(np.uint8))
    np.testing.assert_allclose(sep.disk_image, np.round(disk * 200) / 255, atol=1e-6)


def test_pegs_centres_are_one_based(tmp_path):
    p = tmp_path / "c.txt"
    p.write_text("11.5,21.25,50,-1\n101,201,73,0\n")
    df = pegs.read_centers(p)
    np.testing.assert_allclose(df[["x", "y"]].to_numpy(), [[10.5, 20.25], [100, 200]])
    assert list(df.edge) == [-1, 0]
    q = tmp_path / "out.txt"
    pegs.write_centers(q, df)
    np.testing.assert_allclose(pegs.read_centers(q)[["x", "y", "r"]].to_numpy(), df[["x", "y", "r"]].to_numpy())
    u = tmp_path / "user.csv"
    u.write_text("x,y,r\n10,20,30\n")
    du = pegs.read_centers(u)  # a plain user CSV is 0-based
    assert du.x[0] == 10 and du.y[0] == 20 and du.edge[0] == 0
    t = tmp_path / "tracked.txt"
    t.write_text("frame,particleID,x,y,r,edge'\n1,1,5,6,7,0\n2,1,8,9,7,1\n")
    dt = pegs.read_centers(t, frame=2)
    assert len(dt) == 1 and dt.x[0] == 7 and dt.id[0] == 0 and dt.edge[0] == 1


def test_adjacency_roundtrip(tmp_path):
    c = pd.DataFrame({"frame": [1, 1, 2], "id1": [0, 4, 2], "id2": [3, -1, 0], "ft": [0.1, -0.2, 0.0],
                      "fn": [1.5, 2.5, 3.5]})
    p = tmp_path / "adj.txt"
    pegs.write_adjacency(p, c)
    first = p.read_text().splitlines()[0].split(",")
    assert first[:3] == ["1", "1", "4"]  # 1-based ids in the file, like PeGS2
    assert p.read_text().splitlines()[1].split(",")[2] == "-1"  # walls stay -1
    back = pegs.read_adjacency(p)
    pd.testing.assert_frame_equal(back[["frame", "id1", "id2"]], c[["frame", "id1", "id2"]])
    np.testing.assert_allclose(back[["ft", "fn"]].to_numpy(), c[["ft", "fn"]].to_numpy())


def test_atomic_write_never_half_written(tmp_path):
    p = tmp_path / "a.json"
    files.write_json_atomic(p, {"a": 1})
    with pytest.raises(RuntimeError):
        with files.atomic_path(p) as tmp:
            tmp.write_text("partial")
            raise RuntimeError("crash")
    assert p.read_text().strip().startswith("{") and "partial" not in p.read_text()
    assert sorted(os.listdir(tmp_path)) == ["a.json"]  # no temporary left behind


def test_bad_images(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        io.read_image(tmp_path / "missing.png")
    e = tmp_path / "empty.png"
    e.write_bytes(b"")
    with pytest.raises(ValueError, match="empty"):
        io.read_image(e)
    g = tmp_path / "garbage.png"
    g.write_bytes(b"not an image at all" * 10)
    with pytest.raises(ValueError, match="could not read"):
        io.read_image(g)
    with pytest.raises(ValueError, match="empty"):
        io.load_frame(np.zeros((0, 0)))
    with pytest.raises(ValueError, match="channels"):
        io.load_frame(np.zeros((8, 8, 2), np.uint8))


def test_atomic_writes_use_the_umask_mode(tmp_path):
    """Atomic writes go through mkstemp (mode 0600); the result must have the usual mode."""
    import os

    from photojax.files import current_umask, write_json_atomic

    p = write_json_atomic(tmp_path / "a.json", {"x": 1})
    assert (os.stat(p).st_mode & 0o777) == (0o666 & ~current_umask())
