"""``photojax jamming``: frictionless jamming simulation (jax-md) and its analysis."""
from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from photojax.jamming.settings import ProtocolSettings

# CLI option -> ProtocolSettings field (the parser is built from the settings alone, so it
# works without the jamming extra)
_FIELDS = {"n": "n", "dist": "dist", "poly_width": "poly_width", "potential": "potential", "seeds": "n_seeds",
           "nphi": "n_fine", "protocol": "protocol", "phi_max": "phi_max", "phi_tol": "phi_tol",
           "min_contacts": "min_contacts"}


def _field(name: str):
    return next(f for f in dataclasses.fields(ProtocolSettings) if f.name == name)


def _help(name: str) -> str:
    f = _field(name)
    return f"{f.metadata['doc']} (default {f.default})"


def add_arguments(p: argparse.ArgumentParser) -> None:
    d = ProtocolSettings()
    p.add_argument("--n", type=int, default=d.n, help=_help("n"))
    p.add_argument("--dist", choices=_field("dist").metadata["choices"], default=d.dist, help=_help("dist"))
    p.add_argument("--poly-width", type=float, default=d.poly_width, help=_help("poly_width"))
    p.add_argument("--potential", choices=_field("potential").metadata["choices"], default=d.potential)
    p.add_argument("--seeds", type=int, default=d.n_seeds, help=_help("n_seeds"))
    p.add_argument("--out", type=Path, default=Path("jamming_out"), help="output directory")
    p.add_argument("--nphi", type=int, default=d.n_fine, help=_help("n_fine"))
    p.add_argument("--protocol", choices=_field("protocol").metadata["choices"], default=d.protocol)
    p.add_argument("--walls", action="store_true", help="box with walls instead of periodic")
    p.add_argument("--phi-max", type=float, default=d.phi_max, help=_help("phi_max"))
    p.add_argument("--phi-tol", type=float, default=d.phi_tol, help=_help("phi_tol"))
    p.add_argument("--ftol", type=float, default=None, help=_help("ftol"))
    p.add_argument("--min-contacts", type=int, default=d.min_contacts, help=_help("min_contacts"))
    p.add_argument("--no-states", action="store_true", help="do not write the npz states")
    p.add_argument("--no-figures", action="store_true")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def settings_of(args) -> ProtocolSettings:
    """The :class:`ProtocolSettings` of parsed ``photojax jamming`` arguments (checked)."""
    kw = {field: getattr(args, opt) for opt, field in _FIELDS.items()}
    return ProtocolSettings(periodic=not args.walls, ftol="auto" if args.ftol is None else args.ftol, **kw)


def run(args) -> int:
    import jax

    from photojax.files import jsonable
    from photojax.jamming import fit_summary, observables_table, run_ensemble, save_state

    jax.config.update("jax_enable_x64", True)
    if args.n < 16:
        raise ValueError(f"--n must be >= 16, got {args.n}")
    if args.seeds < 1:
        raise ValueError(f"--seeds must be >= 1, got {args.seeds}")
    s = settings_of(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    sweeps = run_ensemble(s.n, dist=s.dist, potential=s.potential, seeds=range(s.n_seeds), settings=s,
                          progress=not args.quiet)
    t_sim = time.perf_counter() - t0
    if not args.no_states:
        sd = out / "states"
        sd.mkdir(exist_ok=True)
        for sw in sweeps:
            for i, st in enumerate(sw.states):
                save_state(sd / f"seed{sw.seed}_{i:03d}_phi{st.phi:.6f}.npz", st)
    df = observables_table(sweeps, min_contacts=s.min_contacts)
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
