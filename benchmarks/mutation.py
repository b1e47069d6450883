"""Hand-rolled mutation run over photojax's physics and solver modules (not run in CI).

Each mutant is one plausible physics or logic bug (a sign flip, a factor 2 or sqrt(2), a
wrong axis, an off-by-one, ``>`` for ``>=``) applied alone to a copy of the package; the
tests that cover that module run with ``-x -q``; a mutant is *caught* when they fail (or time
out) and *survives* when they pass. An explicit list keeps the run bounded and predictable
(a full mutmut run over these modules is hours of JAX compilation on a CPU).

Usage::

    python benchmarks/mutation.py [--only NAME ...] [--timeout 300] [--out benchmarks/results]

Writes ``mutation.json`` and ``mutation.md`` (score, every mutant's outcome and time, and the
triage of the survivors from ``TRIAGE`` below) into ``--out``.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

FWD = ["tests/test_forward.py", "-k", "brazilian or equilibrium or convention or rim_fringe or nullspace or cos_sqrt"]
FIT = ["tests/test_fit.py", "-k", "covariance or intervals or status or recover"]
AN = ["tests/test_analysis.py"]
ZS = ["tests/test_solve.py", "-k", "zscore"]
CAL = ["tests/test_calibrate.py", "-k", "recovers or check_calibration or api"]

# (name, file, old text, new text, tests). ``old`` must occur exactly once in ``file``.
MUTANTS = [
    # forward/stress.py: the Flamant solution
    ("stress-weight-sign", "photojax/forward/stress.py", "coef = -(2.0 / (jnp.pi * m_per_px)) * f",
     "coef = (2.0 / (jnp.pi * m_per_px)) * f", FWD),
    ("stress-weight-factor2", "photojax/forward/stress.py", "coef = -(2.0 / (jnp.pi * m_per_px)) * f",
     "coef = -(4.0 / (jnp.pi * m_per_px)) * f", FWD),
    ("stress-contact-point-axis", "photojax/forward/stress.py", "R * jnp.cos(beta), R * jnp.sin(beta),",
     "R * jnp.sin(beta), R * jnp.cos(beta),", FWD),
    ("stress-direction-sign", "photojax/forward/stress.py", "-jnp.cos(beta - alpha), -jnp.sin(beta - alpha)",
     "-jnp.cos(beta + alpha), -jnp.sin(beta + alpha)", FWD),
    ("stress-syy-wrong-axis", "photojax/forward/stress.py", "syy = syy + w * dy * dy", "syy = syy + w * dx * dy",
     FWD),
    ("stress-inverse-power", "photojax/forward/stress.py", "(inv * inv)", "(inv)", FWD),
    ("stress-isotropic-2pi", "photojax/forward/stress.py", "/ (2.0 * jnp.pi * radius_px * m_per_px)",
     "/ (jnp.pi * radius_px * m_per_px)", FWD),
    ("principal-difference-4", "photojax/forward/stress.py", "return (sxx - syy) ** 2 + 4.0 * sxy ** 2",
     "return (sxx - syy) ** 2 + 2.0 * sxy ** 2", FWD),
    # forward/optics.py: the photoelastic law
    ("optics-phase-2pi", "photojax/forward/optics.py", "k2 = (2.0 * jnp.pi / f_sigma) ** 2",
     "k2 = (jnp.pi / f_sigma) ** 2", FWD),
    ("optics-dark-bright-swap", "photojax/forward/optics.py", "0.5 * (1.0 - c) if polariscope == \"dark\"",
     "0.5 * (1.0 + c) if polariscope == \"dark\"", FWD),
    ("optics-cos-series-sign", "photojax/forward/optics.py", "series = 1.0 - xs / 2.0", "series = 1.0 + xs / 2.0",
     FWD),
    ("optics-small-branch-threshold", "photojax/forward/optics.py", "small = x < 1e-2", "small = x < 1e1", FWD),
    # inverse/lsq.py: the shared least squares and its uncertainties
    ("lsq-cov-cost-not-rss", "photojax/inverse/lsq.py", "cov, se, dof = _covariance(JTJ, 2.0 * c, nv, pm)",
     "cov, se, dof = _covariance(JTJ, c, nv, pm)", FIT + ["tests/test_solve.py", "-k", "zscore"]),
    ("lsq-dof-off-by-one", "photojax/inverse/lsq.py", "dof = n_valid - jnp.sum(pm)",
     "dof = n_valid - jnp.sum(pm) + 1", FIT),
    ("lsq-dof-ignores-params", "photojax/inverse/lsq.py", "dof = n_valid - jnp.sum(pm)", "dof = n_valid", FIT),
    ("lsq-ci-level", "photojax/inverse/lsq.py", "t = stats.t.ppf(0.5 + level / 2, dof)[..., None]",
     "t = stats.t.ppf(level, dof)[..., None]", FIT),
    ("lsq-accept-worse-step", "photojax/inverse/lsq.py", "ok = jnp.isfinite(cn) & ((cn < c) | first)",
     "ok = jnp.isfinite(cn) & ((cn <= c * 1.5) | first)", FIT),
    ("lsq-damping-sign", "photojax/inverse/lsq.py", "A = JTJ2 + lam2 * jnp.diag(d)", "A = JTJ2 - lam2 * jnp.diag(d)",
     FIT),
    # inverse/result.py: the per-disk result and its status
    ("result-stderr-variance", "photojax/inverse/result.py",
     "se = np.nan_to_num(np.sqrt(np.maximum(np.diagonal(covx, axis1=1, axis2=2), 0.0)), nan=np.inf)",
     "se = np.nan_to_num(np.maximum(np.diagonal(covx, axis1=1, axis2=2), 0.0), nan=np.inf)", ZS),
    ("result-ft-axis-swap", "photojax/inverse/result.py",
     "np.where(kmask, se[:, :K], 0.0), np.where(kmask, se[:, K:], 0.0)",
     "np.where(kmask, se[:, :K], 0.0), np.where(kmask, se[:, :K], 0.0)", ZS),
    ("result-failed-threshold", "photojax/inverse/result.py",
     "return float(settings.fail_factor) * np.sqrt(",
     "return 0.5 * float(settings.fail_factor) * np.sqrt(",
     ["tests/test_status.py", "-k", "honest or failed_named"]),
    # image/contacts.py: contact candidates (non-contacts must be left out)
    ("candidates-window-lower", "photojax/image/contacts.py", "ok = (d >= s * (1 - tol)) & (d <= s * (1 + tol))",
     "ok = (d <= s * (1 + tol))", ["tests/test_detect.py", "-k", "candidates or duplicates"]),
    ("candidates-window-2tol", "photojax/image/contacts.py", "ok = (d >= s * (1 - tol)) & (d <= s * (1 + tol))",
     "ok = (d >= s * (1 - tol)) & (d <= s * (1 + 2 * tol))",
     ["tests/test_detect.py", "-k", "candidates or duplicates"]),
    ("validate-either-side", "photojax/image/contacts.py", "valid = ok_i & ok_j", "valid = ok_i | ok_j",
     ["tests/test_detect.py", "-k", "candidates"]),
    # image/calibration.py: calibrate's trust checks
    ("calibrate-blur-check-radius", "photojax/image/calibration.py", "if v[\"blur_sigma_px\"] > r_min / 4:",
     "if v[\"blur_sigma_px\"] > r_min * 4:", CAL),
    ("calibrate-fixed-blur-start", "photojax/image/calibration.py",
     "(max(optics.blur_sigma_px, 0.5) if \"blur_sigma_px\" in fit else optics.blur_sigma_px)",
     "max(optics.blur_sigma_px, 0.5)", CAL),
    # analysis: jamming power laws and the fit report
    ("fit-report-ci-t", "photojax/analysis/fit.py", "t = stats.t.ppf(0.5 + level / 2, dof)",
     "t = stats.t.ppf(level, dof)", AN),
    ("fit-report-ci-2t", "photojax/analysis/fit.py",
     "ci = {k: (params[k] - t * stderr[k], params[k] + t * stderr[k]) for k in names}",
     "ci = {k: (params[k] - 2 * t * stderr[k], params[k] + 2 * t * stderr[k]) for k in names}", AN),
    ("fit-report-dof-plus-one", "photojax/analysis/fit.py", "dof = max(int(res_row.dof), 1)",
     "dof = max(int(res_row.dof), 1) + 1", AN),
    ("powerlaw-start-above-gte", "photojax/analysis/powerlaws.py", "    above = valid & (phi > pc)\n",
     "    above = valid & (phi >= pc - 1e-3)\n", AN),
    ("powerlaw-log-b-delta", "photojax/analysis/powerlaws.py", "se[\"b\"] = p[\"b\"] * np.log(10) * se[\"log10_b\"]",
     "se[\"b\"] = p[\"b\"] * se[\"log10_b\"]", AN),
    ("powerlaw-offset-sign", "photojax/analysis/powerlaws.py", "model = offset + amp * safe_pow(phi - pc, expo)",
     "model = offset - amp * safe_pow(phi - pc, expo)", AN),
    ("powerlaw-weight-squared", "photojax/analysis/powerlaws.py", "return jnp.where(ok, (model - y) * w, 0.0), ok",
     "return jnp.where(ok, (model - y) * w * w, 0.0), ok", AN),
]

# triage of the survivors of the last recorded run: name -> one line
TRIAGE: dict = {
    'optics-cos-series-sign': (
        "missing test (the subset's tests never reach the series branch x < 1e-2) -> added "
        'tests/test_forward.py::test_cos_sqrt_and_fast_cos_match_numpy; caught on rerun'
    ),
    'optics-small-branch-threshold': (
        'missing test (the 5-term series used up to x = 10 agrees with itself at the branch) -> added '
        'tests/test_forward.py::test_cos_sqrt_and_fast_cos_match_numpy; caught on rerun'
    ),
    'lsq-accept-worse-step': (
        'accepted: LM accepting uphill steps (cost up to 1.5x) still converges to the same optimum on '
        'every test problem (the gain-ratio damping recovers); the rule is about robustness and iteration'
        ' count, which tests do not time'
    ),
    'powerlaw-start-above-gte': (
        'missing test (the start and the point count used >= phi_c - 1e-3; the fit itself reaches the '
        'same optimum) -> added tests/test_analysis.py::test_fits_count_only_points_above_phi_c; caught '
        'on rerun'
    ),
    'powerlaw-weight-squared': (
        'missing test: every power-law test fits unweighted or uniformly weighted data, where w^2 for w '
        'is equivalent (s^2 absorbs the scale); a heteroscedastic-sigma z-score test would catch it; not '
        'added'
    ),
    'calibrate-fixed-blur-start': (
        'missing test: a fixed blur below 0.5 px was fitted at 0.5 px (the reported value is the fixed '
        'one either way); on the test image (rendered with supersampling) the rms does not tell 0.2 from '
        '0.5 px, so no test here sees which blur the fit used; not added'
    ),
}


def _resolve(mutants):
    """Drop the placeholder entries (old text None) and check every old text occurs once."""
    out = []
    for name, path, old, new, tests in mutants:
        if old is None:
            continue
        text = (ROOT / path).read_text()
        if text.count(old) != 1:
            raise SystemExit(f"mutant {name}: the text to replace occurs {text.count(old)} times in {path}")
        out.append((name, path, old, new, tests))
    return out


def run_one(work: Path, mutant, timeout: float) -> dict:
    """Apply ``mutant`` in the copy ``work``, run its tests, restore the file."""
    name, path, old, new, tests = mutant
    shutil.rmtree(work / "tests")  # the tests as they are now (they may change during a long run)
    shutil.copytree(ROOT / "tests", work / "tests", ignore=shutil.ignore_patterns("__pycache__"))
    f = work / path
    orig = f.read_text()
    f.write_text(orig.replace(old, new, 1))
    t0 = time.time()
    env = dict(os.environ, PYTHONPATH=str(work), JAX_PLATFORMS="cpu")
    try:
        p = subprocess.run([sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *tests], cwd=work,
                           env=env, capture_output=True, text=True, timeout=timeout)
        outcome = "survived" if p.returncode == 0 else ("caught" if p.returncode == 1 else f"error({p.returncode})")
        tail = (p.stdout + p.stderr).strip().splitlines()[-1:] or [""]
    except subprocess.TimeoutExpired:
        outcome, tail = "timeout", [f"over {timeout:.0f} s"]
    finally:
        f.write_text(orig)
    return {"name": name, "file": path, "old": old, "new": new, "tests": " ".join(tests), "outcome": outcome,
            "seconds": round(time.time() - t0, 1), "last_line": tail[0][:200]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="*", help="run only these mutants")
    ap.add_argument("--timeout", type=float, default=300.0, help="seconds per mutant (a timeout counts as caught)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    a = ap.parse_args(argv)
    mutants = [m for m in _resolve(MUTANTS) if not a.only or m[0] in a.only]
    rows = []
    with tempfile.TemporaryDirectory(prefix="photojax-mut-") as tmp:
        work = Path(tmp)
        for sub in ("photojax", "tests"):
            shutil.copytree(ROOT / sub, work / sub, ignore=shutil.ignore_patterns("__pycache__"))
        shutil.copy(ROOT / "pyproject.toml", work / "pyproject.toml")
        for m in mutants:
            r = run_one(work, m, a.timeout)
            r["triage"] = TRIAGE.get(r["name"], "") if r["outcome"] == "survived" else ""
            rows.append(r)
            print(f"{r['outcome']:>9s} {r['seconds']:7.1f}s  {r['name']}", flush=True)
    caught = sum(r["outcome"] in ("caught", "timeout") for r in rows)
    summary = {"mutants": len(rows), "caught": caught, "survived": sum(r["outcome"] == "survived" for r in rows),
               "errors": sum(r["outcome"].startswith("error") for r in rows),
               "score": round(caught / max(len(rows), 1), 3), "wall_s": round(sum(r["seconds"] for r in rows), 1)}
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "mutation.json").write_text(json.dumps({"summary": summary, "mutants": rows}, indent=1) + "\n")
    lines = [f"# Mutation run: {caught} of {len(rows)} mutants caught (score {summary['score']:.2f})", "",
             "`python benchmarks/mutation.py` (hand-rolled, one mutant at a time; not run in CI).", "",
             "| mutant | file | outcome | s | triage |", "|---|---|---|---|---|"]
    lines += [f"| {r['name']} | {r['file']} | {r['outcome']} | {r['seconds']} | {r['triage']} |" for r in rows]
    (out / "mutation.md").write_text("\n".join(lines) + "\n")
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
