"""solve_image end to end on a synthetic dense packing, config handling, the `solve` CLI
(outputs, skip / --force, atomic results) and bad input."""
import json
import os

import cv2
import numpy as np
import pytest
import tifffile

from photojax import cli
from photojax.pipeline.config import DEFAULTS, Config, load_config, validate_config
from photojax.pipeline.frame import solve_image
from photojax.synthetic import Camera, PackingSpec, match_frame, packing_frame

FAST = {"solver": {"subsample": 8}}


@pytest.fixture(scope="module")
def solved():
    pf = packing_frame(np.random.default_rng(11), 200, packing=PackingSpec(r_small=20.0, phi=0.845), fringes=0.5,
                       camera=Camera(noise=0.01, blur_sigma_px=0.8, vignetting=0.15, dtype=np.float32))
    cfg = {"image": {"fringe_channel": "gray", "flat_field": "auto"},
           "detect": {"walls": list(pf.walls), "radius_ranges": [[17, 23], [23, 31]]},
           "optics": {"f_sigma": pf.optics.f_sigma, "m_per_px": pf.optics.m_per_px,
                      "blur_sigma_px": pf.optics.blur_sigma_px}, **FAST}
    fr = solve_image(pf.image, cfg, disk_image=pf.disk_image)
    return pf, fr


def test_synthetic_frame_disks_contacts_forces_Z(solved):
    pf, fr = solved
    n = len(pf.disks.radii)
    assert n >= 200
    m = match_frame(pf, fr.disks, fr.contacts)
    d, k = m["centre_err"], m["k"]
    assert len(fr.disks) == n and len(set(k)) == n and d.max() < 0.5
    assert m["radius_err"].max() < 0.5
    assert fr.disks.cut.sum() == (pf.edge != 0).sum() > 0
    precision, recall, err = m["precision"], m["recall"], m["force_err"]
    print(f"\nprecision {precision:.4f} recall {recall:.4f} |F| err median {np.median(err):.5f} "
          f"p95 {np.percentile(err, 95):.5f}; Z {fr.summary['Z']:.4f}; two-sided (independent) "
          f"{fr.summary['two_sided_disagreement']}; timings {fr.summary['timings_s']}")
    assert precision >= 0.98 and recall >= 0.98
    assert np.median(err) <= 0.005 and np.percentile(err, 95) <= 0.02  # the solver's moderate-load tolerances
    Z_true = np.asarray(pf.contacts.mask).sum() / n
    assert abs(fr.summary["Z"] - Z_true) <= 0.015 * Z_true
    assert fr.summary["mode"] == "independent"  # the default; newton3 is tested in test_solve / test_real
    assert fr.summary["two_sided_disagreement"]["median"] < 0.02  # independent fits of shared contacts agree
    assert fr.summary["fit_correlation"] > 0.98
    # tables have the documented columns
    for col in ("id", "x", "y", "r", "edge", "Z", "rattler", "sxx", "syy", "sxy", "pressure", "rms", "noise",
                "chi2_red", "I0", "background", "status"):
        assert col in fr.disks
    ok = fr.disks.status == 0
    assert 0.8 < fr.disks.chi2_red[ok].median() < 1.25  # converged fits explain their pixels down to the noise
    for col in ("frame", "id1", "id2", "beta", "fn", "ft", "f", "alpha", "stderr_fn", "stderr_ft"):
        assert col in fr.contacts
    assert (fr.contacts.id2 == -1).sum() > 0  # wall contacts
    assert fr.summary["P"] > 0


def test_config_defaults_and_errors(tmp_path):
    cfg = validate_config(None)
    assert cfg == Config() and cfg.to_mapping() == DEFAULTS
    t = tmp_path / "c.toml"
    t.write_text('[optics]\nf_sigma = 120\n[detect]\nradius_ranges = [[10, 12], [14, 16]]\n')
    c = load_config(t)
    assert c.optics.f_sigma == 120.0 and c.detect.radius_ranges == ((10.0, 12.0), (14.0, 16.0))
    y = tmp_path / "c.yaml"
    y.write_text("solver:\n  newton3: false\n")
    assert load_config(y).solver.newton3 is False
    bad = {"[optic]\nf_sigma = 1\n": "unknown config section",
           "[optics]\nfsigma = 1\n": "unknown config key optics.fsigma",
           "[optics]\nf_sigma = -1\n": "optics.f_sigma must be a finite number in",
           "[optics]\nf_sigma = 'a'\n": "optics.f_sigma must be a finite number",
           "[detect]\nradius_ranges = [[5, 2]]\n": "detect.radius_ranges",
           "[image]\nfringe_channel = 'purple'\n": "image.fringe_channel",
           "[solver]\nsubsample = 0\n": "solver.subsample",
           "[solver]\nnewton3 = 1\n": "solver.newton3 must be true or false",
           "not toml at all [[[": "could not parse config"}
    for text, msg in bad.items():
        t.write_text(text)
        with pytest.raises(ValueError, match=msg.replace("[", r"\[")):
            load_config(t)


@pytest.fixture(scope="module")
def small_image(tmp_path_factory, rgb_packing):
    pf, rgb = rgb_packing(24, 20.0, 12.0)  # red: disks, green: fringes
    d = tmp_path_factory.mktemp("small")
    p = d / "frame_0001.tif"
    tifffile.imwrite(str(p), rgb)  # 16-bit RGB TIFF
    cfg = d / "cfg.toml"
    cfg.write_text('[image]\nfringe_channel = "green"\n[solver]\nsubsample = 4\nnewton3 = false\n'
                   '[detect]\nradius_ranges = [[17, 23], [23, 31]]\n')
    return pf, p, cfg


def test_cli_solve_writes_skips_and_forces(small_image, tmp_path, capsys):
    pf, img, cfg = small_image
    out = tmp_path / "out"
    assert cli.main(["solve", str(img), "--out", str(out), "--config", str(cfg), "--quiet"]) == 0
    fd = out / "frame_0001"
    names = sorted(os.listdir(fd))
    assert names == ["adjacency.txt", "contacts.csv", "disks.csv", "overlay.png", "summary.json"]
    s = json.loads((fd / "summary.json").read_text())
    assert s["n_disks"] == len(pf.disks.radii) and s["version"] and "solve" in s["timings_s"]
    assert s["settings"]["solver"]["subsample"] == 4
    ov = cv2.imread(str(fd / "overlay.png"))
    H, W = tifffile.imread(str(img)).shape[:2]
    assert ov is not None and ov.shape[1] / ov.shape[0] > 3.2 * W / H  # four panels side by side
    adj = (fd / "adjacency.txt").read_text().splitlines()
    assert len(adj) == s["n_contacts"] + s["n_disk_contacts"]  # both sides of shared contacts, like PeGS2
    m = (fd / "summary.json").stat().st_mtime_ns
    assert cli.main(["solve", str(img), "--out", str(out), "--config", str(cfg), "--quiet"]) == 0
    assert (fd / "summary.json").stat().st_mtime_ns == m  # skipped
    cap = capsys.readouterr()
    assert "already solved" in cap.out + cap.err
    assert cli.main(["solve", str(img), "--out", str(out), "--config", str(cfg), "--quiet", "--force"]) == 0
    assert (fd / "summary.json").stat().st_mtime_ns != m
    assert sorted(os.listdir(out)) == [".locks", "frame_0001", "run.json", "tables", "time_series.png"]  # no temporaries


def test_cli_bad_input(small_image, tmp_path, capsys):
    pf, img, cfg = small_image
    out = tmp_path / "out"

    def run(*args):
        rc = cli.main(["solve", *map(str, args), "--out", str(out), "--quiet"])
        cap = capsys.readouterr()
        return rc, cap.out + cap.err

    rc, err = run(tmp_path / "missing.png")
    assert rc != 0 and "not found" in err
    e = tmp_path / "empty.png"
    e.write_bytes(b"")
    rc, err = run(e)
    assert rc != 0 and "empty" in err
    g = tmp_path / "garbage.jpg"
    g.write_bytes(b"\x00garbage" * 50)
    rc, err = run(g)
    assert rc != 0 and "could not read" in err
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((200, 300, 3), 20, np.uint8))
    rc, err = run(blank, "--config", cfg)
    assert rc != 0 and "no disks" in err
    two = tmp_path / "two.tif"
    tifffile.imwrite(str(two), np.zeros((40, 50, 2), np.uint8), photometric="minisblack", planarconfig="contig")
    rc, err = run(two)
    assert rc != 0 and "channel" in err
    bad = tmp_path / "bad.toml"
    bad.write_text("[solver]\nbogus = 1\n")
    rc, err = run(img, "--config", bad)
    assert rc != 0 and "unknown config key solver.bogus" in err
    assert not out.exists() or set(os.listdir(out)) <= {".locks", "run.json"}  # nothing (partially) written
    if (out / "run.json").exists():  # the run log holds the failures, nothing else
        runs = json.loads((out / "run.json").read_text())["runs"]
        assert all(f["status"] == "failed" and f["error"] for r in runs for f in r["frames"].values())


def test_api_config_and_cli_share_one_set_of_solver_defaults(tmp_path):
    """One defaults object: fit_forces without settings, Config() (what the CLI runs without
    --config, and every config file starts from) and DEFAULTS are SolveSettings()."""
    import inspect

    from photojax.inverse import SolveSettings, fit_forces

    assert inspect.signature(fit_forces).parameters["settings"].default is None  # -> SolveSettings()
    assert Config().solver == SolveSettings() == SolveSettings.preset("default")
    assert validate_config(None).solver is not None and validate_config(None) == Config()
    assert DEFAULTS["solver"] == SolveSettings().to_mapping()
    t = tmp_path / "c.toml"
    t.write_text('[solver]\npreset = "fast"\nn_starts = 2\n')
    assert load_config(t).solver == SolveSettings.preset("fast").replace(n_starts=2)
    t.write_text('[solver]\npreset = "quick"\n')
    with pytest.raises(ValueError, match="unknown solver preset 'quick'"):
        load_config(t)
