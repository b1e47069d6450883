"""Several frames in one batched solve (issue 20): photojax.inverse.batch.fit_frames and
series.frames_per_solve.

Every disk is its own problem in the vmapped solver, so a frame's fit must not depend on the
frames it shares a solve with: only the chunk composition, chunk size, contact class and
padding of its disks change, which moves an answer by round-off. Measured on this file's
frames (chunks of 8 disks both ways): forces bitwise equal, standard errors and backgrounds
within 2e-15 relative where the stack pads a frame's pixel lists; with the default chunk
size (chunks of 8 alone, 32 batched) at most 3e-12 relative (3.4e-13 N on forces of 0.11 N). The tolerance,
1e-9 of the largest value, leaves two to three decades for other BLAS builds and platforms
and stays below the solver's own tolerance (1e-8 relative in float64).
"""
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import tifffile

from photojax import cli, read_run, scene, synthetic
from photojax.forward.render import render
from photojax.inverse.batch import FrameProblem, NotBatchable, fit_frames
from photojax.inverse.result import StartKind
from photojax.inverse.settings import SolveSettings
from photojax.inverse.solve import fit_forces
from photojax.pipeline.run import FramePlan
from photojax.scene import Forces
from photojax.series.runner import warm_sources

OPT = scene.Optics()
#: one rescue round (the dense-grid rounds compile kernels of their own; the neighbour rounds run) and
#: chunks of 8 disks (the frames alone and batched share compiled shapes; chunks still mix frames)
S = SolveSettings(rescue=1, batch_size=8)
LOAD = (synthetic.rim_fringes_to_scale(1.5), synthetic.rim_fringes_to_scale(4.0))
RTOL = 1e-9  # relative to the frame's largest value (round-off: 4e-13 N of 0.1 N measured)
FIELDS = ("fn", "ft", "stderr_fn", "stderr_ft", "rms", "noise", "I0", "background", "cost")


def _frame(seed, n, K, radii=(35.0, 35.5)):
    """``n`` disks with 2-4 contacts padded to K slots."""
    rng = np.random.default_rng(seed)
    shape, disks, contacts, forces = synthetic.random_frame(rng, n, radii=radii, k=(2, 4), fringes=LOAD, K=K)
    img = np.asarray(render(shape, disks, contacts, forces, OPT)) + rng.normal(0.0, 0.02, shape)
    return FrameProblem(img, disks, contacts), forces


def _packing_frame():
    """A packing with disk-disk contacts (shared by two disks: the neighbour rounds pair them)."""
    camera = synthetic.Camera(noise=0.01, blur_sigma_px=0.0, vignetting=0.0, margin_px=6.0, cut_px=-30.0)
    pf = synthetic.packing_frame(np.random.default_rng(7), 6, packing=synthetic.PackingSpec(r_small=26.0, phi=0.83),
                                 fringes=2.0, camera=camera)
    return FrameProblem(np.asarray(pf.image, float), pf.disks, pf.contacts), pf.forces


@pytest.fixture(scope="module")
def frames():
    """Three small frames (5 or 6 disks; padded to K 4 or 6; pixel lists of two lengths, so
    the stack pads both; one with shared contacts), their truth and each one's fit alone."""
    made = [_frame(1, 6, 6), _frame(2, 5, 4, (30.0, 31.0)), _packing_frame()]
    probs = [p for p, _ in made]
    alone = [fit_forces(p.image, p.disks, p.contacts, OPT, S) for p in probs]
    return probs, [f for _, f in made], alone


def _assert_same(a, b):
    np.testing.assert_array_equal(a.status, b.status)
    np.testing.assert_array_equal(a.start, b.start)
    for k in FIELDS:
        x, y = np.asarray(getattr(a, k), float), np.asarray(getattr(b, k), float)
        assert x.shape == y.shape, k
        np.testing.assert_allclose(y, x, rtol=0, atol=RTOL * max(np.nanmax(np.abs(x)), 1e-300), err_msg=k)
    for k in ("f", "alpha"):
        x, y = np.asarray(getattr(a.forces, k)), np.asarray(getattr(b.forces, k))
        np.testing.assert_allclose(y, x, rtol=0, atol=RTOL * max(np.nanmax(np.abs(x)), 1.0), err_msg=k)


def test_batched_equals_alone(frames):
    probs, truth, alone = frames
    assert (np.asarray(probs[2].contacts.partner) >= 0).any()  # shared contacts across the batch
    batched = fit_frames(probs, OPT, S)
    assert len(batched) == 3
    for a, b, p, f in zip(alone, batched, probs, truth):
        assert b.forces.f.shape == np.asarray(p.contacts.beta).shape and b.mode == "independent"
        _assert_same(a, b)
    # the fits are right, not only equal: the converged disks' forces within 5 % of the truth
    m = np.asarray(probs[0].contacts.mask) & (batched[0].status == 0)[:, None]
    f = np.asarray(truth[0].f)
    assert m.any() and np.median(np.abs(np.asarray(batched[0].forces.f) - f)[m] / f[m]) < 0.05


def test_independent_of_group(frames):
    probs, _, alone = frames
    for group, k in (([probs[1], probs[0]], 0), ([probs[2], probs[1]], 1), ([probs[1]] * 3, 1)):
        res = fit_frames(group, OPT, S)
        _assert_same(alone[1], res[k])


def test_warm_and_cold_frames(frames):
    """A warm frame (start given) and a cold one in one call: each as fit_forces gives it."""
    probs, truth, alone = frames
    p0 = probs[0]
    n = len(np.asarray(p0.disks.radii))
    warm = p0._replace(init=Forces(np.asarray(truth[0].f), np.asarray(truth[0].alpha)), warm=np.ones(n, bool))
    w_alone = fit_forces(p0.image, p0.disks, p0.contacts, OPT, S, init=warm.init, warm=warm.warm)
    res = fit_frames([warm, probs[1]], OPT, S)
    _assert_same(w_alone, res[0])
    _assert_same(alone[1], res[1])
    assert np.all(res[0].start == StartKind.WARM)


def test_refused(frames):
    probs, _, _ = frames
    with pytest.raises(NotBatchable, match="newton3"):
        fit_frames(probs[:2], OPT, S.replace(newton3=True))
    with pytest.raises(NotBatchable, match="dtype"):
        fit_frames([probs[0], probs[1]._replace(image=probs[1].image.astype(np.float32))], OPT, S)
    clipped = probs[1]._replace(image=np.minimum(probs[1].image, 0.6))
    with pytest.raises(NotBatchable, match="solver.saturation"):
        fit_frames([probs[0], clipped], OPT, S)
    bad = probs[1]._replace(image=np.where(np.eye(*probs[1].image.shape, dtype=bool), np.nan, probs[1].image))
    with pytest.raises(ValueError, match="frame 1: image contains non-finite"):
        fit_frames([probs[0], bad], OPT, S)
    assert fit_frames([], OPT) == []


def test_warm_sources():
    """frames_per_solve m: frame k warm-starts from frame k - m of its sequence (else cold)."""
    p = lambda k, seq: FramePlan(Path(f"/d/{seq}/f{k}.png"), k, f"f{k}")
    plans = [p(1, "a"), p(2, "a"), p(3, "a"), p(4, "b"), p(5, "b"), p(6, "b")]
    assert warm_sources(plans, 1) == [None, "f1", "f2", None, "f4", "f5"]
    assert warm_sources(plans, 2) == [None, None, "f1", None, None, "f4"]


DATA_CFG = ('[image]\nfringe_channel = "green"\n[solver]\npreset = "fast"\nsubsample = 4\n'
            '[output]\noverlay = false\n[detect]\nradius_ranges = [[10, 14], [14, 19]]\n')


def _solve(files, out, cfg, m):
    return cli.main(["solve", *map(str, files), "--out", str(out), "--config", str(cfg), "--quiet",
                     "--frames-per-solve", str(m)])


@pytest.fixture(scope="module")
def runs(tmp_path_factory, rgb_packing):
    """Three frames in separate folders (so no frame is warm-started: a warm start from
    another frame is another start, not a batching effect), solved with frames_per_solve 1
    and 2: ``(files, cfg, out1, out2)``."""
    _, rgb = rgb_packing(8, 12.0, 8.0)
    d = tmp_path_factory.mktemp("batch_series")
    files = []
    for k in range(1, 4):
        (d / f"s{k}").mkdir()
        files.append(d / f"s{k}" / f"f_{k:04d}.tif")
        tifffile.imwrite(str(files[-1]), np.roll(rgb, k, axis=1))
    cfg = d / "cfg.toml"
    cfg.write_text(DATA_CFG)
    for m in (1, 2):
        assert _solve(files, d / f"out{m}", cfg, m) == 0
    return files, cfg, d / "out1", d / "out2"


def _assert_same_tables(out_a, out_b):
    """The run tables of two runs agree (timings and run ids aside)."""
    ta, tb = read_run(out_a), read_run(out_b)
    for name in ("frames", "disks", "contacts"):
        a, b = getattr(ta, name), getattr(tb, name)
        cols = [c for c in a.columns if not c.startswith("t_") and c != "run"]  # timings, run ids
        assert cols == [c for c in b.columns if not c.startswith("t_") and c != "run"] and len(a) == len(b) > 0
        for c in cols:
            x, y = a[c].to_numpy(), b[c].to_numpy()
            if np.issubdtype(np.asarray(x).dtype, np.number) and np.asarray(x).dtype != bool:
                x, y = x.astype(float), y.astype(float)
                scale = max(np.abs(x[np.isfinite(x)]).max(initial=0.0), 1.0)  # a column may be all NaN
                np.testing.assert_allclose(y, x, rtol=0, atol=RTOL * scale, err_msg=c)
            else:
                assert list(map(str, x)) == list(map(str, y)), (name, c)


def test_series_frames_per_solve(runs):
    """A run with series.frames_per_solve = 2 gives the run tables of frames_per_solve = 1."""
    _, _, out1, out2 = runs
    _assert_same_tables(out1, out2)
    assert "t_batched_fit" in read_run(out2).frames.columns
    s = json.loads((out2 / "f_0001" / "summary.json").read_text())
    assert s["solved_with"] == ["f_0001", "f_0002"] and "batched_fit" in s["timings_s"] and "not_batched" not in s
    assert json.loads((out2 / "f_0003" / "summary.json").read_text())["solved_with"] == ["f_0003"]


def test_series_groups_keep_claims(runs, tmp_path):
    """Resume with frames_per_solve = 2: a frame another process holds is left alone (busy), a
    complete one skipped, the missing one solved; once each, the tables as before."""
    from photojax.pipeline.run import frame_lock

    files, cfg, _, out2 = runs
    out = tmp_path / "out"
    shutil.copytree(out2, out)
    shutil.rmtree(out / "f_0002")
    with frame_lock(out, "f_0001") as mine:  # another open file: a claim of "another run"
        assert mine
        assert _solve(files, out, cfg, 2) == 0
    frames = json.loads((out / "run.json").read_text())["runs"][-1]["frames"]
    assert {v["folder"]: v["status"] for v in frames.values()} == {"f_0001": "busy", "f_0002": "solved",
                                                                  "f_0003": "skipped"}
    _assert_same_tables(out2, out)


def test_frames_per_solve_bad(tmp_path, capsys):
    img = tmp_path / "f_0001.tif"
    tifffile.imwrite(str(img), np.zeros((32, 32, 3), np.uint16))
    rc = cli.main(["solve", str(img), "--out", str(tmp_path / "o"), "--frames-per-solve", "0"])
    err = capsys.readouterr().err
    assert rc != 0 and "frames_per_solve" in err and "--frames-per-solve" in err and "Traceback" not in err
    assert not (tmp_path / "o").exists()


def test_series_group_not_batched(runs, tmp_path, monkeypatch):
    """Frames that cannot share a solve are fitted one by one, with the same results, and
    ``summary.json`` says why."""
    from photojax.inverse import batch

    def refuse(*a, **k):
        raise NotBatchable("the frames' saturated pixels differ")

    monkeypatch.setattr(batch, "fit_frames", refuse)
    files, cfg, out1, _ = runs
    assert _solve(files, tmp_path / "out", cfg, 2) == 0
    s = json.loads((tmp_path / "out" / "f_0001" / "summary.json").read_text())
    assert s["solved_with"] == ["f_0001"] and "saturated" in s["not_batched"] and "batched_fit" not in s["timings_s"]
    _assert_same_tables(out1, tmp_path / "out")
