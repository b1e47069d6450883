"""The benchmark movie (photojax.jamming.movie): its truth, Z with the force threshold, and
weak contacts the geometry says touch kept with a force consistent with the truth."""
import numpy as np
import pytest

pytest.importorskip("jax_md")

from photojax import analysis as A  # noqa: E402
from photojax.jamming.movie import MovieSpec, load_movie, make_movie, movie_frame, rephotograph, save_movie  # noqa: E402
from photojax.scene import Contacts, Forces  # noqa: E402

SPEC = MovieSpec(n=30, n_above=3, dphi_lo=3e-3, dphi_hi=0.02, phi_min=0.74, coarse_step=0.01, phi_max=0.84,
                 radius_px=14.0, fringes=4.0)


@pytest.fixture(scope="module")
def movie():
    return make_movie(SPEC)


def test_force_threshold_fixed_point_and_units():
    c = Contacts(np.zeros((1, 6)), np.array([[True] * 5 + [False]]), np.array([[-1] * 5 + [-2]]))
    f = Forces(np.array([[1.0, 1.0, 1.0, 1.0, 0.01, 50.0]]), np.zeros((1, 6)))  # the padded 50 does not count
    t = A.force_threshold(c, f, 0.1)
    assert t == pytest.approx(0.1)  # 0.1 x the mean of the four counted unit forces
    assert A.coordination(c, forces=f, min_force=t) == 4
    assert A.force_threshold(c, f, 0.5, "N") == 0.5
    assert A.force_threshold(c, f, 0.0) == 0.0
    with pytest.raises(ValueError, match="units"):
        A.force_threshold(c, f, 0.1, "fringes")
    with pytest.raises(ValueError, match="threshold"):
        A.force_threshold(c, f, -1.0)


def test_movie_truth_is_consistent(movie, tmp_path):
    phis = [s.phi for s in movie.states]
    assert np.all(np.diff(phis) > 0) and phis[0] < movie.phi_c < phis[-1]
    assert all(s.converged for s in movie.states)
    assert len({len(s.radii) for s in movie.states}) == 1
    # the same particles in every frame: identical radii (mean diameter 1), ids = rows
    np.testing.assert_allclose(movie.states[0].radii, movie.states[-1].radii)
    shapes = set()
    for k in (0, len(phis) - 1):
        mf = movie_frame(movie, k)
        shapes.add(mf.fringe.shape)
        assert mf.fringe.dtype == np.float32 and np.isfinite(mf.fringe).all()
        xmin, ymin, xmax, ymax = mf.walls
        d = mf.disks
        assert (d.x - d.r >= xmin - 0.5).all() and (d.x + d.r <= xmax + 0.5).all()
        assert (d.y - d.r >= ymin - 0.5).all() and (d.y + d.r <= ymax + 0.5).all()
        c = mf.contacts
        n_sides = 2 * (c.id2 >= 0).sum() + (c.id2 < 0).sum()
        assert mf.truth["Z_all"] == pytest.approx(n_sides / len(d))
        assert mf.truth["Z"] <= mf.truth["Z_all"]
        if mf.dphi < 0:
            assert len(c) == 0 and mf.truth["P"] == 0.0
        else:
            assert (c.f > 0).all() and mf.truth["P"] > 0
            t = mf.truth["threshold_N"]
            sides = np.where(c.id2 >= 0, 2, 1)  # the mean runs over contact sides, as Z counts them
            assert t == pytest.approx(0.1 * np.average(c.f[c.f > t], weights=sides[c.f > t]))
    assert len(shapes) == 1  # one camera view for the whole movie
    save_movie(tmp_path / "m", movie)
    again = load_movie(tmp_path / "m", SPEC)
    assert again is not None and again.phi_c == movie.phi_c and len(again.states) == len(movie.states)
    np.testing.assert_array_equal(again.states[-1].positions, movie.states[-1].positions)
    assert load_movie(tmp_path / "m", SPEC.replace(seed=1)) is None
    # another camera on the saved path: the same states, the force scale follows the fringes
    other = load_movie(tmp_path / "m", SPEC.replace(fringes=8.0, noise=0.02))
    assert other.spec.fringes == 8.0 and other.phi_c == movie.phi_c
    assert other.newton_per_unit == pytest.approx(2 * movie.newton_per_unit, rel=1e-9)
    np.testing.assert_array_equal(other.states[-1].positions, movie.states[-1].positions)


def test_rephotograph_changes_only_the_camera(movie):
    big = rephotograph(movie, radius_px=28.0)
    mf, mf2 = movie_frame(movie, len(movie.states) - 1), movie_frame(big, len(movie.states) - 1)
    assert mf2.fringe.shape[0] > 1.8 * mf.fringe.shape[0]
    np.testing.assert_allclose(mf2.disks.r, 2 * mf.disks.r, rtol=1e-9)
    # the same fringes at the densest frame: the same forces in N are scaled by f_sigma's units
    np.testing.assert_allclose(mf2.truth["Z_nr"], mf.truth["Z_nr"])
    with pytest.raises(ValueError, match="make_movie"):
        rephotograph(movie, seed=3)


@pytest.fixture(scope="module")
def solved(movie):
    from photojax.pipeline.frame import solve_image

    k = int(np.argmin([abs(s.phi - movie.phi_c - 0.01) for s in movie.states]))
    mf = movie_frame(movie, k, min_contacts=3)
    o = mf.optics
    cfg = {"image": {"disk_channel": "gray", "fringe_channel": "gray", "flat_field": "auto"},
           "optics": {"f_sigma": float(o.f_sigma), "m_per_px": float(o.m_per_px), "blur_sigma_px": float(o.blur_sigma_px)},
           "solver": {"newton3": False, "subsample": 2}, "analysis": {"rattler_min_contacts": 3}}
    return mf, cfg, {keep: solve_image(mf.fringe, cfg, disk_image=mf.disk_image, contacts__keep_touching=keep)
                     for keep in (True, False)}


def _matched(mf, res):
    """(true f, fitted f, stderr) of every true contact found (two sides averaged)."""
    from scipy.spatial import cKDTree

    _, idx = cKDTree(mf.disks[["x", "y"]].to_numpy()).query(res.disks[["x", "y"]].to_numpy())
    c = res.contacts
    key = lambda i, j: (min(i, j), max(i, j)) if j >= 0 else (i, -1)
    rec = {}
    for i, j, f, s in zip(idx[c.id1], np.where(c.id2 >= 0, idx[np.maximum(c.id2, 0)], -1), c.f, c.stderr_fn):
        rec.setdefault(key(i, j), []).append((f, s))
    out = [(ft, np.mean([v[0] for v in rec[key(i, j)]]), np.mean([v[1] for v in rec[key(i, j)]]))
           for i, j, ft in zip(mf.contacts.id1, mf.contacts.id2, mf.contacts.f) if key(i, j) in rec]
    return np.array(out).reshape(-1, 3), len(mf.contacts)


def test_touching_contacts_kept_and_Z_counted_with_the_threshold(solved):
    mf, cfg, res = solved
    kept, old = res[True], res[False]
    s = kept.summary
    assert s["z_force_threshold"]["value"] == 0.1 and s["z_force_threshold"]["units"] == "mean"
    assert s["z_force_threshold"]["force_N"] > 0
    assert s["n_contacts"] >= old.summary["n_contacts"]
    m, n_true = _matched(mf, kept)
    assert len(m) >= 0.97 * n_true  # every true contact is in the table, however weak
    ft, f, se = m.T
    t = mf.truth["threshold_N"]
    weak = ft <= 3 * t
    assert weak.sum() >= 3
    # weak contacts: the fitted force is consistent with the truth within its stated interval
    # for most of them (the covariance's stderr holds the noise, not the model's own error of
    # ~2 % of I0, so it is optimistic: 10 of 13 within 3 stderr on this frame), and close to
    # it for all (median 5.0 % of the mean force with numpy 2.4 / scipy 1.17 / jax 0.10, the
    # limit 6 %)
    err = np.abs(f - ft)
    print(f"\nweak contacts: {weak.sum()}, |err| / stderr {np.round(err[weak] / se[weak], 1)}, "
          f"|err| / mean f {np.round(err[weak] / ft.mean(), 3)}")
    assert (err <= 3 * se + 0.02 * ft.mean())[weak].mean() >= 0.7
    assert np.median(err[weak]) <= 0.06 * ft.mean() and err[weak].max() <= 0.25 * ft.mean()
    # Z counts the contacts above the threshold, in the truth and the photograph alike
    assert abs(s["Z"] - mf.truth["Z"]) <= 0.1 * mf.truth["Z"]
    assert abs(s["Z_no_rattlers"] - mf.truth["Z_nr"]) <= 0.1 * mf.truth["Z_nr"]
    assert s["Z_all_contacts"] >= s["Z"]
    assert kept.contacts.counted.dtype == bool
