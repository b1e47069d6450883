"""Physical bounds of the fitted forces (fn >= 0, |ft| <= mu fn): every violation is flagged
in the contacts tables (``bounds``, ``physical``) and counted in summary.json, never silent."""
from types import SimpleNamespace

import numpy as np
import pytest

from photojax.inverse.result import BOUNDS_CODES, bounds_codes, contact_table
from photojax.pipeline.frame import _bounds_summary, solve_image
from photojax.inverse.settings import SolveSettings
from photojax.scene import Contacts, Forces
from photojax.synthetic import Camera, PackingSpec, packing_frame


def test_bounds_codes_name_each_violation():
    fn = np.array([1.0, -0.0023, 0.1, 0.0, 1e-12, np.nan, 0.5])
    ft = np.array([0.3, 0.019, 0.2, 0.0, -1e-13, 0.0, -0.5])
    codes = bounds_codes(fn, ft, mu=0.85)
    # Step09 frame 1's contact 1-2 (fn = -0.0023 N, ft = 0.019 N, alpha = 1.69 rad) is tensile
    assert list(codes) == ["ok", "fn<0", "|ft|>mu*fn", "ok", "ok", "nan", "|ft|>mu*fn"]
    assert set(codes) <= set(BOUNDS_CODES)
    assert list(bounds_codes(fn, ft, mu=1.0))[6] == "ok"  # on the cone with mu = 1: allowed
    assert bounds_codes(np.zeros((2, 3)), np.zeros((2, 3)), 0.5).shape == (2, 3)
    assert list(bounds_codes([-1e-9], [0.0], 0.5, rtol=0.0)) == ["fn<0"]  # no tolerance: strict


def _fake(fn, ft):
    K = fn.shape[1]
    mask = np.ones_like(fn, bool)
    contacts = Contacts(np.zeros_like(fn), np.full(fn.shape, -1), mask)
    f = np.hypot(fn, ft)
    res = SimpleNamespace(fn=fn, ft=ft, forces=Forces(f, np.arctan2(ft, fn)), stderr_fn=np.zeros_like(fn),
                          stderr_ft=np.zeros_like(fn), pairs=[])
    return res, contacts, K


def test_contact_table_and_summary_count_the_violations():
    fn = np.array([[1.0, -0.2, 0.5], [0.4, 0.4, 0.3]])
    ft = np.array([[0.1, 0.0, 0.6], [0.0, 0.1, 0.0]])
    res, contacts, _ = _fake(fn, ft)
    t = contact_table(res, contacts, mu=0.85)
    assert list(t.bounds) == ["ok", "fn<0", "|ft|>mu*fn", "ok", "ok", "ok"]
    assert list(t.physical) == [True, False, False, True, True, True]
    assert "bounds" not in contact_table(res, contacts)  # without mu: the table as before
    s = _bounds_summary(res, contacts, SolveSettings())
    assert s == {"n_unphysical": 2, "bounds_counts": {"ok": 4, "fn<0": 1, "|ft|>mu*fn": 1}, "bounds_imposed": True}


@pytest.fixture(scope="module")
def small_frame():
    pf = packing_frame(np.random.default_rng(3), 24, packing=PackingSpec(r_small=20.0, phi=0.83), fringes=0.5,
                       camera=Camera(noise=0.005, blur_sigma_px=0.0, vignetting=0.0, margin_px=12.0, cut_px=-6.0,
                                     dtype=np.float32))
    cfg = {"image": {"fringe_channel": "gray"}, "detect": {"walls": list(pf.walls), "radius_ranges": [[17, 23], [23, 31]]},
           "optics": {"f_sigma": pf.optics.f_sigma, "m_per_px": pf.optics.m_per_px}, "solver": {"subsample": 4}}
    return pf, cfg


@pytest.mark.parametrize("bounds", [False, True])
def test_pipeline_flags_every_unphysical_contact(small_frame, bounds):
    pf, cfg = small_frame
    fr = solve_image(pf.image, {**cfg, "solver": {**cfg["solver"], "bounds": bounds}}, disk_image=pf.disk_image)
    c, s = fr.contacts, fr.summary
    assert {"bounds", "physical"} <= set(c.columns)
    mu = fr.summary["settings"]["solver"]["mu"]
    fin = np.isfinite(c.fn) & np.isfinite(c.ft)
    viol = fin & ((c.fn < -1e-6 * np.hypot(c.fn, c.ft)[fin].max()) |
                  (np.abs(c.ft) > mu * c.fn + 1e-6 * np.hypot(c.fn, c.ft)[fin].max()))
    assert (~c.physical[viol]).all() and c.physical[fin & ~viol].all()  # every violation flagged, no other
    assert s["n_unphysical"] == int(viol.sum()) and sum(s["bounds_counts"].values()) == len(c)
    assert s["bounds_imposed"] is bounds
