"""Frame sources: folders, globs, image files, multi-page TIFFs and videos as FramePlans."""
from __future__ import annotations

import datetime

import numpy as np
import pytest

tifffile = pytest.importorskip("tifffile")
iio = pytest.importorskip("imageio.v3")
pytest.importorskip("av")

from photojax.image.io import load_frame  # noqa: E402
from photojax.pipeline.run import FramePlan, plan_frames  # noqa: E402
from photojax.series import open_frames  # noqa: E402
from photojax.series.source import close_videos, read_frame  # noqa: E402


def _frames(n, h=24, w=40, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (n, h, w, 3), dtype=np.uint8)


def _png(path, value=0):
    iio.imwrite(path, np.full((8, 10, 3), value, np.uint8))
    return path


def test_video_frames_lossless(tmp_path):
    fr = _frames(6)
    path = tmp_path / "movie.mkv"
    iio.imwrite(path, fr, plugin="pyav", codec="ffv1", fps=10, out_pixel_format="bgr0")  # lossless RGB
    plans = open_frames(path)
    assert [p.frame for p in plans] == [1, 2, 3, 4, 5, 6]
    assert [p.page for p in plans] == list(range(6))
    assert [p.folder for p in plans] == [f"movie-{k:06d}" for k in range(1, 7)]
    np.testing.assert_allclose([p.timestamp for p in plans], np.arange(6) / 10, atol=1e-9)
    for k in (4, 1, 5, 0):  # random access
        np.testing.assert_array_equal(read_frame(plans[k]), fr[k])
    for k in range(6):  # in order, through the reader kept open
        np.testing.assert_array_equal(read_frame(plans[k]), fr[k])
    close_videos()
    np.testing.assert_array_equal(read_frame(plans[3]), fr[3])


@pytest.mark.parametrize("codec", ["mpeg4", "libx264"])
def test_video_frames_lossy_in_order(tmp_path, codec):
    """Lossy, inter-coded (libx264: B-frames, decode order != display order): each frame
    read back is the one written at its place."""
    levels = np.array([30, 200, 90, 160, 60, 230, 120, 10])
    xx = np.mgrid[:32, :48][1]
    fr = np.stack([np.clip(v + 0.5 * xx[..., None], 0, 255).repeat(3, -1) for v in levels])
    path = tmp_path / "run.mp4"
    try:
        iio.imwrite(path, fr.astype(np.uint8), plugin="pyav", codec=codec, fps=25)
    except Exception as e:  # an FFmpeg build without this encoder
        pytest.skip(f"cannot encode {codec}: {e}")
    plans = open_frames([path])
    assert len(plans) == len(levels)
    np.testing.assert_allclose([p.timestamp for p in plans], np.arange(len(levels)) / 25, atol=1e-9)
    for k in (7, 2, 3, 0):
        got = read_frame(plans[k]).astype(float)
        assert got.shape == (32, 48, 3)
        assert abs(got.mean() - fr[k].mean()) < 6.0


def test_multipage_tiff(tmp_path):
    stack = _frames(5)[..., 0].astype(np.uint16) * 100
    path = tmp_path / "stack.tif"
    tifffile.imwrite(path, stack, imagej=True, metadata={"axes": "TYX", "finterval": 0.25})
    plans = open_frames(str(path))
    assert [(p.frame, p.page, p.folder) for p in plans] == [(k + 1, k, f"stack-{k + 1:06d}") for k in range(5)]
    np.testing.assert_allclose([p.timestamp for p in plans], 0.25 * np.arange(5))
    for k in (3, 0, 4):
        a = read_frame(plans[k])
        assert a.dtype == np.uint16
        np.testing.assert_array_equal(a, stack[k])
    fr = load_frame(read_frame(plans[2]))  # the pipeline's loader takes the page
    np.testing.assert_allclose(fr.fringe_image, stack[2] / 65535.0, rtol=1e-6)


def test_multipage_rgb_tiff_without_times(tmp_path):
    stack = _frames(3)
    path = tmp_path / "rgb.tiff"
    tifffile.imwrite(path, stack, photometric="rgb")
    plans = open_frames(path)
    assert len(plans) == 3 and all(p.timestamp is None for p in plans)
    np.testing.assert_array_equal(read_frame(plans[1]), stack[1])


def test_single_page_tiff_is_a_plain_image(tmp_path):
    path = tmp_path / "Step-0007.tif"
    tifffile.imwrite(path, _frames(1)[0], photometric="rgb")
    (plan,) = open_frames(path)
    assert plan == FramePlan(path.resolve(), 7, "Step-0007")
    assert read_frame(plan) == path.resolve()


def test_open_frames_decodes_nothing(tmp_path, monkeypatch):
    iio.imwrite(tmp_path / "a.mkv", _frames(3), plugin="pyav", codec="ffv1", fps=5, out_pixel_format="bgr0")
    tifffile.imwrite(tmp_path / "b.tif", _frames(4)[..., 0], photometric="minisblack")
    _png(tmp_path / "c.png")

    def refuse(*a, **k):
        raise AssertionError("pixels decoded while planning")

    monkeypatch.setattr(iio, "imread", refuse)
    monkeypatch.setattr(iio, "imopen", refuse)
    monkeypatch.setattr(tifffile, "imread", refuse)
    monkeypatch.setattr(tifffile.TiffPage, "asarray", refuse)
    plans = open_frames(tmp_path)
    assert [p.folder for p in plans] == ["a-000001", "a-000002", "a-000003", "b-000001", "b-000002",
                                         "b-000003", "b-000004", "c"]
    with pytest.raises(AssertionError):
        read_frame(plans[0])


def test_plain_files_planned_as_plan_frames(tmp_path):
    files = []
    for sub in ("a", "b"):
        (tmp_path / sub).mkdir()
        files += [_png(tmp_path / sub / f"Step09-{k:04d}.png", k) for k in (3, 1, 2)]
    files.append(_png(tmp_path / "a" / "frame.png"))
    expected = plan_frames(files)
    got = open_frames(files)
    assert [p[:3] for p in got] == [p[:3] for p in expected]
    assert all(p.page is None and p.timestamp is None for p in got)
    # folder and glob: sorted by name, same plans as plan_frames of the sorted files
    a_files = sorted((tmp_path / "a").glob("*.png"))
    assert open_frames(tmp_path / "a") == plan_frames(a_files)
    assert open_frames(str(tmp_path / "a" / "Step09-*.png")) == plan_frames(a_files[:3])
    assert [p.frame for p in open_frames(str(tmp_path / "*" / "Step09-000[12].png"))] == [1, 2, 1, 2]


def test_exif_capture_time(tmp_path):
    from PIL import Image

    path = tmp_path / "shot.jpg"
    exif = Image.Exif()
    exif.get_ifd(0x8769).update({36867: "2016:07:01 11:58:39", 37521: "25", 36881: "+02:00"})
    Image.fromarray(_frames(1)[0]).save(path, exif=exif)
    (plan,) = open_frames(path)
    t = datetime.datetime(2016, 7, 1, 9, 58, 39, tzinfo=datetime.timezone.utc).timestamp() + 0.25
    assert plan.timestamp == pytest.approx(t)
    assert read_frame(plan) == path.resolve()


def test_mixed_inputs_in_order(tmp_path):
    _png(tmp_path / "x-0002.png")
    iio.imwrite(tmp_path / "m.mkv", _frames(2), plugin="pyav", codec="ffv1", fps=5, out_pixel_format="bgr0")
    plans = open_frames([tmp_path / "m.mkv", tmp_path / "x-0002.png", tmp_path / "m.mkv"])
    assert [(p.folder, p.frame, p.page) for p in plans] == [("m-000001", 1, 0), ("m-000002", 2, 1),
                                                             ("x-0002", 2, None)]


def test_bad_inputs(tmp_path):
    with pytest.raises(FileNotFoundError, match="input not found"):
        open_frames(tmp_path / "nope.png")
    with pytest.raises(FileNotFoundError, match="match the pattern"):
        open_frames(str(tmp_path / "*.png"))
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "notes.txt").write_text("x")
    with pytest.raises(ValueError, match="holds no image or video"):
        open_frames(tmp_path / "empty")
    (tmp_path / "broken.mp4").write_bytes(b"not a video" * 50)
    with pytest.raises(ValueError, match="could not read video .*broken.mp4"):
        open_frames(tmp_path / "broken.mp4")
    with pytest.raises(ValueError, match="no inputs"):
        open_frames([])
    iio.imwrite(tmp_path / "m.mkv", _frames(2), plugin="pyav", codec="ffv1", fps=5, out_pixel_format="bgr0")
    _png(tmp_path / "m-000001.png")
    with pytest.raises(ValueError, match="share the output folder m-000001"):
        open_frames([tmp_path / "m.mkv", tmp_path / "m-000001.png"])
    plan = open_frames(tmp_path / "m.mkv")[1]
    with pytest.raises(ValueError, match="could not read frame 5"):
        read_frame(plan._replace(page=5))
    (tmp_path / "m.mkv").unlink()
    with pytest.raises(FileNotFoundError, match="m.mkv"):
        read_frame(plan)
