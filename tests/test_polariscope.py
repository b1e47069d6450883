"""``optics.polariscope = "auto"``: the polariscope chosen by fitting the disks with the most
signal in both modes (photojax.pipeline.polariscope), on synthetic dark- and bright-field
frames and on the real photographs (skipped where ../shared/data/real is absent)."""
import numpy as np
import pytest

from photojax.pipeline.config import validate_config
from photojax.pipeline.frame import prepare_image
from photojax.image.contacts import build_contacts
from photojax.scene import Disks, subset_frame
from photojax.synthetic import Camera, PackingSpec, packing_frame

FAST = {"subsample": 8, "n_scales": 6, "max_steps": 25, "newton3": False}


def test_auto_is_a_setting_with_a_fallback():
    cfg = validate_config({"optics": {"polariscope": "auto", "polariscope_fallback": "bright"}})
    assert cfg.optics.optics().polariscope == "bright"  # before the choice: the fallback
    assert validate_config(None).optics.polariscope == "dark"  # the default is unchanged
    with pytest.raises(ValueError, match="optics.polariscope_fallback"):
        validate_config({"optics": {"polariscope_fallback": "auto"}})
    with pytest.raises(ValueError, match="optics.polariscope_margin"):
        validate_config({"optics": {"polariscope_margin": 0.5}})


def test_sub_contacts_turn_outside_partners_into_walls():
    """The trial disks' frame (photojax.scene.subset_frame of the whole frame's contacts, as
    choose_polariscope builds it): contacts with disks outside it are walls at the same place."""
    ci, cj, cb = np.array([0, 1, 2, 3]), np.array([1, 2, -1, 0]), np.array([0.1, 0.2, 0.3, 0.4])
    frame, _ = build_contacts(4, ci, cj, cb)
    _, sub = subset_frame(Disks(np.zeros((4, 2)), np.ones(4)), frame, np.array([0, 2]))
    r, k = np.nonzero(sub.mask)
    wrap = lambda a: round(float(np.mod(a, 2 * np.pi)), 6)
    got = sorted((int(a), int(sub.partner[a, b]), wrap(sub.beta[a, b])) for a, b in zip(r, k))
    # 0-1: disk 0 sees a wall at 0.1; 1-2: disk 2 (new 1) a wall at 0.2 + pi; 2-wall kept; 3-0: 0 a wall at 0.4 + pi
    assert got == sorted([(0, -1, 0.1), (1, -1, wrap(0.2 + np.pi)), (1, -1, 0.3), (0, -1, wrap(0.4 + np.pi))])


@pytest.mark.parametrize("mode", ["dark", "bright"])
def test_auto_finds_the_synthetic_polariscope(mode):
    pf = packing_frame(np.random.default_rng(5), 60, packing=PackingSpec(r_small=20.0, phi=0.845), fringes=1.0,
                       camera=Camera(noise=0.01, blur_sigma_px=0.8, vignetting=0.15, polariscope=mode,
                                     dtype=np.float32))
    cfg = {"image": {"fringe_channel": "gray"},
           "detect": {"walls": list(pf.walls), "radius_ranges": [[17, 23], [23, 31]]},
           "optics": {"f_sigma": pf.optics.f_sigma, "m_per_px": pf.optics.m_per_px, "polariscope": "auto",
                      "blur_sigma_px": pf.optics.blur_sigma_px}, "solver": FAST}
    prep = prepare_image(pf.image, cfg, disk_image=pf.disk_image)
    p = prep.found.polariscope
    print(f"\nsynthetic {mode}: {p}")
    assert p["chosen"] == mode and p["clear"] and p["ratio"] >= 4 and len(p["disks"]) == 8
    assert prep.cfg_fit.optics.polariscope == mode and prep.cfg.optics.polariscope == "auto"


REAL_CASES = {  # image, the keys tests/test_real.py sets, the polariscope the fit comparison must find
    "Step09-0002": ("step09/Step09-0002.tif", {}, "dark"),  # PeGS2's dark field
    "Step06-0011": ("step06/Step06-0011.jpg", {}, "dark"),  # the same apparatus
    # unloaded disks dark, the contacts bright: a dark field
    "hopper": ("hopper/hopper.jpg", {"image": {"disk_channel": "red", "fringe_channel": "red"},
                                     "detect": {"radius_ranges": [[105, 140]]}}, "dark"),
    # bright field, but the disks show almost no fringes: the fits cannot tell (cost ratio 1.35)
    "DSC_0022": ("shoham_day4/DSC_0022.jpg", {"image": {"disk_channel": "green", "fringe_channel": "green"}},
                 None),
}


@pytest.mark.real
@pytest.mark.parametrize("name", sorted(REAL_CASES))
def test_auto_polariscope_on_real_photographs(real_data, name):
    rel, cfg, expected = REAL_CASES[name]
    path = real_data / rel
    if not path.exists():
        pytest.skip(f"{rel} is absent")
    cfg = {**cfg, "optics": {"polariscope": "auto", "polariscope_fallback": "bright"}, "solver": FAST}
    if expected is None:
        with pytest.warns(UserWarning, match="could not tell dark from bright"):
            prep = prepare_image(path, cfg)
    else:
        prep = prepare_image(path, cfg)
    p = prep.found.polariscope
    print(f"\n{name}: chosen {p['chosen']} (clear {p['clear']}), cost dark {p['cost_dark']:.4g}, "
          f"bright {p['cost_bright']:.4g}, ratio {p['ratio']:.3g}, disks {p['disks']}")
    assert p["clear"] == (expected is not None) and len(p["disks"]) == 8
    assert p["chosen"] == (expected or "bright") == prep.cfg_fit.optics.polariscope  # else the fallback
