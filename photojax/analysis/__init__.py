"""Jamming analysis shared by experiments (image pipeline) and simulations (:mod:`photojax.jamming`).

* :mod:`~photojax.analysis.network`: contact numbers, rattlers, Z (with a force threshold), the fabric tensor;
* :mod:`~photojax.analysis.voronoi`: Voronoi cell areas;
* :mod:`~photojax.analysis.stress`: per-disk Cauchy stress and pressure, the frame mean, virial
  and wall pressures, the mean overlap;
* :mod:`~photojax.analysis.tensors`: principal values, shear and anisotropy of (2, 2) tensors;
* :mod:`~photojax.analysis.fit`: :class:`FitReport` and the plumbing shared by the fits;
* :mod:`~photojax.analysis.powerlaws`: the paper's fits (Majmudar et al. 2007): power laws
  ``Z - Zc = a (phi - phi_c)^beta`` and ``P = b (phi - phi_c)^psi``, the phi_c scan of
  Table S-I, phi_c by the paper's two criteria;
* :mod:`~photojax.analysis.jamming_laws`: the Henkes-Chakraborty relation, exponential rattler
  decay and the bulk modulus ``B = phi dP/dphi``.

Every fit goes through :func:`photojax.inverse.lsq.least_squares` and returns a :class:`FitReport`
whose ``ok`` is False (with a ``message``) when the solver did not converge or the result
fails sanity checks (non-finite values or intervals, exponent out of range, phi_c outside the
data, too few points): failure is reported, never garbage.

Conventions: contacts with ``partner == WALL`` count as contacts; padded (``NONE``/masked)
do not. Stress is compressive-positive, ``P = tr(sigma)``.
"""
from photojax.analysis.fit import FitReport
from photojax.analysis.jamming_laws import bulk_modulus, fit_henkes_chakraborty, fit_rattler_decay, henkes_chakraborty
from photojax.analysis.network import (contact_counts, coordination, fabric_tensor, force_threshold, live_contacts,
                                       rattler_fraction, rattlers)
from photojax.analysis.powerlaws import (fit_contact_number, fit_pressure, phi_c_criteria, phi_c_scan, power_law_curve,
                                         table_markdown)
from photojax.analysis.stress import (contact_vectors, disk_stress, mean_overlap, mean_pressure, mean_stress, pressure,
                                      virial_pressure, virial_stress, wall_pressure)
from photojax.analysis.tensors import anisotropy, principal_stresses, shear_stress
from photojax.analysis.voronoi import voronoi_areas

__all__ = ["FitReport", "anisotropy", "bulk_modulus", "contact_counts", "contact_vectors", "coordination",
           "disk_stress", "fabric_tensor", "fit_contact_number", "fit_henkes_chakraborty", "fit_pressure",
           "fit_rattler_decay", "force_threshold", "henkes_chakraborty", "live_contacts", "mean_overlap", "mean_pressure", "mean_stress",
           "phi_c_criteria", "phi_c_scan", "power_law_curve", "pressure", "principal_stresses", "rattler_fraction",
           "rattlers", "shear_stress", "table_markdown", "virial_pressure", "virial_stress", "voronoi_areas",
           "wall_pressure"]
