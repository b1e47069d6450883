"""photojax: differentiable photoelastic force inversion and the jamming transition in JAX."""
from .scene import (NONE, WALL, Contacts, Disks, Forces, Optics, balance_residual, from_fnft, from_vectors,
                    nullspace_basis, pad_contacts, to_fnft, to_vectors)
from .stress import principal_difference, stress, stress_batched
from .optics import photoelastic_intensity
from .render import PixelSet, disk_intensity, disk_pixels, gaussian_blur, render
from .fit import LSQResult, Status, least_squares
from .solve import FitResult, contact_table, fit_forces


def solve_image(*args, **kwargs):
    """Photograph -> disks, contacts, forces; see :func:`photojax.pipeline.solve_image`."""
    from .pipeline import solve_image as _solve_image

    return _solve_image(*args, **kwargs)

__version__ = "0.1.0"


def calibrate(*args, **kwargs):
    """Fit f_sigma (and I0, background, blur) from an image under a known load; see
    :func:`photojax.calibration.calibrate`."""
    from .calibration import calibrate as _calibrate

    return _calibrate(*args, **kwargs)

