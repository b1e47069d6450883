"""The block-sparse Newton's-third-law joint fit (photojax.inverse.newton3_sparse)."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from photojax import scene, synthetic
from photojax.forward.render import render
from photojax.inverse import newton3_sparse as ns
from photojax.inverse.model import ModelSpec, model_intensity, phase_basis
from photojax.inverse.newton3 import pair_contacts
from photojax.inverse.settings import SolveSettings
from photojax.inverse.solve import fit_forces
from photojax.status import Status

OPT = scene.Optics()
SPARSE = SolveSettings(newton3=True)
DENSE = SolveSettings(newton3=True, newton3_solver="dense")


@pytest.fixture(scope="module")
def lattice():
    """A 3 x 3 lattice (12 shared contacts, 12 wall contacts) at 0.6 fringe forces, noise 0.03."""
    rng = np.random.default_rng(7)
    shape, disks, contacts, forces = synthetic.lattice_frame(rng, 3, 3, radius=28.0, fringes=0.6)
    img = np.asarray(render(shape, disks, contacts, forces, OPT))
    return img + rng.normal(0.0, 0.03, img.shape), disks, contacts, forces


@pytest.fixture(scope="module")
def fits(lattice):
    """The lattice's independent and sparse joint fits."""
    img, disks, contacts, _ = lattice
    return fit_forces(img, disks, contacts, OPT), fit_forces(img, disks, contacts, OPT, SPARSE)


def _rel_err(res, forces, contacts):
    m = np.asarray(contacts.mask)
    return np.abs(res.forces.f - forces.f)[m] / np.asarray(forces.f)[m]


def test_sparse_equals_dense_on_the_same_pixels(lattice, monkeypatch):
    img, disks, contacts, forces = lattice
    dense = fit_forces(img, disks, contacts, OPT, DENSE)
    # the dense fit uses every listed pixel; give the sparse one the same
    monkeypatch.setattr(ns, "_fitted_pixels", lambda plan, pix, start: pix.w_fit)
    sp = fit_forces(img, disks, contacts, OPT, SPARSE)
    assert dense.mode == "newton3-exact" and sp.mode == "newton3-sparse"
    m = np.asarray(contacts.mask)
    se = np.concatenate([dense.stderr_fn[m], dense.stderr_ft[m]])
    d = np.concatenate([(sp.fn - dense.fn)[m], (sp.ft - dense.ft)[m]])
    assert np.max(np.abs(d) / se) <= 0.05  # the same optimum, well inside the uncertainty
    assert np.allclose(sp.I0, dense.I0, rtol=1e-4) and np.allclose(sp.cost, dense.cost, rtol=1e-4)
    assert np.allclose(sp.stderr_fn[m], dense.stderr_fn[m], rtol=0.03)
    assert np.array_equal(sp.pairs, dense.pairs)


def test_shared_contacts_balance_and_recovery(lattice, fits):
    img, disks, contacts, forces = lattice
    ind, sp = fits
    for a in (sp.fn, sp.ft, sp.stderr_fn, sp.stderr_ft, sp.cov_x, sp.I0, sp.background):
        assert np.all(np.isfinite(a))
    p = sp.pairs
    assert len(p) == 12
    # one force per shared contact: identical on both sides (betas differ by pi)
    assert np.allclose(sp.fn[p[:, 0], p[:, 1]], sp.fn[p[:, 2], p[:, 3]], rtol=1e-12, atol=1e-15)
    assert np.allclose(sp.ft[p[:, 0], p[:, 1]], sp.ft[p[:, 2], p[:, 3]], rtol=1e-12, atol=1e-15)
    # while the independent fit's two sides disagree
    assert np.abs(ind.fn[p[:, 0], p[:, 1]] - ind.fn[p[:, 2], p[:, 3]]).max() > 1e-6 * np.abs(ind.fn).max()
    assert np.abs(sp.balance).max() <= 1e-8 * np.abs(sp.fn).max()
    e_ind, e_sp = _rel_err(ind, forces, contacts), _rel_err(sp, forces, contacts)
    assert np.median(e_sp) <= 1.05 * np.median(e_ind) and np.median(e_sp) <= 0.01
    assert np.all(sp.status == Status.CONVERGED)


def test_padded_contacts_change_nothing(lattice, fits):
    img, disks, contacts, forces = lattice
    n = len(disks.radii)
    pad = lambda a, v: np.concatenate([np.asarray(a), np.full((n, 2), v, np.asarray(a).dtype)], 1)
    c2 = scene.Contacts(pad(contacts.beta, 1.234), pad(contacts.mask, False), pad(contacts.partner, scene.NONE))
    a = fits[1]
    b = fit_forces(img, disks, c2, OPT, SPARSE)
    assert np.allclose(b.fn[:, :4], a.fn, rtol=1e-7, atol=1e-12 * np.abs(a.fn).max())
    assert np.allclose(b.stderr_fn[:, :4], a.stderr_fn, rtol=1e-6)
    assert np.all(b.fn[:, 4:] == 0.0) and np.all(b.stderr_fn[:, 4:] == 0.0)


def test_contact_map_is_newton3_by_construction():
    # for any unknowns z the Cartesian forces of both sides of a shared contact are opposite
    rng = np.random.default_rng(1)
    _, disks, contacts, _ = synthetic.lattice_frame(rng, 2, 3, radius=20.0)
    beta, kmask = np.asarray(contacts.beta), np.asarray(contacts.mask)
    F1 = rng.uniform(0.5, 2.0, len(beta))
    pairs = pair_contacts(np.asarray(contacts.partner), kmask, beta)
    cm = ns.contact_map(beta, kmask, F1, pairs, fref=1.3)
    L, cols = ns._local_map(cm)
    z = rng.normal(size=2 * cm.nc)
    x = np.einsum("nab,nb->na", L, z[cols]) * F1[:, None]  # N
    K = beta.shape[1]
    fn, ft = x[:, :K], x[:, K:]
    F = -(fn[..., None] * np.stack([np.cos(beta), np.sin(beta)], -1)
          + ft[..., None] * np.stack([np.sin(beta), -np.cos(beta)], -1))  # force on the disk
    i, k, j, l = pairs.T
    assert np.allclose(F[i, k], -F[j, l], atol=1e-12)
    assert cm.nc == len(pairs) + int((kmask & (np.asarray(contacts.partner) < 0)).sum())
    # the start is an exact inverse on a Newton-3 force set
    z0 = ns.start_z(cm, fn, ft, np.zeros(len(beta), np.int64), F1, 1.3)
    assert np.allclose(z0, z, atol=1e-12)


@pytest.mark.parametrize("blur, censor", [(0.0, False), (1.2, True)])
def test_pixelwise_jacobian_matches_autodiff(blur, censor):
    # the per-pixel chain rule equals the gradient and Gauss-Newton matrix of the plain model,
    # also at zero phase (finite values there)
    rng = np.random.default_rng(3)
    R, K = 20.0, 3
    beta = jnp.array([0.3, 2.4, -2.0])
    kmask = jnp.array([True, True, False])
    pts = jnp.asarray(rng.uniform(-0.8 * R, 0.8 * R, (150, 2)))
    y = jnp.asarray(rng.uniform(0.0, 1.0, 150))
    w = jnp.asarray(rng.uniform(size=150) > 0.2)
    spec = ModelSpec(dark=True, blur=blur, side=0, censor=censor)
    d = ns.DiskData(pts, y, w, jnp.ones(150, bool), jnp.asarray(R), beta, kmask, jnp.asarray(0.9))
    lin = jax.jit(lambda q: ns._disk_linearise(spec, q, d))

    def res(q):
        S = phase_basis(pts, R, beta, kmask)
        args = {"S": S, "y": y, "sat": 0.9, "inside": d.inside}
        if blur:
            bas = lambda pp: phase_basis(pp, R, beta, kmask)
            args |= {"Sx": jax.jvp(bas, (pts,), (jnp.zeros_like(pts).at[:, 0].set(1.0),))[1],
                     "Sy": jax.jvp(bas, (pts,), (jnp.zeros_like(pts).at[:, 1].set(1.0),))[1]}
        return jnp.where(w, model_intensity(spec, q, args) - y, 0.0)

    res_jac = jax.jit(lambda q: (res(q), jax.jacfwd(res)(q)))
    for x in (rng.normal(0.0, 0.5, 2 * K), np.zeros(2 * K)):
        p = jnp.asarray(np.concatenate([x, [0.8, 0.1]]))
        c, JTJ, JTr = lin(p)
        r, J = res_jac(p)
        assert np.all(np.isfinite(JTJ)) and np.all(np.isfinite(JTr))
        assert np.allclose(c, 0.5 * jnp.sum(r ** 2), rtol=1e-12)
        assert np.allclose(JTr, J.T @ r, rtol=1e-9, atol=1e-12)
        assert np.allclose(JTJ, J.T @ J, rtol=1e-9, atol=1e-12)


def test_float32_local_blur_sparse_only(lattice):
    # float32 works, and the sparse fit accepts the local blur model (the dense one models blur
    # exactly only)
    img, disks, contacts, forces = lattice
    opt = OPT._replace(blur_sigma_px=0.6)
    r = fit_forces(img.astype(np.float32), disks, contacts, opt, SPARSE.replace(blur_model="local"))
    assert r.mode == "newton3-sparse"
    for a in (r.fn, r.ft, r.stderr_fn, r.stderr_ft, r.I0):
        assert np.all(np.isfinite(a))
    assert np.median(_rel_err(r, forces, contacts)) <= 0.02  # the image has no blur: a small bias
    with pytest.raises(ValueError, match="newton3_solver='dense'"):
        fit_forces(img, disks, contacts, opt, DENSE.replace(blur_model="local"))
