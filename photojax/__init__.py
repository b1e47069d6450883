"""photojax: differentiable photoelastic force inversion and the jamming transition in JAX."""
from photojax.scene import (NONE, WALL, Contacts, Disks, Forces, Optics, balance_residual, from_fnft, from_vectors,
                    nullspace_basis, pad_contacts, to_fnft, to_vectors)
from photojax.forward.stress import principal_difference, stress, stress_batched
from photojax.forward.optics import photoelastic_intensity
from photojax.forward.blur import gaussian_blur
from photojax.forward.render import PixelSet, disk_intensity, disk_pixels, render
from photojax.inverse.lsq import LSQResult, Status, least_squares
from photojax.inverse.solve import FitResult, contact_table, fit_forces


def solve_image(*args, **kwargs):
    """Photograph -> disks, contacts, forces; see :func:`photojax.pipeline.frame.solve_image`."""
    from photojax.pipeline.frame import solve_image as _solve_image

    return _solve_image(*args, **kwargs)

__version__ = "0.1.0"


def calibrate(*args, **kwargs):
    """Fit f_sigma (and I0, background, blur) from an image under a known load; see
    :func:`photojax.image.calibration.calibrate`."""
    from photojax.image.calibration import calibrate as _calibrate

    return _calibrate(*args, **kwargs)

