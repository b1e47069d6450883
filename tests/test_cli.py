"""The console script: help, a subcommand end to end, clear errors with nothing written."""
import subprocess
import sys


from photojax.cli import SUBCOMMANDS, main


def test_help_lists_every_subcommand(capsys):
    assert main([]) == 0
    out = capsys.readouterr().out
    for name in SUBCOMMANDS:
        assert name in out
    r = subprocess.run([sys.executable, "-m", "photojax.cli", "--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "solve" in r.stdout


def test_every_subcommand_has_its_parser():
    from photojax.cli import build_parser

    p = build_parser()
    for name in SUBCOMMANDS:
        args = p.parse_args([name, "--help"][:1] + (["IMG", "--out", "x"] if name == "solve" else [])
                            + (["IMG", "--load", "1", "--out", "x.toml"] if name == "calibrate" else []))
        assert not getattr(args, "_unavailable", None), args._unavailable


def test_render_example_writes_png(tmp_path):
    import cv2

    out = tmp_path / "ex.png"
    assert main(["render-example", "--out", str(out), "--n", "4"]) == 0
    img = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)
    assert img.shape == (168, 168) and img.max() > 200 and img.min() == 0
    assert not list(tmp_path.glob("*.tmp*"))


def test_bad_argument_is_a_clear_error_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "ex.png"
    assert main(["render-example", "--out", str(out), "--n", "0"]) == 2
    assert "--n must be >= 1" in capsys.readouterr().err
    assert not out.exists()


_REFAULT = """
import os, resource, sys
import numpy as np
from photojax.runtime import tune_malloc
applied = tune_malloc()
flt = lambda: resource.getrusage(resource.RUSAGE_SELF).ru_minflt
a = np.ones(8 << 20); del a  # 64 MB, freed
f0 = flt(); b = np.ones(8 << 20); print(applied, flt() - f0)
"""


def test_tune_malloc_reuses_freed_memory():
    """With tune_malloc a freed 64 MB buffer is reused (no page faults the second time);
    glibc's defaults return it to the OS and fault it in again. PHOTOJAX_MALLOC=default
    turns the tuning off."""
    import os
    import platform

    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        import pytest

        pytest.skip("glibc only")

    def refaults(env):
        r = subprocess.run([sys.executable, "-c", _REFAULT], capture_output=True, text=True,
                           env=dict(os.environ, **env))
        assert r.returncode == 0, r.stderr
        applied, n = r.stdout.split()
        return applied == "True", int(n)

    on, n_on = refaults({})
    off, n_off = refaults({"PHOTOJAX_MALLOC": "default"})
    assert on and not off
    assert n_off >= 32 and n_on * 4 < n_off, (n_on, n_off)
