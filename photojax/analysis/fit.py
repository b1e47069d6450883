"""The fit report shared by the jamming fits, and the plumbing every fit uses: data
preparation, the solver's first batch row, and the sanity-checked report."""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from photojax.inverse.lsq import Status


class FitReport(NamedTuple):
    """A fit's outcome.

    Attributes:
      name: model name.
      params, stderr: dicts by parameter name (fixed parameters have stderr 0).
      ci: dict of (low, high) 95 % (or ``level``) Student-t intervals.
      rmse: root mean squared residual (in the fitted space: log10 for ``log=True`` fits).
      n: number of data points used.
      status: :class:`photojax.inverse.lsq.Status` code of the solver.
      ok: solver converged and all sanity checks passed.
      message: "" or why the fit is not ok.
      extra: dict of model-specific information (e.g. the Henkes-Chakraborty bound).
    """

    name: str
    params: dict
    stderr: dict
    ci: dict
    rmse: float
    n: int
    status: int
    ok: bool
    message: str
    extra: dict

    def pm(self, key: str) -> float:
        """Half width of the interval of ``key``."""
        lo, hi = self.ci[key]
        return 0.5 * (hi - lo)


def safe_pow(x, p):
    """``x^p`` for ``x > 0``, 0 elsewhere, with a finite gradient everywhere (jax)."""
    pos = x > 0
    return jnp.where(pos, jnp.where(pos, x, 1.0) ** p, 0.0)


def fit_report(name, names, res_row, fixed, level, n_used, checks, extra=None, transform=None) -> FitReport:
    """A :class:`FitReport` from one problem's least-squares result, with its sanity checks.

    Args:
      name: model name.
      names: parameter names, in the order of ``res_row.params``.
      res_row: one row of a :class:`photojax.inverse.lsq.LSQResult` (:func:`first_row`).
      fixed: per parameter, whether it was held fixed (its stderr is reported as 0).
      level: confidence level of the Student-t intervals (``dof`` of the fit).
      n_used: number of data points the fit used.
      checks: ``params -> [(ok, message), ...]``, the model's own sanity checks.
      extra: model-specific information for the report.
      transform: ``(params, stderr, ci) -> (params, stderr, ci)``, e.g. adding ``b`` from
        ``log10_b``.

    Returns:
      the report; ``ok`` False and ``message`` saying why when the solver did not converge,
      there are too few points, a value or a free parameter's uncertainty is not finite,
      or a check fails.
    """
    from scipy import stats

    p = np.asarray(res_row.params, float)
    se = np.asarray(res_row.stderr, float)
    dof = max(int(res_row.dof), 1)
    t = stats.t.ppf(0.5 + level / 2, dof)
    params = {k: float(v) for k, v in zip(names, p)}
    stderr = {k: (0.0 if fixed[i] else float(se[i])) for i, k in enumerate(names)}
    ci = {k: (params[k] - t * stderr[k], params[k] + t * stderr[k]) for k in names}
    if transform:
        params, stderr, ci = transform(params, stderr, ci)
    rmse = float(np.sqrt(2 * float(res_row.cost) / max(n_used, 1)))
    status = int(res_row.status)
    msgs = []
    if status != Status.CONVERGED:
        msgs.append(f"solver status {Status.name(status)}")
    if n_used < len(names) - int(np.sum(fixed)) + 1:
        msgs.append(f"too few points ({n_used})")
    if not all(np.isfinite(v) for v in params.values()):
        msgs.append("non-finite parameters")
    free_se = [stderr[k] for i, k in enumerate(names) if not fixed[i]]
    if not all(np.isfinite(free_se)):
        msgs.append("non-finite uncertainties (degenerate fit)")
    for ok, msg in checks(params):
        if not ok:
            msgs.append(msg)
    return FitReport(name, params, stderr, ci, rmse, int(n_used), status, not msgs, "; ".join(msgs), extra or {})


def prepare(phi, y, sigma=None, select=None):
    """Flatten and validate fit data.

    Args:
      phi: (n,) abscissae; y: (n,) data; sigma: (n,) uncertainties of ``y`` or None;
      select: (n,) bool, the points to use, or None.

    Returns:
      ``(phi, y, w, valid)`` (n,): ``y`` zeroed and the weights ``w = 1/sigma`` set to 1 where
      ``valid`` is False (non-finite data or weights, non-positive weights, not selected).
    """
    phi = np.asarray(phi, float).ravel()
    y = np.asarray(y, float).ravel()
    if phi.shape != y.shape:
        raise ValueError(f"phi {phi.shape} and the data {y.shape} must have the same length")
    w = np.ones_like(y) if sigma is None else 1.0 / np.asarray(sigma, float).ravel()
    valid = np.isfinite(phi) & np.isfinite(y) & np.isfinite(w) & (w > 0)
    if select is not None:
        valid &= np.asarray(select, bool)
    return phi, np.where(valid, y, 0.0), np.where(valid, w, 1.0), valid


def first_row(res):
    """The first problem of a batched least-squares result (host arrays)."""
    return type(res)(*[np.asarray(v)[0] for v in res])
