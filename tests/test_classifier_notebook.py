"""notebooks/01_classifier.ipynb runs top to bottom (small settings), so the walkthrough never rots."""

from __future__ import annotations

from pathlib import Path

import pytest

NOTEBOOK = Path(__file__).resolve().parents[1] / "notebooks" / "01_classifier.ipynb"


@pytest.mark.integration
def test_classifier_notebook_executes(tmp_path, monkeypatch):
    import ipykernel  # noqa: F401  (the dev extras: installed by `make install`, so a missing one fails)
    import nbclient
    import nbformat

    monkeypatch.setenv("NLI_NOTEBOOK_SMALL", "1")
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("TRANSFORMERS_OFFLINE", "1")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    nb = nbformat.read(NOTEBOOK, as_version=4)
    client = nbclient.NotebookClient(
        nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(NOTEBOOK.parents[1])}}
    )
    client.execute()
    outputs = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []))
    assert "heads: validation accuracy" in outputs and "the averaged model" in outputs
    assert "most frequent confusions" in outputs
    assert "ActionOverride(steer=" in outputs and "NoOp(reason=" in outputs
    errors = [
        o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.get("output_type") == "error"
    ]
    assert not errors
