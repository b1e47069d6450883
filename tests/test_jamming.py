"""photojax.jamming: contact law, minimisation, protocols, stress identities (float64)."""
import json
import math
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest

from photojax import analysis as an
from photojax import jamming as jm
from photojax.scene import WALL, to_vectors


def grid_system(potential, periodic=True):
    """16 disks on a 4 x 4 grid (spacing 1, box 4) at phi = 0.3: no contacts."""
    pytest.importorskip("jax_md")
    s = jm.JammingSystem(16, "poly", potential, seed=1, periodic=periodic)
    g = np.stack(np.meshgrid(np.arange(4) + 0.5, np.arange(4) + 0.5), -1).reshape(-1, 2)
    return s, g


@pytest.mark.parametrize("potential", ["harmonic", "hertz"])
def test_two_overlapping_disks_energy_and_force_are_analytic(potential):
    s, R = grid_system(potential)
    phi = 0.3
    d = s.diameters(phi)
    sig = 0.5 * (d[0] + d[1])
    delta = 0.05 * sig
    R = R.copy()
    R[1] = R[0] + [sig - delta, 0.0]  # disk 1 overlaps disk 0 along +x; others stay apart
    nb = s.c.neighbor_fn.allocate(jnp.asarray(R))
    a = jm.POTENTIALS[potential]
    E = float(s.c.energy(jnp.asarray(R), nb, jnp.asarray(d)))
    F = np.asarray(s.c.force(jnp.asarray(R), nb, jnp.asarray(d)))
    E_ref = (delta / sig) ** a / a  # eps = 1
    f_ref = (delta / sig) ** (a - 1) / sig
    assert E == pytest.approx(E_ref, rel=1e-12)
    np.testing.assert_allclose(F[0], [-f_ref, 0.0], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(F[1], [f_ref, 0.0], rtol=1e-12, atol=1e-15)
    assert np.abs(F[2:]).max() == 0.0
    # the same from jax-md's soft_sphere_pair with per-particle diameters
    from jax_md import energy, space

    disp, _ = space.periodic(s.L)
    e_pair = energy.soft_sphere_pair(disp, sigma=jnp.asarray(d), alpha=jnp.asarray(a))
    assert float(e_pair(jnp.asarray(R))) == pytest.approx(E_ref, rel=1e-6)  # jax-md downcasts static params
    # the analysed state reports the same contact force (output units: lengths / scale)
    st = s.state(R, phi)
    assert len(st.pairs) == 1 and tuple(st.pairs[0]) == (0, 1)
    scale = s.scale(phi)
    assert st.normal_force[0] == pytest.approx(f_ref * scale, rel=1e-12)
    assert st.overlaps[0] == pytest.approx(delta / scale, rel=1e-10)
    v = np.asarray(to_vectors(st.contacts, st.forces))
    np.testing.assert_allclose(v.sum(1)[0], F[0] * scale, rtol=1e-10, atol=1e-15)
    assert st.contacts.beta[0, 0] == pytest.approx(0.0) and math.cos(st.contacts.beta[1, 0]) == pytest.approx(-1.0)


def test_wall_potential_and_bad_input():
    s, R = grid_system("harmonic", periodic=False)
    d = s.diameters(0.3)
    R = R.copy()
    R[0] = [0.4 * d[0], 0.5]  # overlaps the wall x = 0 by 0.1 d
    nb = s.c.neighbor_fn.allocate(jnp.asarray(R))
    F = np.asarray(s.c.force(jnp.asarray(R), nb, jnp.asarray(d)))
    np.testing.assert_allclose(F[0], [0.1 / d[0], 0.0], rtol=1e-10)
    st = s.state(R, 0.3)
    assert st.pairs[0, 1] == WALL and st.contacts.partner[0, 0] == WALL
    with pytest.raises(ValueError, match="potential"):
        jm.JammingSystem(16, potential="lj")
    with pytest.raises(ValueError, match="dist"):
        jm.JammingSystem(16, dist="gauss")
    with pytest.raises(ValueError, match="phi"):
        s.diameters(1.2)


def test_size_distributions():
    pytest.importorskip("jax_md")
    d = jm.sample_diameters(1000, "exp", 0)
    assert np.isclose(d.max() / d.min(), 0.86 / 0.74) and (d == d.min()).sum() == 800
    d = jm.sample_diameters(1000, "bidisperse", 0)
    assert np.isclose(d.max() / d.min(), 1.4) and (d == d.min()).sum() == 500
    d = jm.sample_diameters(1000, "poly", 0, poly_width=0.2)
    assert abs(d.mean() - 1) < 0.02 and d.min() >= 0.8 - 1e-12 and d.max() <= 1.2 + 1e-12


@pytest.fixture(scope="module")
def small_sweep():
    pytest.importorskip("jax_md")
    s = jm.JammingSystem(256, "poly", "harmonic", seed=3, ftol=1e-12, p_jam=1e-8)
    sw = jm.sweep(s, phi_max=0.87, coarse_step=0.02, offsets=jm.default_offsets(8, 1e-4, 1e-2), phi_tol=1e-4,
                  below=(1e-3, 1e-2))
    return s, sw


def test_small_sweep_phi_c_and_Z_rises(small_sweep):
    s, sw = small_sweep
    assert 0.83 <= sw.phi_c <= 0.85
    assert sw.bracket[0] < sw.phi_c < sw.bracket[1] and sw.bracket[1] - sw.bracket[0] <= 1e-4 + 1e-12
    assert all(st.converged for st in sw.states), [(st.phi, st.status) for st in sw.states if not st.converged]
    above = sorted([st for st in sw.states if st.phi > sw.phi_c], key=lambda st: st.phi)
    Z = np.array([an.coordination(st.contacts, exclude_rattlers=True) for st in above])
    P = np.array([st.pressure for st in above])
    assert np.all(np.diff(P) > 0)  # pressure rises monotonically above phi_c
    # Z rises: rank correlation with phi, and the top is well above the isostatic value
    rho = np.corrcoef(np.argsort(np.argsort(Z)), np.arange(len(Z)))[0, 1]
    assert rho > 0.9 and Z[-1] > Z[0] + 0.4
    assert abs(Z[0] - 4.0) < 0.25  # near phi_c, non-rattlers are (nearly) isostatic
    below = [st for st in sw.states if st.phi < sw.phi_c]
    assert below and all(st.pressure <= s.p_jam for st in below)


def test_jammed_state_is_in_force_balance(small_sweep):
    s, sw = small_sweep
    st = max(sw.states, key=lambda x: x.pressure)
    assert st.converged and st.max_force <= s.ftol * s.scale(st.phi) * 1.0001
    # independently from the contact list: net force per disk << typical contact force
    v = np.asarray(to_vectors(st.contacts, st.forces))
    net = np.linalg.norm(v.sum(1), axis=-1)
    fmean = st.normal_force.mean()
    assert net.max() < 1e-9 * fmean, (net.max(), fmean)


def test_cauchy_pressure_equals_virial_periodic(small_sweep):
    """Area-weighted per-disk Cauchy stress (Voronoi areas, contact point on the lens chord)
    equals the virial stress to 1e-9 relative; the paper's plain disk mean and the rim
    contact point agree to a few per cent."""
    s, sw = small_sweep
    st = max(sw.states, key=lambda x: x.pressure)
    A = an.voronoi_areas(st.positions, box=st.box)
    assert A.sum() == pytest.approx(st.box[0] * st.box[1], rel=1e-10)
    sig = an.disk_stress(st.disks, st.contacts, st.forces, A, lever=st.lever)
    np.testing.assert_allclose(an.mean_stress(sig, A), st.stress, rtol=1e-9, atol=1e-12 * st.pressure)
    P_vir = an.virial_pressure(st.disks, st.contacts, st.forces, st.box[0] * st.box[1], box=st.box)
    assert P_vir == pytest.approx(st.pressure, rel=1e-9)
    assert an.mean_pressure(sig) == pytest.approx(st.pressure, rel=0.1)
    rim = an.disk_stress(st.disks, st.contacts, st.forces, A)
    ov = np.mean(st.overlaps) / np.mean(st.radii)
    assert an.mean_pressure(rim, A) == pytest.approx(st.pressure, rel=2 * ov + 1e-9)


def test_walls_box_wall_pressure_equals_cauchy():
    pytest.importorskip("jax_md")
    s = jm.JammingSystem(64, "bidisperse", "harmonic", seed=0, periodic=False, ftol=1e-12)
    R, st = s.minimize(s.random_positions(0.88), 0.88)
    assert st.converged and st.pressure > 1e-3
    A = an.voronoi_areas(st.positions, bounds=(0, 0, st.box[0], st.box[1]))
    assert A.sum() == pytest.approx(st.box[0] * st.box[1], rel=1e-10)
    sig = an.disk_stress(st.disks, st.contacts, st.forces, A, lever=st.lever)
    assert an.mean_pressure(sig, A) == pytest.approx(st.wall_pressure, rel=1e-6)
    assert st.pressure == pytest.approx(st.wall_pressure, rel=1e-6)
    bounds = (0, 0, st.box[0], st.box[1])
    assert an.wall_pressure(st.contacts, st.forces, bounds) == pytest.approx(st.wall_pressure, rel=1e-6)


def test_observables_fit_summary_and_state_io(small_sweep, tmp_path):
    s, sw = small_sweep
    df = jm.observables_table([sw])
    assert {"Z", "Z_nr", "P", "P_cauchy", "rattler_fraction", "overlap", "dphi"} <= set(df.columns)
    np.testing.assert_allclose(df.P_cauchy[df.P > 0], df.P[df.P > 0], rtol=1e-8)
    summ = jm.fit_summary(df)
    assert summ["Z_without_rattlers"]["ok"], summ["Z_without_rattlers"]["message"]
    assert abs(summ["Z_without_rattlers"]["params"]["Zc"] - 4) < 0.3
    assert 0.3 < summ["Z_without_rattlers"]["params"]["beta"] < 0.8
    assert 0.85 < summ["P"]["params"]["psi"] < 1.3
    st = sw.states[-3]
    jm.save_state(tmp_path / "s.npz", st)
    st2 = jm.load_state(tmp_path / "s.npz")
    assert st2.phi == st.phi and st2.potential == st.potential
    np.testing.assert_array_equal(st2.contacts.partner, st.contacts.partner)


def test_render_state_scales(small_sweep):
    from photojax.forward.stress import fringe_force

    _, sw = small_sweep
    st = max(sw.states, key=lambda x: x.pressure)
    out = jm.render_state(st, radius_px=10, fringes=3.0, render=False)
    assert np.mean(out["disks"].radii) == pytest.approx(10.0)
    load = 0.5 * np.where(st.contacts.mask, out["forces"].f, 0).sum(1)
    ff = fringe_force(float(np.median(out["disks"].radii)), out["optics"].f_sigma, out["m_per_px"])
    assert np.quantile(load, 0.99) / ff == pytest.approx(3.0, rel=1e-9)
    small = jm.make_state(st.positions[:12] * 0 + np.c_[np.arange(12) * 1.05, np.zeros(12)] + 1, st.radii[:12] * 0 + 0.5,
                          (14.0, 3.0), periodic=False)
    img = jm.render_state(small._replace(forces=small.forces._replace(f=small.forces.f + 0.0)), radius_px=6)["image"]
    assert img.shape[0] > 0 and np.all(np.isfinite(np.asarray(img)))


def test_cli_writes_summary_states_and_figures(tmp_path):
    pytest.importorskip("jax_md")
    from photojax.cli import main

    out = tmp_path / "run"
    rc = main(["jamming", "--n", "64", "--seeds", "2", "--nphi", "6", "--out", str(out), "--quiet",
               "--phi-tol", "1e-4", "--dist", "bidisperse"])
    assert rc == 0
    s = json.loads((out / "summary.json").read_text())
    assert len(s["phi_c"]["per_seed"]) == 2 and 0.8 < s["phi_c"]["mean"] < 0.87
    for key in ("Z_without_rattlers", "Z_with_rattlers", "P"):
        assert "ci95" in s[key] and "ok" in s[key]
    assert s["timings"]["states"] > 10 and s["timings"]["per_state_s"] > 0
    assert len(list((out / "states").glob("*.npz"))) == s["timings"]["states"]
    assert all((out / f"jamming_fig{k}.png").exists() for k in (2, 3, 4))
    assert (out / "table_S1.md").exists()


_WITHOUT_JAX_MD = """
import contextlib, io, json, sys
sys.modules["jax_md"] = None  # `import jax_md` now raises ImportError
import photojax, photojax.jamming.settings
from photojax.jamming import ProtocolSettings, make_state
from photojax.cli import main
ProtocolSettings(n=64)
out = {}
try:
    from photojax.jamming import sweep
except ImportError as e:
    out["import"] = str(e)
for name, argv in (("jamming", ["jamming", "--n", "64", "--out", sys.argv[1]]), ("demo", ["demo", "--out", sys.argv[1]])):
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        out[name] = [main(argv), err.getvalue()]
with contextlib.redirect_stdout(io.StringIO()) as help_:
    try:
        main(["jamming", "--help"])
    except SystemExit as e:
        out["help"] = [e.code, "--phi-tol" in help_.getvalue()]
print(json.dumps(out))
"""


def test_without_jax_md_the_message_names_the_extra(tmp_path):
    """Without jax-md: photojax, the jamming settings and the CLI parser import; the
    simulation, `photojax jamming` and `photojax demo` say which extra to install (exit 2)."""
    msg = "the jamming simulation needs jax-md: pip install 'photojax[jamming]'"
    r = subprocess.run([sys.executable, "-c", _WITHOUT_JAX_MD, str(tmp_path / "out")], capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["import"] == msg
    assert out["jamming"] == [2, f"photojax jamming: error: {msg}\n"]
    assert out["demo"] == [2, f"photojax demo: error: {msg}\n"]
    assert out["help"] == [0, True]
    assert not (tmp_path / "out").exists()
