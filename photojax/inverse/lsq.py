"""Shared nonlinear least squares: batched, autodiff Jacobians, per-problem status.

Every fit in photojax (contact forces, calibration, power laws, phi_c scans, the
Henkes-Chakraborty relation) goes through :func:`least_squares`::

    minimise_p  cost(p) = 1/2 sum_i w_i r_i(p, args)^2

for a batch of independent problems at once (``vmap`` over the leading axis of
``params0`` and of ``args``). The residual function has the optimistix signature
``fn(params, args) -> r`` with ``r`` of shape (m,), or ``(r, valid)`` where ``valid`` (m,) bool
marks residuals that count (the others must be 0). ``params`` is a flat (n,) vector.

Uncertainties: ``cov = s^2 (J^T J)^{-1}`` with ``s^2 = 2 cost / (m_valid - n_free)`` evaluated at
the solution; ``stderr = sqrt(diag(cov))`` (the ``"lm"`` engine reuses the normal matrix of its
last accepted point, the solution: no extra linearisation). Parameters flagged inactive by
``param_mask`` (e.g. padded null-space directions) get zero step, zero covariance.

Status codes (per problem, never an exception under vmap): see :class:`Status`.
"""
from __future__ import annotations

from functools import partial
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from photojax.runtime import JIT_OPTIONS
from photojax.status import Status


def to_device(a, dtype=None):
    """A host array on the default device, in JAX's canonical dtype (float32 / int32 unless
    x64). ``jnp.asarray`` of a NumPy array compiles a small conversion kernel per shape
    (jax 0.10), which waits behind any compile in flight; ``jax.device_put`` compiles none."""
    if isinstance(a, jax.Array):
        return a if dtype is None or a.dtype == jnp.dtype(dtype) else a.astype(dtype)
    return jax.device_put(np.asarray(a, dtype))


class LSQResult(NamedTuple):
    """Result of a batched least-squares solve (leading axis = problems).

    Attributes:
      params: (B, n) solution.
      cost: (B,) ``1/2 sum r^2`` at the solution.
      status: (B,) int, :class:`Status` code.
      iterations: (B,) int.
      covariance: (B, n, n) ``s^2 (J^T J)^-1`` (zero on inactive parameters).
      stderr: (B, n) square roots of the covariance diagonal.
      dof: (B,) ``m_valid - n_free`` (residual degrees of freedom).
    """

    params: jnp.ndarray
    cost: jnp.ndarray
    status: jnp.ndarray
    iterations: jnp.ndarray
    covariance: jnp.ndarray
    stderr: jnp.ndarray
    dof: jnp.ndarray


def _split(out):
    if isinstance(out, tuple):
        r, valid = out
        return r, valid
    return out, jnp.ones(out.shape, bool)


def _residual(fn, p, args):
    r, valid = _split(fn(p, args))
    r = jnp.where(valid, r, 0.0)
    return r, valid


def covariance(fn, params, args, param_mask=None):
    """Covariance and stderr of one problem at ``params`` (see module docstring)."""
    n = params.shape[0]
    pm = jnp.ones((n,), bool) if param_mask is None else param_mask
    r, valid = _residual(fn, params, args)
    J = jax.jacfwd(lambda p: _residual(fn, p, args)[0])(params)
    J = jnp.where(pm[None, :], J, 0.0)
    return _covariance(J.T @ J, jnp.sum(r * r), jnp.sum(valid), pm)


def _covariance(JTJ, rss, n_valid, pm):
    """``s^2 (J^T J)^{-1}`` from the normal matrix (n, n) of the masked Jacobian, the residual
    sum of squares and the count of valid residuals; zero rows / columns where ``~pm``."""
    n = pm.shape[0]
    eye = jnp.eye(n, dtype=JTJ.dtype)
    inactive = ~pm
    A = jnp.where(inactive[:, None] | inactive[None, :], eye, JTJ)
    scale = jnp.sqrt(jnp.maximum(jnp.diag(A), jnp.finfo(A.dtype).tiny))
    An = A / scale[:, None] / scale[None, :]
    Ainv = jnp.linalg.pinv(An, rtol=1e3 * jnp.finfo(A.dtype).eps) / scale[:, None] / scale[None, :]
    dof = n_valid - jnp.sum(pm)
    s2 = jnp.where(dof > 0, rss / jnp.maximum(dof, 1), jnp.inf)
    cov = jnp.where(inactive[:, None] | inactive[None, :], 0.0, Ainv * s2)
    return cov, jnp.sqrt(jnp.maximum(jnp.diag(cov), 0.0)), dof


# --------------------------------------------------------------------------- engines


def _lm_single(fn, p0, args, pm, max_steps, tol, lam0):
    """Levenberg-Marquardt (Marquardt scaling, Nielsen damping update) for one problem.

    One linearisation per loop pass: pass 0 evaluates ``p0``, pass j the j-th step; the loop
    keeps ``J^T r`` and ``J^T J`` (n, n) of the accepted point, not the (m, n) Jacobian, and
    forms the next step from them. The residual and its
    Jacobian are traced once, not three times (start, loop, covariance): the photojax LM
    kernel compiles in 2.5 s of CPU instead of 4.3 s, and the covariance reuses the final
    ``J^T J``.

    Returns ``(p, cost, status, iterations, (J^T J, n_valid))`` at the accepted point."""
    dtype = p0.dtype
    n = p0.shape[0]

    def lin(p):
        r, valid = _residual(fn, p, args)
        J = jax.jacfwd(lambda q: _residual(fn, q, args)[0])(p)
        return r, jnp.where(pm[None, :], J, 0.0), jnp.sum(valid)

    nv0 = jnp.zeros((), jax.eval_shape(lin, p0)[2].dtype)
    # state: p, g = J^T r, J^T J, n_valid (at p), cost, lam, nu, passes, done, status, step, pred
    init = (p0, jnp.zeros_like(p0), jnp.zeros((n, n), dtype), nv0, jnp.asarray(jnp.inf, dtype),
            jnp.asarray(lam0, dtype), jnp.asarray(2.0, dtype), 0, jnp.asarray(False), jnp.asarray(Status.MAX_STEPS),
            jnp.zeros_like(p0), jnp.zeros((), dtype))

    def cond(s):
        return (~s[8]) & (s[7] < max_steps + 1)

    def body(s):
        p, g, JTJ, nv, c, lam, nu, it, done, status, step, pred = s
        first = it == 0
        pn = p + step  # pass 0: step = 0
        rn, Jn, nvn = lin(pn)
        cn = 0.5 * jnp.sum(rn * rn)
        ok = jnp.isfinite(cn) & ((cn < c) | first)
        rho = (c - cn) / jnp.maximum(pred, jnp.finfo(dtype).tiny)
        lam_ok = lam * jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
        # gradient and normal matrix at the accepted point
        p2 = jnp.where(ok, pn, p)
        g2 = jnp.where(ok, Jn.T @ rn, g)
        JTJ2 = jnp.where(ok, Jn.T @ Jn, JTJ)
        nv2 = jnp.where(ok, nvn, nv)
        c2 = jnp.where(ok, cn, c)
        lam2 = jnp.where(first, lam, jnp.where(ok, lam_ok, lam * nu))
        nu2 = jnp.where(first | ok, 2.0, nu * 2.0)
        # the next step
        d = jnp.maximum(jnp.diag(JTJ2), 1e-12 * jnp.max(jnp.diag(JTJ2)) + jnp.finfo(dtype).tiny)
        A = JTJ2 + lam2 * jnp.diag(d) + jnp.diag(jnp.where(pm, 0.0, 1.0))
        step2 = -jnp.linalg.solve(A, g2)
        step2 = jnp.where(pm & jnp.isfinite(step2), step2, 0.0)
        pred2 = -(g2 @ step2) - 0.5 * step2 @ (JTJ2 @ step2)  # predicted decrease (> 0)
        # convergence tests of the step just evaluated (none on pass 0)
        small_step = jnp.sqrt(step @ step) <= tol * (jnp.sqrt(p @ p) + tol)
        small_dec = ok & ((c - cn) <= tol * c)
        tiny_cost = c2 <= jnp.finfo(dtype).tiny * 1e3
        grad_small = jnp.max(jnp.abs(g2)) <= tol * 1e-3 * (1.0 + c2)
        # MINPACK's ftol test: actual and predicted relative reductions both below tol, whether
        # or not the step was taken (at the float32 floor every step is rejected), while the
        # damping is light (a heavily damped step predicts little anywhere)
        flat = (jnp.abs(c - cn) <= tol * c) & (pred <= tol * c) & (lam <= 1.0)
        conv = ~first & (small_dec | flat | (small_step & ok) | tiny_cost | grad_small | (small_step & (lam > 1e8)))
        blown = (lam2 > 1e16) | ~jnp.isfinite(c2)
        # a damping blow-up at a stationary point counts as converged
        status2 = jnp.where(conv, Status.CONVERGED, jnp.where(blown, Status.DIVERGED, status))
        done2 = conv | blown
        return (p2, g2, JTJ2, nv2, c2, lam2, nu2, it + 1, done2, status2, step2, pred2)

    p, g, JTJ, nv, c, lam, nu, it, done, status, step, pred = jax.lax.while_loop(cond, body, init)
    return p, c, status, jnp.maximum(it - 1, 0), (JTJ, nv)


def _jaxopt_single(fn, p0, args, pm, max_steps, tol, lam0):
    import jaxopt

    def res(p):
        return _residual(fn, jnp.where(pm, p, p0), args)[0]

    solver = jaxopt.LevenbergMarquardt(lambda p: res(p), maxiter=max_steps, tol=tol, xtol=tol, gtol=tol,
                                       damping_parameter=lam0, materialize_jac=True, jit=True)
    sol, state = solver.run(p0)
    sol = jnp.where(pm, sol, p0)
    r = res(sol)
    c = 0.5 * jnp.sum(r * r)
    it = state.iter_num
    st = jnp.where(~jnp.isfinite(c), Status.DIVERGED, jnp.where(it < max_steps, Status.CONVERGED, Status.MAX_STEPS))
    return sol, c, st, it


def _optimistix_single(fn, p0, args, pm, max_steps, tol, lam0):
    import optimistix as optx

    def res(p, a):
        return _residual(fn, jnp.where(pm, p, p0), a)[0]

    solver = optx.LevenbergMarquardt(rtol=tol, atol=tol * 1e-3)
    sol = optx.least_squares(res, solver, p0, args=args, max_steps=max_steps, throw=False)
    p = jnp.where(pm, sol.value, p0)
    r = res(p, args)
    c = 0.5 * jnp.sum(r * r)
    ok = sol.result == optx.RESULTS.successful
    st = jnp.where(~jnp.isfinite(c), Status.DIVERGED, jnp.where(ok, Status.CONVERGED, Status.MAX_STEPS))
    return p, c, st, sol.stats["num_steps"]


ENGINES = {"lm": _lm_single, "jaxopt": _jaxopt_single, "optimistix": _optimistix_single}
DEFAULT_ENGINE = "lm"


@partial(jax.jit, static_argnames=("fn", "engine", "max_steps", "with_cov"), compiler_options=JIT_OPTIONS)
def _solve(fn, params0, args, param_mask, steps, *, engine, max_steps, tol, lam0, with_cov):
    """The batched solve; photojax's LM takes its iteration budget ``steps`` traced (one
    compiled solver serves every budget: LM rounds of different lengths), the other engines
    the static ``max_steps``."""
    single = ENGINES[engine]
    budget = steps if engine == "lm" else max_steps

    def one(p0, a, pm):
        p, c, st, it, *normal = single(fn, p0, a, pm, budget, tol, lam0)
        bad = ~jnp.all(jnp.isfinite(p))
        p = jnp.where(bad, p0, p)
        st = jnp.where(bad, Status.DIVERGED, st)
        if with_cov and normal:  # the LM's normal matrix at p: no extra linearisation
            JTJ, nv = normal[0]
            cov, se, dof = _covariance(JTJ, 2.0 * c, nv, pm)
        elif with_cov:
            cov, se, dof = covariance(fn, p, a, pm)
        else:
            n = p.shape[0]
            cov, se, dof = jnp.zeros((n, n), p.dtype), jnp.zeros((n,), p.dtype), jnp.asarray(0)
        return LSQResult(p, c, st, it, cov, se, dof)

    return jax.vmap(one)(params0, args, param_mask)


def least_squares(fn: Callable[[jnp.ndarray, Any], Any], params0, args=None, *, param_mask=None,
                  engine: str | None = None, max_steps: int = 50, tol: float = 1e-10, lam0: float = 1e-3,
                  covariance: bool = True) -> LSQResult:
    """Solve a batch of independent nonlinear least-squares problems.

    Args:
      fn: ``fn(params (n,), args) -> r (m,)`` or ``(r, valid)``, for ONE problem. Must be a
        hashable callable (a module-level function or a ``functools.partial`` of one) so the
        compiled solver is cached.
      params0: (B, n) initial parameters.
      args: pytree whose leaves have leading axis B (per-problem data), or None.
      param_mask: (B, n) bool, parameters to fit (default all).
      engine: ``"lm"`` (photojax's batched LM, the measured default), ``"jaxopt"``
        (``jaxopt.LevenbergMarquardt``) or ``"optimistix"`` (``optimistix.LevenbergMarquardt``).
      max_steps: iteration budget per problem.
      tol: relative tolerance on cost decrease / step size.
      lam0: initial damping.
      covariance: also return ``(J^T J)^-1 s^2`` and stderr.

    Returns:
      :class:`LSQResult`, leading axis B.
    """
    engine = engine or DEFAULT_ENGINE
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {sorted(ENGINES)}, got {engine!r}")
    params0 = to_device(params0)
    if params0.ndim != 2:
        raise ValueError(f"params0 must have shape (B, n), got {params0.shape}")
    if not np.isfinite(np.asarray(params0)).all():  # on the host: no small kernel to compile
        raise ValueError("params0 contains non-finite values")
    B, n = params0.shape
    pm = jnp.ones((B, n), bool) if param_mask is None else to_device(param_mask, bool)
    if pm.shape != (B, n):
        raise ValueError(f"param_mask must have shape {(B, n)}, got {pm.shape}")
    if args is None:
        args = jnp.zeros((B,), params0.dtype)
    steps, static = _budget(engine, max_steps)
    return _solve(fn, params0, args, pm, steps, **static, tol=tol, lam0=lam0, with_cov=bool(covariance))


def _budget(engine: str, max_steps: int):
    """``_solve``'s iteration budget: ``(steps, {engine, max_steps})``, traced for photojax's LM
    (``max_steps`` 0, so that every budget shares one compiled solver), static otherwise."""
    lm = engine == "lm"
    return jnp.asarray(int(max_steps), jnp.int32), {"engine": engine, "max_steps": 0 if lm else int(max_steps)}


def precompile(fn, params0, args=None, *, param_mask=None, engine: str | None = None, max_steps: int = 50,
               tol: float = 1e-10, lam0: float = 1e-3, covariance: bool = True):
    """Trace and compile the solver :func:`least_squares` would run for these argument shapes.

    ``params0``, ``args`` and ``param_mask`` may be ``jax.ShapeDtypeStruct`` (same shapes and
    dtypes as the later call; ``param_mask`` is required). The executable lands in JAX's
    compilation caches, so the later ``least_squares`` call with those shapes does not
    compile; useful from a worker thread while other work runs. Returns the compiled object.
    """
    engine = engine or DEFAULT_ENGINE
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {sorted(ENGINES)}, got {engine!r}")
    steps, static = _budget(engine, max_steps)
    return _solve.lower(fn, params0, args, param_mask, steps, **static, tol=tol, lam0=lam0,
                        with_cov=bool(covariance)).compile()


def fit_curve(model: Callable, x, y, p0, *, sigma=None, **kw) -> LSQResult:
    """Fit ``y ~ model(x, p)`` for ONE data set (convenience wrapper, B = 1).

    ``model(x, p)`` must be a hashable module-level function. ``sigma`` (per point) weights
    the residuals ``(model - y) / sigma``. Returns an :class:`LSQResult` with B = 1.
    """
    x = jnp.asarray(x)
    y = jnp.asarray(y)
    s = jnp.ones_like(y) if sigma is None else jnp.asarray(sigma)
    ok = jnp.isfinite(y) & jnp.isfinite(x if x.ndim == 1 else x[..., 0]) & (s > 0)
    args = (x[None], jnp.where(ok, y, 0.0)[None], jnp.where(ok, s, 1.0)[None], ok[None])
    return least_squares(curve_residual(model), jnp.asarray(p0, y.dtype)[None], args, **kw)


def fit_curves(model: Callable, x, y, p0, *, sigma=None, **kw) -> LSQResult:
    """Batched :func:`fit_curve`: x, y (B, m) (NaN in y = missing), p0 (B, n)."""
    x = jnp.asarray(x)
    y = jnp.asarray(y)
    s = jnp.ones_like(y) if sigma is None else jnp.broadcast_to(jnp.asarray(sigma), y.shape)
    ok = jnp.isfinite(y) & (s > 0)
    args = (x, jnp.where(ok, y, 0.0), jnp.where(ok, s, 1.0), ok)
    return least_squares(curve_residual(model), jnp.asarray(p0, y.dtype), args, **kw)


_CURVE_CACHE: dict = {}


def curve_residual(model: Callable):
    """The (cached, hence jit-cache friendly) residual function ``(model(x, p) - y) / sigma``."""
    if model not in _CURVE_CACHE:
        _CURVE_CACHE[model] = partial(_curve_residual, model)
    return _CURVE_CACHE[model]


def _curve_residual(model, p, args):
    x, y, s, ok = args
    return jnp.where(ok, (model(x, p) - y) / s, 0.0), ok


def confidence_interval(result: LSQResult, level: float = 0.95):
    """Two-sided Student-t intervals ``params +- t * stderr``, each (B, n)."""
    from scipy import stats

    dof = np.maximum(np.asarray(result.dof), 1)
    t = stats.t.ppf(0.5 + level / 2, dof)[..., None]
    p = np.asarray(result.params)
    se = np.asarray(result.stderr)
    return p - t * se, p + t * se


def minimize_optax(loss: Callable, params0, args=None, *, optimizer=None, steps: int = 500, tol: float = 1e-10):
    """Minimise a scalar ``loss(params, args)`` of one large problem with optax.

    For joint problems whose dense normal matrix is too big for LM. Default optimizer:
    ``optax.lbfgs()`` with its zoom line search. Returns ``(params, final_loss, status, steps)``.
    """
    import optax

    opt = optimizer or optax.lbfgs()
    value_and_grad = optax.value_and_grad_from_state(lambda p: loss(p, args))

    @jax.jit
    def run(p0):
        state = opt.init(p0)

        def body(carry):
            p, st, it, _ = carry
            v, g = value_and_grad(p, state=st)
            upd, st = opt.update(g, st, p, value=v, grad=g, value_fn=lambda q: loss(q, args))
            return optax.apply_updates(p, upd), st, it + 1, optax.tree.norm(g)

        def cond(carry):
            return (carry[2] < steps) & (carry[3] > tol)

        return jax.lax.while_loop(cond, body, (p0, state, 0, jnp.asarray(jnp.inf, p0.dtype)))

    p, _, it, gnorm = run(jnp.asarray(params0))
    v = loss(p, args)
    status = jnp.where(~jnp.isfinite(v), Status.DIVERGED, jnp.where(gnorm <= tol, Status.CONVERGED, Status.MAX_STEPS))
    return p, v, status, it
