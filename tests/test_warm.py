"""Warm starts (issue 20): fit_forces(init=, warm=), series.warm_start and
solve_image(previous=).

A warm disk is fitted from its given start alone; a warm fit that does not converge or
leaves a residual above noise and model error is refitted cold. The answers must be those of
a cold fit, and the statuses as honest.
"""
import numpy as np
import pandas as pd
import pytest

from photojax import scene, synthetic
from photojax.forward.render import render
from photojax.inverse.result import StartKind
from photojax.inverse.solve import fit_forces
from photojax.scene import WALL, Disks, Forces, pad_contacts
from photojax.series.warm import WarmStart, match_disks, warm_start
from photojax.status import Status

OPT = scene.Optics()
LOAD = (synthetic.rim_fringes_to_scale(1.5), synthetic.rim_fringes_to_scale(4.0))


@pytest.fixture(scope="module")
def frame():
    rng = np.random.default_rng(5)
    shape, disks, contacts, forces = synthetic.random_frame(rng, 8, radii=(33.0, 36.0), k=(3, 5), fringes=LOAD, K=6)
    img = np.asarray(render(shape, disks, contacts, forces, OPT)) + rng.normal(0.0, 0.02, shape)
    return img, disks, contacts, forces, fit_forces(img, disks, contacts, OPT)


def _rel(res, forces, contacts):
    m = np.asarray(contacts.mask)
    f = np.asarray(forces.f)
    mean = np.array([f[i][m[i]].mean() for i in range(len(f))])
    return np.abs(np.asarray(res.forces.f) - f) / mean[:, None], m


def test_warm_from_truth_equals_cold(frame):
    img, disks, contacts, forces, cold = frame
    n = len(np.asarray(disks.radii))
    res = fit_forces(img, disks, contacts, OPT, init=forces, warm=np.ones(n, bool))
    assert np.all(res.start == StartKind.WARM)
    assert np.all(cold.start == StartKind.COLD)
    np.testing.assert_array_equal(res.status, cold.status)
    assert np.all(res.status == Status.CONVERGED)
    d, m = _rel(res, Forces(cold.forces.f, cold.forces.alpha), contacts)
    assert d[m].max() <= 0.01  # the same minimum (pixel sets differ slightly: adaptive exclusion)
    e_warm, _ = _rel(res, forces, contacts)
    e_cold, _ = _rel(cold, forces, contacts)
    assert np.median(e_warm[m]) <= 0.005 and np.median(e_warm[m]) <= 1.5 * np.median(e_cold[m]) + 1e-4


def test_wrong_warm_start_is_refitted_cold(frame):
    img, disks, contacts, forces, cold = frame
    n = len(np.asarray(disks.radii))
    # four times the true forces: fringes out of phase everywhere
    wrong = Forces(4.0 * np.asarray(forces.f), np.asarray(forces.alpha))
    res = fit_forces(img, disks, contacts, OPT, init=wrong, warm=np.ones(n, bool))
    assert np.sum(res.start == StartKind.REFIT) >= n // 2
    assert set(np.unique(res.start)) <= {StartKind.WARM, StartKind.REFIT}
    e, m = _rel(res, forces, contacts)
    worst = np.where(m, e, 0.0).max(1)
    # honest both ways: right answers converged, a wrong one never converged
    assert np.all(worst[res.status == Status.CONVERGED] <= 0.05)
    np.testing.assert_array_equal(res.status, cold.status)
    assert np.all(res.cost <= cold.cost * (1 + 1e-6) + 1e-12)


def test_partial_warm_mask(frame):
    img, disks, contacts, forces, cold = frame
    n = len(np.asarray(disks.radii))
    warm = np.arange(n) % 2 == 0
    res = fit_forces(img, disks, contacts, OPT, init=forces, warm=warm)
    assert np.all(res.start[~warm] == StartKind.COLD) and np.all(res.start[warm] != StartKind.COLD)
    d, m = _rel(res, Forces(cold.forces.f, cold.forces.alpha), contacts)
    assert d[m].max() <= 0.01


def test_warm_mask_errors(frame):
    img, disks, contacts, forces, _ = frame
    n = len(np.asarray(disks.radii))
    with pytest.raises(ValueError, match="warm must be"):
        fit_forces(img, disks, contacts, OPT, init=forces, warm=np.ones(n + 1, bool))
    with pytest.raises(ValueError, match="init"):
        fit_forces(img, disks, contacts, OPT, warm=np.ones(n, bool))


# --------------------------------------------------------------------------- matching


def _now():
    """Three disks in a row, 0-1 and 1-2 touching, disk 0 on the left wall."""
    disks = Disks(np.array([[50.0, 50.0], [90.0, 50.0], [130.0, 50.0]]), np.full(3, 20.0))
    contacts, _ = pad_contacts([[np.pi, 0.0], [np.pi, 0.0], [np.pi]], [[WALL, 1], [0, 2], [1]], K=4)
    return disks, contacts


def _previous(order=(2, 1, 0), shift=0.3, status=None):
    """The previous frame of :func:`_now`, its disks listed in ``order``, moved by ``shift`` px;
    the force on a side is 1 + 0.1 * (its current disk) + 0.01 * (current partner, 9 a wall)."""
    pos = {0: (50.0, 50.0), 1: (90.0, 50.0), 2: (130.0, 50.0)}
    rows = pd.DataFrame([{"x": pos[i][0] + shift, "y": pos[i][1] - shift, "r": 20.0} for i in order])
    if status is not None:
        rows["status"] = [status.get(i, Status.CONVERGED) for i in order]
    pid = {c: p for p, c in enumerate(order)}
    sides = [(0, -1, np.pi), (0, 1, 0.0), (1, 0, np.pi), (1, 2, 0.0), (2, 1, np.pi)]
    cdf = pd.DataFrame([{"id1": pid[i], "id2": pid[j] if j >= 0 else -1, "beta": b,
                         "f": 1 + 0.1 * i + 0.01 * (j if j >= 0 else 9), "alpha": 0.05} for i, j, b in sides])
    return WarmStart(rows, cdf)


def _expected(contacts):
    partner, mask = np.asarray(contacts.partner), np.asarray(contacts.mask)
    i = np.arange(len(partner))[:, None]
    return np.where(mask, 1 + 0.1 * i + 0.01 * np.where(partner >= 0, partner, 9), 0.0)


def test_warm_start_matches_reordered_disks():
    disks, contacts = _now()
    init, warm = warm_start(_previous(), disks, contacts)
    assert warm.tolist() == [True, True, True]
    np.testing.assert_allclose(init.f, _expected(contacts))
    np.testing.assert_allclose(np.asarray(init.alpha)[np.asarray(contacts.mask)], 0.05)


def test_warm_start_disk_added_and_removed():
    disks, contacts = _now()
    # current disk 2 is new (the previous frame has no disk there) ...
    prev = _previous()
    gone = prev.disks.x > 120
    prev = WarmStart(prev.disks.assign(x=np.where(gone, 400.0, prev.disks.x)), prev.contacts)
    init, warm = warm_start(prev, disks, contacts)
    assert warm.tolist() == [True, True, False]  # disk 1's contact with it starts at zero
    assert init.f[1, 1] == 0.0 and init.f[1, 0] == _expected(contacts)[1, 0]
    assert warm_start(prev, disks, contacts, new_contacts="cold")[1].tolist() == [True, False, False]
    # ... and a previous disk that has left (an extra row far away) changes nothing
    extra = _previous()
    extra = WarmStart(pd.concat([extra.disks, pd.DataFrame([{"x": 300.0, "y": 300.0, "r": 20.0}])],
                                ignore_index=True), extra.contacts)
    assert warm_start(extra, disks, contacts)[1].all()
    # a centre moved by more than max_shift radii does not match
    assert not warm_start(_previous(shift=10.0), disks, contacts)[1].any()
    assert match_disks(np.zeros((0, 2)), np.zeros(0), disks.centers, disks.radii).tolist() == [-1, -1, -1]


def test_warm_start_contact_opened_closed_and_walls():
    disks, _ = _now()
    # a contact 0-2 opened (never mind the geometry): it starts at zero force, or its disks cold
    opened, _ = pad_contacts([[np.pi, 0.0, 0.5], [np.pi, 0.0], [np.pi, 2.0]], [[WALL, 1, 2], [0, 2], [1, 0]], K=4)
    init, warm = warm_start(_previous(), disks, opened)
    assert warm.all() and init.f[0, 2] == 0.0 and init.f[2, 1] == 0.0
    np.testing.assert_allclose(np.asarray(init.f)[:, :2], _expected(opened)[:, :2] * (np.arange(4)[:2] < [[3], [2], [1]]))
    assert warm_start(_previous(), disks, opened, new_contacts="cold")[1].tolist() == [False, True, False]
    # contacts 0-1 closed: every remaining contact persisted, all warm
    closed, _ = pad_contacts([[np.pi], [0.0], [np.pi]], [[WALL], [2], [1]], K=4)
    init, warm = warm_start(_previous(), disks, closed)
    assert warm.all()
    np.testing.assert_allclose(init.f, _expected(closed))
    # the wall contact now on the right wall: not the same contact
    right, _ = pad_contacts([[0.05, 0.0], [np.pi, 0.0], [np.pi]], [[WALL, 1], [0, 2], [1]], K=4)
    init, _ = warm_start(_previous(), disks, right)
    assert init.f[0, 0] == 0.0 and init.f[0, 1] > 0
    assert warm_start(_previous(), disks, right, new_contacts="cold")[1].tolist() == [False, True, True]
    with pytest.raises(ValueError, match="new_contacts"):
        warm_start(_previous(), disks, right, new_contacts="maybe")


def test_warm_start_needs_a_trusted_previous_fit():
    disks, contacts = _now()
    _, warm = warm_start(_previous(status={1: Status.FAILED}), disks, contacts)
    assert warm.tolist() == [True, False, True]
    prev = _previous()
    nan = prev.contacts.assign(f=np.where(prev.contacts.id1 == 0, np.nan, prev.contacts.f))  # a no-data disk
    nodata = WarmStart(prev.disks.assign(status=np.where(np.arange(3) == 0, Status.NO_DATA, Status.CONVERGED)), nan)
    assert warm_start(nodata, disks, contacts)[1].tolist() == [True, True, False]
    # NaN forces are never a start
    assert warm_start(WarmStart(prev.disks, nan), disks, contacts, new_contacts="cold")[1].tolist() == \
        [True, True, False]


# --------------------------------------------------------------------------- pipeline


def test_solve_image_previous_two_frames():
    from photojax.pipeline.frame import solve_image
    from photojax.synthetic.drift import drifting_frames

    cam = synthetic.Camera(noise=0.005, blur_sigma_px=0.0, vignetting=0.0, margin_px=12.0, cut_px=-6.0,
                           dtype=np.float32)
    rng = np.random.default_rng(3)
    base = synthetic.packing_frame(rng, 24, packing=synthetic.PackingSpec(r_small=20.0, phi=0.83), fringes=0.5,
                                   camera=cam)
    f0, f1 = drifting_frames(rng, base, 2, camera=cam, shift=(0.3, 0.2), rate=0.02)
    cfg = {"detect": {"radius_ranges": [[17, 23], [23, 31]]},
           "optics": {"f_sigma": base.optics.f_sigma, "m_per_px": base.optics.m_per_px}}
    r0 = solve_image(f0.image, cfg, disk_image=f0.disk_image)
    w0 = r0.summary["warm"]
    assert (w0["detection_seeded"], w0["disks_warm"], w0["disks_refitted_cold"]) == (False, 0, 0)
    assert w0["disks_cold"] + w0["disks_retried"] == len(r0.disks)  # retried: cold, then a retry round
    cold = solve_image(f1.image, cfg, disk_image=f1.disk_image)
    warm = solve_image(f1.image, cfg, disk_image=f1.disk_image, previous=r0)
    w = warm.summary["warm"]
    assert w["detection_seeded"] and w["disks_warm"] + w["disks_cold"] + w["disks_refitted_cold"] + \
        w["disks_retried"] == len(warm.disks)
    assert w["disks_warm"] >= 0.7 * len(warm.disks)
    assert len(warm.disks) == len(cold.disks)
    mc, mw = (synthetic.match_frame(f1, r.disks, r.contacts) for r in (cold, warm))
    assert mw["centre_err"].max() < 0.5 and mw["recall"] == mc["recall"]
    assert np.median(mw["force_err"]) <= 1.2 * np.median(mc["force_err"]) + 1e-3
    assert np.mean(warm.disks.status == Status.CONVERGED) >= np.mean(cold.disks.status == Status.CONVERGED) - 0.05


def _exp_decay(x, p):
    import jax.numpy as jnp

    return p[0] * jnp.exp(-p[1] * x)


def test_lm_rounds_of_any_length_share_one_compiled_solver():
    """The warm passes' short first round and the longer rounds run one compiled LM: its
    step budget is traced, and a budget too small to converge says so."""
    from photojax.inverse import lsq

    x = np.linspace(0.0, 3.0, 40)
    y = np.stack([2.0 * np.exp(-0.7 * x), 0.5 * np.exp(-1.3 * x)])
    p0 = np.array([[1.0, 0.1], [1.0, 0.1]])
    x = np.stack([x, x])
    lsq.fit_curves(_exp_decay, x, y, p0, max_steps=4)
    n0 = lsq._solve._cache_size()
    short = lsq.fit_curves(_exp_decay, x, y, p0, max_steps=2)
    full = lsq.fit_curves(_exp_decay, x, y, p0, max_steps=60)
    assert lsq._solve._cache_size() == n0
    assert np.all(np.asarray(short.status) == Status.MAX_STEPS) and np.all(np.asarray(short.iterations) == 2)
    assert np.all(np.asarray(full.status) == Status.CONVERGED)
    np.testing.assert_allclose(np.asarray(full.params), [[2.0, 0.7], [0.5, 1.3]], rtol=1e-6)


@pytest.mark.parametrize("m", [0, 1, 7, 8, 9, 12, 34, 61, 71, 85, 128, 199, 300])
def test_pass_chunk_sizes_cover_the_disks_in_few_shapes(m):
    """Passes sized to their disks: full chunks, then the remainder in sizes 8, 32, 128
    (61: 32 + 32), at most half padding beyond the smallest chunk; a cold frame's first pass:
    every chunk full-size (the shapes compiled ahead)."""
    from types import SimpleNamespace

    from photojax.inverse.chunks import ChunkScheduler, chunk_buckets

    fake = SimpleNamespace(plan=SimpleNamespace(bs=128))
    fake._pass_size = lambda k: ChunkScheduler._pass_size(fake, k)
    w, c = (ChunkScheduler._chunk_sizes(fake, m, 128, split) for split in (True, False))
    assert chunk_buckets(128) == [8, 32, 128] and set(w) <= {8, 32, 128}
    assert sum(w) >= m and (sum(w) - m <= max(7, (m % 128) // 2) or m == 0)
    assert sum(w[:-1]) < m or m == 0  # no chunk is empty
    assert all(s == 128 for s in c) and (sum(c) - m < 128 or m == 0) and (sum(c[:-1]) < m or m == 0)
    if m == 61:
        assert w == [32, 32]
    assert chunk_buckets(64) == [8, 32, 64] and chunk_buckets(8) == [8] and chunk_buckets(4) == [4]


def test_warm_frame_kernels_compile_ahead_for_the_shapes_it_runs(frame, monkeypatch):
    """A warm frame compiles its first passes' kernels ahead (the warm pass's, then the cold
    pass's guess stage), each for the shapes it is later called with, none unused; the
    answers are those of a fit compiling on first use."""
    from photojax.inverse import chunks

    img, disks, contacts, forces, cold = frame
    warm = np.arange(len(np.asarray(disks.radii))) % 3 != 0
    submitted, called = {}, {}
    ahead, wait = chunks.ChunkScheduler._ahead, chunks.ChunkScheduler._wait
    monkeypatch.setattr(chunks.ChunkScheduler, "_ahead", lambda self, key, av, static, comp: (
        submitted.setdefault(key, chunks._shapes(av)), ahead(self, key, av, static, comp)))
    monkeypatch.setattr(chunks.ChunkScheduler, "_wait", lambda self, key, actual: (
        called.setdefault(key, chunks._shapes(actual)), wait(self, key, actual)))
    monkeypatch.setattr(chunks, "_AHEAD", {})  # every kernel submitted again
    monkeypatch.setattr(chunks.runtime, "PRECOMPILE", True)
    res = fit_forces(img, disks, contacts, OPT, init=forces, warm=warm)
    assert {(k[0],) + k[3:] for k in submitted} == {("starts", True), ("starts", False), ("inputs",), ("lm",)}
    for key, shapes in submitted.items():
        assert called[key] == shapes
    monkeypatch.setattr(chunks.runtime, "PRECOMPILE", False)
    again = fit_forces(img, disks, contacts, OPT, init=forces, warm=warm)
    np.testing.assert_array_equal(res.forces.f, again.forces.f)
    np.testing.assert_array_equal(res.status, again.status)

