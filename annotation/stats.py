"""Corpus statistics of an annotated utterance dataset: :mod:`corpus.stats` with the gold labels of the log.

:mod:`corpus.stats` computes and reports the paper's data analysis and reads the instruction corpus;
the gold labels of an utterance dataset live in the annotation database, which the corpus floor must
not import. This module supplies that reader, and ``nli corpus stats`` (registered by
:func:`annotation.cli.register`) goes through :func:`write_stats_report` here.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from corpus.stats import CorpusRow
from corpus.stats import write_stats_report as _write_corpus_stats
from nli_taxonomy.taxonomy import Taxonomy

from annotation.dataset import load_utterances
from annotation.gold import gold_labels
from annotation.store import AnnotationStore


def utterance_dataset_rows(path: str | Path, db: str | Path | None = None) -> tuple[list[CorpusRow], str]:
    """The dataset's utterances with gold labels from ``db`` (default: the dataset's own), else its ``labels`` column."""
    utts = load_utterances(path)
    db_path = Path(db or utts.default_db_path())
    gold: dict[str, tuple[str, ...]] = {}
    transcripts: dict[str, tuple[str, int]] = {}
    how = "labels column"
    if db_path.is_file():
        with AnnotationStore(db_path) as store:
            gold = {i: g.labels for i, g in gold_labels(store).items()}
            transcripts = store.transcripts()
        how = f"gold labels from {db_path} ({len(gold)} items), else the labels column"
    rows = [
        CorpusRow(
            id=it.item_id,
            text=transcripts.get(it.item_id, (it.text, 0))[0],
            labels=gold.get(it.item_id, it.labels),
            session_id=it.session_id,
            participant_id=it.participant_id,
            training_level=it.training_level,
            duration_s=(it.end_s - it.start_s) if it.start_s is not None and it.end_s is not None else None,
        )
        for it in utts.items
    ]
    return rows, f"utterance dataset {utts.source} ({how})"


def write_stats_report(
    source: str | Path, out_dir: str | Path, *, db: str | Path | None = None, taxonomy: Taxonomy | None = None
) -> dict[str, Any]:
    """:func:`corpus.stats.write_stats_report` for any source, utterance datasets included (labels from ``db``)."""
    return _write_corpus_stats(source, out_dir, taxonomy=taxonomy, dataset_rows=lambda p: utterance_dataset_rows(p, db))
