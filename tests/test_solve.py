"""Force inversion (issue 3): recovery of synthetic forces from the automatic initial guess.

Scenes are rendered with photojax's forward model; noise 0.02 I0 unless stated. Loads are
counted as in the issue: "N fringes" = fringe order at 0.1 R from the rim produced by the
disk's mean contact force (Flamant, ``synthetic.rim_fringes_to_scale``), so <= 4 fringes is
a mean force <= 0.8 fringe-force units and 8-12 fringes is 1.6-2.4 units.

Error metrics: ``|F| error`` = |f_fit - f_true| / f_true per contact; for the weak-force case
the error is relative to the disk's mean force (a relative error on a near-zero force says
nothing). Many disks are fitted per call; shapes are shared so jit caches are reused.
"""
import jax.numpy as jnp
import numpy as np
import pytest

from photojax import scene, synthetic
from photojax.inverse.lsq import Status
from photojax.forward.render import render
from photojax.inverse.settings import SolveSettings
from photojax.inverse.solve import contact_table, fit_forces

OPT = scene.Optics()
SIG = 0.02
RAD = (33.0, 36.0)  # hard cases: one pixel-count bucket -> one compile per configuration
s_lo, s_hi = synthetic.rim_fringes_to_scale(1.5), synthetic.rim_fringes_to_scale(4.0)  # moderate
h_lo, h_hi = synthetic.rim_fringes_to_scale(8.0), synthetic.rim_fringes_to_scale(12.0)  # high


def _image(rng, shape, disks, contacts, forces, optics=OPT, noise=SIG, I0=None, background=None):
    img = np.asarray(render(shape, disks, contacts, forces, optics, I0=I0, background=background))
    return img + rng.normal(0.0, noise, img.shape)


def _errors(res, forces, contacts):
    m = np.asarray(contacts.mask)
    f = np.asarray(forces.f)
    rel = np.abs(res.forces.f - f)[m] / f[m]
    da = np.abs(np.angle(np.exp(1j * (res.forces.alpha - forces.alpha))))[m]
    mean = np.array([f[i][m[i]].mean() if m[i].any() else 1.0 for i in range(len(f))])
    vs_mean = (np.abs(res.forces.f - f) / mean[:, None])[m]
    return rel, da, vs_mean


def _no_nan(res):
    for a in (res.forces.f, res.forces.alpha, res.fn, res.ft, res.stderr_fn, res.stderr_ft, res.rms, res.I0,
              res.background, res.cost):
        assert np.all(np.isfinite(a))


def _hard(seed, n=8, **kw):
    rng = np.random.default_rng(seed)
    kw.setdefault("radii", RAD)
    kw.setdefault("k", (3, 6))
    kw.setdefault("fringes", (s_lo, s_hi))
    shape, disks, contacts, forces = synthetic.random_frame(rng, n, K=6, **kw)
    return rng, shape, disks, contacts, forces


# --------------------------------------------------------------------------- statistics


@pytest.fixture(scope="module")
def moderate():
    rng = np.random.default_rng(0)
    shape, disks, contacts, forces = synthetic.random_frame(rng, 64, radii=(30.0, 60.0), k=(2, 6),
                                                            fringes=(s_lo, s_hi), K=6)
    img = _image(rng, shape, disks, contacts, forces)
    return img, disks, contacts, forces, fit_forces(img, disks, contacts, OPT)


def test_moderate_loads(moderate):
    img, disks, contacts, forces, res = moderate
    rel, da, _ = _errors(res, forces, contacts)
    _no_nan(res)
    assert np.median(rel) <= 0.005
    assert np.percentile(rel, 95) <= 0.02
    assert np.median(da) <= 0.01
    assert np.mean(res.status == Status.CONVERGED) >= 0.98
    # balance is exact by construction
    assert np.abs(res.balance).max() <= 1e-9 * np.abs(res.fn).max()
    # uncertainties: finite, positive on real contacts and of the right size
    m = contacts.mask
    fn_t, ft_t = scene.to_fnft(forces)
    z = (res.fn - fn_t)[m] / res.stderr_fn[m]
    assert np.all(res.stderr_fn[m] > 0)
    assert 0.3 < np.median(np.abs(z)) / 0.674 < 3.0


def test_stderr_zscore_independent(moderate):
    # the standard errors have the scale of the actual errors: the z-scores of the ~240
    # contacts have unit spread (a sqrt(2) error in the stderr moves it to 0.7 or 1.4)
    img, disks, contacts, forces, res = moderate
    m = np.asarray(contacts.mask)
    fn_t, ft_t = scene.to_fnft(forces)
    assert m.sum() >= 200
    for fit, truth, se in ((res.fn, fn_t, res.stderr_fn), (res.ft, ft_t, res.stderr_ft)):
        z = (fit - truth)[m] / se[m]
        assert 0.75 <= np.std(z) <= 1.33, np.std(z)
        assert abs(np.mean(z)) < 0.25, np.mean(z)


def test_answer_independent_of_batch(moderate):
    img, disks, contacts, forces, res = moderate
    sel = np.array([3, 10, 11, 40])
    sub = lambda t: type(t)(*[np.asarray(a)[sel] for a in t])
    r2 = fit_forces(img, sub(disks), sub(contacts), OPT)
    # identical up to the solver tolerance (the batch only changes padding / summation order)
    scale = np.abs(res.fn).max()
    assert np.allclose(r2.fn, res.fn[sel], rtol=1e-4, atol=1e-6 * scale)
    assert np.allclose(r2.ft, res.ft[sel], rtol=1e-4, atol=1e-6 * scale)


def test_high_loads():
    rng = np.random.default_rng(1)
    shape, disks, contacts, forces = synthetic.random_frame(rng, 40, radii=(30.0, 45.0), k=(2, 6),
                                                            fringes=(h_lo, h_hi), K=6)
    img = _image(rng, shape, disks, contacts, forces)
    res = fit_forces(img, disks, contacts, OPT)
    _no_nan(res)
    rel, da, vs_mean = _errors(res, forces, contacts)
    assert np.median(rel) <= 0.01
    ok = res.status == Status.CONVERGED
    assert ok.mean() >= 0.7
    # never silently wrong: every disk with a wrong answer is flagged
    m = np.asarray(contacts.mask)
    worst = np.array([(np.abs(res.forces.f[i] - forces.f[i]) / forces.f[i][m[i]].mean())[m[i]].max()
                      for i in range(len(m))])
    assert np.all(worst[ok] <= 0.05)


# --------------------------------------------------------------------------- hard cases


def test_two_contacts_only():
    rng, shape, disks, contacts, forces = _hard(10, k=2)
    res = fit_forces(_image(rng, shape, disks, contacts, forces), disks, contacts, OPT)
    rel, da, _ = _errors(res, forces, contacts)
    _no_nan(res)
    assert np.all(res.status == Status.CONVERGED)
    assert np.median(rel) <= 0.005 and np.median(da) <= 0.01
    # K = 2 has one free parameter: the two forces are equal and opposite
    assert np.allclose(res.forces.f[:, 0], res.forces.f[:, 1], rtol=1e-9)


def _close_pair(rng, k):
    for _ in range(1000):
        b = synthetic.random_betas(rng, k - 1, 0.6)
        b = np.concatenate([b, [b[0] + 0.3]])
        d = np.abs(np.angle(np.exp(1j * (b[:, None] - b[None]))))
        if np.sort(d[-1])[1] >= 0.3 - 1e-9 and np.sort(d[1:-1, 1:-1], 1)[:, 1].min() >= 0.5:
            return b
    raise RuntimeError


def test_two_contacts_close_together():
    rng, shape, disks, contacts, forces = _hard(11, k=(4, 5), draw=synthetic.DiskDraw(betas_fn=_close_pair))
    res = fit_forces(_image(rng, shape, disks, contacts, forces), disks, contacts, OPT)
    rel, da, _ = _errors(res, forces, contacts)
    _no_nan(res)
    assert np.mean(res.status == Status.CONVERGED) >= 7 / 8
    assert np.median(rel) <= 0.01 and np.median(da) <= 0.02


def test_weak_contact():
    weak = lambda fn, ft: np.hypot(fn, ft).min() < 0.1
    rng, shape, disks, contacts, forces = _hard(12, k=(3, 5), draw=synthetic.DiskDraw(accept=weak))
    res = fit_forces(_image(rng, shape, disks, contacts, forces), disks, contacts, OPT)
    _, _, vs_mean = _errors(res, forces, contacts)
    _no_nan(res)
    assert np.mean(res.status == Status.CONVERGED) >= 7 / 8
    assert np.median(vs_mean) <= 0.005 and np.percentile(vs_mean, 95) <= 0.03


def test_friction_limit():
    lim = lambda rng, b, m: (lambda o: None if o is None else o[:2])(synthetic.friction_limit_forces(rng, b, m))
    rng, shape, disks, contacts, forces = _hard(13, k=(3, 5), draw=synthetic.DiskDraw(forces_fn=lim))
    img = _image(rng, shape, disks, contacts, forces)
    fn_t, ft_t = scene.to_fnft(forces)
    m = contacts.mask
    assert np.any(np.isclose(np.abs(ft_t[m]), 0.85 * fn_t[m], rtol=1e-6))
    res = fit_forces(img, disks, contacts, OPT, SolveSettings(bounds=True, mu=0.85))
    rel, da, _ = _errors(res, forces, contacts)
    _no_nan(res)
    assert np.mean(res.status == Status.CONVERGED) >= 7 / 8
    assert np.median(rel) <= 0.005 and np.median(da) <= 0.01
    # the cone is respected up to the soft penalty's tolerance
    assert np.all(np.abs(res.ft[m]) <= 0.85 * res.fn[m] + 0.01 * np.abs(res.fn).max())


def test_noise_005():
    rng, shape, disks, contacts, forces = _hard(14)
    res = fit_forces(_image(rng, shape, disks, contacts, forces, noise=0.05), disks, contacts, OPT)
    rel, da, _ = _errors(res, forces, contacts)
    _no_nan(res)
    assert np.mean(res.status == Status.CONVERGED) >= 7 / 8
    assert np.median(rel) <= 0.01 and np.median(da) <= 0.02
    assert np.allclose(np.median(res.noise), 0.05, rtol=0.2)


def test_blur_1px():
    rng, shape, disks, contacts, forces = _hard(15)
    opt = OPT._replace(blur_sigma_px=1.0)
    res = fit_forces(_image(rng, shape, disks, contacts, forces, optics=opt), disks, contacts, opt)
    rel, da, _ = _errors(res, forces, contacts)
    _no_nan(res)
    assert np.mean(res.status == Status.CONVERGED) >= 7 / 8
    assert np.median(rel) <= 0.01 and np.median(da) <= 0.02


def test_unknown_I0_and_background():
    rng, shape, disks, contacts, forces = _hard(16)
    I0 = rng.uniform(0.6, 1.3, 8)
    bg = rng.uniform(0.0, 0.3, 8)
    img = _image(rng, shape, disks, contacts, forces, I0=I0, background=bg)
    res = fit_forces(img, disks, contacts, OPT)
    rel, da, _ = _errors(res, forces, contacts)
    _no_nan(res)
    assert np.mean(res.status == Status.CONVERGED) >= 7 / 8
    assert np.median(rel) <= 0.005 and np.median(da) <= 0.01
    ok = res.status == Status.CONVERGED
    assert np.allclose(res.I0[ok], I0[ok], rtol=0.02)
    assert np.allclose(res.background[ok], bg[ok], atol=0.01)


def test_disk_cut_by_image_border():
    rng, shape, disks, contacts, forces = _hard(17)
    img = _image(rng, shape, disks, contacts, forces)
    cut = int(np.max(disks.centers[:, 0]) - 0.5 * RAD[1]) if False else 40
    # drop the left 40 px: the left column of disks loses a third or more of its area
    img2 = img[:, cut:]
    d2 = scene.Disks(disks.centers - np.array([cut, 0.0]), disks.radii)
    res = fit_forces(img2, d2, contacts, OPT)
    _no_nan(res)
    cutd = d2.centers[:, 0] - d2.radii < 0
    assert cutd.sum() >= 2
    rel, da, _ = _errors(res, forces, contacts)
    m = np.asarray(contacts.mask)
    relc = (np.abs(res.forces.f - forces.f) / np.where(m, forces.f, 1.0))[cutd][m[cutd]]
    assert np.median(relc) <= 0.01
    assert np.median(rel) <= 0.005
    assert np.mean(res.status == Status.CONVERGED) >= 7 / 8


def test_saturated_pixels():
    rng, shape, disks, contacts, forces = _hard(18)
    img = np.minimum(_image(rng, shape, disks, contacts, forces, I0=np.full(8, 1.15)), 1.0)
    assert np.mean(img >= 1.0) > 0.01
    res = fit_forces(img, disks, contacts, OPT)
    rel, da, _ = _errors(res, forces, contacts)
    _no_nan(res)
    assert np.mean(res.status == Status.CONVERGED) >= 7 / 8
    assert np.median(rel) <= 0.01 and np.median(da) <= 0.01
    assert np.allclose(np.median(res.I0), 1.15, rtol=0.03)


def test_host_blocks_change_nothing(monkeypatch):
    """The host-side pixel work runs per block of disks on threads (frame-wide saturation level
    and pixel bucket combined from the blocks): any block size gives bit-identical fits."""
    import photojax.inverse.pixels as S

    rng, shape, disks, contacts, forces = _hard(18)
    img = np.minimum(_image(rng, shape, disks, contacts, forces, I0=np.full(8, 1.15)), 1.0)
    opt_b = OPT._replace(blur_sigma_px=1.0)
    # pixel lists (saturated: the clip level is frame-wide) and blurred square crops (every
    # block's crops the frame's size)
    for opt, kw in ((OPT, {}), (opt_b, {"blur_model": "exact", "n_sweeps": 1, "max_steps": 8})):
        out = []
        for size in (10 ** 6, 3):  # one block; blocks of 3, 3 and 2 disks on threads
            monkeypatch.setattr(S, "HOST_BLOCK", size)
            out.append(fit_forces(img, disks, contacts, opt, SolveSettings(**kw)))
        a, b = out
        assert np.asarray(a.status).size == 8
        for f in ("fn", "ft", "stderr_fn", "rms", "noise", "I0", "background", "n_pixels"):
            assert np.array_equal(getattr(a, f), getattr(b, f)), f


def test_zero_contacts():
    rng, shape, disks, contacts, forces = _hard(19)
    zero = np.array([1, 5])
    mask = np.asarray(contacts.mask).copy()
    mask[zero] = False
    f = np.where(mask, forces.f, 0.0)
    c2 = scene.Contacts(contacts.beta, mask, np.where(mask, contacts.partner, scene.NONE))
    f2 = scene.Forces(f, np.where(mask, forces.alpha, 0.0))
    res = fit_forces(_image(rng, shape, disks, c2, f2), disks, c2, OPT)
    _no_nan(res)
    assert np.all(res.forces.f[zero] == 0.0) and np.all(res.status[zero] == Status.CONVERGED)
    rel, _, _ = _errors(res, f2, c2)
    assert np.median(rel) <= 0.005


# --------------------------------------------------------------------------- Newton's third law


def test_newton3_frame():
    rng = np.random.default_rng(20)
    shape, disks, contacts, forces = synthetic.lattice_frame(rng, 4, 4, radius=32.0, fringes=0.6)
    img = _image(rng, shape, disks, contacts, forces, noise=0.05)
    ind = fit_forces(img, disks, contacts, OPT)
    n3 = fit_forces(img, disks, contacts, OPT, SolveSettings(newton3=True))
    _no_nan(n3)
    assert n3.mode == "newton3-sparse"
    assert len(n3.pairs) == 24  # 4x4 lattice: 2 * 4 * 3 shared contacts, each once
    assert len(contact_table(n3, contacts)) == 24 + 16
    p = n3.pairs
    # shared forces equal and opposite (betas differ by pi: same fn, ft on both sides)
    assert np.allclose(n3.fn[p[:, 0], p[:, 1]], n3.fn[p[:, 2], p[:, 3]], rtol=1e-9)
    assert np.allclose(n3.ft[p[:, 0], p[:, 1]], n3.ft[p[:, 2], p[:, 3]], rtol=1e-9, atol=1e-12)
    assert np.abs(n3.balance).max() <= 1e-8 * np.abs(n3.fn).max()
    e_ind, _, _ = _errors(ind, forces, contacts)
    e_n3, _, _ = _errors(n3, forces, contacts)
    assert np.median(e_n3) <= np.median(e_ind) * 1.05
    assert np.median(e_n3) <= 0.005
    assert np.all(n3.status == Status.CONVERGED)


def test_newton3_stderr_zscore():
    # Newton's-third-law uncertainties have the scale of the errors, in both modes: z-scores
    # (fit - truth) / stderr over the fn and ft of every contact, 4 noise seeds
    pooled = {False: [], True: []}
    for seed in (20, 21, 22, 23):
        rng = np.random.default_rng(seed)
        shape, disks, contacts, forces = synthetic.lattice_frame(rng, 4, 4, radius=32.0, fringes=0.6)
        img = _image(rng, shape, disks, contacts, forces, noise=0.05)
        fn_t, ft_t = scene.to_fnft(forces)
        m = np.asarray(contacts.mask)
        for newton3 in (False, True):
            r = fit_forces(img, disks, contacts, OPT, SolveSettings(newton3=newton3))
            assert r.mode == ("newton3-sparse" if newton3 else "independent")
            z = np.concatenate([(r.fn - fn_t)[m] / r.stderr_fn[m], (r.ft - ft_t)[m] / r.stderr_ft[m]])
            assert 0.7 <= np.std(z) <= 1.4, (seed, newton3, np.std(z))
            pooled[newton3].append(z)
    for newton3, zs in pooled.items():
        assert 0.8 <= np.std(np.concatenate(zs)) <= 1.25, (newton3, np.std(np.concatenate(zs)))


# --------------------------------------------------------------------------- API


def test_local_blur_model_nan_free_at_zero_phase():
    """The local blur model's |grad phi|^2 = (ph . d ph)^2 / |ph|^2 at ph = 0 (zero force, and
    isochromatic zeros): value and Jacobian finite, and equal to the sharp model there."""
    import jax

    from photojax.inverse.model import ModelSpec, model_intensity as _model

    rng = np.random.default_rng(3)
    P, M = 50, 5
    args = {k: jnp.asarray(rng.normal(size=(P, 2, M))) for k in ("S", "Sx", "Sy")}
    args["inside"] = jnp.ones(P, bool)
    sharp, blurred = ModelSpec(True, 0.0, 0, False), ModelSpec(True, 0.8, 0, False)
    for th in (np.zeros(M), np.r_[1e-9, np.zeros(M - 1)], rng.normal(size=M)):
        p = jnp.asarray(np.r_[th, 0.9, 0.05])
        for cfg in (sharp, blurred):
            assert np.all(np.isfinite(np.asarray(_model(cfg, p, args))))
            assert np.all(np.isfinite(np.asarray(jax.jacfwd(lambda q: _model(cfg, q, args))(p))))
    zero = jnp.asarray(np.r_[np.zeros(M), 0.9, 0.05])
    np.testing.assert_allclose(np.asarray(_model(blurred, zero, args)), np.asarray(_model(sharp, zero, args)),
                               atol=1e-12)


def test_validation_errors():
    rng, shape, disks, contacts, forces = _hard(21, n=2)
    img = np.zeros(shape)
    with pytest.raises(ValueError, match="single-channel"):
        fit_forces(np.zeros((2,) + shape + (3,)), disks, contacts, OPT)
    bad = img.copy()
    bad[3, 3] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        fit_forces(bad, disks, contacts, OPT)
    with pytest.raises(ValueError, match="rows"):
        fit_forces(img, disks, scene.Contacts(*[np.asarray(a)[:1] for a in contacts]), OPT)
    with pytest.raises(ValueError, match="dtype"):
        fit_forces(img.astype(complex), disks, contacts, OPT)
    with pytest.raises(ValueError, match="partner"):
        c = scene.Contacts(contacts.beta, contacts.mask, np.where(contacts.mask, 1, scene.NONE))
        fit_forces(img, disks, c, OPT, SolveSettings(newton3=True))
    with pytest.raises(ValueError, match="saturation"):
        fit_forces(img, disks, contacts, OPT, SolveSettings(saturation="bright"))


def test_float32():
    rng, shape, disks, contacts, forces = _hard(22)
    img = _image(rng, shape, disks, contacts, forces).astype(np.float32)
    res = fit_forces(img, disks, contacts, OPT, SolveSettings(dtype="float32"))
    _no_nan(res)
    rel, da, _ = _errors(res, forces, contacts)
    assert np.mean(np.isin(res.status, [Status.CONVERGED, Status.MAX_STEPS])) >= 7 / 8
    assert np.median(rel) <= 0.01


def test_condition_on_zero_matches_refit():
    """Dropping a contact whose fitted force is ~0 by conditioning the fit's Gaussian on zero
    force there agrees with a fresh fit without it, and stays balanced."""
    from photojax.inverse.solve import condition_on_zero

    rng, shape, disks, contacts, forces = _hard(21, k=(3, 4))
    img = _image(rng, shape, disks, contacts, forces)
    m = np.asarray(contacts.mask)
    beta = np.asarray(contacts.beta).copy()
    spur = np.zeros_like(m)
    for i in range(len(m)):  # one spurious (force-free) contact, far from the real ones
        k = int(np.argmin(m[i]))
        grid = np.linspace(-np.pi, np.pi, 72, endpoint=False)
        gap = np.abs(np.angle(np.exp(1j * (grid[:, None] - beta[i][m[i]][None]))))
        beta[i, k] = grid[np.argmax(gap.min(1))]
        spur[i, k] = True
    with_spur = contacts._replace(beta=jnp.asarray(beta, contacts.beta.dtype), mask=jnp.asarray(m | spur))
    res = condition_on_zero(fit_forces(img, disks, with_spur, OPT), with_spur, spur)
    ref = fit_forces(img, disks, contacts, OPT)
    assert np.all(res.forces.f[spur] == 0.0) and np.all(res.stderr_fn[spur] == 0.0)
    f = np.asarray(forces.f)[m]
    assert np.max(np.abs(res.forces.f[m] - ref.forces.f[m]) / f) < 0.01
    rel, _, _ = _errors(res, forces, contacts)
    rel_ref, _, _ = _errors(ref, forces, contacts)
    assert np.median(rel) <= 1.5 * np.median(rel_ref) + 1e-3
    assert np.max(np.abs(res.balance)) < 1e-6 * max(f.max(), 1.0)
    assert np.all(np.isfinite(res.stderr_fn)) and np.all(res.stderr_fn[m] > 0)


def test_near_contacts_matches_direct():
    """The patch-wise contact neighbourhoods equal the direct all-pixel distances (disks cut
    by the image border, a disk without active contacts, contacts on the rim, thresholds
    that are negative for some disks)."""
    from photojax.forward.render import disk_pixels, pixel_template
    from photojax.inverse.pixels import near_contacts as _near_contacts

    rng = np.random.default_rng(5)
    n, K = 37, 4
    C = rng.uniform(-5, 205, (n, 2))
    R = rng.uniform(10, 25, n)
    pix = disk_pixels(scene.Disks(C, R), (200, 200))
    px, py = pix.cols - C[:, None, 0], pix.rows - C[:, None, 1]
    beta = rng.uniform(-np.pi, np.pi, (n, K))
    pkx, pky = R[:, None] * np.cos(beta), R[:, None] * np.sin(beta)
    km = rng.random((n, K)) < 0.6
    km[3] = False
    ci = np.rint(C).astype(np.int64)
    t = pixel_template(float(R.max()))
    assert np.array_equal(pix.cols[0] - ci[0, 0], t[:, 0])
    thr = [rng.uniform(1, 8, n) ** 2, np.where(np.arange(n) % 5 == 0, -1.0, rng.uniform(2, 12, n) ** 2)]
    got = _near_contacts(C, t, pkx, pky, km, thr)
    dk = (px[:, :, None] - pkx[:, None]) ** 2 + (py[:, :, None] - pky[:, None]) ** 2
    d2 = np.where(km[:, None], dk, np.inf).min(-1)
    for g, th in zip(got, thr):
        ref = d2 <= th[:, None]
        assert ref.sum() > 100
        assert np.array_equal(g, ref)
    # restricted to the pixels within a radius of the centre
    w = R - 3.0
    got = _near_contacts(C, t, pkx, pky, km, thr, within=w)
    inner = px ** 2 + py ** 2 <= (w ** 2)[:, None]
    for g, th in zip(got, thr):
        assert np.array_equal(g & inner, (d2 <= th[:, None]) & inner)


def test_compile_ahead(moderate, monkeypatch):
    """Kernels compiled ahead in the worker thread are the ones the chunks run: the main
    thread compiles no guess-stage or LM kernel, each is compiled once, and the answer is the
    one without compiling ahead."""
    import logging
    import warnings

    import jax

    import photojax.inverse.plan as S
    from photojax import runtime

    img, disks, contacts, _, _ = moderate
    recs = []

    class Grab(logging.Handler):
        def emit(self, r):
            m = r.getMessage()
            if m.startswith("Finished XLA compilation of jit(") and ("jit(starts)" in m or "jit(_solve)" in m):
                recs.append((r.threadName, m.split()[4]))

    h = Grab()
    logging.getLogger("jax").addHandler(h)
    old = jax.config.jax_log_compiles
    jax.config.update("jax_log_compiles", True)
    kw = dict(batch_size=8, n_scales=7)  # unusual static settings: kernels not compiled yet
    monkeypatch.setattr(S, "CLASS_MERGE_TOLERANCE", -1.0)  # keep every contact class of >= 1 chunk
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # "compiled ahead for other shapes" would raise
            r1 = fit_forces(img, disks, contacts, OPT, SolveSettings(**kw))
    finally:
        jax.config.update("jax_log_compiles", old)
        logging.getLogger("jax").removeHandler(h)
    kinds = [k for _, k in recs]
    assert kinds.count("jit(starts)") >= 2  # several contact classes
    assert all(t.startswith("photojax-compile") for t, _ in recs), recs
    assert kinds.count("jit(_solve)") == kinds.count("jit(starts)")
    monkeypatch.setattr(runtime, "PRECOMPILE", False)
    r2 = fit_forces(img, disks, contacts, OPT, SolveSettings(**kw))
    assert np.array_equal(r1.fn, r2.fn) and np.array_equal(r1.ft, r2.ft) and np.array_equal(r1.status, r2.status)


def test_early_bucket_is_the_frame_bucket():
    """The guess stage's pixel bucket found from a few disks before the pixel lists are built
    (pixels.early_bucket) equals the bucket of the full lists, for disks cut by the border,
    contacts, blur and both lattices; with too few disks allowed it answers None or the same."""
    from photojax.forward.render import disk_pixels
    from photojax.inverse.pixels import bucket as _bucket, early_bucket as _early_bucket
    from photojax.inverse.pixels import PixelGeometry, pixel_geometry as _pixel_geometry
    from photojax.inverse.pixels import subsample_mask as _subsample_mask

    rng = np.random.default_rng(3)
    H, W = 300, 420
    n, K = 60, 5
    C = np.stack([rng.uniform(-10, W + 10, n), rng.uniform(-10, H + 10, n)], -1)
    R = rng.uniform(12.0, 30.0, n)
    C[0], R[0] = (0.0, 0.0), 40.0  # the largest bound is a disk cut to a quarter by the corner
    beta = rng.uniform(-np.pi, np.pi, (n, K))
    kmask = rng.random((n, K)) < 0.7
    pkx, pky = R[:, None] * np.cos(beta), R[:, None] * np.sin(beta)
    excl = np.maximum(3.0, 0.12 * R)
    seen = set()
    for blur, rim, q in [(0.0, 1.0, 1), (0.0, 1.0, 2), (0.8, 3.4, 2), (1.5, 2.0, 1)]:
        pix = disk_pixels(scene.Disks(C, R), (H, W), layout="list")
        rows, cols = pix.rows.astype(np.int32), pix.cols.astype(np.int32)
        g = PixelGeometry(C, R, rim, excl, pkx, pky, kmask, (H, W), blur)
        use = _pixel_geometry(rows, cols, g)[-1]
        full = _bucket(max(int((use & _subsample_mask(rows, cols, q)).sum(1).max()), 1))
        assert _early_bucket(g, q) == full
        for batch, most in [(1, 1), (2, 4), (7, 14)]:
            got = _early_bucket(g, q, batch=batch, max_disks=most)
            assert got in (None, full)
            seen.add(got is None)
    assert seen == {True, False}  # both outcomes exercised


def test_contact_classes():
    """Chunk classes: a class under one chunk joins the next larger one; classes merge while
    the chunk work sum(8 + M) grows by at most the tolerance."""
    from photojax.inverse.chunks import contact_classes as _contact_classes

    md = lambda Kc: max(2 * Kc - 3, 1)

    def mask(counts, K=8):
        m = np.zeros((len(counts), K), bool)
        for i, c in enumerate(counts):
            m[i, :c] = True
        return m

    cls = lambda counts, tol=0.1: dict(zip(*np.unique(_contact_classes(mask(counts), 128, md, tol), return_counts=True)))
    # the 1200-disk benchmark frame's counts: 4 + 7 chunks of M = 5 / 9 (work 171) vs 10 of
    # M = 9 (170): one class
    frame = [0] * 10 + [1] * 3 + [3] * 64 + [4] * 354 + [5] * 579 + [6] * 190
    assert cls(frame) == {6: 1200}
    assert cls(frame, -1.0) == {4: 431, 6: 769}  # the 13 disks of class 2 joined class 4
    # cheap disks stay apart: 5 x 9 + 5 x 13 = 110 vs 10 x 13 = 130 (+18 %)
    assert cls([2] * 600 + [4] * 600) == {2: 600, 4: 600}
    assert cls([2] * 600 + [4] * 600, 0.2) == {4: 1200}
    # merging stops at the first merge that would cost too much
    assert cls([3] * 500 + [6] * 300 + [8] * 400) == {6: 800, 8: 400}
