"""Sphinx configuration of the torchrl_dali documentation (the API reference and the guide pages).

Build (needs the ``docs`` extra, ``pip install -e ".[docs]"``)::

    sphinx-build -W --keep-going -b html docs docs/_build/html
"""

import os
import sys

sys.path.insert(0, os.path.abspath(".."))
from torchrl_dali import __version__  # noqa: E402

project = "torchrl_dali"
author = "torchrl_dali developers"
release = version = __version__

# No intersphinx: the build must not need the network (unresolved cross-references are not warnings).
extensions = ["sphinx.ext.autodoc", "sphinx.ext.napoleon", "myst_parser"]
root_doc = "contents"
source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
# docs/results.md and docs/results/ are study records (figures, raw tables, run logs), linked, not built.
exclude_patterns = ["_build", "results.md", "results/**"]

# Google docstrings (DESIGN.md §5), rendered by napoleon; members in source order, signatures with types.
napoleon_google_docstring = True
napoleon_numpy_docstring = False
autodoc_member_order = "bysource"
autodoc_typehints = "signature"
autodoc_default_options = {"members": False}
# Optional extras stay optional for the docs build too (the evaluation extra is imported lazily anyway).
autodoc_mock_imports = ["wandb", "submitit", "ray"]

myst_heading_anchors = 3
myst_enable_extensions = ["colon_fence"]

html_theme = "alabaster"
html_title = f"torchrl_dali {release}"
