"""`photojax solve` writes only inside --out, keys frames by file, and survives crashes,
concurrent runs and bad frames: output names, frame numbers and folders, an unwritable
--out, kill-and-resume, two runs into one --out, the folder exchange of --force, one bad
frame in a batch."""
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
import tifffile

from photojax import cli
from photojax.pipeline import frame as frame_module
from photojax.pipeline.config import load_config
from photojax.pipeline.outputs import exchange_dirs, replace_dir, write_frame
from photojax.pipeline.run import RUN_OUTPUTS, clean_stale, frame_number, plan_frames

ROOT = Path(__file__).resolve().parents[1]
CFG = ('[image]\nfringe_channel = "green"\n[solver]\npreset = "fast"\nsubsample = 4\nnewton3 = false\n'
       '[output]\noverlay = false\n[detect]\nradius_ranges = [[10, 14], [14, 19]]\n')


@pytest.fixture(scope="module")
def tiny(tmp_path_factory, rgb_packing):
    """An 8-disk frame (RGB: red disks, green fringes) and a fast config."""
    _, rgb = rgb_packing(8, 12.0, 8.0)
    d = tmp_path_factory.mktemp("tiny")
    cfg = d / "cfg.toml"
    cfg.write_text(CFG)
    return rgb, cfg


def _write(path: Path, rgb) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".png":
        assert cv2.imwrite(str(path), rgb[..., ::-1])  # OpenCV writes BGR
    else:
        tifffile.imwrite(str(path), rgb)
    return path


def _frames(out: Path) -> list[str]:
    return sorted(n for n in os.listdir(out) if not n.startswith(".") and n not in RUN_OUTPUTS)


def _litter(out: Path) -> list[str]:
    return [n for n in os.listdir(out) if n.endswith((".tmp", ".old", ".tmp.json")) or ".old." in n]


def _solve_cmd(images, out, cfg, *extra):
    return [sys.executable, "-m", "photojax.cli", "solve", *map(str, images), "--out", str(out), "--config",
            str(cfg), "--quiet", *extra]


def _env():
    return dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))


def _solved_counts(out: Path) -> dict:
    """folder -> how many runs (in run.json) solved it."""
    n: dict = {}
    for r in json.loads((out / "run.json").read_text())["runs"]:
        for f in r["frames"].values():
            n[f["folder"]] = n.get(f["folder"], 0) + (f["status"] == "solved")
    return n


# (a) output names


@pytest.mark.parametrize("name", ["../../../x.txt", "/abs/x.txt", "sub/x.txt", "contacts.csv", "Disks.CSV",
                                  "summary.json", "", ".hidden", "a\x00b"])
def test_bad_adjacency_name_is_rejected_naming_the_key(tmp_path, name):
    t = tmp_path / "c.toml"
    t.write_text(f"[output]\nadjacency_name = {json.dumps(name)}\n")
    with pytest.raises(ValueError, match="output.adjacency_name"):
        load_config(t)
    with pytest.raises(ValueError, match="adjacency_name"):
        write_frame(None, tmp_path / "f", adjacency_name=name)  # the API checks it too, before writing
    assert sorted(os.listdir(tmp_path)) == ["c.toml"]


def test_good_adjacency_name_is_kept(tmp_path):
    t = tmp_path / "c.toml"
    t.write_text('[output]\nadjacency_name = "Adjacency_list.txt"\n')
    assert load_config(t).output.adjacency_name == "Adjacency_list.txt"


# (b) frames keyed by file


def test_frame_numbers_and_folder_names():
    assert frame_number("Step09-0003.png", 7) == 3 and frame_number("/d/x.tif", 7) == 7
    p = [Path("/d/a/x.tif"), Path("/d/b/x.tif"), Path("/d/a/x.png"), Path("/d/a/Step09-0003.png"),
         Path("/d/b/y.tif"), Path("/d/a/x.tif")]  # the last one twice: solved once
    plans = plan_frames(p)
    assert [q.folder for q in plans] == ["a__x.tif", "b__x.tif", "a__x.png", "Step09-0003", "y"]
    # no digits: the position in the sorted inputs (a/Step09-0003.png, a/x.png, a/x.tif, b/x.tif, b/y.tif)
    assert [q.frame for q in plans] == [3, 4, 2, 3, 5]
    assert plan_frames([Path("/d/a/x.tif"), Path("/d/a/x.png")])[0].folder == "x.tif"
    assert plan_frames([Path("/d/.x.tif"), Path("/d/run.json.png")])[0].folder == "_.x"
    assert plan_frames([Path("/d/run.json.png")])[0].folder == "_run.json"


def test_same_stem_frames_get_distinct_folders_and_file_frame_numbers(tiny, tmp_path, capsys):
    rgb, cfg = tiny
    imgs = [_write(tmp_path / "a" / "s_0007.tif", rgb), _write(tmp_path / "b" / "s_0007.tif", rgb[:, ::-1]),
            _write(tmp_path / "a" / "s_0007.png", rgb[::-1])]
    out = tmp_path / "out"
    assert cli.main(["solve", *map(str, imgs), "--out", str(out), "--config", str(cfg), "--quiet"]) == 0
    text = capsys.readouterr().out
    assert _frames(out) == ["a__s_0007.png", "a__s_0007.tif", "b__s_0007.tif"] and not _litter(out)
    for img, folder in zip(imgs, ["a__s_0007.tif", "b__s_0007.tif", "a__s_0007.png"]):
        s = json.loads((out / folder / "summary.json").read_text())
        assert Path(s["image"]) == img.resolve() and s["frame"] == 7
        assert set(pd.read_csv(out / folder / "contacts.csv").frame) == {7}  # the contacts table's frame column
    assert text.count("converged") == 3 and text.count("failed") == 3  # per-frame status counts
    log = json.loads((out / "run.json").read_text())["runs"][-1]
    assert {f["image"]: (f["frame"], f["folder"]) for f in log["frames"].values()} == {
        str(imgs[0].resolve()): (7, "a__s_0007.tif"), str(imgs[1].resolve()): (7, "b__s_0007.tif"),
        str(imgs[2].resolve()): (7, "a__s_0007.png")}
    assert log["exit_code"] == 0 and all(f["status"] == "solved" for f in log["frames"].values())
    alone = tmp_path / "alone"
    assert cli.main(["solve", str(imgs[1]), "--out", str(alone), "--config", str(cfg), "--quiet"]) == 0
    assert json.loads((alone / "s_0007" / "summary.json").read_text())["frame"] == 7  # same number alone
    # a folder holding another image's results is not taken for this one
    other = tmp_path / "c" / "s_0007.tif"
    _write(other, rgb)
    assert cli.main(["solve", str(other), "--out", str(alone), "--config", str(cfg), "--quiet"]) == 2
    assert "holds the results of another image" in capsys.readouterr().err


# (c) an unwritable --out


def test_unwritable_out_is_found_before_any_frame_is_solved(tiny, tmp_path, capsys, monkeypatch):
    rgb, cfg = tiny
    img = _write(tmp_path / "f_0001.tif", rgb)
    blocker = tmp_path / "afile"
    blocker.write_text("not a folder")
    calls = []
    monkeypatch.setattr(frame_module, "prepare_image", lambda *a, **k: calls.append(a))  # a frame's first stage
    for out in (blocker / "sub", blocker):
        assert cli.main(["solve", str(img), "--out", str(out), "--config", str(cfg), "--quiet"]) == 2
        err = capsys.readouterr().err
        assert "photojax solve: error: --out" in err and str(out) in err and "not a writable folder" in err
    assert calls == [] and blocker.read_text() == "not a folder"


# (d) kill and resume


def test_sigkill_mid_run_then_rerun_solves_every_frame_once_without_litter(tiny, tmp_path):
    rgb, cfg = tiny
    imgs = [_write(tmp_path / f"f_{k:04d}.tif", np.roll(rgb, k, axis=1)) for k in (1, 2, 3)]
    out = tmp_path / "out"
    p = subprocess.Popen(_solve_cmd(imgs, out, cfg), env=_env(), stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL)
    t0 = time.monotonic()
    while not (out / "f_0001" / "summary.json").exists() and p.poll() is None and time.monotonic() - t0 < 600:
        time.sleep(0.05)
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    # what a kill during a write or a replace leaves, whatever the moment above hit
    (out / ".f_0002~abc123.tmp").mkdir(exist_ok=True)
    (out / ".f_0002~abc123.tmp" / "disks.csv").write_text("half")
    (out / ".f_0003~9x1.old").mkdir(exist_ok=True)
    (out / ".run.ab12.tmp.json").write_text("{")
    r = subprocess.run(_solve_cmd(imgs, out, cfg), env=_env(), capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert _frames(out) == ["f_0001", "f_0002", "f_0003"] and not _litter(out), os.listdir(out)
    for k, img in enumerate(imgs, start=1):
        s = json.loads((out / f"f_{k:04d}" / "summary.json").read_text())
        assert s["frame"] == k and Path(s["image"]) == img.resolve()
    runs = json.loads((out / "run.json").read_text())["runs"]
    assert len(runs) == 2 and runs[0]["exit_code"] is None and runs[1]["exit_code"] == 0  # the killed one
    assert set(_solved_counts(out).values()) == {1}  # each frame solved by exactly one of the two runs


# (e) two runs into one --out


@pytest.mark.parametrize("force", [(), ("--force",)])
def test_two_concurrent_runs_solve_every_frame_exactly_once(tiny, tmp_path, force):
    rgb, cfg = tiny
    imgs = [_write(tmp_path / f"f_{k:04d}.tif", np.roll(rgb, k, axis=0)) for k in (1, 2, 3)]
    out = tmp_path / "out"
    # opposite orders: each run reaches frames the other one is solving or has just solved
    ps = [subprocess.Popen(_solve_cmd(order, out, cfg, *force), env=_env(), stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True) for order in (imgs, imgs[::-1])]
    res = [p.communicate(timeout=600) for p in ps]
    assert [p.returncode for p in ps] == [0, 0], res
    assert _frames(out) == ["f_0001", "f_0002", "f_0003"] and not _litter(out)
    assert _solved_counts(out) == {"f_0001": 1, "f_0002": 1, "f_0003": 1}
    said = "".join(o for o, _ in res)
    assert sum(said.count(f"f_{k:04d}.tif: frame {k},") for k in (1, 2, 3)) == 3  # three solves in all
    assert all((out / f"f_{k:04d}" / "summary.json").is_file() for k in (1, 2, 3))


# (f) --force replaces a folder without a gap


def test_replace_dir_never_leaves_the_folder_missing(tmp_path, monkeypatch):
    folder = tmp_path / "f"
    folder.mkdir()
    (folder / "summary.json").write_text("0")
    (tmp_path / "p1").mkdir()
    (tmp_path / "p2").mkdir()
    (tmp_path / "p1" / "x").write_text("x")
    if not exchange_dirs(tmp_path / "p1", tmp_path / "p2"):
        pytest.skip("no renameat2(RENAME_EXCHANGE) on this system")
    assert os.listdir(tmp_path / "p1") == [] and os.listdir(tmp_path / "p2") == ["x"]
    shutil.rmtree(tmp_path / "p1"), shutil.rmtree(tmp_path / "p2")
    missing, real_rename = [], os.rename

    def rename(a, b):  # a rename that leaves the frame folder absent, even for an instant, is seen
        real_rename(a, b)
        if not folder.is_dir():
            missing.append((a, b))

    monkeypatch.setattr(os, "rename", rename)
    stop = threading.Event()

    def watch():
        while not stop.is_set():
            if not folder.is_dir():
                missing.append("watcher")

    w = threading.Thread(target=watch)
    w.start()
    old_interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)
    try:
        for k in range(1, 101):
            new = tmp_path / f".f~{k}.tmp"
            new.mkdir()
            (new / "summary.json").write_text(str(k))
            replace_dir(new, folder)
            assert not new.exists()
    finally:
        sys.setswitchinterval(old_interval)
        stop.set()
        w.join()
    assert missing == []
    assert (folder / "summary.json").read_text() == "100" and os.listdir(tmp_path) == ["f"]


def test_clean_stale_spares_a_frame_another_run_holds(tmp_path):
    from photojax.pipeline.run import frame_lock

    for n in (".a~1.tmp", ".b~2.tmp", ".c.d~3.old"):
        (tmp_path / n).mkdir()
    (tmp_path / "a").mkdir()
    with frame_lock(tmp_path, "b") as mine:
        assert mine
        r = subprocess.run([sys.executable, "-c", "import sys; from photojax.pipeline.run import clean_stale; "
                            "print(clean_stale(sys.argv[1]))", str(tmp_path)], env=_env(),
                           capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        assert sorted(os.listdir(tmp_path)) == [".b~2.tmp", ".locks", "a"]
    assert clean_stale(tmp_path) == [".b~2.tmp"]


# (g) one bad frame in a batch


def test_one_bad_frame_is_reported_and_the_others_are_solved(tiny, tmp_path, capsys, monkeypatch):
    rgb, cfg = tiny
    good = [_write(tmp_path / "f_0001.tif", rgb), _write(tmp_path / "f_0004.tif", rgb[::-1])]
    corrupt = tmp_path / "f_0002.tif"
    corrupt.write_bytes(b"II*\x00" + b"\x00garbage" * 40)
    crash = _write(tmp_path / "f_0003.tif", rgb)
    real = frame_module.prepare_image  # the first stage of every frame a run solves

    def solve(image, *a, frame=None, **k):  # an unexpected (non-ValueError) bug on one frame
        if frame == 3:
            raise RuntimeError("boom in frame 3")
        return real(image, *a, frame=frame, **k)

    monkeypatch.setattr(frame_module, "prepare_image", solve)
    out = tmp_path / "out"
    imgs = [good[0], corrupt, crash, good[1]]
    assert cli.main(["solve", *map(str, imgs), "--out", str(out), "--config", str(cfg), "--quiet"]) == 2
    cap = capsys.readouterr()
    assert f"photojax solve: error: {corrupt.resolve()}" in cap.err
    assert f"photojax solve: error: {crash.resolve()}: RuntimeError: boom in frame 3" in cap.err
    assert "2 of 4 frame(s) failed" in cap.err
    assert _frames(out) == ["f_0001", "f_0004"] and not _litter(out)
    log = json.loads((out / "run.json").read_text())["runs"][-1]
    st = {f["folder"]: f["status"] for f in log["frames"].values()}
    assert st == {"f_0001": "solved", "f_0002": "failed", "f_0003": "failed", "f_0004": "solved"}
    assert "boom in frame 3" in log["frames"]["f_0003"]["error"] and log["frames"]["f_0002"]["error"]
    assert log["exit_code"] == 2

    def interrupt(image, *a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(frame_module, "prepare_image", interrupt)
    with pytest.raises(KeyboardInterrupt):  # a user's interrupt stops the batch
        cli.main(["solve", str(crash), "--out", str(out), "--config", str(cfg), "--quiet"])
    assert json.loads((out / "run.json").read_text())["runs"][-1]["exit_code"] == 130


def test_runs_of_one_process_within_a_second_have_distinct_ids(tmp_path):
    # a run id equal to an earlier run's would take that run's frames for a retried block's own
    from photojax.pipeline.run import RunLog

    a, b = RunLog(tmp_path, []), RunLog(tmp_path, [])
    assert a.record["run"] != b.record["run"]
    runs = json.loads((tmp_path / "run.json").read_text())["runs"]
    assert [r["run"] for r in runs] == [a.record["run"], b.record["run"]]  # both records kept
