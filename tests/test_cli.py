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
