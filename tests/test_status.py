"""Per-disk status of the force fit (issue 22): honest both ways, and ``no_data``.

The sweep: single disks, R = 40 px, 3-5 contacts (``synthetic.random_frame``), mean force 0,
0.5, 1, 2, 4, 8, 12, 16 and 20 fringe forces (:func:`photojax.forward.stress.fringe_force`;
1 fringe force is 5 rim fringes, ``synthetic.rim_fringes_to_scale``), rendered with
``supersample=2`` (pixel-averaged fringes, as a camera sees them), clean and with noise
0.015 I0; the disks of one load share a frame (one batched fit), default settings.

A disk's error is its worst contact, ``max_k |f_k - f_true,k| / max(mean_k f_true,k, F1 / 2)``
(the disk's mean force: a weak contact's own relative error says nothing; half a fringe force
at zero load). Acceptance: no disk ``converged`` with an error above 10 %, and at least 95 %
of the disks within 1 % not ``failed``.
"""
import numpy as np
import pytest

from photojax import scene, synthetic
from photojax.forward.render import render
from photojax.forward.stress import fringe_force
from photojax.inverse.settings import SolveSettings
from photojax.inverse.solve import fit_forces
from photojax.status import Status

OPT = scene.Optics()
LOADS = (0.0, 0.5, 1.0, 2.0, 4.0, 8.0, 12.0, 16.0, 20.0)
NOISES = (0.0, 0.015)
N_PER_LOAD = 10


def _frame(seed, load, noise, n=N_PER_LOAD, k=(3, 5)):
    rng = np.random.default_rng(seed)
    shape, disks, contacts, forces = synthetic.random_frame(rng, n, radii=40.0, k=k, fringes=float(load), K=5)
    img = np.asarray(render(shape, disks, contacts, forces, OPT, supersample=2))
    return img + rng.normal(0.0, noise, img.shape), disks, contacts, forces


def _worst_error(res, forces, contacts, disks):
    """(N,) each disk's worst contact error relative to its mean force (at least F1 / 2)."""
    m = np.asarray(contacts.mask)
    f = np.asarray(forces.f)
    F1 = fringe_force(np.asarray(disks.radii), OPT.f_sigma, OPT.m_per_px)
    mean = np.where(m, f, 0.0).sum(1) / np.maximum(m.sum(1), 1)
    err = np.where(m, np.abs(np.asarray(res.forces.f) - f), 0.0).max(1)
    return err / np.maximum(mean, 0.5 * F1)


@pytest.fixture(scope="module")
def sweep():
    rows = []
    for a, noise in enumerate(NOISES):
        for b, load in enumerate(LOADS):
            img, disks, contacts, forces = _frame(100 + 10 * a + b, load, noise)
            res = fit_forces(img, disks, contacts, OPT)
            rows.append((noise, load, _worst_error(res, forces, contacts, disks), np.asarray(res.status)))
    return rows


def test_status_honest_both_ways(sweep):
    """No wrong answer called converged; accurate answers not called failed (0-20 fringe forces)."""
    print("\nnoise  load  disks  converged  failed  conv>10%  within1%  within1%&failed")
    bad = good = good_failed = 0
    for noise, load, err, st in sweep:
        conv, fail = st == Status.CONVERGED, st == Status.FAILED
        wrong, right = conv & (err > 0.10), err <= 0.01
        print(f"{noise:5.3f} {load:5.1f} {len(st):6d} {conv.sum():10d} {fail.sum():7d} {wrong.sum():9d} "
              f"{right.sum():9d} {(right & fail).sum():16d}")
        bad += int(wrong.sum())
        good += int(right.sum())
        good_failed += int((right & fail).sum())
    assert bad == 0
    assert good >= 60  # the sweep has accurate disks to judge (loads 0-2 at least)
    assert good_failed <= 0.05 * good


def test_noise_estimate_not_fooled_by_fine_fringes():
    """At 16 fringe forces every interior pixel carries fringes; the noise estimate is the
    image's (0.015), not the fringes' (the median filter response read ~0.1)."""
    img, disks, contacts, forces = _frame(7, 16.0, 0.015, n=4)
    res = fit_forces(img, disks, contacts, OPT, SolveSettings(max_steps=2, rescue=0))
    assert np.allclose(res.noise, 0.015, rtol=0.25)


def test_failed_named():
    """A fit that cannot explain its pixels is ``failed``: contacts placed 0.6 rad away from
    where the image's loads are, and (2) forces started from other forces with one LM step."""
    img, disks, contacts, forces = _frame(3, 2.0, 0.01, n=6)
    moved = contacts._replace(beta=np.asarray(contacts.beta) + 0.6)
    res = fit_forces(img, disks, moved, OPT)
    assert np.all(res.status == Status.FAILED)
    assert np.all(res.rms > 5 * res.noise)
    # the same frame, started elsewhere and stopped after one step
    _, _, _, other = _frame(4, 2.0, 0.01, n=6)
    other = scene.Forces(np.asarray(other.f)[:, :5], np.asarray(other.alpha)[:, :5])
    m = np.asarray(contacts.mask)
    other = scene.Forces(np.where(m, other.f, 0.0), np.where(m, other.alpha, 0.0))
    res1 = fit_forces(img, disks, contacts, OPT, SolveSettings(max_steps=1, rescue=0, n_scales=1, n_sweeps=0),
                      init=other)
    err = _worst_error(res1, forces, contacts, disks)
    assert np.any(res1.status == Status.FAILED)
    assert np.all((res1.status == Status.FAILED) | (err <= 0.1))


def test_zero_load_reports_zero():
    """An unloaded disk in noise: the fit could trade I0 -> 0 against arbitrary forces; they
    are indistinguishable from zero and reported as 0."""
    img, disks, contacts, forces = _frame(5, 0.0, 0.02, n=8)
    res = fit_forces(img, disks, contacts, OPT)
    assert np.all(res.forces.f == 0.0)
    assert np.all(res.status == Status.CONVERGED)


def test_no_data_disk():
    """A disk entirely off the image has no data: status ``no_data``, NaN forces and standard
    errors on its contacts; the other disks' answers are those of a fit without it."""
    img, disks, contacts, forces = _frame(6, 1.0, 0.01, n=4)
    C = np.asarray(disks.centers).copy()
    C[1] = [-500.0, 40.0]
    moved = scene.Disks(C, disks.radii)
    res = fit_forces(img, moved, contacts, OPT)
    m = np.asarray(contacts.mask)
    assert Status.name(Status.NO_DATA) == "no_data"
    assert res.status[1] == Status.NO_DATA and res.n_pixels[1] == 0
    for a in (res.fn, res.ft, res.stderr_fn, res.stderr_ft, res.forces.f):
        assert np.all(np.isnan(np.asarray(a)[1][m[1]]))
        assert np.all(np.asarray(a)[1][~m[1]] == 0.0)
    others = np.array([0, 2, 3])
    assert np.all(np.isfinite(res.fn[others])) and np.all(res.status[others] == Status.CONVERGED)
    sub = lambda t: type(t)(*[np.asarray(v)[others] for v in t])
    ref = fit_forces(img, sub(disks), sub(contacts), OPT)
    assert np.allclose(res.fn[others], ref.fn, rtol=1e-6, atol=1e-9)


def test_no_data_downstream():
    """NaN forces of a no-data disk are missing values downstream: its stress is NaN, the frame
    mean and the two-sided statistics use the other disks, the model check keeps contacts
    measured on one side."""
    from photojax.analysis.stress import disk_stress, mean_pressure
    from photojax.pipeline.compare import two_sided_stats
    from photojax.pipeline.refit import significant

    img, disks, contacts, forces = _frame(6, 1.0, 0.01, n=4)
    C = np.asarray(disks.centers).copy()
    C[1] = [-500.0, 40.0]
    res = fit_forces(img, scene.Disks(C, disks.radii), contacts, OPT)
    areas = np.full(4, 90.0 ** 2)
    sig = disk_stress(disks, contacts, res.forces, areas)
    assert np.all(np.isnan(sig[1])) and np.all(np.isfinite(sig[[0, 2, 3]]))
    keep = np.array([0, 2, 3])
    sub = lambda t: type(t)(*[np.asarray(v)[keep] for v in t])
    assert np.isclose(mean_pressure(sig), mean_pressure(disk_stress(sub(disks), sub(contacts), sub(res.forces),
                                                                    areas[keep])))
    a = np.array([[1.0, 0.1], [np.nan, np.nan], [2.0, 0.0]])
    b = np.array([[1.1, 0.1], [1.0, 0.0], [2.0, 0.0]])
    st = two_sided_stats(a, b)
    assert st["n"] == 2 and np.isfinite(st["median"])
    # contacts (disk, slot): (1, 0) no data on either side (wall), (0, 0) measured
    ci, cj = np.array([1, 0]), np.array([-1, -1])
    slots = np.zeros((2, 2), int)
    assert list(significant(res, slots, ci, cj, 2.0)) == [False, True]
