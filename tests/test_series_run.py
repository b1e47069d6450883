"""Run tables and scale-out of `photojax solve`: every frame exactly once in the Parquet
tables (equal to the frame folders' CSV), after SIGKILLs at several moments, on Dask workers
(equal to the serial run), and with a Dask worker killed mid-block."""
import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import tifffile
from distributed import WorkerPlugin

from photojax import cli, read_run
from photojax.series.settings import SeriesSettings

ROOT = Path(__file__).resolve().parents[1]
CFG = ('[image]\nfringe_channel = "green"\n[solver]\npreset = "fast"\nsubsample = 4\nnewton3 = false\n'
       '[output]\noverlay = false\n[detect]\nradius_ranges = [[10, 14], [14, 19]]\n[series]\nblock_size = 2\n')
N_FRAMES = 4
FOLDERS = [f"f_{k:04d}" for k in range(1, N_FRAMES + 1)]
TIMEOUT = 900  # s: generous, for a loaded 2-core machine


@pytest.fixture(scope="module")
def movie(tmp_path_factory, rgb_packing):
    """Four frames of an 8-disk packing drifting 1 px per frame (TIFF, red disks, green
    fringes) and a fast config with blocks of 2 frames."""
    _, rgb = rgb_packing(8, 12.0, 8.0)
    d = tmp_path_factory.mktemp("movie")
    for k in range(1, N_FRAMES + 1):
        tifffile.imwrite(str(d / f"f_{k:04d}.tif"), np.roll(rgb, k, axis=1))
    (d / "cfg.toml").write_text(CFG)
    return d, d / "cfg.toml"


@pytest.fixture(scope="module")
def serial(movie):
    """The serial run's output folder."""
    d, cfg = movie
    out = d / "serial"
    assert cli.main(["solve", str(d), "--out", str(out), "--config", str(cfg), "--quiet"]) == 0
    return out


def _env():
    return dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))


def _solve_cmd(d, out, cfg, *extra):
    return [sys.executable, "-m", "photojax.cli", "solve", str(d), "--out", str(out), "--config", str(cfg),
            "--quiet", *extra]


def _litter(out: Path) -> list[str]:
    """Temporaries anywhere under ``out`` (frame folders, tables, run log)."""
    return [str(p.relative_to(out)) for p in out.rglob("*") if ".tmp" in p.name or p.name.endswith(".old")]


def _assert_once(out: Path):
    """Every frame exactly once in every run table, matching its folder."""
    t = read_run(out)
    assert list(t.frames.folder) == FOLDERS and list(t.frames.frame) == list(range(1, N_FRAMES + 1))
    for name, df in (("disks", t.disks), ("contacts", t.contacts)):
        n = df.groupby("folder").size().to_dict()
        for f in FOLDERS:
            s = json.loads((out / f / "summary.json").read_text())
            want = s["n_disks"] if name == "disks" else s["n_contacts"] + s["n_disk_contacts"]  # both sides
            assert n.get(f, 0) == want, (name, f)
        assert not df.duplicated(["folder", "id"] if name == "disks" else ["folder", "id1", "id2"]).any()
    assert not _litter(out), _litter(out)
    return t


def _wait_for(cond, p=None, timeout=TIMEOUT, dt=0.01):
    t0 = time.monotonic()
    while not cond() and (p is None or p.poll() is None) and time.monotonic() - t0 < timeout:
        time.sleep(dt)
    return cond()


# (a) tables: every frame once, Parquet equals CSV, tracks


def test_run_tables_hold_every_frame_once_with_tracks_and_equal_the_csv(serial):
    t = _assert_once(serial)
    for f in FOLDERS:
        for name, df in (("disks", t.disks), ("contacts", t.contacts)):
            csv = pd.read_csv(serial / f / f"{name}.csv")
            got = df[df.folder == f][list(csv.columns)].reset_index(drop=True)
            pd.testing.assert_frame_equal(got, csv, check_dtype=False, rtol=0, atol=0)
    d = t.disks
    assert d.track.ge(0).all() and not d.duplicated(["folder", "track"]).any()  # one disk per track and frame
    spans = d.groupby("track").folder.nunique()
    assert (spans == N_FRAMES).sum() >= 6, spans  # the drifting disks are followed through the run
    # a track's disk moves by the drift (1 px per frame in x), not to another disk
    for _, g in d[d.track.isin(spans[spans == N_FRAMES].index)].groupby("track"):
        assert np.allclose(np.diff(g.sort_values("frame").x), 1.0, atol=0.5)
    # contacts name their disks' tracks; walls keep -1
    c = t.contacts.merge(d[["folder", "id", "track"]], left_on=["folder", "id1"], right_on=["folder", "id"])
    assert (c.track1 == c.track).all() and (t.contacts.track2[t.contacts.id2 < 0] == -1).all()
    assert set(t.events.event) <= {"open", "close"} and set(t.events.folder) <= set(FOLDERS)
    # the frames table summarises each folder; blocks of 2 frames on disk
    fr = t.frames.set_index("folder")
    for f in FOLDERS:
        s = json.loads((serial / f / "summary.json").read_text())
        assert fr.loc[f, "n_disks"] == s["n_disks"] and np.isclose(fr.loc[f, "Z"], s["Z"])
        assert fr.loc[f, "n_converged"] == s["status_counts"].get("0", 0)
        assert np.isclose(fr.loc[f, "mean_force"], t.contacts[t.contacts.folder == f].f.mean())
    assert list(t.frames.block) == [0, 0, 1, 1]
    assert (serial / "tables" / "disks" / "block=000001" / "part-0.parquet").is_file()
    assert pd.read_parquet(serial / "tables" / "contacts").shape[0] == len(t.contacts)  # any Parquet reader
    assert (serial / "time_series.png").stat().st_size > 1000


def test_warm_starts_stay_inside_a_block_and_a_sequence(serial, monkeypatch):
    from photojax.pipeline.run import FramePlan
    from photojax.series import runner

    warm = {f: json.loads((serial / f / "summary.json").read_text())["warm_from"] for f in FOLDERS}
    assert warm == {"f_0001": None, "f_0002": "f_0001", "f_0003": None, "f_0004": "f_0003"}  # blocks of 2
    seen = []
    monkeypatch.setattr(runner, "solve_frame", lambda plan, job, previous=None, bar=None: seen.append(
        (plan.folder, previous)) or runner.Outcome(plan.folder, {"status": "solved"}, []))
    plans = [FramePlan(Path("/a/x1.png"), 1, "x1"), FramePlan(Path("/a/x2.png"), 2, "x2"),
             FramePlan(Path("/b/y3.png"), 3, "y3"), FramePlan(Path("/m.tif"), 1, "m-000001", 0),
             FramePlan(Path("/m.tif"), 2, "m-000002", 1)]
    job = runner.Job(Path("/out"), None, None, False, 0.0, "run", True, False)  # one frame per solve
    runner.solve_block(plans, job=job)
    # another folder or file is another sequence: a cold start
    assert seen == [("x1", None), ("x2", "x1"), ("y3", None), ("m-000001", None), ("m-000002", "m-000001")]
    assert [len(b) for b in runner.blocks(plans, 2)] == [2, 2, 1]


def test_a_multipage_tiff_is_a_series_like_its_files(movie, serial, tmp_path):
    d, cfg = movie
    stack = tmp_path / "stack.tif"
    tifffile.imwrite(str(stack), np.stack([tifffile.imread(str(d / f"{f}.tif")) for f in FOLDERS]))
    out = tmp_path / "out"
    assert cli.main(["solve", str(stack), "--out", str(out), "--config", str(cfg), "--quiet"]) == 0
    t = read_run(out)
    assert list(t.frames.folder) == [f"stack-{k:06d}" for k in range(1, N_FRAMES + 1)]
    assert list(t.frames.page) == list(range(N_FRAMES)) and set(t.frames.image) == {str(stack.resolve())}
    a, b = read_run(serial).contacts, t.contacts
    np.testing.assert_allclose(b.f.to_numpy(), a.f.to_numpy(), rtol=1e-5, atol=1e-9)  # same frames, same forces
    assert list(b.frame) == list(a.frame)


def test_read_run_without_tables_names_the_fix(tmp_path):
    with pytest.raises(FileNotFoundError, match="no run tables in .*photojax solve"):
        read_run(tmp_path)


def test_series_options_are_checked(movie, tmp_path, capsys):
    d, cfg = movie
    assert cli.main(["solve", str(d), "--out", str(tmp_path / "o"), "--config", str(cfg), "--block-size", "0"]) == 2
    assert "series.block_size" in capsys.readouterr().err and not (tmp_path / "o").exists()
    with pytest.raises(ValueError, match="series.workers"):
        SeriesSettings(workers=-1)


# (b) SIGKILL at several moments, then a rerun


def test_sigkill_at_several_moments_then_rerun_has_every_frame_once(movie, tmp_path):
    d, cfg = movie
    out = tmp_path / "out"
    # 1: killed once the first frame is written
    p = subprocess.Popen(_solve_cmd(d, out, cfg), env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _wait_for(lambda: (out / FOLDERS[0] / "summary.json").exists(), p)
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    # 2: killed in the tables stage (when its temporary folder shows), or at the end
    p = subprocess.Popen(_solve_cmd(d, out, cfg), env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _wait_for(lambda: any(n.startswith(".tables~") for n in os.listdir(out)), p, dt=0.002)
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    # what a kill inside the tables stage leaves, whatever moment the kill above hit
    half = out / ".tables~k1ll3d.tmp" / "disks" / "block=000000"
    half.mkdir(parents=True, exist_ok=True)
    (half / "part-0.parquet").write_bytes(b"PAR1 half")
    # 3: the rerun completes
    r = subprocess.run(_solve_cmd(d, out, cfg), env=_env(), capture_output=True, text=True, timeout=TIMEOUT)
    assert r.returncode == 0, r.stderr
    t = _assert_once(out)
    runs = json.loads((out / "run.json").read_text())["runs"]
    assert len(runs) == 3 and runs[-1]["exit_code"] == 0
    solved = [f["folder"] for run in runs for f in run["frames"].values() if f["status"] == "solved"]
    assert len(solved) == len(set(solved))  # no frame solved twice (a killed run may not have logged its last)
    # each frame was solved by one of the three runs, and the last one solved what was left
    assert set(t.frames.run) <= {r["run"] for r in runs}
    assert set(t.frames.folder[t.frames.run == runs[-1]["run"]]) <= set(solved)


# (c) Dask


def _children_gone(timeout=120):
    """Whether this process's children (multiprocessing's resource tracker aside) are gone."""
    import psutil

    def alive():
        left = []
        for c in psutil.Process().children(recursive=True):
            with contextlib.suppress(psutil.Error):
                if c.status() != psutil.STATUS_ZOMBIE and "resource_tracker" not in " ".join(c.cmdline()):
                    left.append(c)
        return left

    return _wait_for(lambda: not alive(), timeout=timeout, dt=0.2)


def _assert_same_forces(serial: Path, out: Path):
    """The same contacts with the same forces (float tolerance) as the serial run."""
    a, b = (read_run(o).contacts.sort_values(["folder", "id1", "id2", "beta"]).reset_index(drop=True)
            for o in (serial, out))
    pd.testing.assert_frame_equal(a[["folder", "id1", "id2"]], b[["folder", "id1", "id2"]])
    np.testing.assert_allclose(b[["fn", "ft", "f", "beta"]].to_numpy(), a[["fn", "ft", "f", "beta"]].to_numpy(),
                               rtol=1e-5, atol=1e-9)


def test_local_cluster_of_two_workers_equals_the_serial_run(movie, serial, tmp_path):
    d, cfg = movie
    out = tmp_path / "dask"
    assert cli.main(["solve", str(d), "--out", str(out), "--config", str(cfg), "--quiet", "--workers", "2"]) == 0
    assert _children_gone(), "worker processes left running"
    _assert_once(out)
    _assert_same_forces(serial, out)
    log = json.loads((out / "run.json").read_text())["runs"][-1]
    assert log["exit_code"] == 0 and {f["status"] for f in log["frames"].values()} == {"solved"}


class KillOnce(WorkerPlugin):
    """Worker plugin: the first worker to start block 1 kills itself (SIGKILL) once that
    block's first frame is written, i.e. mid-block (a marker file makes it happen once)."""

    def __init__(self, marker: str, first_folder: str):
        self.marker, self.first = marker, first_folder

    def transition(self, key, start, finish, **kwargs):
        import threading

        name = key if isinstance(key, str) else str(key)
        if finish != "executing" or not name.startswith("photojax-block-1-"):
            return
        try:
            os.close(os.open(self.marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
        except FileExistsError:
            return

        def die():
            while not os.path.exists(os.path.join(self.first, "summary.json")):
                time.sleep(0.005)
            os.kill(os.getpid(), signal.SIGKILL)

        threading.Thread(target=die, daemon=True).start()


def test_a_worker_killed_mid_block_loses_no_frame_and_duplicates_none(movie, serial, tmp_path):
    import cloudpickle
    from distributed import Client, LocalCluster

    from photojax.pipeline.config import load_config
    from photojax.series.runner import run_series
    from photojax.series.source import open_frames

    d, cfg_path = movie
    out = tmp_path / "killed"
    marker = tmp_path / "killed.marker"
    cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the plugin travels by value
    try:
        with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
                Client(cluster) as client:
            client.register_plugin(KillOnce(str(marker), str(out / FOLDERS[2])), name="kill-once")
            cfg = load_config(cfg_path)
            res = run_series(open_frames([d]), cfg, out, settings=cfg.series.replace(scheduler=cluster.scheduler_address),
                             quiet=True)
    finally:
        cloudpickle.unregister_pickle_by_value(sys.modules[__name__])
    assert _children_gone(), "worker processes left running"
    assert marker.exists()  # a worker did die mid-block
    assert res.exit_code == 0 and res.failed == []
    t = _assert_once(out)
    assert len(t.frames) == N_FRAMES
    log = json.loads((out / "run.json").read_text())["runs"][-1]
    assert {f["status"] for f in log["frames"].values()} == {"solved"}
    assert set(t.frames.run) == {log["run"]}  # all solved by this run, each once
    # the retried block's second frame was warm-started from the first one's folder, as in the serial run
    assert json.loads((out / FOLDERS[3] / "summary.json").read_text())["warm_from"] == FOLDERS[2]
    _assert_same_forces(serial, out)
