"""Sphinx configuration of the torchrl_core documentation.

Build: ``bash scripts/build_docs.sh`` (warnings are errors). The API reference comes from the
docstrings (autodoc + napoleon, Google style); pages are MyST markdown; the tutorial notebooks are
copied from ``tutorials/`` at build time and rendered by myst-nb without re-executing them (the test
suite executes them).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

DOCS = Path(__file__).resolve().parent
ROOT = DOCS.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "osmesa")

import torchrl_core  # noqa: E402

project = "torchrl_core"
author = "The torchrl_core authors"
copyright = "2026, The torchrl_core authors"  # noqa: A001
release = torchrl_core.__version__
version = release

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
    "sphinx.ext.viewcode",
    "myst_nb",
]

# Markdown pages and notebooks.
source_suffix = {".md": "myst-nb", ".ipynb": "myst-nb", ".rst": "restructuredtext"}
myst_enable_extensions = ["dollarmath", "amsmath", "colon_fence", "deflist"]
myst_heading_anchors = 3
nb_execution_mode = "off"
# Warnings (tqdm, Meta-World) in the executed notebooks are noise on a page.
nb_output_stderr = "remove"
exclude_patterns = ["_build", "Thumbs.db", ".DS_Store", "api/_cli_help.md"]

# The API reference.
autodoc_default_options = {"members": True, "show-inheritance": True}
autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_class_signature = "separated"
# Inherited docstrings of third-party bases (gymnasium, torch) are not ours to render.
autodoc_inherit_docstrings = False
napoleon_google_docstring = True
napoleon_numpy_docstring = False
napoleon_use_rtype = False
# Attributes as fields of their class: many classes share names such as `seed`.
napoleon_use_ivar = True
# The re-exports of each subpackage are documented where they are listed (its __all__), once.
add_module_names = False

html_theme = "furo"
html_title = f"torchrl_core {release}"
html_static_path: list[str] = []

# No network here or in CI: no intersphinx inventories; links to other sites are not checked.
linkcheck_ignore = [r"https?://.*"]


def _copy_tutorials(app) -> None:
    """The notebooks live in tutorials/ (their home for users); Sphinx needs them under docs/.

    The copies get the notebook language metadata that jupytext leaves out, so that code cells
    are highlighted as Python. Where the test suite left an executed copy (it does when
    ``TORCHRL_CORE_EXECUTED_NOTEBOOKS`` names a folder, as CI sets it), that copy is used, so the
    pages show the outputs and plots of a real run.
    """
    import nbformat

    target = DOCS / "tutorials"
    executed = Path(os.environ.get("TORCHRL_CORE_EXECUTED_NOTEBOOKS", DOCS / "_build" / "executed"))
    for notebook in sorted((ROOT / "tutorials").glob("[0-9][0-9]_*.ipynb")):
        run = executed / notebook.name
        nb = nbformat.read(run if run.is_file() else notebook, as_version=4)
        nb.metadata.setdefault("kernelspec", {"name": "python3", "display_name": "Python 3", "language": "python"})
        nb.metadata.setdefault("language_info", {"name": "python", "pygments_lexer": "ipython3"})
        text = nbformat.writes(nb)
        destination = target / notebook.name
        if not destination.exists() or destination.read_text() != text:
            destination.write_text(text)


def _reports_are_orphans(app, docname: str, source: list[str]) -> None:
    """Study reports (results/*/report.md) and the pages of result folders (results/*/README.md,
    results/*/results.md) are written beside their cells and linked from results/README.md, not
    listed in a toctree."""
    if docname.startswith("results/") and docname != "results/README":
        source[0] = "---\norphan: true\n---\n" + source[0]


def _write_cli_help(app) -> None:
    """``api/_cli_help.md``: each subcommand's ``--help``, generated from its dataclass."""
    from torchrl_core.cli import COMMANDS, help_text

    parts = [f"## `torchrl-core {name}`\n\n```text\n{help_text(name)}```\n" for name in COMMANDS]
    target = DOCS / "api" / "_cli_help.md"
    text = "\n".join(parts)
    if not target.exists() or target.read_text() != text:
        target.write_text(text)


def setup(app) -> None:
    app.connect("builder-inited", _copy_tutorials)
    app.connect("builder-inited", _write_cli_help)
    app.connect("source-read", _reports_are_orphans)
