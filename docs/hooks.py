"""mkdocs hooks: regenerate the config reference and add the notebooks as pages.

* ``on_pre_build``: ``docs/config.md`` is rewritten from the settings types
  (``docs/gen_config.py``), so the published table is always the code's.
* ``on_files``: the jupytext notebooks ``notebooks/*.py`` (outside ``docs/``) join the site as
  ``notebooks/<name>.py``; mkdocs-jupyter renders them without executing them (the test
  suite executes them). This runs before mkdocs-jupyter's own ``on_files``.
* ``on_page_content``: the Sphinx roles of the docstrings (``:func:`name```, ``:class:`~a.B```)
  are shown as plain code (the role and a leading ``~`` dropped), and the ``::`` that
  introduces a literal block ends its paragraph as ``:``; mkdocstrings renders both literally
  otherwise.
"""
from __future__ import annotations

import importlib.util
import re
import sys
from pathlib import Path

from mkdocs.plugins import event_priority
from mkdocs.structure.files import File

ROOT = Path(__file__).resolve().parent.parent
NOTEBOOKS = ROOT / "notebooks"
#: a Sphinx role in front of the inline code it marks, as Markdown renders it
_ROLE = re.compile(r":(?:func|class|mod|meth|attr|data|obj|exc):<code>~?")


def _gen_config():
    spec = importlib.util.spec_from_file_location("photojax_docs_gen_config", Path(__file__).with_name("gen_config.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def on_pre_build(config, **kwargs):
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    _gen_config().write()


@event_priority(50)
def on_files(files, config, **kwargs):
    for nb in sorted(NOTEBOOKS.glob("*.py")):
        # a plain File whose source folder is the repository root (src_uri notebooks/<name>.py),
        # not File.generated: mkdocs-jupyter's wrapper reads abs_src_path from src_dir
        files.append(File(f"notebooks/{nb.name}", src_dir=str(ROOT), dest_dir=config.site_dir,
                          use_directory_urls=config.use_directory_urls))
    return files


def on_page_content(html, page, config, files, **kwargs):
    return _ROLE.sub("<code>", html).replace("::</p>", ":</p>")
