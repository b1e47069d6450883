"""Jamming benchmark (issue 5): N = 1950 polydisperse harmonic disks, decompression, 3 seeds,
>= 30 phi values per seed across phi_c (log-spaced near it), plus a smaller Hertzian run.

Writes benchmarks/results/jamming.json (targets vs measured, timings), jamming_fig2/3/4.png
(the paper's Fig. 2-4 from our data), jamming_hertz_fig2.png and jamming_table_S1.{csv,md}.

    python benchmarks/jamming.py            # full run (<= 10 min on a 2-core CPU)
    python benchmarks/jamming.py --quick    # N = 512, 2 seeds, fewer phi (about 1-2 min)
"""
from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

from photojax import analysis as an  # noqa: E402
from photojax import jamming as jm  # noqa: E402
from photojax.files import jsonable  # noqa: E402
from photojax.plot import jamming_figures  # noqa: E402

OUT = Path(__file__).resolve().parent / "results"
# beta: the paper's MD value 0.5015 is for Z with rattlers included (its Fig. 3 caption: Zc =
# 3.94, beta = 0.5015), so the 0.50 +- 0.05 target applies to that definition; beta without
# rattlers is reported next to it (the paper's experiment: 0.561).
TARGETS = {"phi_c": (0.837, 0.843), "Zc_nr": (3.9, 4.1), "beta": (0.45, 0.55), "psi": (0.95, 1.15),
           "psi_hertz": (1.4, 1.6), "total_s": (0, 600)}
REPORTED = ("beta_nr",)  # measured and reported, no target


def run(n, potential, seeds, n_fine, lo, below, phi_tol, progress):
    t = time.perf_counter()
    sw = jm.run_ensemble(n, dist="poly", potential=potential, seeds=seeds, progress=progress,
                         offsets=jm.default_offsets(n_fine, lo, 1e-2), below=below, phi_tol=phi_tol, phi_max=0.86)
    t_sim = time.perf_counter() - t
    t = time.perf_counter()
    df = jm.observables_table(sw)
    t_an = time.perf_counter() - t
    return sw, df, t_sim, t_an


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="N=512, 2 seeds, fewer phi values")
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--out", type=Path, default=OUT)
    a = ap.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    cpu0 = time.process_time()
    n, seeds, nf = (512, (0, 1), 14) if a.quick else (1950, (0, 1, 2), 28)
    sw, df, t_sim, t_an = run(n, "harmonic", seeds, nf, 1e-5, (1e-4, 1e-3, 1e-2), 1e-5, not a.no_progress)
    summ = jm.fit_summary(df, dphi_min=5e-5)
    pcm = summ["phi_c"]["mean"]
    conv = df.converged
    jam = conv & (df.dphi > 0)  # the scan fits the jammed side (seeds aligned on their own phi_c)
    scan = an.phi_c_scan(df.dphi[jam] + pcm, df.Z_nr[jam], df.Z[jam], pcm + np.array([-4e-4, -2e-4, -1e-4, -5e-5, 0.0, 5e-6]))
    prefix = "jamming_quick" if a.quick else "jamming"
    scan.to_csv(a.out / f"{prefix}_table_S1.csv", index=False)
    (a.out / f"{prefix}_table_S1.md").write_text(an.table_markdown(scan) + "\n")
    figs = jamming_figures(df, summ, a.out, prefix=prefix)
    crit = an.phi_c_criteria(df.phi[conv], df.P[conv], df.Z_nr[conv], z_target=4.0)
    # Hertzian (smaller)
    nh, sh = (256, (0,)) if a.quick else (256, (0, 1))
    swh, dfh, th_sim, th_an = run(nh, "hertz", sh, 12, 1e-4, (1e-3,), 1e-5, not a.no_progress)
    summh = jm.fit_summary(dfh, dphi_min=2e-4)
    figs += jamming_figures(dfh, summh, a.out, prefix=f"{prefix}_hertz")
    total = time.perf_counter() - t0
    n_states = len(df)
    zp = summ["Z_without_rattlers"]["params"]
    measured = {"phi_c": pcm, "Zc_nr": zp.get("Zc"), "beta": summ["Z_with_rattlers"]["params"].get("beta"),
                "beta_nr": zp.get("beta"), "psi": summ["P"]["params"].get("psi"),
                "psi_hertz": summh["P"]["params"].get("psi"), "total_s": total}
    verdict = {k: (measured[k] is not None and TARGETS[k][0] <= measured[k] <= TARGETS[k][1]) for k in TARGETS}
    res = {
        "benchmark": "jamming", "quick": a.quick,
        "machine": {"cpu_count": __import__("os").cpu_count(), "platform": platform.platform(),
                    "jax": jax.__version__, "device": str(jax.devices()[0])},
        "config": {"n": n, "dist": "poly (uniform diameters, +-20 %)", "potential": "harmonic", "seeds": list(seeds),
                   "protocol": "decompress from a random quench at phi = 0.86", "fine_offsets": nf,
                   "ftol": "1e-12 (harmonic), 1e-13 (hertz) eps/d, largest net force per disk; <= 50000 FIRE steps per state",
                   "hertz": {"n": nh, "seeds": list(sh)}},
        "targets": TARGETS, "measured": measured, "pass": verdict,
        "harmonic": summ, "hertz": summh, "phi_c_criteria": crit,
        "timings": {"total_s": total, "cpu_s": time.process_time() - cpu0,
                    "load_average_1_5_15min_at_end": list(__import__("os").getloadavg()), "harmonic_sim_s": t_sim, "harmonic_analysis_s": t_an, "hertz_sim_s": th_sim,
                    "hertz_analysis_s": th_an, "states_harmonic": n_states, "per_state_s": t_sim / n_states,
                    "minimisations": int(sum(s.n_minimisations for s in sw)),
                    "fire_steps": int(sum(s.steps for s in sw)),
                    "per_fire_step_ms": 1e3 * t_sim / max(sum(s.steps for s in sw), 1),
                    "states_hertz": len(dfh), "per_seed_s": [s.seconds for s in sw]},
        "table_S1": json.loads(scan.to_json(orient="records")),
        "figures": [str(p.name) for p in figs],
    }
    (a.out / f"{prefix}.json").write_text(json.dumps(jsonable(res), indent=2))
    df.to_csv(a.out / f"{prefix}_observables.csv", index=False)
    print(json.dumps(jsonable({"measured": measured, "pass": verdict, "timings": res["timings"]}), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
