"""Interop with the tools people already use: Label Studio JSON and plain JSONL/CSV, both ways.

Export writes *tasks*: each utterance with its media, the model's pre-annotation, and (plain
formats) the labels gathered so far. Import reads *annotations* back into the event log, one
label event per (item, annotator), idempotently: importing the same file twice stores it once.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable
from xml.sax.saxutils import quoteattr

from nli_taxonomy.atomic import atomic_path, atomic_write_json, atomic_write_jsonl, atomic_write_text
from nli_taxonomy.jsonl import iter_jsonl
from nli_taxonomy.taxonomy import Taxonomy

from annotation.dataset import UtteranceSet
from annotation.gold import gold_labels, labeled_only
from annotation.shortcuts import label_shortcuts, validate_labels
from annotation.store import AnnotationStore, StoreError, Suggestion

LS_FROM_NAME = "labels"
LS_TO_NAME = "text"


@dataclass
class ImportResult:
    imported: int = 0
    unchanged: int = 0
    errors: list[str] = field(default_factory=list)

    def summary(self) -> str:
        return f"{self.imported} label(s) imported, {self.unchanged} already present, {len(self.errors)} error(s)"


def _latest_suggestions(store: AnnotationStore, model: str | None) -> dict[str, Suggestion]:
    if model is None:
        return {}
    return {i: s for (i, _t), s in store.get_suggestions(model).items()}


# --- Label Studio -------------------------------------------------------------------------------


def label_studio_config(taxonomy: Taxonomy, *, with_audio: bool = True, with_image: bool = True) -> str:
    """A Label Studio labeling config generated from the taxonomy (values = subtype ids via ``alias``)."""
    keys = label_shortcuts(taxonomy)
    lines = ["<View>"]
    if with_image:
        lines.append('  <Image name="frame" value="$image" maxWidth="480px"/>')
    if with_audio:
        lines.append('  <Audio name="audio" value="$audio"/>')
    lines.append(f'  <Text name="{LS_TO_NAME}" value="$text"/>')
    lines.append(f'  <Choices name="{LS_FROM_NAME}" toName="{LS_TO_NAME}" choice="multiple" showInline="true">')
    for s in taxonomy.subtypes:
        hint = taxonomy.type_of(s.id)
        lines.append(
            f"    <Choice value={quoteattr(s.name)} alias={quoteattr(s.id)} hotkey={quoteattr(keys[s.id])} hint={quoteattr(hint)}/>"
        )
    lines += ["  </Choices>", "</View>"]
    return "\n".join(lines) + "\n"


def export_label_studio(
    store: AnnotationStore,
    utterances: UtteranceSet,
    taxonomy: Taxonomy,
    out_path: str | Path,
    *,
    model: str | None = None,
    media_prefix: str = "/data/local-files/?d=",
) -> dict[str, Any]:
    """Write Label Studio tasks (with the model's suggestions as ``predictions``) and ``label_config.xml``.

    Media paths are ``media_prefix`` + the path relative to the dataset folder; with Label Studio's
    local file serving, set ``LOCAL_FILES_DOCUMENT_ROOT`` to the dataset folder.
    """
    sugs = _latest_suggestions(store, model)
    transcripts = store.transcripts()
    tasks = []
    for n, it in enumerate(utterances.items, 1):
        data: dict[str, Any] = {
            "text": transcripts.get(it.item_id, (it.text, 0))[0],
            "utterance_id": it.item_id,
            "original_text": it.text,
        }
        if it.audio_path:
            data["audio"] = media_prefix + it.audio_path
        if it.thumbnail_path:
            data["image"] = media_prefix + it.thumbnail_path
        for k in ("session_id", "participant_id", "training_level"):
            if getattr(it, k):
                data[k] = getattr(it, k)
        task: dict[str, Any] = {"id": n, "data": data}
        s = sugs.get(it.item_id)
        if s is not None and s.labels:
            task["predictions"] = [
                {
                    "model_version": s.model,
                    "score": s.confidence,
                    "result": [
                        {
                            "from_name": LS_FROM_NAME,
                            "to_name": LS_TO_NAME,
                            "type": "choices",
                            "value": {"choices": list(s.labels)},
                        }
                    ],
                }
            ]
        tasks.append(task)
    out = Path(out_path)
    atomic_write_json(out, tasks, indent=1)
    cfg = out.with_name("label_config.xml")
    atomic_write_text(
        cfg,
        label_studio_config(
            taxonomy,
            with_audio=any(t.audio_path for t in utterances.items),
            with_image=any(t.thumbnail_path for t in utterances.items),
        ),
    )
    return {
        "tasks": str(out),
        "label_config": str(cfg),
        "n_tasks": len(tasks),
        "n_predictions": sum("predictions" in t for t in tasks),
    }


def _ls_annotator(ann: dict[str, Any]) -> str:
    who = ann.get("completed_by")
    if isinstance(who, dict):
        who = who.get("email") or who.get("username") or who.get("id")
    return f"ls:{who if who not in (None, '') else 'unknown'}"


def import_label_studio(
    path: str | Path,
    store: AnnotationStore,
    utterances: UtteranceSet,
    taxonomy: Taxonomy,
    *,
    annotator: str | None = None,
) -> ImportResult:
    """Read a Label Studio JSON export (tasks with ``annotations``) into the event log.

    Tasks are matched by ``data.utterance_id`` (what :func:`export_label_studio` writes). Choices may
    be subtype ids or display names. A cancelled annotation becomes a skip. Bad tasks are reported
    and the rest are imported.
    """
    p = Path(path)
    try:
        tasks = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{p}: not a readable Label Studio JSON export: {e}") from None
    if isinstance(tasks, dict):
        tasks = [tasks]
    if not isinstance(tasks, list):
        raise ValueError(f"{p}: expected a JSON list of tasks, got {type(tasks).__name__}")
    res = ImportResult()
    for n, task in enumerate(tasks):
        where = f"{p} task {n}"
        try:
            if not isinstance(task, dict) or not isinstance(task.get("data"), dict):
                raise ValueError("task has no 'data' object")
            item_id = task["data"].get("utterance_id")
            if item_id is None or str(item_id) not in utterances:
                raise ValueError(f"data.utterance_id {item_id!r} is not an utterance of {utterances.name}")
            item_id = str(item_id)
            where = f"{p} task {task.get('id', n)} ({item_id})"
            pred = (task.get("predictions") or [None])[0]
            suggestion, score, model = None, None, None
            if isinstance(pred, dict):
                ch = _choices(pred.get("result") or [])
                if ch:
                    suggestion = validate_labels(taxonomy, ch, f"{where} prediction")
                    score, model = pred.get("score"), pred.get("model_version")
            for ann in task.get("annotations") or []:
                who = annotator or _ls_annotator(ann)
                eid = f"ls:{p.name}:{task.get('id', n)}:{ann.get('id', who)}"
                if store.has_event(eid):
                    res.unchanged += 1
                    continue
                common = dict(
                    suggestion=suggestion,
                    suggestion_confidence=score,
                    model=model,
                    source="import:label-studio",
                    event_id=eid,
                    created_at=ann.get("created_at"),
                )
                if ann.get("was_cancelled"):
                    store.record(item_id, who, "skip", **common)
                else:
                    labels = validate_labels(taxonomy, _choices(ann.get("result") or []), where)
                    if not labels:
                        raise ValueError("annotation has no choices")
                    store.record(item_id, who, "label", labels=labels, **common)
                res.imported += 1
        except (ValueError, StoreError, KeyError, TypeError) as e:
            res.errors.append(f"{where}: {e}")
    return res


def _choices(result: Iterable[Any]) -> list[str]:
    out: list[str] = []
    for r in result:
        if isinstance(r, dict) and r.get("type") == "choices" and r.get("from_name", LS_FROM_NAME) == LS_FROM_NAME:
            out += list((r.get("value") or {}).get("choices") or [])
    return out


# --- plain JSONL / CSV --------------------------------------------------------------------------


def plain_rows(store: AnnotationStore, utterances: UtteranceSet, *, model: str | None = None) -> list[dict[str, Any]]:
    """One row per utterance: text, media, model suggestion, each annotator's labels and the gold label."""
    current = store.current()
    gold = gold_labels(store)
    sugs = _latest_suggestions(store, model)
    transcripts = store.transcripts()
    rows = []
    for it in utterances.items:
        per = labeled_only(current.get(it.item_id, {}))
        s = sugs.get(it.item_id)
        if s is None:  # fall back to the suggestion recorded with a label
            rec = [x for x in per.values() if x.suggestion]
            s = Suggestion(None, rec[-1].suggestion, rec[-1].suggestion_confidence, "") if rec else None
        rows.append(
            {
                "id": it.item_id,
                "text": transcripts.get(it.item_id, (it.text, 0))[0],
                "original_text": it.text,
                "session_id": it.session_id,
                "participant_id": it.participant_id,
                "training_level": it.training_level,
                "audio_path": it.audio_path,
                "thumbnail_path": it.thumbnail_path,
                "suggestion": list(s.labels) if s else None,
                "suggestion_confidence": s.confidence if s else None,
                "annotations": {a: list(x.labels) for a, x in sorted(per.items())},
                "gold": list(gold[it.item_id].labels) if it.item_id in gold else None,
            }
        )
    return rows


CSV_FORMULA_PREFIXES = ("=", "+", "-", "@", "\t", "\r")
"""A cell starting with one of these is a formula to Excel / LibreOffice / Google Sheets (``=HYPERLINK(...)``
in a transcript edit would run when the export is opened), so the CSV export writes it with a leading ``'``."""


def csv_cell(value: Any) -> Any:
    """``value`` as a spreadsheet shows it as text: a string starting with a formula character, or with ``'``
    (so the escape can be undone exactly), gets a leading ``'`` (OWASP's advice); other values are kept."""
    if isinstance(value, str) and value.startswith(CSV_FORMULA_PREFIXES + ("'",)):
        return "'" + value
    return value


def csv_uncell(value: Any) -> Any:
    """The inverse of :func:`csv_cell`, for reading an exported CSV back."""
    if isinstance(value, str) and value.startswith("'"):
        return value[1:]
    return value


def export_plain(
    store: AnnotationStore, utterances: UtteranceSet, out_path: str | Path, *, model: str | None = None
) -> dict[str, Any]:
    """Write :func:`plain_rows` as JSONL (``.jsonl``) or CSV (``.csv``; lists joined with ``|``)."""
    out = Path(out_path)
    rows = plain_rows(store, utterances, model=model)
    suffix = out.suffix.lower()
    if suffix == ".jsonl":
        atomic_write_jsonl(out, rows)
    elif suffix == ".csv":
        annotators = sorted({a for r in rows for a in r["annotations"]})
        cols = [
            "id",
            "text",
            "original_text",
            "session_id",
            "participant_id",
            "training_level",
            "audio_path",
            "thumbnail_path",
            "suggestion",
            "suggestion_confidence",
            "gold",
        ] + [f"labels:{a}" for a in annotators]
        with atomic_path(out) as tmp, tmp.open("w", encoding="utf-8", newline="") as f:
            w = csv.DictWriter(f, fieldnames=[csv_cell(c) for c in cols])
            w.writeheader()
            for r in rows:
                flat = {k: r[k] for k in cols if k in r}
                flat["suggestion"] = "|".join(r["suggestion"] or [])
                flat["gold"] = "|".join(r["gold"] or [])
                for a in annotators:
                    flat[f"labels:{a}"] = "|".join(r["annotations"].get(a, []))
                w.writerow({csv_cell(k): csv_cell(v) for k, v in flat.items()})
    else:
        raise ValueError(f"{out}: use a .jsonl or .csv file name for the plain export")
    return {"path": str(out), "n_rows": len(rows)}


def _split_labels(v: Any) -> list[str]:
    if v is None:
        return []
    if isinstance(v, list):
        return [str(x) for x in v]
    s = str(v).strip()
    if s.startswith("["):
        return [str(x) for x in json.loads(s)]
    return [x.strip() for x in s.replace(",", "|").replace(";", "|").split("|") if x.strip()]


def import_plain(
    path: str | Path,
    store: AnnotationStore,
    utterances: UtteranceSet,
    taxonomy: Taxonomy,
    *,
    annotator: str | None = None,
) -> ImportResult:
    """Read labels from JSONL/CSV.

    Accepted row shapes: ``{"id", "annotator", "labels"}`` (one label per row), ``{"id",
    "annotations": {name: [labels]}}`` (this module's export), or a CSV with ``labels:<name>``
    columns. ``--annotator`` names rows that have no annotator.
    """
    p = Path(path)
    suffix = p.suffix.lower()
    rows: list[tuple[str, dict[str, Any]]] = []
    try:
        if suffix == ".jsonl":

            def bad_line(where: str, problem: str) -> None:  # reported with the other bad rows, not fatal
                rows.append((where, {"__error__": problem}))

            for where, obj in iter_jsonl(p, on_bad_line=bad_line):
                rows.append((where, obj))
        elif suffix == ".csv":
            with p.open(encoding="utf-8", newline="") as f:
                rows = [
                    (f"{p}:{n}", {csv_uncell(k): csv_uncell(v) for k, v in r.items()})
                    for n, r in enumerate(csv.DictReader(f), 2)
                ]
        else:
            raise ValueError(f"{p}: use a .jsonl or .csv file for a plain import")
    except OSError as e:
        raise ValueError(f"{p}: cannot read: {e}") from None
    res = ImportResult()
    for where, row in rows:
        try:
            if "__error__" in row:
                raise ValueError(row["__error__"])
            item_id = str(row.get("id") or row.get("utterance_id") or "")
            if item_id not in utterances:
                raise ValueError(f"id {item_id!r} is not an utterance of {utterances.name}")
            per: dict[str, list[str]] = {}
            if isinstance(row.get("annotations"), dict):
                per = {str(a): _split_labels(v) for a, v in row["annotations"].items()}
            for k, v in row.items():
                if isinstance(k, str) and k.startswith("labels:"):
                    per[k.split(":", 1)[1]] = _split_labels(v)
            if "labels" in row and not per:
                who = row.get("annotator") or annotator
                if not who:
                    raise ValueError("row has labels but no annotator; pass --annotator NAME")
                per[str(who)] = _split_labels(row["labels"])
            for who, labs in per.items():
                if not labs:
                    continue
                labels = validate_labels(taxonomy, labs, where)
                eid = f"plain:{p.name}:{item_id}:{who}:{'|'.join(labels)}"
                if store.has_event(eid):
                    res.unchanged += 1
                    continue
                store.record(
                    item_id,
                    who,
                    "label",
                    labels=labels,
                    note=row.get("note") or None,
                    source=f"import:{suffix[1:]}",
                    event_id=eid,
                )
                res.imported += 1
        except (ValueError, StoreError, TypeError) as e:
            res.errors.append(f"{where}: {e}")
    return res
