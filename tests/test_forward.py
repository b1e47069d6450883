"""Forward model: analytic cases, autodiff identities, conventions, padding, batching, dtypes,
gradients and bad input."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import photojax as pj
from photojax.forward.optics import cos_sqrt
from photojax.forward.render import disk_intensity, exclusion_mask
from photojax.scene import Contacts, Disks, Forces, Optics, nullspace_basis, pad_contacts
from photojax.forward.stress import stress, stress_batched
from photojax.synthetic import random_balanced_forces, random_betas

MPP = 0.007 / 160
FS = 140.0


def brazilian_closed_form(x, y, P, R):
    """Textbook Brazilian disk (unit thickness), loads P at (0, +-R) pushing inwards."""
    D = 2 * R
    r1 = x**2 + (R - y) ** 2
    r2 = x**2 + (R + y) ** 2
    c = 2 * P / np.pi
    sxx = -c * (x**2 * (R - y) / r1**2 + x**2 * (R + y) / r2**2 - 1 / D)
    syy = -c * ((R - y) ** 3 / r1**2 + (R + y) ** 3 / r2**2 - 1 / D)
    sxy = c * (x * (R - y) ** 2 / r1**2 - x * (R + y) ** 2 / r2**2)
    return sxx, syy, sxy


def _brazil(K=2):
    beta = jnp.array([np.pi / 2, -np.pi / 2] + [0.0] * (K - 2))
    mask = jnp.array([True, True] + [False] * (K - 2))
    f = jnp.array([1.3, 1.3] + [0.0] * (K - 2))
    return f, jnp.zeros(K), beta, mask


def test_brazilian_disk_closed_form():
    R_px, F = 40.0, 1.3
    f, a, b, m = _brazil()
    rng = np.random.default_rng(0)
    rr = R_px * np.sqrt(rng.uniform(0, 0.95, 400))
    th = rng.uniform(0, 2 * np.pi, 400)
    pts = np.stack([rr * np.cos(th), rr * np.sin(th)], -1)
    # both axes explicitly
    ax = np.linspace(-0.95, 0.95, 41) * R_px
    pts = np.concatenate([pts, [[0.0, 0.0]], np.stack([ax, 0 * ax], -1), np.stack([0 * ax, ax], -1)])
    sxx, syy, sxy = stress(jnp.asarray(pts), R_px, f, a, b, m, MPP, isotropic=True)
    R = R_px * MPP
    ex = brazilian_closed_form(pts[:, 0] * MPP, pts[:, 1] * MPP, F, R)
    scale = F / (np.pi * 2 * R)
    for got, want in zip((sxx, syy, sxy), ex):
        np.testing.assert_allclose(np.asarray(got) / scale, want / scale, rtol=1e-10, atol=1e-10)
    # centre value of sigma1 - sigma2 is 8F/(pi D)
    d = pj.principal_difference(sxx[400], syy[400], sxy[400])
    np.testing.assert_allclose(float(d), 8 * F / (np.pi * 2 * R), rtol=1e-12)
    # along the loaded diameter sxx = 2F/(pi D) (uniform tension); along the other axis the
    # textbook profiles
    on_y = slice(401 + 41, 401 + 82)
    np.testing.assert_allclose(np.asarray(sxx[on_y]), 2 * F / (np.pi * 2 * R), rtol=1e-10)
    on_x = slice(401, 401 + 41)
    x = ax * MPP
    D = 2 * R
    np.testing.assert_allclose(np.asarray(sxx[on_x]), 2 * F / (np.pi * D) * ((D**2 - 4 * x**2) / (D**2 + 4 * x**2)) ** 2,
                               rtol=1e-10)
    np.testing.assert_allclose(np.asarray(syy[on_x]), -2 * F / (np.pi * D) * (4 * D**4 / (D**2 + 4 * x**2) ** 2 - 1),
                               rtol=1e-10)


def _random_balanced(seed, k):
    rng = np.random.default_rng(seed)
    beta = random_betas(rng, k, 0.4)
    mask = np.ones(k, bool)
    fr = random_balanced_forces(rng, beta[None], mask[None], scale=1.0, mu=0.85)
    return jnp.asarray(fr.f[0]), jnp.asarray(fr.alpha[0]), jnp.asarray(beta), jnp.asarray(mask), rng


@pytest.mark.parametrize("seed,k", [(1, 3), (2, 4), (3, 5), (4, 6), (5, 6)])
def test_equilibrium_and_traction_free_rim(seed, k):
    f, a, b, m, rng = _random_balanced(seed, k)
    assert np.max(np.abs(np.tan(np.asarray(a)))) <= 0.85 + 1e-12
    R = 40.0

    def sig(p):
        sxx, syy, sxy = stress(p[None], R, f, a, b, m, MPP, isotropic=True)
        return jnp.array([[sxx[0], sxy[0]], [sxy[0], syy[0]]])

    scale = float(jnp.sum(f)) / (R * MPP)  # N/m
    # divergence (derivatives in px -> per metre)
    for _ in range(30):
        r = R * np.sqrt(rng.uniform(0, 0.9))
        t = rng.uniform(0, 2 * np.pi)
        p = jnp.array([r * np.cos(t), r * np.sin(t)])
        J = jax.jacfwd(sig)(p) / MPP  # (2,2,2): d sigma_ij / d x_k
        div = jnp.array([J[0, 0, 0] + J[0, 1, 1], J[1, 0, 0] + J[1, 1, 1]])
        assert float(jnp.max(jnp.abs(div))) * R * MPP <= 1e-9 * scale
    # traction on the rim away from contacts
    th = np.linspace(0, 2 * np.pi, 361)[:-1]
    dist = np.abs(np.angle(np.exp(1j * (th[:, None] - np.asarray(b)[None]))))
    th = th[dist.min(1) > 0.1]
    n = np.stack([np.cos(th), np.sin(th)], -1)
    sxx, syy, sxy = stress(jnp.asarray(R * n), R, f, a, b, m, MPP, isotropic=True)
    tx = sxx * n[:, 0] + sxy * n[:, 1]
    ty = sxy * n[:, 0] + syy * n[:, 1]
    assert float(jnp.max(jnp.hypot(tx, ty))) <= 1e-9 * scale


def test_convention_direction_and_hand_computed_point():
    contacts, forces = pad_contacts([[0.0]], forces=[[(2.0, 0.0)]])
    v = np.asarray(pj.to_vectors(contacts, forces))[0, 0]
    np.testing.assert_allclose(v, [-2.0, 0.0], atol=1e-15)  # beta=0, alpha=0 pushes towards -x
    # beta = +pi/2 is the bottom of the image (larger row); positive alpha rotates the force
    contacts, forces = pad_contacts([[np.pi / 2]], forces=[[(1.0, 0.3)]])
    v = np.asarray(pj.to_vectors(contacts, forces))[0, 0]
    np.testing.assert_allclose(v, [-np.cos(np.pi / 2 - 0.3), -np.sin(np.pi / 2 - 0.3)], atol=1e-15)
    fn, ft = pj.to_fnft(forces)
    np.testing.assert_allclose([float(fn[0, 0]), float(ft[0, 0])], [np.cos(0.3), np.sin(0.3)])
    # a known three-contact disk: compare one rendered pixel with a hand evaluation of the
    # Flamant sum written directly in image (row, col) terms
    R = 30.0
    cx, cy = 40.0, 35.0
    betas = [np.pi / 2, -np.pi / 2 + 0.7, -np.pi / 2 - 0.7]
    beta = np.array(betas)
    fr = random_balanced_forces(np.random.default_rng(3), beta[None], np.ones((1, 3), bool), scale=0.4)
    contacts, _ = pad_contacts([betas])
    disks = Disks(np.array([[cx, cy]]), np.array([R]))
    optics = Optics(f_sigma=FS, m_per_px=MPP)
    img = np.asarray(pj.render((80, 80), disks, contacts, fr, optics))
    row, col = 52, 45  # a pixel below and right of the centre
    sig = np.zeros((2, 2))
    for k in range(3):
        px = cx + R * np.cos(beta[k])  # column of the contact
        py = cy + R * np.sin(beta[k])  # row of the contact
        d = np.array([col - px, row - py]) * MPP
        c = -np.array([np.cos(beta[k] - fr.alpha[0, k]), np.sin(beta[k] - fr.alpha[0, k])])
        r = np.linalg.norm(d)
        e = d / r  # unit vector from the contact
        sig += -(2 * fr.f[0, k] / np.pi) * (e @ c) / r * np.outer(e, e)
    ds = np.sqrt((sig[0, 0] - sig[1, 1]) ** 2 + 4 * sig[0, 1] ** 2)
    np.testing.assert_allclose(img[row, col], np.sin(np.pi * ds / FS) ** 2, rtol=1e-10)
    assert img[5, 5] == 0.0  # background outside disks


def _scene(K, pad_junk=False):
    f, a, b, m, _ = _random_balanced(7, 4)
    if K > 4:
        extra = K - 4
        junk = 0.37 if pad_junk else 0.0
        f = jnp.concatenate([f, jnp.full(extra, 5.0 * junk)])
        a = jnp.concatenate([a, jnp.full(extra, junk)])
        b = jnp.concatenate([b, jnp.full(extra, 1.0 + junk)])
        m = jnp.concatenate([m, jnp.zeros(extra, bool)])
    return f, a, b, m


def test_padding_invariance_values_and_gradients():
    pts = jnp.asarray(np.random.default_rng(0).uniform(-28, 28, (300, 2)))
    optics = Optics(f_sigma=FS, m_per_px=MPP)

    def loss(f, a, b, m):
        return jnp.sum(disk_intensity(pts, 30.0, f, a, b, m, optics, supersample=2) ** 2)

    f4, a4, b4, m4 = _scene(4)
    f7, a7, b7, m7 = _scene(7, pad_junk=True)
    I4 = disk_intensity(pts, 30.0, f4, a4, b4, m4, optics)
    I7 = disk_intensity(pts, 30.0, f7, a7, b7, m7, optics)
    np.testing.assert_allclose(np.asarray(I4), np.asarray(I7), rtol=0, atol=1e-10)
    g4 = jax.grad(loss, argnums=(0, 1, 2))(f4, a4, b4, m4)
    g7 = jax.grad(loss, argnums=(0, 1, 2))(f7, a7, b7, m7)
    for x4, x7 in zip(g4, g7):
        np.testing.assert_allclose(np.asarray(x7[:4]), np.asarray(x4), rtol=1e-13, atol=1e-13)
        np.testing.assert_array_equal(np.asarray(x7[4:]), 0.0)  # padded entries: exactly zero gradient
    # whole images too
    disks = Disks(np.array([[40.0, 40.0]]), np.array([30.0]))
    mk = lambda f, a, b, m: (Contacts(b[None], m[None], jnp.where(m, -1, -2)[None]), Forces(f[None], a[None]))
    c4, F4 = mk(f4, a4, b4, m4)
    c7, F7 = mk(f7, a7, b7, m7)
    # (summation order may differ inside XLA's fused reductions: equal to round-off)
    np.testing.assert_allclose(np.asarray(pj.render((80, 80), disks, c4, F4, optics)),
                               np.asarray(pj.render((80, 80), disks, c7, F7, optics)), rtol=0, atol=1e-10)


def test_loop_vmap_jit_agree():
    rng = np.random.default_rng(11)
    N, K, P = 5, 6, 200
    beta = np.stack([np.concatenate([random_betas(rng, 4, 0.5), [0, 0]]) for _ in range(N)])
    mask = np.zeros((N, K), bool)
    mask[:, :4] = True
    fr = random_balanced_forces(rng, beta, mask)
    pts = rng.uniform(-30, 30, (N, P, 2))
    R = np.full(N, 35.0)
    loop = [stress(pts[i], R[i], fr.f[i], fr.alpha[i], beta[i], mask[i], MPP) for i in range(N)]
    vm = stress_batched(pts, R, fr.f, fr.alpha, beta, mask, MPP)
    jt = jax.jit(stress_batched)(pts, R, fr.f, fr.alpha, beta, mask, MPP)
    for c in range(3):
        L = np.stack([np.asarray(l[c]) for l in loop])
        np.testing.assert_allclose(np.asarray(vm[c]), L, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(np.asarray(jt[c]), L, rtol=1e-12, atol=1e-9)


def test_float32_matches_float64():
    """Tolerance: |I32 - I64| <= 2e-3 at pixels >= 3 px from every contact, median <= 1e-5."""
    rng = np.random.default_rng(5)
    from photojax.synthetic import grid_of_disks

    shape, disks, contacts, forces = grid_of_disks(rng, 9, radius=30.0, fringes=(1.0, 4.0))
    optics = Optics(f_sigma=FS, m_per_px=MPP)
    i64 = np.asarray(pj.render(shape, disks, contacts, forces, optics, dtype=jnp.float64))
    i32 = np.asarray(pj.render(shape, disks, contacts, forces, optics, dtype=jnp.float32))
    assert i32.dtype == np.float32
    # supersampling and exclusion keep float32 (no float64 promotion by sub-pixel offsets)
    s32 = np.asarray(pj.render(shape, disks, contacts, forces, optics, dtype=jnp.float32, supersample=2,
                               exclusion_px=2.0))
    s64 = np.asarray(pj.render(shape, disks, contacts, forces, optics, dtype=jnp.float64, supersample=2,
                               exclusion_px=2.0))
    assert s32.dtype == np.float32 and np.median(np.abs(s32 - s64)) <= 1e-5
    # distance to the nearest contact
    yy, xx = np.mgrid[: shape[0], : shape[1]]
    far = np.ones(shape, bool)
    for i in range(9):
        for k in np.nonzero(contacts.mask[i])[0]:
            px = disks.centers[i, 0] + 30 * np.cos(contacts.beta[i, k])
            py = disks.centers[i, 1] + 30 * np.sin(contacts.beta[i, k])
            far &= (xx - px) ** 2 + (yy - py) ** 2 >= 9
    err = np.abs(i32.astype(float) - i64)[far]
    assert err.max() <= 2e-3
    assert np.median(err) <= 1e-5


def _fd_check(fun, x, h=1e-6, rtol=1e-5, atol=1e-8):
    g = np.asarray(jax.grad(fun)(x))
    assert np.all(np.isfinite(g))
    x = np.asarray(x, float)
    fd = np.zeros_like(x)
    for i in range(x.size):
        e = np.zeros_like(x)
        e.flat[i] = h
        fd.flat[i] = (float(fun(jnp.asarray(x + e))) - float(fun(jnp.asarray(x - e)))) / (2 * h)
    np.testing.assert_allclose(g, fd, rtol=rtol, atol=atol)
    return g


def test_gradients_vs_finite_differences():
    optics = Optics(f_sigma=FS, m_per_px=MPP)
    f, a, b, m, _ = _random_balanced(21, 4)
    pts = jnp.asarray(np.random.default_rng(1).uniform(-20, 20, (50, 2)))
    w = jnp.asarray(np.random.default_rng(2).normal(size=50))
    I = lambda f_, a_, b_, p_: jnp.sum(w * disk_intensity(p_, 30.0, f_, a_, b_, m, optics))
    # ordinary points: wrt f, alpha, beta and the points
    _fd_check(lambda x: I(x, a, b, pts), f)
    _fd_check(lambda x: I(f, x, b, pts), a)
    _fd_check(lambda x: I(f, a, x, pts), b)
    _fd_check(lambda x: I(f, a, b, x.reshape(-1, 2)), pts.ravel(), h=1e-5, rtol=1e-4)


def test_hard_points_nan_free_and_smooth():
    optics = Optics(f_sigma=FS, m_per_px=MPP)
    R = 30.0
    # sigma1 = sigma2 at the centre of three equal forces at 120 degrees
    b3 = jnp.array([0.0, 2 * np.pi / 3, -2 * np.pi / 3])
    m3 = jnp.ones(3, bool)
    f3 = jnp.full(3, 0.3)
    centre = jnp.zeros((1, 2))
    sxx, syy, sxy = stress(centre, R, f3, jnp.zeros(3), b3, m3, MPP)
    assert abs(float(sxx[0] - syy[0])) < 1e-9 * float(jnp.abs(sxx[0])) and abs(float(sxy[0])) < 1e-9 * float(jnp.abs(sxx[0]))
    Ic = lambda f: disk_intensity(centre, R, f, jnp.zeros(3), b3, m3, optics)[0]
    _fd_check(Ic, f3, h=1e-6, rtol=1e-5, atol=1e-9)
    # gradient wrt the point through sigma1 = sigma2
    Ip = lambda p: disk_intensity(p.reshape(1, 2), R, f3, jnp.zeros(3), b3, m3, optics)[0]
    _fd_check(Ip, jnp.zeros(2), h=1e-4, rtol=1e-4, atol=1e-10)
    # zero force
    Iz = lambda f: jnp.sum(disk_intensity(jnp.array([[3.0, -4.0], [10.0, 2.0]]), R, f, jnp.zeros(3), b3, m3, optics))
    _fd_check(Iz, jnp.zeros(3), h=1e-6, rtol=1e-5, atol=1e-9)
    # exactly at a contact point: finite value and gradient
    at_contact = jnp.array([[R, 0.0]])
    val, grads = jax.value_and_grad(lambda f, a, b, p: disk_intensity(p, R, f, a, b, m3, optics, supersample=2)[0],
                                    argnums=(0, 1, 2, 3))(f3, jnp.zeros(3), b3, at_contact)
    assert np.isfinite(float(val)) and all(np.all(np.isfinite(np.asarray(g))) for g in grads)
    sg = jax.jacfwd(lambda p: jnp.stack(stress(p, R, f3, jnp.zeros(3), b3, m3, MPP, isotropic=True)))(at_contact)
    assert np.all(np.isfinite(np.asarray(sg)))
    # all contacts masked: background, zero gradients
    mz = jnp.zeros(3, bool)
    val, g = jax.value_and_grad(lambda f: jnp.sum(disk_intensity(jnp.array([[1.0, 2.0]]), R, f, jnp.zeros(3), b3, mz,
                                                                 optics)))(f3)
    assert float(val) == 0.0 and np.all(np.asarray(g) == 0.0)
    # smooth optics: derivative of cos(sqrt(x)) at 0 is -1/2, and continuous across the branch
    np.testing.assert_allclose(float(jax.grad(cos_sqrt)(0.0)), -0.5)
    np.testing.assert_allclose(float(cos_sqrt(1e-2 - 1e-15)), float(cos_sqrt(1e-2 + 1e-15)), rtol=1e-14)
    np.testing.assert_allclose(float(jax.grad(cos_sqrt)(1e-2 - 1e-15)), float(jax.grad(cos_sqrt)(1e-2 + 1e-15)), rtol=1e-12)


def test_cos_sqrt_and_fast_cos_match_numpy():
    # the photoelastic law's cosine, on both branches of cos(sqrt(x)) (the series below
    # x = 1e-2, fast_cos above) and over many periods, values and derivatives
    x = np.concatenate([np.linspace(0.0, 2e-2, 401), np.geomspace(2e-2, 4e4, 400)])
    np.testing.assert_allclose(np.asarray(cos_sqrt(jnp.asarray(x))), np.cos(np.sqrt(x)), rtol=0, atol=1e-12)
    xp = x[x > 0]
    d = np.asarray(jax.vmap(jax.grad(cos_sqrt))(jnp.asarray(xp)))
    np.testing.assert_allclose(d, -np.sin(np.sqrt(xp)) / (2 * np.sqrt(xp)), rtol=1e-8, atol=1e-12)


def test_bright_field_is_complement_and_exclusion_and_blur():
    optics = Optics(f_sigma=FS, m_per_px=MPP)
    pts = jnp.asarray(np.random.default_rng(0).uniform(-20, 20, (100, 2)))
    f, a, b, m, _ = _random_balanced(8, 3)
    dark = disk_intensity(pts, 30.0, f, a, b, m, optics)
    bright = disk_intensity(pts, 30.0, f, a, b, m, optics._replace(polariscope="bright"))
    np.testing.assert_allclose(np.asarray(dark + bright), 1.0, atol=1e-12)
    ex = exclusion_mask(jnp.array([[30.0, 0.0], [0.0, 0.0]]), 30.0, jnp.array([0.0]), jnp.array([True]), 3.0)
    assert bool(ex[0]) and not bool(ex[1])
    img = jnp.zeros((21, 21)).at[10, 10].set(1.0)
    bl = pj.gaussian_blur(img, 1.5)
    np.testing.assert_allclose(float(bl.sum()), 1.0, rtol=1e-10)
    yy, xx = np.mgrid[:21, :21]
    var = float(jnp.sum(bl * (xx - 10.0) ** 2))
    np.testing.assert_allclose(var, 1.5**2, rtol=2e-3)


def test_blur_is_differentiable_in_sigma():
    """With a static radius the blur takes a traced sigma: its gradient matches central
    differences, and a traced sigma blurs as a concrete one does."""
    img = jnp.zeros((21, 21)).at[10, 10].set(1.0)
    f = lambda s: pj.gaussian_blur(img, s, 6)[10, 10]
    g = float(jax.grad(f)(1.2))
    h = 1e-3
    np.testing.assert_allclose(g, (float(f(1.2 + h)) - float(f(1.2 - h))) / (2 * h), rtol=1e-3)
    traced = jax.jit(lambda s: pj.gaussian_blur(img, s, 6))(1.5)
    np.testing.assert_allclose(np.asarray(traced), np.asarray(pj.gaussian_blur(img, 1.5)), atol=1e-6)
    with pytest.raises(ValueError, match="radius_px"):
        jax.jit(lambda s: pj.gaussian_blur(img, s))(1.0)


def test_nullspace_dimensions():
    rng = np.random.default_rng(0)
    betas = [[], [0.3], [0.3, 0.3 + np.pi], list(random_betas(rng, 4, 0.5)), list(random_betas(rng, 6, 0.5))]
    c, _ = pad_contacts(betas, K=6)
    B, free = nullspace_basis(c.beta, c.mask)
    assert free.sum(1).tolist() == [0, 0, 1, 5, 9]
    from photojax.scene import balance_matrix

    A = balance_matrix(c.beta, c.mask)
    np.testing.assert_allclose(np.einsum("nij,njm->nim", A, B), 0.0, atol=1e-12)
    for i in range(5):
        Bi = B[i][:, free[i]]
        np.testing.assert_allclose(Bi.T @ Bi, np.eye(Bi.shape[1]), atol=1e-12)
    # two contacts: the one free direction is a pair of equal normal forces along the chord
    np.testing.assert_allclose(np.abs(B[2, [0, 1], 0]), np.sqrt(0.5), atol=1e-12)


@pytest.mark.parametrize("case", ["neg_radius", "shape", "f_sigma", "nan_force", "polariscope", "image_shape"])
def test_bad_input_raises_value_error(case):
    disks = Disks(np.array([[20.0, 20.0]]), np.array([10.0]))
    contacts, forces = pad_contacts([[0.0, np.pi]], forces=[[(0.1, 0.0), (0.1, 0.0)]])
    optics = Optics(f_sigma=FS, m_per_px=MPP)
    shape = (40, 40)
    if case == "neg_radius":
        disks = disks._replace(radii=np.array([-10.0]))
        msg = "radii"
    elif case == "shape":
        disks = Disks(np.array([[20.0, 20.0], [30.0, 30.0]]), np.array([10.0, 5.0]))
        msg = "Contacts has 1 rows"
    elif case == "f_sigma":
        optics = optics._replace(f_sigma=0.0)
        msg = "f_sigma"
    elif case == "nan_force":
        forces = forces._replace(f=np.array([[np.nan, 0.1]]))
        msg = "Forces.f"
    elif case == "polariscope":
        optics = optics._replace(polariscope="grey")
        msg = "polariscope"
    else:
        shape = (0, 40)
        msg = "shape"
    with pytest.raises(ValueError, match=msg):
        pj.render(shape, disks, contacts, forces, optics)


def test_rim_fringe_scale_matches_forward_model():
    from photojax.forward.stress import fringe_force
    from photojax.synthetic import rim_fringes_to_scale

    R = 40.0
    F1 = fringe_force(R, FS, MPP)
    f = rim_fringes_to_scale(10.0, 0.1) * F1
    s = stress(jnp.array([[0.9 * R, 0.0]]), R, jnp.array([f]), jnp.array([0.0]), jnp.array([0.0]), jnp.array([True]), MPP)
    np.testing.assert_allclose(float(pj.principal_difference(*s)[0]) / FS, 10.0, rtol=1e-12)


def test_from_fnft_to_vectors_host_and_device_agree_and_nan_free():
    """from_fnft / to_vectors: NumPy in -> NumPy out, JAX in -> JAX out, the same values;
    zero force (and masked slots) give zeros, with NaN-free gradients on the JAX path."""
    fn = np.array([[0.3, 0.0, -0.2, 0.0]])
    ft = np.array([[0.1, 0.0, 0.0, 0.4]])
    fh = pj.from_fnft(fn, ft)
    fd = pj.from_fnft(jnp.asarray(fn), jnp.asarray(ft))
    assert isinstance(fh.f, np.ndarray) and isinstance(fd.f, jax.Array)
    np.testing.assert_allclose(fh.f, np.asarray(fd.f), rtol=1e-6)
    np.testing.assert_allclose(fh.alpha, np.asarray(fd.alpha), rtol=1e-6, atol=1e-7)
    assert fh.f[0, 1] == 0.0 and fh.alpha[0, 1] == 0.0 and np.all(np.isfinite(fh.alpha))
    g = jax.grad(lambda a: jnp.sum(pj.from_fnft(a, 0.0 * a).f) + jnp.sum(pj.from_fnft(a, a).alpha))(jnp.zeros(3))
    assert np.all(np.isfinite(np.asarray(g)))
    contacts = Contacts(np.array([[0.3, 1.2, 2.5, -1.0]]), np.array([[True, True, True, False]]),
                        np.array([[-1, -1, -1, -2]]))
    vh = pj.to_vectors(contacts, fh)
    vd = pj.to_vectors(Contacts(*(jnp.asarray(a) for a in contacts)), fd)
    assert isinstance(vh, np.ndarray) and isinstance(vd, jax.Array)
    np.testing.assert_allclose(vh, np.asarray(vd), rtol=1e-6, atol=1e-7)
    assert np.all(vh[0, 1] == 0.0) and np.all(vh[0, 3] == 0.0)
