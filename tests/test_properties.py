"""Property-based tests (hypothesis) of what a user can pass in.

* Config validation: any value for any key of any settings type either raises ValueError
  naming ``section.key`` or builds a settings object whose value lies in the documented
  range (and builds the same object again: the check is idempotent).
* fit_forces inputs: a tiny scene with drawn perturbations (non-finite pixels, centres and
  radii, 0-4 real contacts, loads 0-20 fringes, float32 / float64) either raises
  ValueError or returns a FitResult without NaN whose statuses are photojax's codes.
"""
import dataclasses
import math

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from photojax.forward.render import render
from photojax.image.settings import MAX_RADIUS_PX
from photojax.inverse import FitResult, SolveSettings, fit_forces
from photojax.pipeline.config import SECTIONS, validate_config
from photojax.scene import Contacts, Disks, Optics
from photojax.status import Status
from photojax.synthetic import single_disk_scene

KEYS = [(sec, f) for sec, t in SECTIONS.items() for f in dataclasses.fields(t)]

_num = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-1e3, 1e3),
                 st.integers(-10**12, 10**12), st.integers(-5, 70), st.sampled_from([0, 1, -1, 1e300, -0.0, 5e-324]))
_scalar = st.one_of(_num, st.text(max_size=12), st.none(), st.booleans(),
                    st.sampled_from(["auto", "none", "red", "gray", "green - 0.5*red", "f_sigma,I0", "", "x.txt",
                                     "../x.txt", "contacts.csv", "float32", "int32", "exact", "alt", "dark"]))
VALUES = st.one_of(_scalar, st.lists(_scalar, max_size=4), st.lists(st.lists(_num, max_size=3), max_size=3),
                   st.dictionaries(st.text(max_size=3), _num, max_size=2))


def _in_range(f: dataclasses.Field, v) -> bool:
    """Whether an accepted value ``v`` of field ``f`` lies in the field's documented range."""
    m = f.metadata
    if isinstance(v, str) and m.get("choices"):
        return v in m["choices"]
    if isinstance(f.default, bool):
        return isinstance(v, bool)
    if m.get("lo") is not None or m.get("hi") is not None:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            return False
        lo, hi = m["lo"], m["hi"]
        ok = (lo is None or v > lo or (v == lo and not m["open_lo"])) and (hi is None or v <= hi)
        return ok and (not m["integer"] or isinstance(v, int))
    if f.name == "radius_ranges":
        return v == "auto" or (len(v) > 0 and all(0 < a <= b <= MAX_RADIUS_PX for a, b in v))
    if isinstance(f.default, str) and m.get("check") is None:
        return isinstance(v, str)
    return True


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(key=st.sampled_from(KEYS), value=VALUES)
def test_any_config_value_is_rejected_naming_the_key_or_in_range(key, value):
    sec, f = key
    name = f"{sec}.{f.name}"
    try:
        cfg = validate_config({sec: {f.name: value}})
    except ValueError as e:
        assert name in str(e), f"{name}: message does not name the key: {e}"
        return
    s = getattr(cfg, sec)
    v = getattr(s, f.name)
    assert _in_range(f, v), f"{name} accepted {value!r} as {v!r}, outside its documented range"
    assert type(s)(**{f.name: v}) == s  # the normalised value passes its own check unchanged


# --------------------------------------------------------------------------- fit_forces

SHAPE = (40, 40)  # one image size, K padded to 4: every example reuses the compiled shapes
FAST = SolveSettings(n_scales=2, max_steps=5, rescue=0)
BAD = st.sampled_from([None, None, None, np.nan, np.inf, -np.inf])


@st.composite
def scenes(draw):
    seed = draw(st.integers(0, 2**16))
    rng = np.random.default_rng(seed)
    R = draw(st.sampled_from([12.0, 14.0, 16.0]))
    k_real = draw(st.integers(0, 4))
    fringes = draw(st.sampled_from([0.0, 0.5, 2.0, 8.0, 20.0]))
    _, disks, contacts, forces = single_disk_scene(rng, radius=R, k=max(k_real, 2), fringes=max(fringes, 1e-3), K=4)
    c = np.asarray(disks.centers, float) + draw(st.floats(-2.0, 2.0))
    r = np.asarray(disks.radii, float)
    img = np.asarray(render(SHAPE, Disks(c, r), contacts, forces, Optics()), float)
    img = img + 0.01 * rng.standard_normal(SHAPE) * draw(st.sampled_from([0.0, 1.0]))
    mask = np.asarray(contacts.mask).copy()
    mask[:, k_real:] = False  # fewer real contacts than the disk carries (0 or 1: no balanced load)
    for target, where in ((img, (int(rng.integers(SHAPE[0])), int(rng.integers(SHAPE[1])))), (c, (0, 0)),
                          (r, (0,))):
        bad = draw(BAD)
        if bad is not None:
            target[where] = bad
    if draw(st.booleans()):
        r[0] = draw(st.sampled_from([0.0, -R, R]))
    dtype = draw(st.sampled_from([np.float32, np.float64]))
    return img.astype(dtype), Disks(c, r), Contacts(contacts.beta, mask, contacts.partner)


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scene=scenes())
def test_fit_forces_inputs_raise_value_error_or_give_finite_results(scene):
    img, disks, contacts = scene
    try:
        res = fit_forces(img, disks, contacts, Optics(), FAST)
    except ValueError as e:
        assert str(e)
        bad_input = not (np.all(np.isfinite(img)) and np.all(np.isfinite(disks.centers))
                         and np.all(np.isfinite(disks.radii)) and np.all(np.asarray(disks.radii) > 0))
        assert bad_input, f"valid input refused: {e}"
        return
    assert isinstance(res, FitResult)
    for name in ("fn", "ft", "stderr_fn", "stderr_ft", "rms", "I0", "background"):
        a = np.asarray(getattr(res, name), float)
        assert not np.isnan(a).any(), f"NaN in {name}"
    assert not np.isnan(np.asarray(res.forces.f, float)).any()
    assert set(np.asarray(res.status).tolist()) <= set(Status.NAMES)
    assert np.all(np.asarray(res.fn)[~np.asarray(contacts.mask)] == 0)  # padded slots carry no force
    # statuses consistent with the error: a converged disk's residual per degree of freedom is
    # within what noise and model error explain (the tolerance with the fitted |I0|, which
    # bounds the one the status uses), and its standard errors are finite
    conv = np.asarray(res.status) == Status.CONVERGED
    k = np.asarray(contacts.mask).sum(1)
    dof = np.maximum(np.asarray(res.n_pixels, float) - np.where(k >= 2, 2 * k - 3, 0) - 2.0, 1.0)
    noise2 = np.square(np.maximum(res.noise, 1e-12))
    limit2 = FAST.fail_factor ** 2 * (noise2 + np.square(FAST.model_error * np.abs(res.I0)))
    assert np.all((2.0 * np.asarray(res.cost) / dof)[conv] <= limit2[conv] * (1 + 1e-6))
    assert np.all(np.isfinite(np.asarray(res.stderr_fn))[conv])
