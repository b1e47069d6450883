"""Inverse problem: contact forces from a photoelastic image.

:func:`fit_forces` fits every disk of a frame at once (:mod:`photojax.inverse.solve` lists
the steps); :func:`photojax.inverse.lsq.least_squares` is the batched solver every fit in
photojax goes through.
"""
from photojax.inverse.lsq import LSQResult, least_squares
from photojax.inverse.result import FitResult, condition_on_zero, contact_table
from photojax.inverse.settings import PRESETS, SolveSettings
from photojax.inverse.solve import fit_forces

__all__ = ["FitResult", "LSQResult", "PRESETS", "SolveSettings", "condition_on_zero", "contact_table", "fit_forces",
           "least_squares"]
