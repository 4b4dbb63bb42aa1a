"""The corpus walkthrough notebook runs top to bottom on a short synthetic session."""

from __future__ import annotations

from pathlib import Path

import pytest

NB = Path(__file__).resolve().parents[1] / "notebooks" / "02_corpus_pipeline.ipynb"


@pytest.mark.integration
def test_corpus_notebook_executes(tmp_path, monkeypatch):
    import nbformat
    from nbclient import NotebookClient

    monkeypatch.setenv("NLI_NOTEBOOK_WORKDIR", str(tmp_path))
    monkeypatch.setenv("NLI_NOTEBOOK_DURATION", "10")
    nb = nbformat.read(NB, as_version=4)
    NotebookClient(nb, timeout=150, kernel_name="python3", resources={"metadata": {"path": str(NB.parent)}}).execute()
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    assert not [o for o in outputs if o.get("output_type") == "error"]
    assert (tmp_path / "dataset" / "utterances.parquet").exists()
    text = "".join(o.get("text", "") for o in outputs)
    assert "offset found by sync_tone" in text
    assert any("image/png" in o.get("data", {}) for o in outputs)  # the frame + utterance figure
