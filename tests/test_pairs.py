"""One force per shared contact from its two sides (photojax.analysis.pairs)."""
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from photojax.analysis.pairs import pair_mean, repair_forces, shared_slots
from photojax.scene import WALL, Forces, pad_contacts, to_vectors


def _chain():
    """Disks 0-1-2 in a row along x, wall contacts at both ends; slots 0-1-2 padded to K=3."""
    betas = [[np.pi, 0.0], [np.pi, 0.0], [np.pi, 0.0]]
    partners = [[WALL, 1], [0, 2], [1, WALL]]
    forces = [[(1.0, 0.2), (2.0, -0.1)], [(2.4, -0.1), (3.0, 0.3)], [(3.2, 0.3), (4.0, 0.0)]]
    return pad_contacts(betas, partners, forces, K=3)


def test_shared_slots_lists_each_contact_once():
    c, _ = _chain()
    i, k, j, l = shared_slots(c)
    assert sorted(zip(i.tolist(), k.tolist(), j.tolist(), l.tolist())) == [(0, 1, 1, 0), (1, 1, 2, 0)]


def test_pair_mean_trusted_side_wins_and_walls_keep_their_own():
    c, F = _chain()
    se = np.full(F.f.shape, 0.1)
    f, s = pair_mean(c, F.f, se, np.array([True, False, True]))
    assert f[0, 1] == f[1, 0] == 2.0  # disk 1 failed: disk 0's side
    assert f[1, 1] == f[2, 0] == 3.2  # disk 2's side
    assert f[0, 0] == 1.0 and f[2, 1] == 4.0  # walls
    assert s[0, 1] == pytest.approx(0.1)
    f, s = pair_mean(c, F.f, se, np.ones(3, bool))
    assert f[0, 1] == f[1, 0] == pytest.approx(2.2)
    assert s[0, 1] == pytest.approx(0.1 * np.sqrt(2) / 2)
    f_none, _ = pair_mean(c, F.f, se, np.zeros(3, bool))  # neither trusted: both sides, as with both
    np.testing.assert_allclose(f_none, f)


def test_pair_mean_skips_nan_sides():
    c, F = _chain()
    fa = np.array(F.f)
    fa[0, 1] = np.nan
    f, _ = pair_mean(c, fa, np.ones_like(fa), np.array([True, False, True]))
    assert f[0, 1] == f[1, 0] == 2.4  # the trusted side is NaN: the finite one
    fa[1, 0] = np.nan
    f, _ = pair_mean(c, fa, np.ones_like(fa), np.ones(3, bool))
    assert np.isnan(f[0, 1]) and np.isnan(f[1, 0])


def test_repair_obeys_newtons_third_law():
    """An untrusted side takes its partner's (f, alpha): the two force vectors are then
    equal and opposite (the scene's sign convention)."""
    c, F = _chain()
    R = repair_forces(c, F, np.array([True, False, True]))
    v = np.asarray(to_vectors(c, R))
    np.testing.assert_allclose(v[1, 0], -v[0, 1], atol=1e-12)
    np.testing.assert_allclose(v[1, 1], -v[2, 0], atol=1e-12)
    np.testing.assert_array_equal(R.f[[0, 2]], np.asarray(F.f)[[0, 2]])  # trusted disks keep their own
    R_all = repair_forces(c, F, np.ones(3, bool))
    np.testing.assert_array_equal(R_all.f, F.f)
    np.testing.assert_array_equal(R_all.alpha, F.alpha)


@settings(max_examples=40, deadline=None)
@given(st.integers(2, 7), st.integers(0, 2**31 - 1))
def test_pair_mean_is_symmetric_and_bounded(n, seed):
    """Random frames: both slots of a shared contact carry one value, between its two sides."""
    rng = np.random.default_rng(seed)
    pairs = [(a, b) for a in range(n) for b in range(a + 1, n) if rng.random() < 0.5]
    betas, partners = [[] for _ in range(n)], [[] for _ in range(n)]
    for a, b in pairs:
        ang = rng.uniform(-np.pi, np.pi)
        betas[a].append(ang), partners[a].append(b)
        betas[b].append(ang + np.pi), partners[b].append(a)
    c, _ = pad_contacts(betas, partners, K=max(n - 1, 1))
    f = rng.uniform(0, 1, c.beta.shape)
    trusted = rng.random(n) < 0.5
    m, _ = pair_mean(c, f, np.ones_like(f), trusted)
    i, k, j, l = shared_slots(c)
    np.testing.assert_array_equal(m[i, k], m[j, l])
    lo, hi = np.minimum(f[i, k], f[j, l]), np.maximum(f[i, k], f[j, l])
    assert np.all((m[i, k] >= lo - 1e-12) & (m[i, k] <= hi + 1e-12))
    one = trusted[i] ^ trusted[j]
    np.testing.assert_array_equal(m[i, k][one], np.where(trusted[i], f[i, k], f[j, l])[one])
