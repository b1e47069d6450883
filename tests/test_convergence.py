"""Convergence from the automatic guess at high loads (issue 21): the dense rescue round and the
retry rounds.

Two R = 40 px disks at 14 rim fringes (``synthetic.rim_fringes_to_scale``), 3-5 contacts,
rendered with ``supersample=2`` plus noise 0.015 I0. The seeded frame's first disk lands in a
wrong basin from the guess on the guess stage's 36 x 9 refinement grid, with or without one
rescue round on it; the second rescue round, on the denser grid (``rescue_grid_magnitudes`` x
``rescue_grid_directions``), finds the right one. Error: the disk's worst contact over its
mean force (as ``tests/test_status.py``). Then the per-contact coordinate search of the retry
rounds on a disk started off its basin.
"""
import numpy as np
import pytest

from photojax import scene, synthetic
from photojax.forward.render import render
from photojax.forward.stress import fringe_force
from photojax.inverse.guess import GuessSpec
from photojax.inverse.pixels import build_pixels
from photojax.inverse.plan import N_NEAR, plan_frame
from photojax.inverse.result import StartKind
from photojax.inverse.search import contact_search, search_disks
from photojax.inverse.settings import SolveSettings
from photojax.inverse.solve import fit_forces
from photojax.status import Status

OPT = scene.Optics()


@pytest.fixture(scope="module")
def frame():
    rng = np.random.default_rng(1009)
    shape, disks, contacts, forces = synthetic.random_frame(rng, 2, radii=40.0, k=(3, 5),
                                                            fringes=synthetic.rim_fringes_to_scale(14.0), K=5)
    img = np.asarray(render(shape, disks, contacts, forces, OPT, supersample=2)) + rng.normal(0, 0.015, shape)
    return img, disks, contacts, forces


def _worst(res, forces, contacts):
    m = np.asarray(contacts.mask)
    f = np.asarray(forces.f)
    mean = np.where(m, f, 0.0).sum(1) / m.sum(1)
    return np.where(m, np.abs(np.asarray(res.forces.f) - f), 0.0).max(1) / np.maximum(
        mean, 0.5 * fringe_force(40.0, OPT.f_sigma, OPT.m_per_px))


def test_dense_rescue_converges(frame):
    """One rescue round (no retry round) leaves disk 0 in a wrong basin, flagged ``failed``; the second
    round (dense grid) converges it within 2 %; both disks honest either way."""
    img, disks, contacts, forces = frame
    one = fit_forces(img, disks, contacts, OPT, SolveSettings(rescue=1, retry_exclusion=()))
    e1 = _worst(one, forces, contacts)
    assert e1[0] > 0.10 and one.status[0] == Status.FAILED
    res = fit_forces(img, disks, contacts, OPT)
    e = _worst(res, forces, contacts)
    assert np.all(e <= 0.02) and np.all(res.status == Status.CONVERGED)
    for r, err in ((one, e1), (res, e)):  # never converged while wrong, never failed while right
        assert not np.any((r.status == Status.CONVERGED) & (err > 0.10))
        assert not np.any((r.status == Status.FAILED) & (err <= 0.01))


def test_grid_setting_reaches_guess():
    """The grid settings reach the guess stage's static spec; defaults: 36 x 9, rescue 141 x 17."""
    s = SolveSettings()
    assert (s.grid_magnitudes, s.grid_directions, s.rescue) == (36, 9, 2)
    assert (s.rescue_grid_magnitudes, s.rescue_grid_directions) == (141, 17)
    assert GuessSpec(True, 0.0, 0, 12, 3.0, 1, False, False, False).grid == (36, 9)
    with pytest.raises(ValueError):
        SolveSettings(rescue_grid_directions=1)


def test_retry_round_converges():
    """Three R = 40 px disks at 16 rim fringes, 5-6 contacts: without the retry rounds disk 2
    stays in a wrong basin (flagged ``failed``) after every rescue round; the default retry
    rounds (pixels nearer than d R to a contact left out, then warm on the ordinary pixels)
    converge it within 2 %, and the disks that were right are untouched."""
    rng = np.random.default_rng(2001)
    shape, disks, contacts, forces = synthetic.random_frame(rng, 3, radii=40.0, k=(5, 6),
                                                            fringes=synthetic.rim_fringes_to_scale(16.0), K=6)
    img = np.asarray(render(shape, disks, contacts, forces, OPT, supersample=2)) + rng.normal(0, 0.015, shape)
    off = fit_forces(img, disks, contacts, OPT, SolveSettings(retry_exclusion=()))
    e0 = _worst(off, forces, contacts)
    assert e0[2] > 0.10 and off.status[2] == Status.FAILED
    res = fit_forces(img, disks, contacts, OPT)
    e = _worst(res, forces, contacts)
    assert np.all(e <= 0.02) and np.all(res.status == Status.CONVERGED)
    assert res.start[2] == StartKind.RETRY and np.all(res.start[:2] == StartKind.COLD)
    np.testing.assert_allclose(res.fn[:2], off.fn[:2])
    for r, err in ((off, e0), (res, e)):
        assert not np.any((r.status == Status.CONVERGED) & (err > 0.10))
        assert not np.any((r.status == Status.FAILED) & (err <= 0.01))


def test_retry_subset_partners():
    """A subset frame keeps partners inside it (renumbered) and turns the others into walls."""
    d = scene.Disks(np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]]), np.array([5.0, 5.0, 5.0]))
    c = scene.Contacts(np.zeros((3, 2)), np.array([[True, False], [True, True], [True, False]]),
                       np.array([[1, scene.NONE], [0, 2], [1, scene.NONE]]))
    sd, sc = scene.subset_frame(d, c, [1, 2])
    np.testing.assert_array_equal(sd.radii, [5.0, 5.0])
    np.testing.assert_array_equal(sc.partner, [[scene.WALL, 1], [0, scene.NONE]])
    with pytest.raises(ValueError, match="retry_exclusion"):
        SolveSettings(retry_exclusion=[0.3, 1.5])


def test_contact_search_reaches_basin():
    """One R = 40 px disk at 16 rim fringes, 6 contacts, started from the truth with contact 0's
    magnitude 1.6x and contact 2's direction 0.4 rad off: Levenberg-Marquardt from there alone
    ends in a wrong minimum (flagged ``failed``); the per-contact coordinate search of the retry
    rounds (:func:`photojax.inverse.search.search_disks`), then the same warm fit, converges
    within 2 %, and never raises the cost of its start."""
    rng = np.random.default_rng(5)
    shape, disks, contacts, forces = synthetic.random_frame(rng, 1, radii=40.0, k=6,
                                                            fringes=synthetic.rim_fringes_to_scale(16.0), K=6)
    img = np.asarray(render(shape, disks, contacts, forces, OPT, supersample=2)) + rng.normal(0, 0.015, shape)
    f, a = np.array(forces.f), np.array(forces.alpha)
    f[0, 0] *= 1.6
    a[0, 2] += 0.4
    start = scene.Forces(f, a)
    s = SolveSettings(retry_exclusion=(), rescue=0, neighbour_rescue=0, warm_refit="off")
    warm = np.ones(1, bool)
    lm = fit_forces(img, disks, contacts, OPT, s, init=start, warm=warm)
    e0 = _worst(lm, forces, contacts)
    assert e0[0] > 0.10 and lm.status[0] == Status.FAILED
    F1 = fringe_force(40.0, OPT.f_sigma, OPT.m_per_px)
    plan = plan_frame(img, disks, contacts, OPT, s)
    pix = build_pixels(plan, img.astype(np.float64), None, N_NEAR)
    x0 = np.concatenate([np.asarray(v) for v in scene.to_fnft(start)], 1) / F1
    x = search_disks(plan, pix, x0, np.arange(1), 2) * F1
    res = fit_forces(img, disks, contacts, OPT, s, init=scene.from_fnft(x[:, :6], x[:, 6:]), warm=warm)
    e = _worst(res, forces, contacts)
    assert e[0] <= 0.02 and res.status[0] == Status.CONVERGED
    # the search keeps its start among the candidates: its cost never rises
    B, free = scene.nullspace_basis(plan.beta, plan.kmask)
    data = (pix.yv[0], pix.w_fit[0], 0.6 * pix.I0est[0], 1.6 * pix.I0est[0])
    _, c = contact_search(np.stack([pix.px[0], pix.py[0]], -1), 40.0, plan.beta[0], plan.kmask[0],
                          B[0] * free[0][None], data, x0[0], dark=bool(plan.dark), blur=0.0, n_sweeps=2)
    assert np.isfinite(c).all() and c[1] <= c[0]
