"""Finite contact width in the forward model: the point-load limit, equilibrium identities
(traction-free rim, resultant of the traction across a cut), symmetry, padding, gradients,
the 2-D Hertz law and the rendered image."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from photojax.forward.render import render, render_width
from photojax.forward.stress import (ArcLoad, arc_isotropic_term, arc_nodes, hertz_half_width, isotropic_term,
                                     stress, stress_arc)
from photojax.scene import Contacts, Disks, Forces, Optics, nullspace_basis

MPP = 0.007 / 160
R = 40.0


def _balanced(seed=0, K=4, active=3):
    """A balanced frictional set of ``active`` contacts padded to K (f, alpha, beta, mask)."""
    rng = np.random.default_rng(seed)
    beta = np.zeros(K)
    beta[:active] = np.sort(rng.uniform(0, 2 * np.pi, active)) + np.arange(active) * 0.3
    mask = np.arange(K) < active
    B, _ = nullspace_basis(beta[None], mask[None])
    x = B[0] @ rng.normal(size=B.shape[-1])
    fn, ft = x[:K], x[K:]
    fn = np.where(mask, fn, 0.0)
    # a positive normal load: shift along the null space by the mean normal force direction
    f = np.hypot(fn, ft)
    alpha = np.arctan2(ft, fn)
    return jnp.asarray(f), jnp.asarray(alpha), jnp.asarray(beta), jnp.asarray(mask)


def _disk_points(n=300, rmax=0.9, seed=1):
    rng = np.random.default_rng(seed)
    rr = R * np.sqrt(rng.uniform(0, rmax**2, n))
    th = rng.uniform(0, 2 * np.pi, n)
    return jnp.asarray(np.stack([rr * np.cos(th), rr * np.sin(th)], -1))


@pytest.mark.parametrize("profile", ["hertz", "uniform"])
def test_arc_nodes_normalised_symmetric(profile):
    u, w = arc_nodes(9, profile)
    np.testing.assert_allclose(w.sum(), 1.0, rtol=1e-15)
    np.testing.assert_allclose(u, -u[::-1], atol=1e-15)
    np.testing.assert_allclose(w, w[::-1], rtol=1e-14)
    # second moment of the profile: <s^2> / a^2 = 1/4 (Hertz), 1/3 (uniform)
    np.testing.assert_allclose((w * u**2).sum(), 0.25 if profile == "hertz" else 1.0 / 3.0, rtol=1e-12)


@pytest.mark.parametrize("bad", [dict(n=0), dict(profile="gauss")])
def test_arc_nodes_bad_input(bad):
    with pytest.raises(ValueError):
        arc_nodes(bad.get("n", 4), bad.get("profile", "hertz"))


@pytest.mark.parametrize("isotropic", [False, True])
def test_zero_width_is_the_point_load(isotropic):
    f, al, be, mk = _balanced(2)
    pts = _disk_points()
    s0 = stress(pts, R, f, al, be, mk, MPP, isotropic=isotropic)
    s1 = stress_arc(pts, R, f, al, be, mk, MPP, ArcLoad(0.0, nodes=7), isotropic=isotropic)
    scale = float(jnp.max(jnp.abs(s0[0])))
    for a, b in zip(s0, s1):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=0, atol=1e-13 * scale)
    # a small width converges to the point load as a^2
    d = [float(jnp.max(jnp.abs(stress_arc(pts, R, f, al, be, mk, MPP, ArcLoad(a), isotropic=isotropic)[0] - s0[0]))) for a in (0.2, 0.4)]
    assert 3.5 < d[1] / d[0] < 4.5


@pytest.mark.parametrize("profile", ["hertz", "uniform"])
def test_rim_traction_free_away_from_contacts(profile):
    """A balanced set of arc loads plus the isotropic term is the exact disk solution: the rim
    carries no traction outside the arcs."""
    f, al, be, mk = _balanced(3)
    a = jnp.array([2.0, 3.0, 4.0, 0.0])
    th = np.linspace(0, 2 * np.pi, 720, endpoint=False)
    gap = np.min(np.abs(np.angle(np.exp(1j * (th[:, None] - np.asarray(be)[None, :3])))), 1)
    th = th[gap > 0.4]  # well away from every arc (a / R <= 0.1)
    n = np.stack([np.cos(th), np.sin(th)], -1)
    sxx, syy, sxy = stress_arc(jnp.asarray(R * n), R, f, al, be, mk, MPP, ArcLoad(a, profile, 16), isotropic=True)
    tx = sxx * n[:, 0] + sxy * n[:, 1]
    ty = sxy * n[:, 0] + syy * n[:, 1]
    scale = float(jnp.max(f)) / (np.pi * 2 * R * MPP)
    assert float(jnp.max(jnp.hypot(tx, ty))) < 1e-9 * scale


def _chord_resultant(x0, f, al, be, mk, arc):
    """``int (sxx, sxy) dy`` (N) across the chord ``x = x0``."""
    h = np.sqrt(R * R - x0 * x0)
    u, w = np.polynomial.legendre.leggauss(400)
    y = h * u
    pts = jnp.asarray(np.stack([np.full_like(y, x0), y], -1))
    sxx, _, sxy = stress_arc(pts, R, f, al, be, mk, MPP, arc, isotropic=True)
    return np.array([np.sum(w * np.asarray(sxx)), np.sum(w * np.asarray(sxy))]) * h * MPP


def test_traction_resultant_equals_applied_force():
    """The traction across a chord balances the contact forces on one side of it."""
    f, al, be, mk = _balanced(4)
    arc = ArcLoad(jnp.array([3.0, 2.0, 4.0, 0.0]), "hertz", 16)
    bx = R * np.cos(np.asarray(be)[:3])
    for x0 in (-0.5 * R, 0.0, 0.45 * R):
        right = np.asarray(mk)[:3] & (bx > x0)
        if not right.any() or right.all():
            continue
        bb, aa, ff = (np.asarray(v)[:3][right] for v in (be, al, f))
        F = -np.array([np.sum(ff * np.cos(bb - aa)), np.sum(ff * np.sin(bb - aa))])
        assert np.min(np.abs(bx - x0)) > 6.0  # the chord passes well clear of the arcs
        np.testing.assert_allclose(_chord_resultant(x0, f, al, be, mk, arc), F, rtol=0, atol=1e-8 * np.max(np.abs(F)))


def test_brazilian_width_symmetric():
    f = jnp.array([1.3, 1.3])
    al, be, mk = jnp.zeros(2), jnp.array([np.pi / 2, -np.pi / 2]), jnp.array([True, True])
    arc = ArcLoad(5.0)
    p = _disk_points(100)
    s = stress_arc(p, R, f, al, be, mk, MPP, arc, isotropic=True)
    for flip, sign in (((-1, 1), -1), ((1, -1), -1)):
        q = stress_arc(p * jnp.array(flip), R, f, al, be, mk, MPP, arc, isotropic=True)
        np.testing.assert_allclose(np.asarray(q[0]), np.asarray(s[0]), rtol=1e-10, atol=1e-6)
        np.testing.assert_allclose(np.asarray(q[1]), np.asarray(s[1]), rtol=1e-10, atol=1e-6)
        np.testing.assert_allclose(np.asarray(q[2]), sign * np.asarray(s[2]), rtol=1e-10, atol=1e-6)
    # the width lowers the peak stress next to the contact and leaves the far field
    near = jnp.array([[0.0, R - 2.0]])
    far = jnp.array([[0.0, 0.0]])
    pk = lambda a, x: float(stress_arc(x, R, f, al, be, mk, MPP, ArcLoad(a), isotropic=True)[1][0])
    assert abs(pk(5.0, near)) < 0.7 * abs(pk(0.0, near))
    np.testing.assert_allclose(pk(5.0, far), pk(0.0, far), rtol=(5.0 / R) ** 2)  # O((a / R)^2)


def test_isotropic_term_limit():
    f, al, _, mk = _balanced(5)
    np.testing.assert_allclose(float(arc_isotropic_term(R, f, al, mk, MPP, 0.0, arc_nodes(5))),
                               float(isotropic_term(R, f, al, mk, MPP)), rtol=1e-14)


def test_padding_and_gradients():
    """Padded contacts change nothing, values or gradients; gradients are finite at a = 0."""
    f, al, be, mk = _balanced(6)
    pts = _disk_points(20)
    g_f = jnp.where(mk, f, 7.0)  # garbage in the padded slot
    g_a = jnp.where(mk, al, 3.0)
    loss = jax.jit(lambda f_, al_, a_: jnp.sum(stress_arc(pts, R, f_, al_, be, mk, MPP, ArcLoad(a_, nodes=4))[0] ** 2))
    for a in (jnp.zeros(4), jnp.array([1.0, 2.0, 3.0, 5.0])):
        np.testing.assert_allclose(float(loss(g_f, g_a, a)), float(loss(f, al, a)), rtol=1e-14)
        grads = jax.jit(jax.grad(loss, argnums=(0, 1, 2)))(g_f, g_a, a)
        for g in grads:
            assert np.all(np.isfinite(np.asarray(g)))
            assert float(g[3]) == 0.0  # the padded slot
    ga = jax.jit(jax.grad(loss, argnums=2))(f, al, jnp.array([1.0, 2.0, 3.0, 0.0]))
    assert np.all(np.asarray(ga[:3]) != 0.0)


def test_hertz_half_width():
    # a = sqrt(4 F R* / (pi E* t)): 10 N, R* = 5 mm, E* = 2 MPa, t = 3 mm -> 1.457 mm
    a = float(hertz_half_width(10.0, 5e-3, 2e6, 3e-3))
    np.testing.assert_allclose(a, np.sqrt(4 * 10.0 * 5e-3 / (np.pi * 2e6 * 3e-3)), rtol=1e-14)
    f = jnp.array([0.0, -1.0, 2.0])
    assert np.asarray(hertz_half_width(f, 5e-3, 2e6, 3e-3))[:2].tolist() == [0.0, 0.0]
    g = jax.grad(lambda f_: jnp.sum(hertz_half_width(f_, 5e-3, 2e6, 3e-3)))(f)
    assert np.all(np.isfinite(np.asarray(g))) and float(g[0]) == 0.0


def _scene():
    disks = Disks(jnp.array([[40.0, 42.0], [125.0, 40.0]]), jnp.array([36.0, 38.0]))
    f = jnp.array([[0.5, 0.5, 0.0], [0.4, 0.4, 0.0]])  # 2-3 fringes at the centres
    beta = jnp.array([[0.2, 0.2 + np.pi, 0.0], [1.0, 1.0 + np.pi, 0.0]])
    mask = jnp.array([[True, True, False], [True, True, False]])
    contacts = Contacts(beta, mask, jnp.full((2, 3), -1))
    return disks, contacts, Forces(f, jnp.zeros((2, 3))), Optics(f_sigma=140.0, m_per_px=MPP, I0=1.0)


def test_render_width_limit_and_effect():
    disks, contacts, forces, optics = _scene()
    shape = (84, 170)
    img0 = np.asarray(render(shape, disks, contacts, forces, optics))
    img1 = np.asarray(render_width(shape, disks, contacts, forces, optics, ArcLoad(0.0, nodes=5)))
    np.testing.assert_allclose(img1, img0, atol=1e-10)
    a = jnp.array([[4.0, 4.0, 9.0], [3.0, 3.0, 9.0]])
    img2 = np.asarray(render_width(shape, disks, contacts, forces, optics, ArcLoad(a)))
    assert np.all(np.isfinite(img2)) and np.abs(img2 - img0).max() > 0.1
    # far from the contacts the images agree (the width is a near-field effect)
    yy, xx = np.mgrid[:84, :170]
    centre = np.hypot(xx - 40.0, yy - 42.0) < 8
    near = np.min([np.hypot(xx - 40.0 - 36.0 * np.cos(b), yy - 42.0 - 36.0 * np.sin(b)) for b in (0.2, 0.2 + np.pi)],
                  0) < 6
    assert np.abs(img2 - img0)[centre].max() < 0.25 * np.abs(img2 - img0)[near].max()
    img32 = np.asarray(render_width(shape, disks, contacts, forces, optics, ArcLoad(a), dtype=jnp.float32))
    assert img32.dtype == np.float32 and np.abs(img32 - img2).max() < 1e-3


@pytest.mark.parametrize("bad", [-1.0, np.nan])
def test_render_width_bad_input(bad):
    disks, contacts, forces, optics = _scene()
    with pytest.raises(ValueError, match="half_width"):
        render_width((84, 170), disks, contacts, forces, optics, ArcLoad(bad))
    with pytest.raises(TypeError):
        render_width((84, 170), disks, contacts, forces, optics, 3.0)
