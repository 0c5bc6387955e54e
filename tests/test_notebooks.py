"""Every notebook runs top to bottom at small sizes (so they cannot rot) and shows Meshcat inline."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))


@pytest.fixture(scope="module")
def notebook_env(tiny_scan, tmp_path_factory):
    work = tmp_path_factory.mktemp("notebooks")
    env = {"F3RM_NOTEBOOK_SMALL": "1", "F3RM_NOTEBOOK_WORK": str(work), "F3RM_NOTEBOOK_SCAN": str(tiny_scan)}
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    yield work
    for k, v in old.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


def test_the_five_walkthroughs_exist():
    assert [p.name[:2] for p in NOTEBOOKS] == ["01", "02", "03", "04", "05"]


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_runs(path, notebook_env):
    import nbformat
    from nbclient import NotebookClient

    book = nbformat.read(path, as_version=4)
    NotebookClient(book, timeout=300, kernel_name="python3",
                   resources={"metadata": {"path": str(path.parent)}}).execute()
    outputs = [o for c in book.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    assert not [o for o in outputs if o.get("output_type") == "error"]
    if path.stem != "04_evaluation":
        html = [o["data"]["text/html"] for o in outputs if "text/html" in o.get("data", {})]
        assert any("<iframe srcdoc=" in h and "meshcat" in h.lower() for h in html), "no inline Meshcat view"
