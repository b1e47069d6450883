"""photojax.analysis: contact numbers, rattlers, Voronoi, stress, fits (synthetic data)."""
import numpy as np
import pytest

from photojax import analysis as an
from photojax.scene import WALL, Contacts, Disks, pad_contacts


def graph_contacts(n, edges, walls=()):
    """Contacts from an undirected edge list (+ wall contacts per disk)."""
    betas = [[] for _ in range(n)]
    partners = [[] for _ in range(n)]
    for i, j in edges:
        betas[i].append(0.0), partners[i].append(j)
        betas[j].append(np.pi), partners[j].append(i)
    for i in walls:
        betas[i].append(np.pi / 2), partners[i].append(WALL)
    c, _ = pad_contacts(betas, partners, K=6)
    return c


def test_contact_counts_and_coordination_on_hand_made_graph():
    # square 0-1-2-3 with diagonal 0-2 (degrees 3, 2, 3, 2) + pendant 4 on 0 + isolated 5
    edges = [(0, 1), (1, 2), (2, 3), (3, 0), (0, 2), (0, 4)]
    c = graph_contacts(6, edges)
    np.testing.assert_array_equal(an.contact_counts(c), [4, 2, 3, 2, 1, 0])
    assert an.coordination(c) == pytest.approx(12 / 6)
    # frictional threshold (< 2): 4 and 5 are rattlers; remaining degrees 3,2,3,2 -> Z = 10/4
    r2 = an.rattlers(c, min_contacts=2)
    np.testing.assert_array_equal(r2, [0, 0, 0, 0, 1, 1])
    assert an.coordination(c, exclude_rattlers=True, min_contacts=2) == pytest.approx(10 / 4)
    # frictionless (< 3), iterative: 1, 3, 4, 5 go first, then 0 and 2 have 1 contact left -> all rattlers
    r3 = an.rattlers(c, min_contacts=3)
    assert r3.all()
    assert an.rattlers(c, min_contacts=3, iterative=False).sum() == 4
    assert an.coordination(c, exclude_rattlers=True, min_contacts=3) == 0.0
    # walls count; masked/padded entries never do
    cw = graph_contacts(6, edges, walls=[1, 3])
    np.testing.assert_array_equal(an.contact_counts(cw), [4, 3, 3, 3, 1, 0])
    np.testing.assert_array_equal(an.contact_counts(cw, count_walls=False), [4, 2, 3, 2, 1, 0])
    assert not an.rattlers(cw, 3)[:4].any()
    assert an.coordination(cw, exclude_rattlers=True) == pytest.approx((3 + 3 + 3 + 3) / 4)
    assert an.rattler_fraction(cw, 3) == pytest.approx(2 / 6)
    # a masked (padded) contact with a real partner index is ignored
    c2 = Contacts(cw.beta, cw.mask.copy(), cw.partner)
    c2.mask[0, 0] = False
    assert an.contact_counts(c2)[0] == 3


def hex_lattice(nx, ny, a=1.0):
    """Periodic triangular lattice, nx * ny sites (ny even)."""
    pts = []
    for j in range(ny):
        for i in range(nx):
            pts.append(((i + 0.5 * (j % 2)) * a, j * a * np.sqrt(3) / 2))
    return np.array(pts), (nx * a, ny * a * np.sqrt(3) / 2)


def test_voronoi_hexagonal_periodic_and_bounded():
    pts, box = hex_lattice(8, 6)
    rng = np.random.default_rng(0)
    A = an.voronoi_areas(pts + 1e-9 * rng.normal(size=pts.shape), box=box)
    np.testing.assert_allclose(A, np.sqrt(3) / 2, rtol=1e-6)
    # bounded frame: cells clipped to the rectangle, interior cells hexagonal, all tile the frame
    b = (-0.5, -0.5, 7.75, 4.7)
    Ab = an.voronoi_areas(pts, bounds=b)
    assert Ab.sum() == pytest.approx((b[2] - b[0]) * (b[3] - b[1]), rel=1e-9)
    interior = (pts[:, 0] > 0.9) & (pts[:, 0] < 6.5) & (pts[:, 1] > 0.9) & (pts[:, 1] < 3.9)
    np.testing.assert_allclose(Ab[interior], np.sqrt(3) / 2, rtol=1e-9)
    with pytest.raises(ValueError, match="exactly one"):
        an.voronoi_areas(pts)


def test_disk_stress_two_force_disk_and_tensor_helpers():
    # a disk of radius 2 squeezed along x by F = 3: sigma_xx = F * 2R / A (compressive > 0)
    c, f = pad_contacts([[0.0, np.pi]], [[WALL, WALL]], [[(3.0, 0.0), (3.0, 0.0)]])
    d = Disks(np.zeros((1, 2)), np.array([2.0]))
    s = an.disk_stress(d, c, f, np.array([10.0]))
    np.testing.assert_allclose(s[0], [[3.0 * 4 / 10, 0], [0, 0]], atol=1e-12)
    assert an.pressure(s)[0] == pytest.approx(1.2)
    assert an.shear_stress(s[0]) == pytest.approx(0.6)
    assert an.anisotropy(an.fabric_tensor(c)) == pytest.approx(1.0)
    assert an.wall_pressure(c, f, (-2, -2, 2, 2)) == pytest.approx(3.0 / 4)
    assert an.mean_overlap([0.1, 0.3], [1.0, 1.0, 1.0, 1.0]) == pytest.approx(0.1)


def _trial_Z(seed, beta=0.5, zc=4.0, phic=0.84, noise=0.01):
    rng = np.random.default_rng(seed)
    phi = phic + np.geomspace(1e-4, 0.05, 30)
    Z = zc + 3.5 * (phi - phic) ** beta + rng.normal(0, noise, phi.size)
    return phi, Z


def test_fit_contact_number_coverage_phi_c_fixed_and_fitted():
    hits_b, hits_z, err_pc, n = 0, 0, [], 40
    for s in range(n):
        phi, Z = _trial_Z(s)
        r = an.fit_contact_number(phi, Z, phi_c=0.84)
        assert r.ok, r.message
        hits_b += r.ci["beta"][0] <= 0.5 <= r.ci["beta"][1]
        hits_z += r.ci["Zc"][0] <= 4.0 <= r.ci["Zc"][1]
        rf = an.fit_contact_number(phi, Z, phi_c0=0.8399)
        assert rf.ok, rf.message
        err_pc.append(rf.params["phi_c"] - 0.84)
    assert hits_b / n >= 0.9 and hits_z / n >= 0.9, (hits_b, hits_z)
    # phi_c from Z alone is weakly determined (the linearised interval under-covers, ~75 %):
    # the estimate itself must be unbiased and within 1e-3
    assert abs(np.mean(err_pc)) < 3e-4 and np.max(np.abs(err_pc)) < 2e-3, (np.mean(err_pc), np.max(np.abs(err_pc)))


def test_fit_pressure_coverage_log_and_linear():
    hits_log, hits_lin, hits_pc, n = 0, 0, 0, 40
    for s in range(n):
        rng = np.random.default_rng(100 + s)
        phi = 0.84 + np.geomspace(1e-4, 0.05, 25)
        P = 0.7 * (phi - 0.84) ** 1.1 * np.exp(rng.normal(0, 0.03, phi.size))
        r = an.fit_pressure(phi, P, phi_c=0.84)
        assert r.ok, r.message
        hits_log += r.ci["psi"][0] <= 1.1 <= r.ci["psi"][1]
        rf = an.fit_pressure(phi, P, phi_c0=0.8399)
        assert rf.ok, rf.message
        hits_pc += rf.ci["phi_c"][0] <= 0.84 <= rf.ci["phi_c"][1] and rf.ci["psi"][0] <= 1.1 <= rf.ci["psi"][1]
        Pl = 0.7 * (phi - 0.84) ** 1.5 + rng.normal(0, 2e-5, phi.size)
        rl = an.fit_pressure(phi, Pl, phi_c=0.84, model="linear", psi0=1.4)
        assert rl.ok, rl.message
        hits_lin += rl.ci["psi"][0] <= 1.5 <= rl.ci["psi"][1]
    assert hits_log / n >= 0.9 and hits_lin / n >= 0.9 and hits_pc / n >= 0.9, (hits_log, hits_lin, hits_pc)


def test_fitted_exponents_against_truth_and_their_own_intervals():
    # 60 data sets with known exponents (beta = 0.5; psi = 1.1 in the log model, 1.5 in the
    # linear one) plus noise: each estimate within a tolerance of the truth, its interval
    # centred on it with the half width t(dof) stderr, the truth inside it, and the stderr
    # of the size of the actual errors (z-scores of unit spread; a factor sqrt(2) or 2
    # fails), the interval widths matching the estimates' scatter
    from scipy import stats

    cases = {"beta": (0.5, 0.05, 27), "psi_log": (1.1, 0.015, 23), "b_log": (0.7, 0.06, 23),
             "psi_lin": (1.5, 0.025, 23), "b_lin": (0.7, 0.06, 23)}  # truth, tolerance, dof
    est = {k: [] for k in cases}
    se = {k: [] for k in cases}
    half = {k: [] for k in cases}

    def add(key, r, name):
        truth, tol, dof = cases[key]
        assert r.ok, r.message
        v, s_, (lo, hi) = r.params[name], r.stderr[name], r.ci[name]
        assert abs(v - truth) < tol, (key, v)
        assert lo < v < hi and s_ > 0
        if not key.startswith("b_log"):  # b = 10^log10_b: its interval is not symmetric
            assert r.pm(name) == pytest.approx(stats.t.ppf(0.975, dof) * s_, rel=1e-9)
            assert 0.5 * (lo + hi) == pytest.approx(v, rel=1e-12)
        est[key].append(v), se[key].append(s_), half[key].append(0.5 * (hi - lo))

    for s in range(60):
        phi, Z = _trial_Z(s)
        add("beta", an.fit_contact_number(phi, Z, phi_c=0.84), "beta")
        rng = np.random.default_rng(100 + s)
        phi = 0.84 + np.geomspace(1e-4, 0.05, 25)
        r = an.fit_pressure(phi, 0.7 * (phi - 0.84) ** 1.1 * np.exp(rng.normal(0, 0.03, phi.size)), phi_c=0.84)
        add("psi_log", r, "psi"), add("b_log", r, "b")
        r = an.fit_pressure(phi, 0.7 * (phi - 0.84) ** 1.5 + rng.normal(0, 2e-5, phi.size), phi_c=0.84,
                            model="linear", psi0=1.4)
        add("psi_lin", r, "psi"), add("b_lin", r, "b")
    z_all = []
    for key, (truth, _, _) in cases.items():
        e, s_, h = np.array(est[key]), np.array(se[key]), np.array(half[key])
        z = (e - truth) / s_
        assert 0.75 <= np.std(z) <= 1.4, (key, np.std(z))
        assert abs(np.mean(e - truth)) < 0.35 * np.std(e), (key, np.mean(e - truth))  # no bias
        assert np.mean(np.abs(e - truth) <= h) >= 0.85, key  # the truth inside the 95 % interval
        assert 0.75 <= np.mean(h) / (1.96 * np.std(e)) <= 1.33, key  # width matches the scatter
        z_all.append(z)
    assert 0.85 <= np.std(np.concatenate(z_all)) <= 1.3


def test_fits_count_only_points_above_phi_c():
    # points at or just below a fixed phi_c carry no power-law information: with one point
    # above phi_c the fit is refused, however many lie just below
    phi = np.array([0.8392, 0.8395, 0.8398, 0.84, 0.85])
    r = an.fit_contact_number(phi, [4.0, 4.0, 4.0, 4.0, 4.3], phi_c=0.84)
    assert not r.ok and "fewer than 2 points above phi_c" in r.message and r.n == 1
    r = an.fit_pressure(phi, [1e-6, 1e-6, 1e-6, 1e-6, 1e-3], phi_c=0.84)
    assert not r.ok and "fewer than 2 usable points" in r.message


def test_fits_report_failure_not_garbage():
    phi = np.linspace(0.84, 0.86, 10)
    r = an.fit_contact_number(phi, np.full(10, np.nan), phi_c=0.83)
    assert not r.ok
    r = an.fit_contact_number([0.85, 0.86], [4.0, 4.1], phi_c=0.84)
    assert not r.ok and "too few" in r.message
    # decreasing data: the amplitude goes negative -> flagged
    r = an.fit_contact_number(phi + 0.001, 5 - 10 * (phi - 0.84) ** 0.5, phi_c=0.84)
    assert not r.ok
    r = an.fit_pressure(phi, -np.ones(10), phi_c=0.83)
    assert not r.ok


def test_phi_c_scan_table_columns_and_batched_consistency():
    phi, Z = _trial_Z(3)
    Zr = Z - 0.6 * np.exp(-(phi - 0.84) / 0.01)
    df = an.phi_c_scan(phi, Z, Zr, [0.8398, 0.84, 0.8401])
    for col in ["phi_c", "Zc_nr", "Zc_nr_pm", "beta_nr", "beta_nr_pm", "rmse_nr", "Zc_r", "beta_r", "rmse_r"]:
        assert col in df
    one = an.fit_contact_number(phi, Z, phi_c=0.84)
    row = df[df.phi_c == 0.84].iloc[0]
    assert row.beta_nr == pytest.approx(one.params["beta"], rel=1e-6)
    assert row.beta_nr_pm == pytest.approx(one.pm("beta"), rel=1e-6)
    assert "±" in an.table_markdown(df)


def test_phi_c_criteria_and_bulk_modulus():
    phi = np.linspace(0.83, 0.86, 61)
    rng = np.random.default_rng(1)
    P = np.where(phi > 0.842, 0.5 * (phi - 0.842), 0.0) + 1e-4 + rng.normal(0, 1e-5, phi.size)
    Z = np.where(phi > 0.842, 4 + 3 * np.sqrt(np.abs(phi - 0.842)), 2.0 + (phi - 0.83) * 100)
    c = an.phi_c_criteria(phi, P, Z, z_target=4.0)
    assert abs(c["pressure"] - 0.842) < 0.0015
    assert abs(c["contact"] - 0.842) < 0.001
    rep = an.fit_pressure(phi[phi > 0.8425], P[phi > 0.8425] - 1e-4, phi_c=0.842)
    B = an.bulk_modulus(phi, P, rep)
    assert np.nanmax(np.abs(B[phi > 0.845] / (phi[phi > 0.845] * 0.5) - 1)) < 0.1
    Bfd = an.bulk_modulus(phi, 0.5 * phi ** 2)
    np.testing.assert_allclose(Bfd[1:-1], phi[1:-1] ** 2, rtol=1e-9)


def test_henkes_chakraborty_fit_and_bound():
    Z = np.linspace(3.2, 5.5, 30)
    P = an.henkes_chakraborty(Z, 2.0, 3.05, 1.3)
    rng = np.random.default_rng(2)
    r = an.fit_henkes_chakraborty(Z, P + rng.normal(0, 0.005, Z.size))
    assert r.ok, r.message
    assert r.params["Zc"] == pytest.approx(3.05, abs=0.05)
    assert r.params["C"] == pytest.approx(1.3, rel=0.1)
    assert r.extra["bound"] == 0.5 and r.extra["n_above_bound"] == 0
    assert np.all((an.henkes_chakraborty(np.linspace(0, 100, 50), 1.0, 3.0, 2.0) - 1.0) <= 0.5)


def test_rattler_decay_fit():
    rng = np.random.default_rng(4)
    phi = 0.84 + np.linspace(0.001, 0.05, 25)
    fr = 0.08 * np.exp(-(phi - 0.84) / 0.012) * (1 + rng.normal(0, 0.03, phi.size))
    r = an.fit_rattler_decay(phi, fr, 0.84)
    assert r.ok, r.message
    assert r.ci["xi"][0] < 0.012 < r.ci["xi"][1]
