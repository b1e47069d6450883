"""The illumination planes: the model term (padding, gradients), recovery of frames under a strong
lighting gradient, the selection leaving the term off on evenly lit point-load frames, settings."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from photojax.forward.render import render
from photojax.inverse.illumination import illuminated, select_illumination
from photojax.inverse.model import ModelSpec, plane_gradient
from photojax.inverse.model import model_intensity as _model_intensity
from photojax.inverse.model import residual as _residual
from photojax.inverse.settings import SolveSettings
from photojax.inverse.solve import fit_forces
from photojax.scene import Optics
from photojax.synthetic.scenes import random_frame


model_intensity = jax.jit(_model_intensity, static_argnums=0)
residual = jax.jit(_residual, static_argnums=0)


def _args(P=60, M=5, pad=0, seed=0):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-0.9, 0.9, (P, 2))
    S = rng.normal(size=(P, 2, M))
    y = rng.uniform(0, 1, P)
    if pad:  # padded slots: arbitrary values, not fitted
        xy, S, y = (np.concatenate([a, 5 * rng.normal(size=(pad,) + a.shape[1:])]) for a in (xy, S, y))
    w = np.arange(P + pad) < P
    d = dict(S=S, Sx=0.1 * S, Sy=-0.2 * S, y=y, w=w, xy=xy, inside=np.ones(P + pad, bool), sat=np.inf)
    return {k: jnp.asarray(v) for k, v in d.items()}


@pytest.mark.parametrize("blur", [0.0, 0.8])
def test_plane_term_padding_and_gradients(blur):
    spec0 = ModelSpec(True, blur, 0, False)
    theta = jnp.asarray(np.random.default_rng(1).normal(size=5) * 0.5)
    p0 = jnp.concatenate([theta, jnp.array([0.9, 0.05])])
    for illum in (2, 4):
        spec = spec0._replace(illum=illum)
        a, ap = _args(), _args(pad=13)
        # zero planes: the scalar model exactly
        pz = jnp.concatenate([p0, jnp.zeros(illum)])
        np.testing.assert_allclose(model_intensity(spec, pz, a), model_intensity(spec0, p0, a), rtol=1e-14)
        # the plane: I0 (1 + g . u) s2 + bg (+ b . u)
        q = jnp.array([0.3, -0.2, 0.02, -0.01])[:illum]
        p = jnp.concatenate([p0, q])
        m0 = model_intensity(spec0, p0, a)
        u = a["xy"]
        gx, gy = np.asarray(plane_gradient(q[:2], spec.gmax))
        assert np.hypot(gx, gy) < spec.gmax and np.allclose([gx, gy], spec.gmax * np.array([0.3, -0.2]), rtol=0.1)
        want = (m0 - 0.05) * (1 + gx * u[:, 0] + gy * u[:, 1]) + 0.05
        if illum == 4:
            want = want + 0.02 * u[:, 0] - 0.01 * u[:, 1]
        np.testing.assert_allclose(model_intensity(spec, p, a), want, rtol=1e-12)
        # padded slots change nothing: residuals, cost and gradient
        r, v = residual(spec, p, a)
        rp, vp = residual(spec, p, ap)
        np.testing.assert_allclose(rp[:60], r, rtol=1e-14)
        assert np.all(np.asarray(rp)[60:] == 0) and not np.asarray(vp)[60:].any()
        cost = lambda q, args: 0.5 * jnp.sum(residual(spec, q, args)[0] ** 2)
        gr, grp = jax.jit(jax.grad(cost))(p, a), jax.jit(jax.grad(cost))(p, ap)
        assert np.all(np.isfinite(gr)) and np.abs(gr[-illum:]).max() > 0
        np.testing.assert_allclose(grp, gr, rtol=1e-12, atol=1e-14)
        # finite at zero stress (the blur model's |grad phi|^2 at phi = 0)
        q = jnp.concatenate([jnp.zeros(5), p[5:]])
        assert np.all(np.isfinite(jax.jit(jax.jacfwd(lambda t: residual(spec, t, a)[0]))(q)))


def _lit_frame(seed, strength, n=6, fringes=(0.3, 1.0)):
    """A frame lit by a strong linear gradient across the image (a relative brightness change of
    ``strength`` across its width, half that across its height), 2 x 2 sub-pixel rendering."""
    rng = np.random.default_rng(seed)
    shape, d, c, f = random_frame(rng, n, radii=(30.0, 36.0), k=(3, 4), fringes=fringes)
    o = Optics()
    H, W = shape
    yy, xx = np.mgrid[0:H, 0:W]
    light = 1.0 + strength * (xx - W / 2) / W + 0.5 * strength * (yy - H / 2) / H
    img = np.asarray(render(shape, d, c, f, o, supersample=2)) * light + 0.01 * rng.normal(size=shape)
    return img, (d, c, o), f


def _err(res, c, f):
    m = np.asarray(c.mask)
    return float(np.median(np.abs(np.asarray(res.forces.f)[m] - np.asarray(f.f)[m]) / np.asarray(f.f)[m]))


def test_lit_frame_recovered():
    """Brightness changing by 0.4 to 1.6 across the frame (fitted planes up to 0.4 per R):
    'auto' keeps the planes and the forces come back within 0.5 % (median), the scalar-I0 fit
    is several times worse on the same frame."""
    img, scene, f = _lit_frame(1, 1.2)
    # no rescue / retry rounds: the scalar-I0 fit misfits every disk here (faster, same answer)
    s = SolveSettings(illumination="auto", rescue=0, neighbour_rescue=0, retry_exclusion=())
    point = fit_forces(img, *scene, s)
    res, ev = select_illumination(img, scene, s, point)
    e_point, e_plane = _err(point, scene[1], f), _err(res, scene[1], f)
    print(f"\nlit frame: median |F| error scalar I0 {100 * e_point:.3f} %, planes {100 * e_plane:.3f} %; {ev}")
    assert ev["used"] and ev["delta_bic"] < -1000 and ev["rss_ratio"] < 0.5
    assert e_plane < 0.005 and e_point > 3 * e_plane
    g = res.illumination
    assert g.shape == (6, 2) and np.all(np.isfinite(g)) and 0.1 < ev["median_gradient"] < 0.5
    assert np.all(np.hypot(g[:, 0], g[:, 1]) < s.illumination_max_gradient)
    # the brightness grows to the right and down: every disk's fitted plane says so
    assert np.all(g[:, 0] > 0) and np.all(g[:, 1] > 0)
    assert np.all(res.status == 0)
    # the rendered fit with the planes follows the photograph better than without
    d = scene[0]
    fit_img = np.asarray(render(img.shape, d, scene[1], res.forces, scene[2], I0=res.I0, background=res.background))
    lit = illuminated(fit_img, d, res.background, g)
    H, W = img.shape
    yy, xx = np.mgrid[0:H, 0:W]
    c, r = np.asarray(d.centers), np.asarray(d.radii)
    inside = np.any((xx[..., None] - c[:, 0]) ** 2 + (yy[..., None] - c[:, 1]) ** 2 < (0.6 * r) ** 2, -1)
    assert np.std((lit - img)[inside]) < 0.5 * np.std((fit_img - img)[inside])


def test_plain_frames_leave_the_term_off():
    """Evenly lit point-load frames (1.5-4 rim fringes, 2 x 2 sub-pixel rendering): 'auto'
    keeps the scalar brightness on at least 19 of 20 frames; where it is off the fit is the
    point-load fit itself, and the forced planes change the accuracy little."""
    s = SolveSettings(illumination="auto")
    used, e0, e1 = [], [], []
    for seed in range(20):
        rng = np.random.default_rng(100 + seed)
        shape, d, c, f = random_frame(rng, 4, radii=(30.0, 36.0), k=(3, 4), fringes=(1.5, 4.0))
        o = Optics()
        img = np.asarray(render(shape, d, c, f, o, supersample=2)) + 0.01 * rng.normal(size=shape)
        point = fit_forces(img, d, c, o, s, init=f, warm=np.ones(4, bool))  # LM from the truth: fast
        res, ev = select_illumination(img, (d, c, o), s, point)
        used.append(ev["used"])
        assert ev["used"] or res is point
        forced, _ = select_illumination(img, (d, c, o), s.replace(illumination="plane"), point)
        e0.append(_err(point, c, f)), e1.append(_err(forced, c, f))
    print(f"\nplain frames: planes kept on {sum(used)} of 20; median error off {100 * np.median(e0):.4f} %, "
          f"forced {100 * np.median(e1):.4f} %")
    assert sum(used) <= 1
    assert np.median(e1) < 1.5 * np.median(e0) + 1e-4


def test_off_and_settings():
    img, scene, f = _lit_frame(2, 0.5, n=3)
    s = SolveSettings()
    assert s.illumination == "off" and not s.illumination_background
    point = fit_forces(img, *scene, s, init=f, warm=np.ones(3, bool))
    res, ev = select_illumination(img, scene, s, point)
    assert res is point and ev == {"mode": "off", "used": False} and point.illumination is None
    res4, ev4 = select_illumination(img, scene, s.replace(illumination="plane", illumination_background=True), point)
    assert ev4["used"] and ev4["parameters"] == 4 and res4.illumination.shape == (3, 4)
    assert np.all(np.isfinite(res4.illumination))
    with pytest.raises(ValueError):
        SolveSettings(illumination="quadratic")
    with pytest.raises(ValueError):
        SolveSettings(illumination_evidence=-1.0)
    with pytest.raises(ValueError):
        SolveSettings(illumination_max_gradient=1.0)  # the brightness would reach 0 at the rim
