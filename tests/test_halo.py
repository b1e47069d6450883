"""The residual-stress halo term of the force fit (photojax.inverse.halo): the phase column
against the stress field, padding and gradients, recovery of synthetic halo frames, and the
selection leaving it off on point-load frames."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from photojax import synthetic
from photojax.forward.render import render
from photojax.forward.stress import residual_halo
from photojax.inverse import fit_forces
from photojax.inverse.halo import halo_column, select_halo
from photojax.inverse.settings import SolveSettings
from photojax.scene import Optics

OPT = Optics()


def test_halo_column_is_the_residual_halo_phase():
    # a rho^p (cos 2 psi, sin 2 psi) = 2 pi / f_sigma (sxx - syy, 2 sxy) with a = 2 pi K p / f_sigma
    rng = np.random.default_rng(0)
    R, K, p = 37.0, 3.1, 4.5
    pts = jnp.asarray(rng.uniform(-R, R, (200, 2)))
    sxx, syy, sxy = residual_halo(pts, R, K, p)
    want = 2 * np.pi / OPT.f_sigma * np.stack([sxx - syy, 2 * sxy], -1)
    a = 2 * np.pi * K * p / OPT.f_sigma
    np.testing.assert_allclose(a * np.asarray(halo_column(pts, R, p)), want, rtol=1e-10, atol=1e-14)


def test_halo_column_finite_at_the_centre_with_gradients():
    pts = jnp.zeros((3, 2)).at[1].set(jnp.array([5.0, -2.0]))
    f = lambda q: jnp.sum(halo_column(q, 20.0, 3.0) ** 2)
    g = jax.grad(f)(pts)
    assert np.all(np.isfinite(np.asarray(halo_column(pts, 20.0, 3.0)))) and np.all(np.isfinite(np.asarray(g)))
    assert np.all(np.asarray(halo_column(pts, 20.0, 3.0))[0] == 0.0)
    # d/dp of the column finite too (the exponent is searched, never differentiated, but stays clean)
    assert np.isfinite(float(jax.grad(lambda p: jnp.sum(halo_column(pts, 20.0, p)))(3.0)))


def test_render_halo_zero_is_the_point_load_image():
    rng = np.random.default_rng(1)
    shape, disks, contacts, forces = synthetic.random_frame(rng, 4, radii=(30.0, 30.0), k=(3, 4), fringes=(1.0, 2.0))
    a = np.asarray(render(shape, disks, contacts, forces, OPT))
    b = np.asarray(render(shape, disks, contacts, forces, OPT, halo=(0.0, 4.0)))
    np.testing.assert_allclose(a, b, atol=1e-12)
    with pytest.raises(ValueError, match="p > 0"):
        render(shape, disks, contacts, forces, OPT, halo=(1.0, 0.0))


def _halo_frame(seed, K_fringes, p=5.0, n=8):
    """A frame of n disks (R 40 px, 3-5 contacts, 1.5-4 fringe loads, noise 0.02) with a halo
    per disk: ``K = K_fringes f_sigma`` times a factor in [0.5, 1.5] (0: point loads)."""
    rng = np.random.default_rng(seed)
    shape, disks, contacts, forces = synthetic.random_frame(rng, n, radii=(40.0, 40.0), k=(3, 5),
                                                            fringes=(1.5, 4.0), K=5)
    K = K_fringes * OPT.f_sigma * rng.uniform(0.5, 1.5, n)
    img = np.asarray(render(shape, disks, contacts, forces, OPT, halo=(K, p) if K_fringes else None))
    return img + rng.normal(0, 0.02, shape), disks, contacts, forces, K


def _median_err(res, forces, contacts):
    m = np.asarray(contacts.mask)
    return float(np.median(np.abs(res.forces.f - forces.f)[m] / forces.f[m]))


@pytest.mark.parametrize("K_fringes", [0.03, 0.1])
def test_halo_frames_recovered_with_the_term(K_fringes):
    # halos of 0.15-0.7 fringes at the rim (a = 2 pi K p / f_sigma): the point-load model is
    # off by 0.5-6 %; with the term, within 0.1 % (median), the exponent found, and no disk
    # reported converged while off
    img, disks, contacts, forces, K = _halo_frame(3, K_fringes)
    st = SolveSettings(halo="auto")
    point = fit_forces(img, disks, contacts, OPT, st)
    res, ev, halo = select_halo(img, (disks, contacts, OPT), st, point)
    e0, e1 = _median_err(point, forces, contacts), _median_err(res, forces, contacts)
    print(f"\nhalo K = {K_fringes} f_sigma: median |F| error point-load {e0:.4f}, with the halo {e1:.5f}; {ev}")
    assert e0 > 0.004 and e1 < 0.001
    assert ev["used"] and ev["p"] == 5.0 and halo is not None
    conv = res.status == 0
    assert conv.sum() >= 5
    np.testing.assert_allclose(halo[0][conv], K[conv], rtol=0.02)
    m = np.asarray(contacts.mask)
    per_disk = np.array([np.max(np.abs(res.forces.f - forces.f)[i][m[i]] / forces.f[i][m[i]]) for i in range(len(K))])
    assert not np.any(conv & (per_disk > 0.1))


@pytest.mark.parametrize("seed", range(6))
def test_halo_selection_leaves_point_load_frames_alone(seed):
    img, disks, contacts, forces, _ = _halo_frame(100 + seed, 0.0, n=6)
    st = SolveSettings(halo="auto")
    point = fit_forces(img, disks, contacts, OPT, st)
    res, ev, halo = select_halo(img, (disks, contacts, OPT), st, point)
    assert not ev["used"] and halo is None and res is point, ev


def test_halo_with_the_illumination_planes():
    """A frame with halos (0.05 f_sigma) under a lighting gradient (brightness 0.7 to 1.3
    across it): the planes are selected first, then the halo refit carries them, and the
    two terms together recover the forces (each alone does not)."""
    from photojax.inverse.illumination import select_illumination

    img, disks, contacts, forces, K = _halo_frame(3, 0.05)
    H, W = img.shape
    yy, xx = np.mgrid[0:H, 0:W]
    light = 1.0 + 1.2 * (xx - W / 2) / W + 0.6 * (yy - H / 2) / H
    lit = img * light
    st = SolveSettings(halo="auto", illumination="auto")
    scene = (disks, contacts, OPT)
    point = fit_forces(lit, disks, contacts, OPT, st)
    planes, ev_p = select_illumination(lit, scene, st, point)
    res, ev, halo = select_halo(lit, scene, st, planes)
    e = [_median_err(r, forces, contacts) for r in (point, planes, res)]
    print(f"\nhalo + lighting: median |F| error point {e[0]:.4f}, planes {e[1]:.4f}, planes + halo {e[2]:.5f}; {ev_p}; {ev}")
    assert ev_p["used"] and ev["used"] and halo is not None
    assert res.illumination is not None and res.illumination.shape == (len(K), 2)
    g = res.illumination
    assert np.all(g[:, 0] > 0) and np.all(g[:, 1] > 0)  # brighter to the right and down
    assert e[2] < 0.005 and e[1] > 3 * e[2]
    # the pipeline's sequence, whose refits share their phase bases: the same answer
    from photojax.pipeline.refit import model_terms

    shared, (_, _, ev_ps, ev_s, _) = model_terms(lit, scene, st, point, None)
    assert ev_ps["used"] and ev_s["used"] and ev_s["p"] == ev["p"]
    np.testing.assert_allclose(shared.fn, res.fn, rtol=1e-9, atol=1e-12)
    # halo-only, without the planes, on the same lit frame: far worse
    res_h, ev_h, _ = select_halo(lit, scene, st, point)
    assert _median_err(res_h, forces, contacts) > 2 * e[2]
