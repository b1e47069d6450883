"""Every notebook (jupytext percent-format .py) runs to the end at small size."""
import os
from pathlib import Path

import pytest

NB = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("[0-9][0-9]_*.py"))


@pytest.mark.parametrize("path", NB, ids=[p.stem for p in NB])
def test_notebook_executes(path, tmp_path):
    jupytext = pytest.importorskip("jupytext")
    nbclient = pytest.importorskip("nbclient")
    if "jamming" in path.stem:
        pytest.importorskip("jax_md")  # the optional extra photojax[jamming]
    nb = jupytext.read(path)
    os.environ["PHOTOJAX_SMALL"] = "1"
    os.environ.setdefault("MPLBACKEND", "Agg")
    client = nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                                     resources={"metadata": {"path": str(tmp_path)}})
    client.execute()  # raises CellExecutionError on any failing cell
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.get("output_type") == "error"]
    assert not errors
