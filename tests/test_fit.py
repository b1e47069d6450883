"""Shared least-squares layer: recovery, covariance, status codes, batching, engines."""

import jax.numpy as jnp
import numpy as np
import pytest

from photojax.inverse import lsq as fit


def expo(x, p):
    return p[0] * jnp.exp(-p[1] * x) + p[2]


def line(x, p):
    return p[0] + p[1] * x


@pytest.mark.parametrize("engine", ["lm", "jaxopt", "optimistix"])
def test_engines_recover_and_agree(engine):
    x = np.linspace(0, 5, 60)
    y = expo(x, np.array([2.0, 0.7, 0.3])) + 0.01 * np.random.default_rng(0).normal(size=60)
    r = fit.fit_curve(expo, x, y, [1.0, 1.0, 0.0], engine=engine)
    ref = fit.fit_curve(expo, x, y, [1.0, 1.0, 0.0], engine="lm")
    assert int(r.status[0]) == fit.Status.CONVERGED
    np.testing.assert_allclose(np.asarray(r.params), np.asarray(ref.params), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(r.params[0]), [2.0, 0.7, 0.3], atol=0.05)


def test_linear_covariance_matches_ols():
    rng = np.random.default_rng(1)
    x = np.linspace(-1, 2, 40)
    y = 0.5 + 1.5 * x + 0.1 * rng.normal(size=40)
    r = fit.fit_curve(line, x, y, [0.0, 0.0])
    X = np.stack([np.ones_like(x), x], -1)
    beta, res, *_ = np.linalg.lstsq(X, y, rcond=None)
    s2 = res[0] / (40 - 2)
    cov = s2 * np.linalg.inv(X.T @ X)
    np.testing.assert_allclose(np.asarray(r.params[0]), beta, rtol=1e-8)
    np.testing.assert_allclose(np.asarray(r.covariance[0]), cov, rtol=1e-8)
    assert int(r.dof[0]) == 38
    lo, hi = fit.confidence_interval(r)
    assert np.all(lo < beta) and np.all(beta < hi)


def _expo_valid(p, args):
    x, y = args
    valid = x < 4.5  # residuals past x = 4.5 do not count
    return jnp.where(valid, expo(x, p) - y, 0.0), valid


def test_lm_covariance_is_the_covariance_at_the_solution():
    """The LM reuses its last normal matrix for the covariance: equal to fit.covariance (a
    fresh Jacobian) at the returned parameters, with masked residuals and an inactive
    parameter."""
    x = np.linspace(0, 5, 60)
    rng = np.random.default_rng(3)
    y = np.stack([expo(x, np.array([2.0, 0.7, 0.3])), expo(x, np.array([1.0, 1.3, -0.2]))]) + \
        0.01 * rng.normal(size=(2, 60))
    args = (jnp.asarray(np.tile(x, (2, 1))), jnp.asarray(y))
    pm = jnp.array([[True, True, True], [True, False, True]])
    r = fit.least_squares(_expo_valid, jnp.array([[1.0, 1.0, 0.0], [1.0, 1.3, 0.0]]), args, param_mask=pm)
    assert np.all(np.asarray(r.status) == fit.Status.CONVERGED)
    for b in range(2):
        cov, se, dof = fit.covariance(_expo_valid, r.params[b], (args[0][b], args[1][b]), pm[b])
        np.testing.assert_allclose(np.asarray(r.covariance[b]), np.asarray(cov), rtol=1e-7, atol=1e-14)
        np.testing.assert_allclose(np.asarray(r.stderr[b]), np.asarray(se), rtol=1e-7)
        assert int(r.dof[b]) == int(dof) == 54 - int(np.asarray(pm[b]).sum())


def test_intervals_cover_truth():
    """95 % intervals contain the truth in >= 90 % of seeded trials."""
    trials = 200
    x = np.tile(np.linspace(0, 4, 30), (trials, 1))
    rng = np.random.default_rng(100)
    y = expo(x, np.array([1.0, 0.8, 0.2])) + 0.02 * rng.normal(size=x.shape)
    r = fit.fit_curves(expo, x, y, np.tile([0.5, 0.5, 0.0], (trials, 1)))
    assert np.all(np.asarray(r.status) == fit.Status.CONVERGED)
    lo, hi = fit.confidence_interval(r)
    truth = np.array([1.0, 0.8, 0.2])
    cover = np.mean((lo <= truth) & (truth <= hi), 0)
    assert np.all(cover >= 0.9), cover


def _quad(p, args):
    a, = args
    return jnp.stack([p[0] - a, 10 * (p[1] - p[0] ** 2), p[2]])


def _nan_fn(p, args):
    return jnp.stack([jnp.log(p[0] - 10.0), p[1]])


def test_status_codes_and_param_mask_and_batch_independence():
    a = jnp.array([1.0, 2.0, -1.0])
    r = fit.least_squares(_quad, jnp.zeros((3, 3)), (a,))
    assert np.all(np.asarray(r.status) == fit.Status.CONVERGED)
    np.testing.assert_allclose(np.asarray(r.params[:, 0]), np.asarray(a), atol=1e-8)
    # one step only -> max_steps
    r1 = fit.least_squares(_quad, jnp.zeros((3, 3)), (a,), max_steps=1)
    assert np.all(np.asarray(r1.status) == fit.Status.MAX_STEPS)
    # inactive parameter stays put and gets zero covariance
    pm = jnp.array([[True, True, False]] * 3)
    r2 = fit.least_squares(_quad, jnp.full((3, 3), 0.5), (a,), param_mask=pm)
    np.testing.assert_array_equal(np.asarray(r2.params[:, 2]), 0.5)
    assert np.all(np.asarray(r2.covariance[:, 2, :]) == 0)
    # non-finite residuals -> diverged, parameters returned finite, no exception
    r3 = fit.least_squares(_nan_fn, jnp.ones((2, 2)), None)
    assert np.all(np.asarray(r3.status) == fit.Status.DIVERGED)
    assert np.all(np.isfinite(np.asarray(r3.params)))
    # a problem's answer does not depend on the other problems of the batch
    single = fit.least_squares(_quad, jnp.zeros((1, 3)), (a[1:2],))
    np.testing.assert_allclose(np.asarray(single.params[0]), np.asarray(r.params[1]), rtol=1e-12)


def test_bad_arguments():
    with pytest.raises(ValueError, match="engine"):
        fit.least_squares(_quad, jnp.zeros((1, 3)), (jnp.ones(1),), engine="nope")
    with pytest.raises(ValueError, match="params0"):
        fit.least_squares(_quad, jnp.zeros(3), (jnp.ones(1),))
    with pytest.raises(ValueError, match="non-finite"):
        fit.least_squares(_quad, jnp.full((1, 3), jnp.nan), (jnp.ones(1),))


def test_minimize_optax():
    loss = lambda p, a: jnp.sum((p - a) ** 2) + 0.1 * jnp.sum(p**4)
    p, v, st, it = fit.minimize_optax(loss, jnp.zeros(5), jnp.arange(5.0), steps=300, tol=1e-9)
    assert int(st) == fit.Status.CONVERGED
    g = 2 * (np.asarray(p) - np.arange(5.0)) + 0.4 * np.asarray(p) ** 3
    assert np.max(np.abs(g)) < 1e-8
