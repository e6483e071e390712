"""Every tutorial notebook executes to the end, and its two forms agree.

Each tutorial is a Jupyter notebook paired by jupytext with a percent-format script
(``tutorials/NN_name.ipynb`` and ``tutorials/NN_name.py``): the script keeps diffs readable, the
notebook is what readers open. The notebook is executed here by a real Jupyter kernel (nbclient), in
a scratch folder, on the tiny settings the tutorials use by default.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

jupytext = pytest.importorskip("jupytext")
nbclient = pytest.importorskip("nbclient")
nbformat = pytest.importorskip("nbformat")

TUTORIALS = Path(__file__).parents[1] / "tutorials"
SCRIPTS = sorted(TUTORIALS.glob("[0-9][0-9]_*.py"))


def _sources(path: Path) -> list[tuple[str, str]]:
    return [(cell.cell_type, cell.source.strip()) for cell in jupytext.read(path).cells]


def test_there_are_tutorials() -> None:
    assert len(SCRIPTS) >= 6, [p.name for p in SCRIPTS]


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.stem)
def test_notebook_and_script_agree(script: Path) -> None:
    notebook = script.with_suffix(".ipynb")
    assert notebook.exists(), f"{notebook.name} is missing: run `jupytext --sync {script}`"
    assert _sources(notebook) == _sources(script), (
        f"{notebook.name} and {script.name} differ: run `jupytext --sync {script}`"
    )
    outputs = [c for c in jupytext.read(notebook).cells if c.get("outputs")]
    assert not outputs, f"{notebook.name} is committed with outputs: clear them"


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.stem)
def test_notebook_executes(script: Path, tmp_path: Path) -> None:
    notebook = jupytext.read(script.with_suffix(".ipynb"))
    client = nbclient.NotebookClient(
        notebook,
        timeout=900,
        kernel_name="python3",
        resources={"metadata": {"path": str(tmp_path)}},
    )
    client.execute()  # raises CellExecutionError, with the failing cell and traceback
    # CI keeps the executed notebooks for the documentation build (plots included)
    keep = os.environ.get("TORCHRL_CORE_EXECUTED_NOTEBOOKS")
    if keep:
        Path(keep).mkdir(parents=True, exist_ok=True)
        nbformat.write(notebook, Path(keep) / f"{script.stem}.ipynb")
    figures = list((tmp_path / "outputs").rglob("*.png"))
    assert figures, "a tutorial should leave its figures under outputs/"
