"""``photojax jamming``: frictionless jamming simulation (jax-md) and its analysis."""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from photojax.jamming import DISTRIBUTIONS, POTENTIALS


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--n", type=int, default=256, help="number of disks (default 256)")
    p.add_argument("--dist", choices=DISTRIBUTIONS, default="poly",
                   help="size distribution: exp (paper's 80/20, 0.74/0.86), bidisperse (50:50, 1.4), poly (uniform)")
    p.add_argument("--poly-width", type=float, default=0.2, help="poly: diameters uniform in [1-w, 1+w]")
    p.add_argument("--potential", choices=sorted(POTENTIALS), default="harmonic")
    p.add_argument("--seeds", type=int, default=3, help="number of samples (seeds 0..S-1)")
    p.add_argument("--out", type=Path, default=Path("jamming_out"), help="output directory")
    p.add_argument("--nphi", type=int, default=20, help="fine phi values (log-spaced in phi - phi_c)")
    p.add_argument("--protocol", choices=("decompress", "compress"), default="decompress")
    p.add_argument("--walls", action="store_true", help="box with walls instead of periodic")
    p.add_argument("--phi-max", type=float, default=0.86,
                   help="decompress: quench phi of the random start (phi_c depends on it: 0.86 -> ~0.841, 0.92 -> ~0.845)")
    p.add_argument("--phi-tol", type=float, default=1e-5, help="bisection tolerance on phi_c")
    p.add_argument("--ftol", type=float, default=None, help="FIRE force tolerance (eps/d)")
    p.add_argument("--min-contacts", type=int, default=3, help="rattler threshold (3 frictionless, 2 paper)")
    p.add_argument("--no-states", action="store_true", help="do not write the npz states")
    p.add_argument("--no-figures", action="store_true")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args) -> int:
    import jax

    from photojax.files import jsonable
    from photojax.jamming import default_offsets, fit_summary, observables_table, run_ensemble, save_state

    jax.config.update("jax_enable_x64", True)
    if args.n < 16:
        raise ValueError(f"--n must be >= 16, got {args.n}")
    if args.seeds < 1:
        raise ValueError(f"--seeds must be >= 1, got {args.seeds}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    sweeps = run_ensemble(args.n, dist=args.dist, potential=args.potential, seeds=range(args.seeds),
                          protocol=args.protocol, periodic=not args.walls, progress=not args.quiet,
                          system_kw={"poly_width": args.poly_width, "ftol": args.ftol},
                          offsets=default_offsets(args.nphi), phi_max=args.phi_max, phi_tol=args.phi_tol)
    t_sim = time.perf_counter() - t0
    if not args.no_states:
        sd = out / "states"
        sd.mkdir(exist_ok=True)
        for sw in sweeps:
            for i, st in enumerate(sw.states):
                save_state(sd / f"seed{sw.seed}_{i:03d}_phi{st.phi:.6f}.npz", st)
    df = observables_table(sweeps, min_contacts=args.min_contacts)
    df.to_csv(out / "observables.csv", index=False)
    summary = fit_summary(df)
    from photojax import analysis as an

    scan = an.phi_c_scan(df.dphi[df.converged] + summary["phi_c"]["mean"], df.Z_nr[df.converged], df.Z[df.converged],
                         summary["phi_c"]["mean"] + np.linspace(-4e-4, 4e-4, 9))
    scan.to_csv(out / "table_S1.csv", index=False)
    (out / "table_S1.md").write_text(an.table_markdown(scan) + "\n")
    n_states = int(sum(len(s.states) for s in sweeps))
    summary.update({
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items() if not k.startswith("_")},
        "timings": {"simulation_s": t_sim, "total_s": time.perf_counter() - t0, "states": n_states,
                    "per_state_s": t_sim / max(n_states, 1),
                    "minimisations": int(sum(s.n_minimisations for s in sweeps)),
                    "fire_steps": int(sum(s.steps for s in sweeps))},
    })
    if not args.no_figures:
        from photojax.plot import jamming_figures

        summary["figures"] = [str(p) for p in jamming_figures(df, summary, out)]
    (out / "summary.json").write_text(json.dumps(jsonable(summary), indent=2))
    pcs = summary["phi_c"]
    print(f"phi_c = {pcs['mean']:.5f} (seeds {', '.join(f'{v:.5f}' for v in pcs['per_seed'])}); "
          f"Zc(no rattlers) = {summary['Z_without_rattlers']['params'].get('Zc', float('nan')):.3f}, "
          f"beta = {summary['Z_without_rattlers']['params'].get('beta', float('nan')):.3f}, "
          f"psi = {summary['P']['params'].get('psi', float('nan')):.3f}; {n_states} states in {t_sim:.1f} s -> {out}")
    if summary["not_converged"]:
        print(f"warning: {summary['not_converged']} states did not reach the force tolerance (see observables.csv)")
    return 0
