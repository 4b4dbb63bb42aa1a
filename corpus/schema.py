"""Column schema of the utterance dataset the corpus pipeline writes and annotation reads.

The schema is defined once, as the dataclass :class:`corpus.rows.UtteranceRow` (type hints and a line
of prose per field); this module keeps the old import path. ``UTTERANCE_COLUMNS`` is generated from
it: ``{column: "<type>: <what it means>"}`` in column order. One row per utterance; saved with
``datasets.Dataset.save_to_disk`` (Arrow) and also as ``utterances.parquet`` in the output folder.
"""

from __future__ import annotations

from corpus.rows import FIELD_NAMES, UTTERANCE_COLUMNS, UtteranceRow, arrow_schema, hf_features

__all__ = ["FIELD_NAMES", "UTTERANCE_COLUMNS", "UtteranceRow", "arrow_schema", "hf_features"]
