"""Finite contact width in the fit: the arc phase basis, the refit's recovery of synthetic
finite-width frames, the model selection (off on point-load frames) and the settings."""
import jax.numpy as jnp
import numpy as np
import pytest

from photojax.forward.render import render, render_width
from photojax.forward.stress import ArcLoad, arc_nodes, fringe_force, stress_arc
from photojax.inverse.model import phase_basis, phase_basis_arc
from photojax.inverse.selection import delta_bic, select_contact_width
from photojax.inverse.settings import SolveSettings
from photojax.inverse.solve import fit_forces
from photojax.scene import Optics
from photojax.status import Status
from photojax.synthetic.scenes import random_frame


def test_arc_basis_is_the_forward_model():
    R, fs, m = 40.0, 140.0, 1e-4
    pts = jnp.asarray(np.random.default_rng(0).uniform(-25, 25, (40, 2)))
    beta, mask = jnp.array([0.3, 2.0, 4.0, 0.0]), jnp.array([True, True, True, False])
    np.testing.assert_allclose(np.asarray(phase_basis_arc(pts, R, beta, mask, 0.0, arc_nodes(5))),
                               np.asarray(phase_basis(pts, R, beta, mask)), rtol=1e-12, atol=1e-12)
    a = jnp.array([3.0, 2.0, 4.0, 1.0])
    x = np.array([1.0, 0.5, 0.7, 0.0, 0.2, -0.1, 0.1, 0.0])
    ph = np.asarray(phase_basis_arc(pts, R, beta, mask, a, arc_nodes(6)) @ x)
    F1 = fringe_force(R, fs, m)
    fn, ft = x[:4] * F1, x[4:] * F1
    sxx, syy, sxy = stress_arc(pts, R, np.hypot(fn, ft), np.arctan2(ft, fn), beta, mask, m, ArcLoad(a, nodes=6))
    want = np.stack([2 * np.pi * (sxx - syy) / fs, 4 * np.pi * sxy / fs], -1)
    np.testing.assert_allclose(ph, want, rtol=1e-10, atol=1e-10 * np.abs(want).max())


def test_delta_bic():
    cost0, cost, npix = np.array([50.0, 50.0]), np.array([40.0, 45.0]), np.array([1000, 1000])
    np.testing.assert_allclose(delta_bic(cost, cost0, npix), 2000 * np.log(85.0 / 100.0) + np.log(2000.0))
    assert delta_bic(cost0, cost0, npix) == pytest.approx(np.log(2000.0))  # no gain: the penalty
    assert delta_bic(cost, cost0, np.zeros(2)) == 0.0


def _frame(h, seed=3, n=6):
    rng = np.random.default_rng(seed)
    shape, d, c, f = random_frame(rng, n, radii=(30.0, 36.0), k=(3, 4), fringes=(1.5, 3.0))
    o = Optics()
    if h > 0:
        img = render_width(shape, d, c, f, o, ArcLoad(h * np.asarray(d.radii)[:, None] * np.ones(np.shape(c.mask))),
                           supersample=2)
    else:
        img = render(shape, d, c, f, o, supersample=2)
    return np.asarray(img) + 0.01 * rng.normal(size=shape), (d, c, o), f


def _err(res, c, f):
    m = np.asarray(c.mask)
    return float(np.median(np.abs(np.asarray(res.forces.f)[m] - np.asarray(f.f)[m]) / np.asarray(f.f)[m]))


@pytest.fixture(scope="module")
def width_frame():
    img, scene, f = _frame(0.1)
    s = SolveSettings(contact_width="auto")
    point = fit_forces(img, scene[0], scene[1], scene[2], s)
    return img, scene, f, s, point, select_contact_width(img, scene, s, point)


def test_width_frame_recovered(width_frame):
    """A frame rendered with arcs of half-width 0.1 R: the selection keeps the term, fits h
    and recovers the forces far better than the point loads do."""
    img, (d, c, o), f, s, point, (res, ev, arcs) = width_frame
    hw = np.asarray(arcs.half_width)
    assert ev["used"] and ev["delta_bic"] < -100
    assert abs(ev["half_width_R"] - 0.1) < 0.02
    assert hw.shape == np.shape(c.mask) and np.all(hw[~np.asarray(c.mask)] == 0) and arcs.profile == s.contact_profile
    e_point, e_width = _err(point, c, f), _err(res, c, f)
    assert e_width < 0.006 and e_point > 2 * e_width
    # statuses stay honest: converged where the forces are right, failed where the point-load
    # start was in a wrong basin (one disk of six here; the refit starts from it)
    m = np.asarray(c.mask)
    worst = np.max(np.where(m, np.abs(np.asarray(res.forces.f) - np.asarray(f.f)) / np.where(m, f.f, 1.0), 0.0), 1)
    conv = res.status == Status.CONVERGED
    assert conv.sum() >= 5 and np.all(worst[conv] < 0.01) and np.all(worst[~conv] > 0.1)
    assert np.all(np.abs(res.balance) < 1e-6 * np.max(np.asarray(f.f)))


def test_point_frame_leaves_the_term_off():
    img, scene, f = _frame(0.0, seed=4)
    s = SolveSettings(contact_width="auto")
    point = fit_forces(img, *scene, s)
    res, ev, hw = select_contact_width(img, scene, s, point)
    assert not ev["used"] and ev["delta_bic"] > -s.width_evidence and hw is None
    assert res is point  # unchanged
    assert ev["half_width_R"] < 0.05
    # forced on, the point-load image still fits (h near 0) with the point loads' accuracy
    res_on, ev_on, _ = select_contact_width(img, scene, s.replace(contact_width="on"), point)
    assert ev_on["used"] and _err(res_on, scene[1], f) < max(2 * _err(point, scene[1], f), 0.003)


def test_off_and_settings():
    img, scene, _ = _frame(0.0, seed=5, n=2)
    s = SolveSettings()
    assert s.contact_width == "off"
    point = fit_forces(img, *scene, s)
    res, ev, hw = select_contact_width(img, scene, s, point)
    assert res is point and ev == {"mode": "off", "used": False} and hw is None
    for bad in (dict(contact_width="maybe"), dict(contact_half_width=0.9), dict(contact_width_law="linear")):
        with pytest.raises(ValueError):
            SolveSettings(**bad)


def test_blurred_float32_frame():
    """The refit with camera blur (local model: the basis' spatial derivatives) in float32."""
    rng = np.random.default_rng(6)
    shape, d, c, f = random_frame(rng, 2, radii=(30.0, 32.0), k=3, fringes=2.0)
    o = Optics(blur_sigma_px=0.7)
    a = 0.1 * np.asarray(d.radii)[:, None] * np.ones(np.shape(c.mask))
    img = np.asarray(render_width(shape, d, c, f, o, ArcLoad(a), supersample=2)) + 0.01 * rng.normal(size=shape)
    img = img.astype(np.float32)
    s = SolveSettings(contact_width="on", contact_width_max=0.2)
    point = fit_forces(img, d, c, o, s)
    res, ev, _ = select_contact_width(img, (d, c, o), s, point)
    assert ev["used"] and abs(ev["half_width_R"] - 0.1) < 0.03 and ev["delta_bic"] < 0
    assert np.all(np.isfinite(res.fn)) and np.all(np.isfinite(res.stderr_fn))
    # where the point-load start is in the right basin (disk 0 here; disk 1's is not, and the
    # refit starts from it) the width refit recovers the forces
    m = np.asarray(c.mask)
    worst = lambda r: np.max(np.where(m, np.abs(np.asarray(r.forces.f) - f.f) / np.where(m, f.f, 1.0), 0.0), 1)
    good = worst(point) < 0.05
    assert good.any() and np.all(worst(res)[good] < 0.01) and np.all(worst(res)[good] < worst(point)[good])


def test_rounds_match_one_long_run(width_frame, monkeypatch):
    """The refit's rounds (a few LM steps, then the disks still iterating continue from there,
    in chunks of 8) reach the answer of one uninterrupted run of the same budget."""
    import photojax.inverse.width as W

    img, scene, f, s, point, (res, ev, arcs) = width_frame
    prob = W.width_problem(img, scene, s, point)
    a = np.asarray(arcs.half_width)
    idx = np.arange(prob.plan.n)
    monkeypatch.setattr(W, "ROUND", 2)  # short rounds: every disk here needs 4-6 steps
    rounds = W.solve_at(prob, a, idx, s.max_steps, s)
    assert rounds["iterations"].max() > 2 * W.ROUND  # disks went on for several rounds
    monkeypatch.setattr(W, "ROUND", s.max_steps)
    once = W.solve_at(prob, a, idx, s.max_steps, s)
    np.testing.assert_allclose(rounds["cost"], once["cost"], rtol=1e-6)
    M = prob.B.shape[-1]
    np.testing.assert_allclose(rounds["params"][:, :M], once["params"][:, :M], rtol=1e-4, atol=1e-6)
    # the two variants of one call share the bases and equal two separate calls
    planes, plain = W.solve_variants(prob, a, idx, s.max_steps, s, (2, 0))
    np.testing.assert_allclose(plain["cost"], once["cost"], rtol=1e-6)
    assert np.all(planes["cost"] <= plain["cost"] * (1 + 1e-6))


def test_basis_cache_serves_the_same_bases(width_frame):
    """Within :func:`basis_cache` a chunk's bases are computed once and served again, whole
    or as rows gathered for another chunk; other arcs are computed anew; outside it, nothing
    is kept; a zero budget keeps nothing."""
    import photojax.inverse.width as W

    img, scene, f, s, point, (res, ev, arcs) = width_frame
    prob = W.width_problem(img, scene, s, point)
    a, pad = np.asarray(arcs.half_width), np.arange(prob.plan.n)
    fresh = [np.asarray(x) for x in W.chunk_bases(prob, a, pad, s)]
    with W.basis_cache() as cache:
        first = W.chunk_bases(prob, a, pad, s)
        assert cache.bytes > 0 and W.chunk_bases(prob, a, pad, s) is first
        for x, y in zip(W.chunk_bases(prob, a, pad[[3, 1, 1]], s), fresh):
            np.testing.assert_array_equal(np.asarray(x), y[[3, 1, 1]])
        held = cache.bytes
        half = W.chunk_bases(prob, 0.5 * a, pad, s)
        assert cache.bytes == 2 * held and not np.allclose(np.asarray(half[0]), fresh[0])
        with W.basis_cache() as inner:
            assert inner is cache
    assert W._ACTIVE.get() is None
    with W.basis_cache(budget=0) as empty:
        W.chunk_bases(prob, a, pad, s)
        assert empty.bytes == 0 and not empty.rows
