"""Neighbour rescue: failed fits restarted from their converged neighbours (inverse.neighbours)."""
import numpy as np

import photojax as pj
from photojax.inverse.neighbours import neighbour_start
from photojax.inverse.newton3 import pair_contacts
from photojax.synthetic.scenes import lattice_frame


def test_neighbour_start_takes_the_trusted_partners_slots_in_own_units():
    # disk 0 (untrusted) shares slot 1 with disk 1 (slot 0) and slot 0 with disk 2 (slot 1);
    # slot 2 is a wall; disk 2 is untrusted too, so only disk 1's value moves
    partner = np.array([[2, 1, -1], [0, -1, -2], [-2, 0, -1]])
    kmask = partner != -2
    K = 3
    x = np.arange(3 * 2 * K, dtype=float).reshape(3, 2 * K)
    F1 = np.array([1.0, 2.0, 4.0])
    pairs = pair_contacts(partner, kmask, np.zeros(partner.shape))
    assert sorted(pairs.tolist()) == [[0, 0, 2, 1], [0, 1, 1, 0]]
    out, seeded = neighbour_start(x, pairs, F1, np.array([False, True, False]))
    assert seeded.tolist() == [True, False, False]
    assert out[0, 1] == x[1, 0] * 2.0 and out[0, K + 1] == x[1, K + 0] * 2.0  # fn and ft, in disk 0's F1
    keep = np.ones_like(x, bool)
    keep[0, [1, K + 1]] = False
    np.testing.assert_array_equal(out[keep], x[keep])  # walls, untrusted partners and trusted disks


def _lattice(seed=0, fringes=3.0):
    shape, d, c, F = lattice_frame(np.random.default_rng(seed), 4, 4, fringes=fringes)
    optics = pj.Optics(f_sigma=140.0, m_per_px=0.007 / 160)
    img = np.asarray(pj.render(shape, d, c, F, optics, supersample=2))
    return img + 0.01 * np.random.default_rng(seed).standard_normal(img.shape), d, c, F, optics


def test_neighbour_rescue_recovers_failed_disks_and_never_hurts():
    """A 4x4 lattice at 3 fringes: six disks fail from the automatic guess; restarted from
    their neighbours, those with converged neighbours on their shared contacts converge to
    within 2 % (at least two: the corner and edge disks 0, 1, 12 and 15 carry wall contacts the
    neighbours do not measure, and stay failed), no disk's cost goes up and no disk is reported
    converged while wrong."""
    img, d, c, F, optics = _lattice()
    # one rescue round (no dense-grid round and no retry round, which fix these disks too): the
    # neighbours alone
    fits = [pj.fit_forces(img, d, c, optics, pj.SolveSettings(neighbour_rescue=n, rescue=1, retry_exclusion=()))
            for n in (0, 3)]
    f, m = np.asarray(F.f), np.asarray(c.mask)
    err = [np.where(m, np.abs(r.forces.f - f) / f[m].mean(), 0).max(1) for r in fits]
    failed = [int((r.status == pj.Status.FAILED).sum()) for r in fits]
    assert failed[0] >= 3 and failed[1] <= failed[0] - 2
    assert np.all(fits[1].cost <= fits[0].cost * (1 + 1e-9))
    ok = fits[1].status == pj.Status.CONVERGED
    assert np.all(err[1][ok] < 0.02)
    assert np.all(err[1][fits[0].status == pj.Status.FAILED][ok[fits[0].status == pj.Status.FAILED]] < 0.02)
