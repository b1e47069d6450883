"""The unloaded disks' residual (summary.json's ``unloaded_residual``): noise alone reads about 1
times the noise, a frozen-in texture reads more, and only unloaded disks with data count."""
from typing import NamedTuple

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from photojax.pipeline.compare import unloaded_residual
from photojax.scene import Disks, Forces
from photojax.status import Status


class _Fit(NamedTuple):  # the FitResult fields unloaded_residual reads
    forces: Forces
    status: np.ndarray
    noise: np.ndarray


SIGMA = 0.01
CENTERS = np.array([[60.0, 60.0], [180.0, 60.0], [60.0, 180.0], [180.0, 180.0], [5.0, 230.0]])
RADII = np.full(5, 40.0)


def _frame(texture: float, seed: int = 0):
    """A fitted image of fringes, the observation = fitted + white noise (+ a smooth texture of
    std ``texture`` on disk 0), and a fit in which disks 0, 1 and 4 carry no force (4 is mostly
    outside the image), disk 2 carries one and disk 3 has no data."""
    rng = np.random.default_rng(seed)
    H = W = 240
    yy, xx = np.mgrid[0:H, 0:W]
    fitted = 0.3 + 0.2 * np.sin(xx / 7.0) * np.cos(yy / 11.0)
    observed = fitted + SIGMA * rng.standard_normal((H, W))
    if texture:
        t = gaussian_filter(rng.standard_normal((H, W)), 6.0)
        on0 = (xx - 60.0) ** 2 + (yy - 60.0) ** 2 <= 40.0 ** 2
        observed += np.where(on0, texture * t / t[on0].std(), 0.0)
    f = np.zeros((5, 4))
    f[2, 1] = 0.7
    f[3] = np.nan
    status = np.array([Status.CONVERGED, Status.FAILED, Status.CONVERGED, Status.NO_DATA, Status.CONVERGED])
    fit = _Fit(Forces(f, np.zeros_like(f)), status, np.full(5, SIGMA))
    return observed, fitted, Disks(CENTERS, RADII), fit


def test_noise_alone_reads_about_one_and_only_unloaded_disks_with_data_count():
    u = unloaded_residual(*_frame(0.0))
    assert u["ids"] == [0, 1]  # 2 is loaded, 3 has no data, 4 is mostly outside the image
    assert np.allclose(u["over_noise"], 1.0, atol=0.08), u
    assert u["over_noise_median"] == pytest.approx(1.0, abs=0.08)
    assert np.allclose(u["residual_std"], SIGMA * np.asarray(u["over_noise"]))


@pytest.mark.parametrize("texture", [0.02, 0.05])
def test_a_frozen_texture_reads_above_the_noise(texture):
    u = unloaded_residual(*_frame(texture))
    expected = np.hypot(texture, SIGMA) / SIGMA
    assert u["over_noise"][0] == pytest.approx(expected, rel=0.1), u
    assert u["over_noise"][1] == pytest.approx(1.0, abs=0.08)  # the other disk is untouched


def test_a_disk_without_a_noise_reading_is_not_a_ratio():
    obs, fim, disks, fit = _frame(0.0)
    u = unloaded_residual(obs, fim, disks, fit._replace(noise=np.array([0.0, SIGMA, SIGMA, SIGMA, SIGMA])))
    assert u["ids"] == [0, 1] and np.isnan(u["over_noise"][0])
    assert u["over_noise_median"] == pytest.approx(u["over_noise"][1])


def test_no_unloaded_disk():
    obs, fim, disks, fit = _frame(0.0)
    f = np.full((5, 4), 0.5)
    u = unloaded_residual(obs, fim, disks, fit._replace(forces=Forces(f, np.zeros_like(f))))
    assert u == {"ids": [], "residual_std": [], "over_noise": [], "over_noise_median": None}
