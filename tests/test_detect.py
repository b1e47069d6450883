"""Disk and contact detection on a synthetic dense packing rendered by photojax itself
(>= 200 bidisperse disks, R 20-27 px, noise, blur, vignetting, disks cut by the border)."""
import numpy as np
import pytest
from scipy.spatial import cKDTree

from photojax.image import contacts, disks as D, rim
from photojax.image.disks import estimate_radius_ranges
from photojax.image.io import load_frame
from photojax.synthetic import Camera, PackingSpec, packing_frame

RANGES = [(17.0, 23.0), (23.0, 31.0)]


@pytest.fixture(scope="module")
def frame():
    pf = packing_frame(np.random.default_rng(7), 200, packing=PackingSpec(r_small=20.0, phi=0.845), fringes=0.5,
                       camera=Camera(noise=0.01, blur_sigma_px=0.8, vignetting=0.15, dtype=np.float32))
    fr = load_frame(pf.image, fringe_channel="gray", centers_image=pf.disk_image, flat_field="auto")
    disks = D.find_disks(fr.disk_image, RANGES)
    return pf, fr, disks


def _match(pf, disks):
    c = np.asarray(pf.disks.centers, float)
    d, k = cKDTree(c).query(disks[["x", "y"]].to_numpy())
    return d, k


def test_every_disk_found_subpixel(frame):
    pf, fr, disks = frame
    n = len(pf.disks.radii)
    assert n >= 200
    assert (pf.edge != 0).sum() >= 10  # the frame has disks cut by its border
    d, k = _match(pf, disks)
    assert len(disks) == n and len(set(k)) == n  # every disk, once
    assert d.max() < 0.5  # centres within 0.5 px
    dr = np.abs(disks.r.to_numpy() - np.asarray(pf.disks.radii)[k])
    assert dr.max() < 0.5  # radii within 0.5 px
    # disks cut by the image border are kept and flagged with PeGS edge codes
    np.testing.assert_array_equal(disks.edge.to_numpy() != 0, pf.edge[k] != 0)
    np.testing.assert_array_equal(disks.edge.to_numpy()[pf.edge[k] != 0], pf.edge[k][pf.edge[k] != 0])


def test_rim_fit_converges_from_offset_starts(frame):
    # Hough centres 0.3 r off with radii 15 % too large: the consensus stage still finds the rim
    pf, fr, _ = frame
    c = np.asarray(pf.disks.centers, float)
    r = np.asarray(pf.disks.radii, float)
    ang = np.random.default_rng(1).uniform(0, 2 * np.pi, len(r))
    start = np.c_[c[:, 0] + 0.3 * r * np.cos(ang), c[:, 1] + 0.3 * r * np.sin(ang), 1.15 * r]
    fit = rim.refine_circles(fr.disk_image, start, radius_bounds=(17.0, 31.0))
    assert np.hypot(fit.x - c[:, 0], fit.y - c[:, 1]).max() < 0.5
    assert np.abs(fit.r - r).max() < 0.5


def test_rim_fit_threads_change_nothing(frame):
    # disks are refined in blocks on threads: one thread or several, the same numbers, and
    # the process's warning filters are left as they were
    import warnings

    pf, fr, _ = frame
    c = np.asarray(pf.disks.centers, float)
    r = np.asarray(pf.disks.radii, float)
    start = np.c_[c[:, 0] + 2.0, c[:, 1] - 1.5, 1.1 * r]
    before = list(warnings.filters)
    one = rim.refine_circles(fr.disk_image, start, radius_bounds=(17.0, 31.0), workers=1)
    many = rim.refine_circles(fr.disk_image, start, radius_bounds=(17.0, 31.0), workers=3)
    assert warnings.filters == before
    for a, b in zip(one, many):
        np.testing.assert_array_equal(a, b)
    assert np.hypot(one.x - c[:, 0], one.y - c[:, 1]).max() < 0.5


def test_radius_classes_from_the_image(frame):
    pf, fr, _ = frame
    rr = estimate_radius_ranges(fr.disk_image)
    assert len(rr) == 2
    assert rr[0][0] < 20 < rr[0][1] and rr[1][0] < 27 < rr[1][1]


def test_contact_candidates_and_photoelastic_validation(frame):
    pf, fr, disks = frame
    d, k = _match(pf, disks)
    cand = contacts.contact_candidates(disks.x, disks.y, disks.r, tol=0.1, walls=pf.walls)
    sig = contacts.validate_candidates(fr.fringe_image, disks, cand, pf.optics)
    truth = {(min(i, j), max(i, j)) for i, j in pf.pairs if j >= 0}
    key = [(min(k[a], k[b]), max(k[a], k[b])) for a, b in zip(cand.i, cand.j) if b >= 0]
    dd = cand.j >= 0
    assert truth <= set(key)  # the +-10 % window holds every true disk-disk contact
    valid = {q for q, v in zip(key, sig.valid[dd]) if v}
    assert len(valid & truth) >= 0.98 * len(truth)  # G^2 validation keeps the real contacts
    walls_true = sum(1 for i, j in pf.pairs if j < 0)
    assert abs(int((cand.j < 0).sum()) - walls_true) <= 0.05 * walls_true + 1
    # thresholds come from the image (noise floor) and the forward model
    assert sig.noise_g2 > 0 and np.all(sig.threshold_i > sig.noise_g2)
    assert sig.f_threshold > 0 and np.all(np.isfinite(sig.f_init))


def test_candidates_g2_precision_on_the_dense_packing(frame):
    # in a dense, loaded packing the G^2 patch of a near miss is often lit by the disk's other
    # contacts, so this stage alone keeps some (47 near misses in the window, 30 kept:
    # precision 0.93); the model-based check after the fit removes the rest (test_pipeline).
    # A floor: the stage must not keep more of them
    pf, fr, disks = frame
    d, k = _match(pf, disks)
    cand = contacts.contact_candidates(disks.x, disks.y, disks.r, tol=0.1, walls=pf.walls)
    sig = contacts.validate_candidates(fr.fringe_image, disks, cand, pf.optics)
    truth = {(min(i, j), max(i, j)) for i, j in pf.pairs if j >= 0}
    dd = cand.j >= 0
    key = [(min(k[a], k[b]), max(k[a], k[b])) for a, b in zip(cand.i[dd], cand.j[dd])]
    kept = [q for q, v in zip(key, sig.valid[dd]) if v]
    misses = set(key) - truth
    assert len(misses) >= 30  # the window holds near misses
    assert len(set(kept) & truth) / len(kept) >= 0.92
    assert len(set(kept) & misses) <= 0.7 * len(misses)


def _window_reference(x, y, r, tol, walls):
    """Every candidate by definition, pair by pair: ``{(i, j)}`` with ``(r_i + r_j)(1 - tol)
    <= d <= (r_i + r_j)(1 + tol)`` and ``{(i, side)}`` with the rim within ``tol r`` of a wall."""
    pairs = {(i, j) for i in range(len(x)) for j in range(i + 1, len(x))
             if (r[i] + r[j]) * (1 - tol) <= np.hypot(x[j] - x[i], y[j] - y[i]) <= (r[i] + r[j]) * (1 + tol)}
    xmin, ymin, xmax, ymax = walls
    dist = (x - r - xmin, y - r - ymin, xmax - x - r, ymax - y - r)
    return pairs, {(i, side) for side in range(4) for i in range(len(x)) if abs(dist[side][i]) <= tol * r[i]}


@pytest.mark.parametrize("seed", range(6))
def test_contact_candidates_are_exactly_the_window(seed):
    # non-contacts are left out: the candidates are the pairs inside the +-tol window, all of
    # them and nothing else (pairs just outside it and wall gaps just over tol r included)
    rng = np.random.default_rng(seed)
    n = 60
    r = rng.uniform(15.0, 25.0, n)
    x, y = rng.uniform(0.0, 300.0, n), rng.uniform(0.0, 300.0, n)
    # put pairs right at the window's edges: inside and outside by 0.01 % of r_i + r_j
    for a in range(0, 20, 2):
        u = rng.uniform(0.0, 2 * np.pi)
        s = (r[a] + r[a + 1]) * (1 + rng.choice([-1, 1]) * 0.1 * (1 + rng.choice([-1e-4, 1e-4])))
        x[a + 1], y[a + 1] = x[a] + s * np.cos(u), y[a] + s * np.sin(u)
    walls = (-5.0, -5.0, 305.0, 305.0)
    tol = 0.1
    c = contacts.contact_candidates(x, y, r, tol=tol, walls=walls)
    pairs, wall = _window_reference(x, y, r, tol, walls)
    dd = c.j >= 0
    got = {(min(i, j), max(i, j)) for i, j in zip(c.i[dd], c.j[dd])}
    assert len(got) == dd.sum()  # each pair once
    assert got == pairs and len(pairs) >= 5
    assert {(i, s) for i, s in zip(c.i[~dd], c.wall[~dd])} == wall
    # the contact angle points from i to j, the gap is d - (r_i + r_j)
    d = np.hypot(x[c.j[dd]] - x[c.i[dd]], y[c.j[dd]] - y[c.i[dd]])
    np.testing.assert_allclose(c.gap[dd], d - r[c.i[dd]] - r[c.j[dd]], atol=1e-9)
    np.testing.assert_allclose(np.cos(c.beta[dd]), (x[c.j[dd]] - x[c.i[dd]]) / d, atol=1e-12)


def test_candidates_validation_leaves_out_near_misses():
    # a loaded chain of 4 disks between two walls; below it, 1.5 px away (inside the +-10 %
    # window), an unloaded row of 3, 1.5 px apart and 1.5 px from the left wall. The
    # candidates hold 3 chain contacts and 2 wall contacts (true) and 3 + 2 + 1 near misses:
    # the G^2 check must keep the true ones and leave out every near miss, including the
    # chain-to-row pairs where one side (the loaded chain disk) is bright
    import pandas as pd

    from photojax.forward.render import render
    from photojax.forward.stress import fringe_force
    from photojax.scene import WALL, Disks, Optics, pad_contacts

    R, g, m = 30.0, 1.5, 20.0
    opt = Optics(blur_sigma_px=0.8)
    xs1 = m + R + 2 * R * np.arange(4)
    xs2 = m + g + R + (2 * R + g) * np.arange(3)
    x = np.r_[xs1, xs2]
    y = np.r_[np.full(4, m + R), np.full(3, m + 3 * R + g)]
    walls = (m, 0.0, m + 8 * R, 400.0)
    F = 0.8 * fringe_force(R, opt.f_sigma, opt.m_per_px)
    betas = [[0.0, np.pi]] * 4 + [[]] * 3
    partners = [[1, WALL], [2, 0], [3, 1], [WALL, 2]] + [[]] * 3
    cs, fs = pad_contacts(betas, partners, [[(F, 0.0), (F, 0.0)]] * 4 + [[]] * 3)
    shape = (int(y.max() + R + m), int(walls[2] + m))
    img = np.asarray(render(shape, Disks(np.c_[x, y], np.full(7, R)), cs, fs, opt))
    img = img + 0.01 * np.random.default_rng(3).standard_normal(img.shape)
    df = pd.DataFrame({"x": x, "y": y, "r": np.full(7, R)})
    cand = contacts.contact_candidates(x, y, df.r, tol=0.1, walls=walls)
    sig = contacts.validate_candidates(img, df, cand, opt)
    truth = {(0, 1), (1, 2), (2, 3), (0, -1), (3, -1)}
    key = [(min(i, j), max(i, j)) if j >= 0 else (i, -1) for i, j in zip(cand.i, cand.j)]
    assert len(key) == len(truth) + 3 + 2 + 1 and truth <= set(key), key
    kept = {q for q, v in zip(key, sig.valid) if v}
    precision = len(kept & truth) / max(len(kept), 1)
    recall = len(kept & truth) / len(truth)
    assert precision >= 0.99 and recall >= 0.99, (sorted(kept - truth), sorted(truth - kept))


def test_g2_model_calibration_rises_with_force(frame):
    pf, _, _ = frame
    fs, g = contacts.g2_calibration(20.0, pf.optics)
    assert g[0] < g[2] < g[4]  # small loads: G^2 grows with the force
    f = contacts.initial_force_guess(np.array([g[3]]), np.array([20.0]), pf.optics)
    assert f[0] == pytest.approx(fs[3], rel=0.05)
    # several radii in one render (one canvas) match one render per radius
    contacts.clear_g2_calibration()
    both = contacts.g2_calibration(np.array([20.0, 31.0]), pf.optics)
    g31 = contacts.model_patch_g2(31.0, both[1][0], pf.optics)
    np.testing.assert_allclose(both[0][1], g, rtol=1e-4)
    np.testing.assert_allclose(both[1][1], g31, rtol=1e-4)


def test_model_based_check():
    keep = contacts.significant_contacts(np.array([1.0, 1e-4, -1.0]), np.array([0.01, 1e-4, 0.01]), z=3)
    assert list(keep) == [True, False, False]


def test_duplicates_walls_and_empty():
    x = np.array([100.0, 100.5, 160.0])
    y = np.array([100.0, 100.2, 100.0])
    r = np.array([30.0, 30.0, 30.0])
    keep = D.resolve_overlaps(x, y, r, np.array([0.5, 0.9, 0.7]))
    assert sorted(keep) == [1, 2]  # the duplicate with the lower score goes, touching disks stay
    import pandas as pd

    w = D.walls_from_disks(pd.DataFrame({"x": x[1:], "y": y[1:], "r": r[1:]}))
    assert w == pytest.approx((70.5, 70.1, 190.0, 130.1))  # top, bottom: the median of two rims 0.2 px apart
    # disks pressed into a wall by different amounts: the wall at the median of the rims near
    # it, so the lightly touching disks (rim 3 px inside the outermost one) keep their contacts
    rims = np.array([104.0, 103.5, 101.0, 101.2, 100.8, 100.5, 70.0])
    w = D.wall_line(rims, np.full(7, 28.0), 1)
    assert w == pytest.approx(101.2)  # the median of the near rims, at most 0.1 r inside the outermost
    assert D.wall_line(-rims, np.full(7, 28.0), -1) == pytest.approx(-w)
    c = contacts.contact_candidates(rims - 28.0, np.arange(7) * 60.0, np.full(7, 28.0), walls=(-1e3, -1e3, w, 1e4))
    assert sorted(c.i[c.wall == 2].tolist()) == [0, 1, 2, 3, 4, 5]
    codes = D.edge_codes([5.0, 50.0, 95.0, 50.0], [50.0, 4.0, 50.0, 97.0], [6.0] * 4, (0, 0, 99, 99), 1.0)
    assert list(codes) == [-1, -2, 1, 2]
    blank = np.full((120, 160), 0.1, np.float32) + 0.01 * np.random.default_rng(0).standard_normal((120, 160))
    assert len(D.find_disks(blank.astype(np.float32), [(20, 30)])) == 0


def test_edge_candidates_matches_sliding_window_reference():
    """The running-minimum form of the rim test equals the direct sliding-window one,
    missing (NaN) samples included."""
    import warnings

    from photojax.image.rim import edge_candidates

    rng = np.random.default_rng(2)
    M, R, S, d = 7, 16, 30, 3
    ps = np.cumsum(rng.normal(0, 0.2, (M, R, S)), -1)[..., ::-1].copy()
    ps[rng.random(ps.shape) < 0.08] = np.nan
    I_out, tau = rng.uniform(-1, 0, M), rng.uniform(0.0, 0.3, M)
    got = edge_candidates(ps, I_out, tau, d)
    # reference: reduce explicit windows
    g = np.full_like(ps, np.nan)
    g[..., 1:-1] = ps[..., :-2] - ps[..., 2:]
    inner, outer = np.full_like(ps, np.nan), np.full_like(ps, np.nan)
    inner[..., d:], outer[..., :-d] = ps[..., :-d], ps[..., d:]
    peak = np.zeros(ps.shape, bool)
    peak[..., 1:-1] = (g[..., 1:-1] >= g[..., :-2]) & (g[..., 1:-1] > g[..., 2:])
    L = d + 8
    pad = np.concatenate([ps, np.full(ps.shape[:-1] + (L,), np.nan)], -1)
    win = np.lib.stride_tricks.sliding_window_view(pad[..., 1:], L, axis=-1)[..., :S, :]
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        low = np.nanmin(win, -1)
        reach = low < I_out[:, None, None] + 0.3 * (inner - I_out[:, None, None])
        ref = peak & (inner - outer > tau[:, None, None]) & reach & np.isfinite(win[..., :d + 2]).all(-1) \
            & np.isfinite(inner)
    assert ref.sum() > 20
    np.testing.assert_array_equal(got, ref)


def _consensus_circle_reference(px, py, ray, x0, y0, r0, rlo, rhi, tol, u):
    """The circle through three candidate rim points (``px, py`` (P,), on rays ``ray``)
    that the most rays support (a candidate within ``tol`` px), radius in ``[rlo, rhi]``
    and centre within 0.45 r0 of the start: RANSAC over the triples drawn by the uniforms
    ``u`` (trials, 3) in [0, 1). Returns ``(x, y, r, support)`` or None. The per-disk
    reference of :func:`photojax.image.rim.consensus_circles` (the rim capture's loop over
    disks before it was vectorised)."""
    P = len(px)
    if P < 6 or len(np.unique(ray)) < 6:
        return None
    idx = np.minimum((u * P).astype(np.int64), P - 1)
    q = np.stack([px, py], -1)
    cen, rr = rim.circle3(q[idx[:, 0]], q[idx[:, 1]], q[idx[:, 2]])
    r3 = ray[idx]
    distinct = (r3[:, 0] != r3[:, 1]) & (r3[:, 1] != r3[:, 2]) & (r3[:, 0] != r3[:, 2])
    good = distinct & np.isfinite(rr) & (rr >= rlo) & (rr <= rhi) & \
        (np.hypot(cen[:, 0] - x0, cen[:, 1] - y0) <= 0.45 * r0)
    if not good.any():
        return None
    cen, rr = cen[good], rr[good]
    dx, dy = px[None] - cen[:, :1], py[None] - cen[:, 1:]
    res = np.abs(np.sqrt(dx * dx + dy * dy) - rr[:, None])  # (T, P)
    hit = res < tol
    nray = int(ray.max()) + 1
    sup = np.zeros((len(rr), nray), bool)
    t_i, p_i = np.nonzero(hit)
    sup[t_i, ray[p_i]] = True
    score = sup.sum(1) + 1e-3 * np.sum(np.where(hit, tol - res, 0.0), 1) / max(tol, 1e-9)
    b = int(np.argmax(score))
    return float(cen[b, 0]), float(cen[b, 1]), float(rr[b]), int(sup[b].sum())


def test_consensus_circles_equal_the_per_disk_ransac():
    """The block-vectorised RANSAC capture returns, disk by disk, the circle, support and
    'found' of the per-disk reference (:func:`_consensus_circle_reference`): rims with
    outliers, missing rays, several candidates per ray and disks with too few points to try."""
    from photojax.image.rim import Circles, RimPoints, consensus_circles

    rng = np.random.default_rng(5)
    m, nr, K, T = 23, 60, 4, 300
    th = np.linspace(0, 2 * np.pi, nr, endpoint=False)
    x0, y0 = rng.uniform(100, 200, m), rng.uniform(100, 200, m)
    r0 = rng.uniform(20, 50, m)
    xt, yt = x0 + rng.normal(0, 3, m), y0 + rng.normal(0, 3, m)
    # candidates per ray: the true rim (+ noise) in slot 0, spurious edges (fringes) inside
    R = np.concatenate([r0[:, None, None] + rng.normal(0, 0.3, (m, nr, 1)),
                        r0[:, None, None] * rng.uniform(0.6, 0.95, (m, nr, K - 1))], -1)
    PX = xt[:, None, None] + R * np.cos(th)[None, :, None]
    PY = yt[:, None, None] + R * np.sin(th)[None, :, None]
    ok = rng.random((m, nr, K)) < np.array([0.85, 0.4, 0.2, 0.1])
    ok[3] = False  # no candidate at all
    ok[4, 5:] = False  # too few rays
    ok[5, :, 1:] = True  # every slot used
    tol = np.maximum(1.5, 0.012 * r0)
    u = rng.random((m, T, 3))
    rlo, rhi = 0.9 * 20, 1.1 * 50
    got = consensus_circles(RimPoints(PX, PY, ok), Circles(x0, y0, r0), rlo, rhi, tol, u, sub=8)
    n_found = 0
    for i in range(m):
        ray = np.nonzero(ok[i])[0]
        ref = _consensus_circle_reference(PX[i][ok[i]], PY[i][ok[i]], ray, x0[i], y0[i], r0[i], rlo, rhi, tol[i],
                                          u[i])
        assert got[4][i] == (ref is not None), i
        if ref is not None:
            n_found += 1
            np.testing.assert_allclose([got[0][i], got[1][i], got[2][i]], ref[:3], rtol=0, atol=1e-9)
            assert got[3][i] == ref[3]
            assert np.hypot(got[0][i] - xt[i], got[1][i] - yt[i]) < 1.0  # the true rim wins
    assert n_found == m - 2


# ---------------------------------------------------------------- other cameras and scales
# Bright field (unloaded disks bright, the fringe image is the disk image: one channel),
# strong vignetting, JPEG compression, radii 15-450 px, disks cut by the border with their
# centres outside the image, a single disk filling the view: the size classes are found
# from the image itself (estimate_radius_ranges) and every disk is found.


def _auto_detect(image):
    rr = estimate_radius_ranges(image)
    return rr, D.find_disks(image, rr)


def _check_found(df, centers, radii, *, tol_px: float):
    c, R = np.asarray(centers, float), np.asarray(radii, float)
    d, k = cKDTree(c).query(df[["x", "y"]].to_numpy())
    assert len(df) == len(R) and len(set(k)) == len(R), (len(df), len(R))  # every disk, once
    assert d.max() < tol_px and np.abs(df.r.to_numpy() - R[k]).max() < tol_px, (d.max(), df.r.to_numpy() - R[k])


@pytest.mark.parametrize("r_small, n, cut, quality", [(120.0, 8, "auto", 75), (120.0, 8, 156.0, 60), (330.0, 3, -8.0, 80)])
def test_bright_field_vignetting_jpeg(r_small, n, cut, quality):
    # bidisperse packings of 8 (r 120 / 162 px) and 3 (330 / 446 px) disks; cut_px = 156:
    # the disks along the left and top walls have their centres up to 36 px outside the image
    cam = Camera(noise=0.01, vignetting=0.7, polariscope="bright", jpeg_quality=quality, supersample=1, cut_px=cut,
                 dtype=np.float32)
    pf = packing_frame(np.random.default_rng(1), n, packing=PackingSpec(r_small=r_small, phi=0.8), fringes=0.3,
                       camera=cam)
    assert pf.image.dtype == np.float32 and np.all(pf.image >= 0) and np.all(pf.image <= 1)
    fr = load_frame(pf.image, disk_channel="gray", fringe_channel="gray")
    rr, df = _auto_detect(fr.disk_image)
    assert len(rr) == 2
    for r in np.unique(np.asarray(pf.disks.radii)):
        assert any(lo < r < hi for lo, hi in rr), (r, rr)
    _check_found(df, pf.disks.centers, pf.disks.radii, tol_px=0.5)
    if cut != "auto" and cut > r_small:
        assert (np.asarray(pf.disks.centers)[:, :2].min(1) < 0).any()  # centres outside the image, found


def test_small_dark_field_disks_jpeg():
    # r 15 / 20 px, dark field with a separate unpolarised image, JPEG quality 60
    cam = Camera(noise=0.01, vignetting=0.5, jpeg_quality=60, supersample=1, dtype=np.float32)
    pf = packing_frame(np.random.default_rng(1), 40, packing=PackingSpec(r_small=15.0, phi=0.8), fringes=0.3,
                       camera=cam)
    fr = load_frame(pf.image, fringe_channel="gray", centers_image=pf.disk_image)
    rr, df = _auto_detect(fr.disk_image)
    assert len(rr) == 2
    _check_found(df, pf.disks.centers, pf.disks.radii, tol_px=0.3)


def test_single_disk_filling_the_view():
    # one bright-field disk of r = 450 px in a 907 px image, three contacts
    from photojax.forward.render import render
    from photojax.scene import Optics
    from photojax.synthetic.scenes import single_disk_scene

    rng = np.random.default_rng(0)
    shape, disks, cs, fs = single_disk_scene(rng, radius=450.0, k=3, fringes=0.3)
    cam = Camera(noise=0.01, vignetting=0.6, polariscope="bright", jpeg_quality=80)
    img = np.asarray(render(shape, disks, cs, fs, Optics(polariscope="bright", I0=0.8, background=0.03),
                            dtype=np.float32))
    rr, df = _auto_detect(cam.expose(rng, img, cam.lighting(shape)))
    assert len(rr) == 1
    _check_found(df, disks.centers, disks.radii, tol_px=0.5)


def test_jpeg_roundtrip_quantises_and_keeps_the_image():
    from photojax.synthetic.camera import jpeg_roundtrip

    a = np.clip(np.random.default_rng(0).normal(0.5, 0.1, (64, 80)), 0, 1).astype(np.float32)
    b = jpeg_roundtrip(a, 90)
    assert b.dtype == np.float32 and b.shape == a.shape
    assert np.allclose(b * 255, np.round(b * 255), atol=1e-4)  # 8-bit levels
    assert 0 < np.abs(b - a).mean() < 0.05


def test_radius_classes_one_two_three():
    # groups of radii split at gaps > 10 %; a stray detection covering little area is dropped
    rng = np.random.default_rng(0)
    for sizes in ([40.0], [40.0, 55.0], [213.0, 268.0, 322.0]):
        r = np.concatenate([s * (1 + 0.01 * rng.standard_normal(6)) for s in sizes] + [[0.3 * sizes[0]]])
        cl = D.radius_classes(r)
        assert len(cl) == len(sizes)
        for s, (lo, hi) in zip(sizes, cl):
            assert lo < s < hi and hi / lo < 1.35


def test_lone_disk_between_two_platens_has_two_walls():
    # a disk loaded at top and bottom by two platens: walls there, none left and right
    import pandas as pd

    from photojax.forward.render import render
    from photojax.forward.stress import fringe_force
    from photojax.scene import WALL, Disks, Optics, pad_contacts

    R = 60.0
    for pol in ("dark", "bright"):
        opt = Optics(blur_sigma_px=0.8, polariscope=pol)
        F = 0.8 * fringe_force(R, opt.f_sigma, opt.m_per_px)
        cs, fs = pad_contacts([[-np.pi / 2, np.pi / 2]], [[WALL, WALL]], [[(F, 0.0), (F, 0.0)]])
        img = np.asarray(render((200, 220), Disks(np.array([[110.0, 100.0]]), np.array([R])), cs, fs, opt))
        img = img + 0.01 * np.random.default_rng(0).standard_normal(img.shape)
        df = pd.DataFrame({"x": [110.0], "y": [100.0], "r": [R]})
        w = D.walls_from_disks(df, shape=img.shape, fringe_image=img)
        assert w == (-np.inf, 40.0, np.inf, 160.0), (pol, w)
        assert D.walls_from_disks(df) == (50.0, 40.0, 170.0, 160.0)  # without the image: the box
        c = contacts.contact_candidates(df.x, df.y, df.r, walls=w)
        assert sorted(c.wall.tolist()) == [1, 3]


def test_no_walls_beyond_the_image_border():
    # disks cut by the top and bottom of the image: walls left and right only
    import pandas as pd

    df = pd.DataFrame({"x": [100.0, 300.0, 200.0], "y": [50.0, 60.0, 380.0], "r": [100.0, 100.0, 100.0]})
    w = D.walls_from_disks(df, shape=(400, 400))
    assert w == (0.0, -np.inf, 400.0, np.inf)


def test_cut_disks_keep_their_class_radius():
    # a disk cut by the border whose short arc fits a radius outside its class gets the
    # class's radius (the median of the whole disks in it), its centre refitted
    import pandas as pd

    from photojax.synthetic.photo import disk_coverage

    centers = np.array([[100.0, 100.0], [260.0, 100.0], [100.0, 260.0], [262.0, 330.0]])
    radii = np.array([70.0, 70.0, 70.0, 70.0])  # the last one: centre 10 px below the image
    img = (0.1 + 0.7 * disk_coverage((320, 400), centers, radii)).astype(np.float32)
    img += 0.01 * np.random.default_rng(0).standard_normal(img.shape).astype(np.float32)
    df = D.find_disks(img, [(60.0, 80.0)])
    d, k = cKDTree(centers).query(df[["x", "y"]].to_numpy())
    assert len(df) == 4 and len(set(k)) == 4
    assert d.max() < 0.5 and np.abs(df.r - 70.0).max() < 0.3
    assert isinstance(df, pd.DataFrame) and df.y.max() > 319  # the centre outside the image is kept


@pytest.mark.parametrize("light", ["red", "green"])
def test_auto_disk_channel_follows_the_light(light):
    # a photograph in red or green light: the disks are in that channel only (the others hold
    # a little stray light and noise); 'auto' picks it and the disks are found in it
    from photojax.image.io import auto_channel
    from photojax.synthetic.photo import disk_coverage

    rng = np.random.default_rng(0)
    centers, radii = np.array([[60.0, 60.0], [150.0, 70.0], [100.0, 150.0]]), np.array([40.0, 40.0, 50.0])
    disk = 0.1 + 0.7 * disk_coverage((210, 220), centers, radii)
    rgb = np.stack([0.02 + 0.01 * rng.random(disk.shape)] * 3, -1)
    rgb[..., 0 if light == "red" else 1] = disk + 0.01 * rng.standard_normal(disk.shape)
    img = (np.clip(rgb, 0, 1) * 255).astype(np.uint8)
    assert auto_channel(img / 255.0) == light
    fr = load_frame(img, disk_channel="auto", fringe_channel=light)
    np.testing.assert_array_equal(fr.disk_image, fr.fringe_image)
    _check_found(D.find_disks(fr.disk_image, estimate_radius_ranges(fr.disk_image)), centers, radii, tol_px=0.5)
