"""The documentation site builds with warnings as errors, and its config page is the code's."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def test_docs_build_strict(tmp_path):
    pytest.importorskip("mkdocs")
    pytest.importorskip("mkdocstrings_handlers.python")
    pytest.importorskip("mkdocs_jupyter")
    site = tmp_path / "site"
    proc = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-f", str(ROOT / "mkdocs.yml"),
                           "-d", str(site)], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    config_page = (site / "config" / "index.html").read_text()
    assert "solver.subsample" in config_page
    for nb in sorted((ROOT / "notebooks").glob("*.py")):
        assert (site / "notebooks" / nb.stem / "index.html").is_file(), nb.name


def test_committed_config_page_is_current():
    """docs/config.md (committed, regenerated at every docs build) matches the settings types."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("photojax_docs_gen_config", ROOT / "docs" / "gen_config.py")
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    assert (ROOT / "docs" / "config.md").read_text() == gen.render(), \
        "docs/config.md is stale: run `python docs/gen_config.py` (or `mkdocs build`) and commit it"
