"""Figures (photojax.plot)."""
import numpy as np
import pandas as pd

from photojax.plot import frame_overlay


def test_frame_overlay_has_observed_fitted_residual_and_network(tmp_path):
    rng = np.random.default_rng(0)
    obs = rng.uniform(0, 1, (60, 80)).astype(np.float32)
    fit = obs + 0.01 * rng.standard_normal(obs.shape).astype(np.float32)
    disks = pd.DataFrame({"id": [0, 1], "x": [20.0, 50.0], "y": [30.0, 30.0], "r": [15.0, 15.0]})
    contacts = pd.DataFrame({"id1": [0, 1], "id2": [1, 0], "beta": [0.0, np.pi], "f": [1.0, 1.0],
                             "alpha": [0.0, 0.0], "fn": [1.0, 1.0], "ft": [0.0, 0.0]})
    fig = frame_overlay(obs, fit, disks, contacts, tmp_path / "o.png")
    titles = [ax.get_title() for ax in fig.axes]
    assert [t.split(" ")[0] for t in titles] == ["observed", "fitted", "residual", "force"]
    res = fig.axes[2].images[0].get_array()
    np.testing.assert_allclose(res, obs - fit, atol=1e-6)
    lo, hi = fig.axes[2].images[0].get_clim()
    assert lo == -hi and 0.01 < hi < 0.05  # symmetric, the 99th percentile of |residual|
    assert (tmp_path / "o.png").stat().st_size > 0
