"""photojax: differentiable photoelastic force inversion and the jamming transition in JAX.

The names most users need are here: the scene pytrees, the forward model, the force fit
and its settings, the photograph pipeline and its config. Layers: :mod:`photojax.forward`
(forces -> image), :mod:`photojax.inverse` (image -> forces), :mod:`photojax.image`
(photographs -> disks, contacts, calibration), :mod:`photojax.pipeline` (photographs ->
tables), :mod:`photojax.analysis`, :mod:`photojax.synthetic`, :mod:`photojax.jamming`
(the simulation, optional extra ``photojax[jamming]``).
"""
from photojax.forward.blur import gaussian_blur
from photojax.forward.optics import photoelastic_intensity
from photojax.forward.render import PixelSet, disk_intensity, disk_pixels, render
from photojax.forward.stress import fringe_force, principal_difference, stress, stress_batched
from photojax.inverse import (PRESETS, FitResult, LSQResult, SolveSettings, condition_on_zero, contact_table,
                              fit_forces, least_squares)
from photojax.scene import (NONE, PEGS2_F_SIGMA, PEGS2_M_PER_PX, WALL, Contacts, Disks, Forces, Optics,
                            balance_residual, from_fnft, from_vectors, nullspace_basis, pad_contacts, to_fnft,
                            to_vectors)
from photojax.status import Status

__version__ = "0.1.0"


def solve_image(*args, **kwargs):
    """Photograph -> disks, contacts, forces; see :func:`photojax.pipeline.frame.solve_image`."""
    from photojax.pipeline.frame import solve_image as _solve_image

    return _solve_image(*args, **kwargs)


def calibrate(*args, **kwargs):
    """Fit f_sigma (and I0, background, blur) from disks under known loads; see
    :func:`photojax.image.calibration.calibrate`."""
    from photojax.image.calibration import calibrate as _calibrate

    return _calibrate(*args, **kwargs)


def read_run(*args, **kwargs):
    """A run folder's tables (disks, contacts, frames for every frame) as pandas DataFrames;
    see :func:`photojax.series.tables.read_run`."""
    from photojax.series.tables import read_run as _read_run

    return _read_run(*args, **kwargs)
