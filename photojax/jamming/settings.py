"""Settings of the jamming simulation (config ``[jamming]``, the ``photojax jamming`` CLI).

Pure Python (no jax, no jax-md), so the command line and the config reference can be built
where the ``jamming`` extra is not installed.
"""
from __future__ import annotations

from dataclasses import dataclass

from photojax.settings import Settings, setting

__all__ = ["DISTRIBUTIONS", "PHI_CAP", "POTENTIALS", "PROTOCOLS", "ProtocolSettings"]

#: pair potential -> exponent ``a`` of ``U = eps / a (1 - r / s)^a``
POTENTIALS = {"harmonic": 2.0, "hertz": 2.5}
DISTRIBUTIONS = ("exp", "bidisperse", "poly")
PROTOCOLS = ("decompress", "compress")
PHI_CAP = 0.97  #: the largest packing fraction a system is built for (neighbour cutoff)


def _check_below(v) -> tuple:
    """A tuple (possibly empty) of ``phi_c - phi`` offsets, each in (0, 0.5]."""
    msg = "must be a list of numbers in (0, 0.5]"
    if isinstance(v, (str, bytes)) or not hasattr(v, "__iter__"):
        raise ValueError(f"{msg}, got {v!r}")
    out = []
    for x in v:
        if isinstance(x, bool) or not isinstance(x, (int, float)) or not (0.0 < float(x) <= 0.5):
            raise ValueError(f"{msg}, got {v!r}")
        out.append(float(x))
    return tuple(out)


@dataclass(frozen=True)
class ProtocolSettings(Settings):
    """One jamming study: the samples (size distribution, potential, box), the FIRE
    minimiser's tolerances and the decompression / compression protocol.

    Units: lengths in the distribution's mean diameter ``d``, energies in ``eps``, forces in
    ``eps / d``, pressures in ``eps / d^2``. ``"auto"`` tolerances follow the float precision
    (``jax_enable_x64``) and the potential (see :class:`photojax.jamming.JammingSystem`).
    """

    section = "jamming"
    # ---- the samples
    n: int = setting(256, "number of disks per sample", lo=2, hi=1_000_000, integer=True)
    dist: str = setting("poly", "size distribution: 'exp' (the paper's 80/20 mixture, 0.74/0.86), "
                        "'bidisperse' (50:50, ratio 1.4), 'poly' (uniform in [1 - w, 1 + w])",
                        choices=DISTRIBUTIONS)
    poly_width: float = setting(0.2, "'poly': half width w of the uniform diameter distribution", units="d",
                                lo=0.0, hi=0.99)
    potential: str = setting("harmonic", "pair potential: 'harmonic' (a = 2, linear force law) or 'hertz' "
                             "(a = 5/2)", choices=tuple(sorted(POTENTIALS)))
    periodic: bool = setting(True, "periodic box (else a square box with walls)")
    n_seeds: int = setting(3, "number of samples of a study (seeds 0 .. n_seeds - 1)", lo=1, hi=100_000,
                           integer=True)
    # ---- the minimiser
    ftol: object = setting("auto", "FIRE stops when the largest net force on a disk is below this; 'auto': "
                           "1e-12 (harmonic) / 1e-13 (hertz) in float64, 1e-5 in float32", units="eps/d",
                           lo=0.0, hi=1.0, open_lo=True, choices=("auto",))
    e_floor: object = setting("auto", "energy per disk below which a state counts as unjammed and relaxed; "
                              "'auto': 1e-30 in float64, 1e-14 in float32", units="eps", lo=0.0, hi=1.0,
                              choices=("auto",))
    p_jam: object = setting("auto", "virial pressure above which a state counts as jammed; 'auto': 1e-9 "
                            "(harmonic) / 1e-11 (hertz) in float64, 1e-4 in float32", units="eps/d^2",
                            lo=0.0, hi=1.0, choices=("auto",))
    max_steps: int = setting(50_000, "FIRE step budget per state", lo=1, hi=100_000_000, integer=True)
    dr_threshold: float = setting(0.15, "neighbour-list skin: lists are rebuilt once a disk moved half of it",
                                  units="d", lo=0.0, hi=2.0, open_lo=True)
    dt_max: float = setting(0.5, "largest FIRE time step", lo=0.0, hi=10.0, open_lo=True)
    # ---- the protocol
    protocol: str = setting("decompress", "'decompress' (quench at phi_max, then decompress through phi_c) or "
                            "'compress' (from a dilute state at phi_min)", choices=PROTOCOLS)
    phi_max: float = setting(0.86, "decompress: packing fraction of the quenched random start (phi_c depends "
                             "on it: 0.86 -> ~0.841, 0.92 -> ~0.845); compress: the last state",
                             lo=0.0, hi=PHI_CAP, open_lo=True)
    phi_min: float = setting(0.80, "compress: the dilute start; decompress: the coarse steps stop here",
                             lo=0.0, hi=PHI_CAP, open_lo=True)
    coarse_step: float = setting(0.01, "packing-fraction step of the coarse part of the path", lo=0.0, hi=0.2,
                                 open_lo=True)
    phi_tol: float = setting(1e-5, "width of the final bisection bracket around phi_c", lo=0.0, hi=0.1,
                             open_lo=True)
    max_trials: int = setting(40, "largest number of bisection (and step-down) trials", lo=1, hi=1000,
                              integer=True)
    n_fine: int = setting(20, "fine states at log-spaced phi - phi_c in [offset_lo, offset_hi]", lo=1,
                          hi=1000, integer=True)
    offset_lo: float = setting(2e-5, "smallest fine offset phi - phi_c", lo=0.0, hi=0.5, open_lo=True)
    offset_hi: float = setting(1e-2, "largest fine offset phi - phi_c", lo=0.0, hi=0.5, open_lo=True)
    below: tuple = setting((1e-4, 1e-3, 3e-3, 1e-2), "unjammed states at phi_c - these offsets "
                           "(decompress), each in (0, 0.5]", check=_check_below, kind="list[float]")
    # ---- the analysis
    min_contacts: int = setting(3, "rattler threshold: disks with fewer contacts are removed iteratively "
                                "(3 frictionless, 2 the paper's experiment)", lo=1, hi=12, integer=True)
