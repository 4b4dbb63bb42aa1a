"""Build the instruction corpus splits from the hand-written sources.

    python -m corpus.build_instruction_corpus                        # rewrite corpus/data/instructions/*
    python -m corpus.build_instruction_corpus --out DIR              # build elsewhere
    python -m corpus.build_instruction_corpus --check --report DIR   # verify shipped files, write a report

Steps (documented in corpus/DATA_CARD.md):

1. Read ``sources/*.txt`` (one utterance a line, see ``sources/README.md``) and expand
   ``sources/templates.toml`` (slot filling, ``source="template"``).
2. Normalise the text (whitespace, quotes); validate labels against the taxonomy.
3. Remove exact duplicates (identical text) and near-duplicates: the same *dedup key*
   (lowercase, no punctuation or apostrophes, fillers like "um"/"uh" dropped, "OK" = "okay",
   whitespace collapsed). The same key with different labels is a labelling conflict and stops the build,
   naming both source lines.
4. Group similar items (kept, not removed): token-set Jaccard >= 0.9 (repetition and word-order
   variants, "left left left" / "Left!") or character-trigram Jaccard >= 0.8 (spelling and STT
   variants, "your on the grass" / "you're on the grass"), joined transitively (union-find).
   Groups never straddle splits.
5. Assign groups to train / validation / test (70/15/15), stratified by primary label, in an order
   fixed by ``--seed`` (a hash, not a stateful RNG): the same sources give the same bytes.
6. Write the split files, ``stats.json``, ``duplicates.json`` (what was removed, what was grouped)
   and ``build_config.json`` atomically; with the default output folder also refresh the
   generated tables in ``corpus/DATA_CARD.md``.
"""

from __future__ import annotations

import argparse
import hashlib
import itertools
import json
import math
import re
import sys
import tempfile
import tomllib
import unicodedata
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path

from corpus.instructions import DEFAULT_DATA_DIR, SOURCES, SPLITS, CorpusError, InstructionRecord
from nli_taxonomy.taxonomy import Taxonomy, load_taxonomy
from nli_taxonomy.atomic import atomic_write_json, atomic_write_jsonl, atomic_write_text
from nli_taxonomy.config_base import ConfigBase

DEFAULT_SOURCES_DIR = DEFAULT_DATA_DIR / "sources"
DEFAULT_CARD = Path(__file__).with_name("DATA_CARD.md")
CARD_BEGIN = "<!-- BEGIN GENERATED: python -m corpus.build_instruction_corpus -->"
CARD_END = "<!-- END GENERATED -->"

# Hesitation sounds carry no meaning for deduplication ("um take a left" == "take a left").
FILLERS = frozenset("um umm uhm uh uhh uhhh er erm hmm hm mm mmm mhm ah ahh eh".split())
# Spelling variants of one word, which speech-to-text engines write either way.
SPELLINGS = {"ok": "okay", "alright": "all right"}
_SOURCE_RANK = {s: i for i, s in enumerate(SOURCES)}  # paper first: kept over its duplicates


@dataclass
class BuildConfig(ConfigBase):
    """Everything that decides the build's output; written to ``build_config.json``."""

    seed: int = 13
    """Orders the groups before the stratified assignment."""
    split_fractions: tuple[float, float, float] = (0.70, 0.15, 0.15)
    """train / validation / test share of each primary label."""
    token_jaccard: float = 0.9
    """Token-set Jaccard (of dedup keys) at or above which two items share a split group."""
    trigram_jaccard: float = 0.8
    """Character-trigram Jaccard (of dedup keys) at or above which two items share a split group."""


@dataclass
class Candidate:
    text: str
    labels: tuple[str, ...]
    source: str
    where: str  # "file:line"
    splits: tuple[str, ...] = SPLITS
    """Where the item may go: an ``@splits`` line restricts extension data to train/validation."""
    key: str = ""
    tokens: frozenset[str] = field(default_factory=frozenset)
    grams: frozenset[str] = field(default_factory=frozenset)


# --- text -------------------------------------------------------------------------------------
def clean_text(text: str) -> str:
    """The stored form: NFC, straight quotes, collapsed whitespace. Case and punctuation are kept."""
    t = unicodedata.normalize("NFC", text)
    t = t.replace("\u2019", "'").replace("\u2018", "'").replace("\u201c", '"').replace("\u201d", '"')
    return re.sub(r"\s+", " ", t).strip()


def dedup_key(text: str) -> str:
    """Lowercase, drop apostrophes and punctuation, drop fillers, unify spellings ("OK" = "okay");
    equal keys are duplicates.

    >>> dedup_key("Um, take a LEFT... take a left!")
    'take a left take a left'
    """
    t = clean_text(text).lower().replace("'", "")
    t = re.sub(r"[^\w\s]", " ", t)
    words = " ".join(SPELLINGS.get(w, w) for w in t.split()).split()
    kept = [w for w in words if w not in FILLERS]
    return " ".join(kept or words)


def _trigrams(key: str) -> frozenset[str]:
    s = f" {key} "
    return frozenset(s[i : i + 3] for i in range(max(1, len(s) - 2)))


def _jaccard(a: frozenset, b: frozenset) -> float:
    if not a and not b:
        return 1.0
    return len(a & b) / len(a | b)


def _similar_pairs(sets: list[frozenset], threshold: float) -> list[tuple[int, int]]:
    """All (i, j), i < j, with Jaccard >= threshold (0 < threshold <= 1).

    Prefix filtering (the All-Pairs set-similarity join): with elements ordered rare-first, two
    sets this similar must share an element among the first ``|s| - ceil(t |s|) + 1`` of each,
    so only sets sharing such an element are compared. Exact, and fast enough for a test.
    """
    if not 0 < threshold <= 1:
        raise ValueError(f"similarity threshold must be in (0, 1], got {threshold}")
    freq = Counter(x for st in sets for x in st)
    index: dict[str, list[int]] = defaultdict(list)
    pairs = set()
    for i in sorted(range(len(sets)), key=lambda k: (len(sets[k]), k)):
        si = sets[i]
        prefix = sorted(si, key=lambda x: (freq[x], x))[: len(si) - math.ceil(threshold * len(si) - 1e-9) + 1]
        candidates = set()
        for x in prefix:
            candidates.update(index[x])
            index[x].append(i)
        for j in candidates:
            if _jaccard(si, sets[j]) >= threshold:
                pairs.add((min(i, j), max(i, j)))
    return sorted(pairs)


# --- sources ----------------------------------------------------------------------------------
def _order_labels(labels: list[str], tax: Taxonomy, where: str) -> tuple[str, ...]:
    known = tax.label_names
    for lab in labels:
        if lab not in known:
            raise CorpusError(f"{where}: unknown label {lab!r}; known: {', '.join(known)}")
    if "none" in labels and len(set(labels)) > 1:
        raise CorpusError(f"{where}: 'none' cannot be combined with other labels, got {labels}")
    return tuple(sorted(set(labels), key=known.index))


def read_source_file(path: Path, tax: Taxonomy) -> list[Candidate]:
    """Parse one ``sources/*.txt`` file (format in ``sources/README.md``)."""
    labels: list[str] | None = [path.stem] if path.stem in tax.label_names else None
    source = "handwritten"
    splits = SPLITS
    out = []
    for n, raw in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        where = f"{path}:{n}"
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith("@"):
            directive, _, value = line[1:].partition(" ")
            value = value.strip()
            if directive == "labels":
                labels = value.split()
                _order_labels(labels, tax, where)
            elif directive == "source":
                if value not in SOURCES:
                    raise CorpusError(f"{where}: unknown source {value!r}; allowed: {', '.join(SOURCES)}")
                source = value
            elif directive == "splits":
                wanted = tuple(value.split())
                if not wanted or set(wanted) - set(SPLITS) or "test" in wanted:
                    raise CorpusError(
                        f"{where}: @splits takes some of 'train validation' (the test split is fixed), got {value!r}"
                    )
                splits = tuple(sp for sp in SPLITS if sp in wanted)
            else:
                raise CorpusError(f"{where}: unknown directive @{directive}; allowed: @labels, @source, @splits")
            continue
        text, sep, lab_part = line.partition("|")
        line_labels = lab_part.split() if sep else labels
        if not line_labels:
            raise CorpusError(f"{where}: no labels: add '| label ...' or an '@labels' line above")
        text = clean_text(text)
        if not text:
            raise CorpusError(f"{where}: empty text")
        out.append(Candidate(text, _order_labels(line_labels, tax, where), source, where, splits))
    return out


def expand_templates(path: Path, tax: Taxonomy, seed: int) -> list[Candidate]:
    """Slot-filling templates: every ``[[template]]`` yields at most ``max`` filled patterns.

    A template is ``{labels = [...], patterns = ["{verb} {dir}", ...], slots = {verb = [...]}, max = N}``;
    the filled forms are ordered by a seeded hash, so the pick is deterministic.
    """
    if not path.is_file():
        return []
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as e:
        raise CorpusError(f"{path}: not valid TOML: {e}") from None
    out = []
    for i, tpl in enumerate(data.get("template", [])):
        where = f"{path}: template[{i}]"
        bad = set(tpl) - {"labels", "patterns", "slots", "max", "name"}
        if bad:
            raise CorpusError(f"{where}: unknown key(s) {sorted(bad)}")
        labels = _order_labels(list(tpl.get("labels", [])), tax, where)
        if not labels:
            raise CorpusError(f"{where}: needs 'labels'")
        slots: dict[str, list[str]] = tpl.get("slots", {})
        patterns = tpl.get("patterns")
        if not isinstance(patterns, list) or not patterns or not all(isinstance(x, str) for x in patterns):
            raise CorpusError(
                f"{where}: 'patterns' must be a non-empty list of strings (is it below [template.slots]?)"
            )
        for name, values in slots.items():
            if not isinstance(values, list) or not all(isinstance(v, str) for v in values):
                raise CorpusError(f"{where}: slot {name!r} must be a list of strings, got {values!r}")
        filled = []
        for pattern in patterns:
            names = re.findall(r"{(\w+)}", pattern)
            for n in names:
                if n not in slots:
                    raise CorpusError(f"{where}: pattern {pattern!r} uses unknown slot {{{n}}}")
            uniq = list(dict.fromkeys(names))
            for combo in itertools.product(*(slots[n] for n in uniq)):
                filled.append(clean_text(pattern.format(**dict(zip(uniq, combo)))))
        filled = list(dict.fromkeys(filled))
        filled.sort(key=lambda t: hashlib.sha1(f"{seed}:{t}".encode()).hexdigest())
        for t in filled[: int(tpl.get("max", len(filled)))]:
            out.append(Candidate(t, labels, "template", f"{where} {tpl.get('name', '')}".strip()))
    return out


def read_sources(sources_dir: Path, tax: Taxonomy, seed: int) -> list[Candidate]:
    if not sources_dir.is_dir():
        raise CorpusError(f"{sources_dir}: sources folder not found")
    cands = []
    for path in sorted(sources_dir.glob("*.txt")):
        cands.extend(read_source_file(path, tax))
    cands.extend(expand_templates(sources_dir / "templates.toml", tax, seed))
    return cands


# --- dedup, grouping, splitting ---------------------------------------------------------------
def deduplicate(cands: list[Candidate]) -> tuple[list[Candidate], dict, list[dict]]:
    """Drop exact duplicates (identical text) and near-duplicates (same :func:`dedup_key`).

    Items of the fixed splits win over extension data (``@splits``); then the earliest by source rank
    (paper, handwritten, handwritten-asr, template) and file
    order is kept. Returns the kept items, the counts, and one entry per removed item.
    """
    for c in cands:
        c.key = dedup_key(c.text)
        c.tokens = frozenset(c.key.split())
        c.grams = _trigrams(c.key)
    # unrestricted items first: extension data (``@splits``) never displaces an item of the fixed splits
    ranked = sorted(range(len(cands)), key=lambda i: (cands[i].splits != SPLITS, _SOURCE_RANK[cands[i].source], i))
    by_key: dict[str, Candidate] = {}
    kept: list[Candidate] = []
    removed: list[dict] = []
    counts = {"exact_duplicates_removed": 0, "near_duplicates_removed": 0}
    for i in ranked:
        c = cands[i]
        first = by_key.get(c.key)
        if first is None:
            by_key[c.key] = c
            kept.append(c)
            continue
        if first.labels != c.labels:
            raise CorpusError(
                f"labelling conflict: {c.where} {c.text!r} is {list(c.labels)} but "
                f"{first.where} {first.text!r} is {list(first.labels)} (same text after normalising)"
            )
        kind = "exact" if c.text == first.text else "near"
        counts[f"{kind}_duplicates_removed"] += 1
        removed.append({"kind": kind, "text": c.text, "where": c.where, "kept": first.text, "kept_where": first.where})
    return kept, counts, removed


def group_items(items: list[Candidate], cfg: BuildConfig) -> list[list[int]]:
    """Union-find over similar items (token-set or char-trigram Jaccard); index groups, sorted.

    Similar items stay: "left left left" and "Left!" are both real coach speech. Grouping keeps
    them in one split, so the held-out splits never test a paraphrase seen in training.
    """
    parent = list(range(len(items)))

    def find(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    pairs = _similar_pairs([c.tokens for c in items], cfg.token_jaccard)
    pairs += _similar_pairs([c.grams for c in items], cfg.trigram_jaccard)
    for i, j in sorted(set(pairs)):
        ri, rj = find(i), find(j)
        if ri != rj:
            parent[max(ri, rj)] = min(ri, rj)
    groups: dict[int, list[int]] = defaultdict(list)
    for i in range(len(items)):
        groups[find(i)].append(i)
    return sorted(groups.values())


def assign_splits(
    items: list[Candidate],
    groups: list[list[int]],
    tax: Taxonomy,
    cfg: BuildConfig,
    fractions: dict[str, float] | None = None,
) -> dict[str, list[Candidate]]:
    """Stratified by primary label: each group goes to the split furthest below its target share."""
    fractions = fractions or dict(zip(SPLITS, cfg.split_fractions))
    names = [s for s in SPLITS if s in fractions]
    by_label: dict[str, list[list[int]]] = defaultdict(list)
    for g in groups:
        prim = Counter(tax.primary_label(list(items[i].labels)) for i in g)
        label = min(prim, key=lambda lab: (-prim[lab], tax.label_names.index(lab)))
        by_label[label].append(g)
    out: dict[str, list[Candidate]] = {s: [] for s in SPLITS}
    for label in tax.label_names:
        gs = sorted(
            by_label.get(label, []),
            key=lambda g: hashlib.sha1(f"{cfg.seed}:{items[g[0]].key}".encode()).hexdigest(),
        )
        counts = {s: 0 for s in names}
        for g in gs:
            total = sum(counts.values()) + len(g)
            split = max(names, key=lambda s: (fractions[s] * total - counts[s], -SPLITS.index(s)))
            counts[split] += len(g)
            out[split].extend(items[i] for i in g)
    return out


def assign_with_extensions(
    items: list[Candidate], tax: Taxonomy, cfg: BuildConfig
) -> tuple[dict[str, list[Candidate]], list[list[int]], list[dict]]:
    """Split the corpus so that extension data (``@splits train validation``) never moves the fixed splits.

    The unrestricted items are grouped and assigned exactly as if the extension did not exist, so the
    test split stays byte-identical when data is added. An extension item similar to fixed items
    follows them; it is dropped (and listed) when they sit in a split it may not enter, or in two
    splits. The rest of the extension is grouped and assigned, stratified, over its allowed splits.
    Returns the splits, the groups over all items, and the dropped extension items.
    """
    base = [c for c in items if c.splits == SPLITS]
    out = assign_splits(base, group_items(base, cfg), tax, cfg)
    groups = group_items(items, cfg)
    if len(base) == len(items):
        return out, groups, []
    split_of = {id(c): sp for sp, cs in out.items() for c in cs}
    dropped: list[dict] = []
    free: dict[tuple[str, ...], list[list[int]]] = defaultdict(list)
    for g in groups:
        ext = [i for i in g if items[i].splits != SPLITS]
        if not ext:
            continue
        fixed = {split_of[id(items[i])] for i in g if items[i].splits == SPLITS}
        allowed = set(SPLITS).intersection(*(items[i].splits for i in ext))
        if not fixed and allowed:
            free[tuple(sp for sp in SPLITS if sp in allowed)].append(ext)
            continue
        if len(fixed) == 1 and fixed <= allowed:
            out[fixed.pop()].extend(items[i] for i in ext)
            continue
        why = f"similar to items in {'/'.join(sorted(fixed))}" if fixed else "conflicting @splits in one group"
        for i in ext:
            near = next((items[j] for j in g if items[j].splits == SPLITS), None)
            dropped.append(
                {
                    "kind": "extension",
                    "text": items[i].text,
                    "where": items[i].where,
                    "why": why,
                    "kept": near.text if near else "",
                    "kept_where": near.where if near else "",
                }
            )
    share = dict(zip(SPLITS, cfg.split_fractions))
    for allowed, gs in free.items():
        total = sum(share[sp] for sp in allowed) or 1.0
        part = assign_splits(items, gs, tax, cfg, {sp: share[sp] / total for sp in allowed})
        for sp, cs in part.items():
            out[sp].extend(cs)
    return out, groups, dropped


def record_id(c: Candidate) -> str:
    return "ins-" + hashlib.sha1(c.key.encode()).hexdigest()[:12]


def record_families(
    sources_dir: Path = DEFAULT_SOURCES_DIR, tax: Taxonomy | None = None, seed: int = BuildConfig.seed
) -> dict[str, str]:
    """Record id -> the phrasing family it was written in: its source file's stem (``stop``, ``v3_praise``),
    or ``templates`` for slot-filled items. The leave-one-family-out benchmark holds each family out in turn."""
    kept, _, _ = deduplicate(read_sources(sources_dir, tax or load_taxonomy(), seed))
    return {record_id(c): Path(c.where.split(":")[0]).stem for c in kept}


def to_records(splits: dict[str, list[Candidate]], tax: Taxonomy) -> dict[str, list[InstructionRecord]]:
    out = {}
    for s, cs in splits.items():
        recs = [
            InstructionRecord(record_id(c), c.text, c.labels, tax.primary_label(list(c.labels)), c.source) for c in cs
        ]
        out[s] = sorted(recs, key=lambda r: r.id)
    return out


# --- stats, card, writing ---------------------------------------------------------------------
def compute_stats(
    records: dict[str, list[InstructionRecord]], dedup: dict, groups: list[list[int]], n_read: int, tax: Taxonomy
) -> dict:
    all_recs = [r for s in SPLITS for r in records[s]]
    per_label = {lab: {s: sum(r.label == lab for r in records[s]) for s in SPLITS} for lab in tax.label_names}
    for lab in per_label:
        per_label[lab]["total"] = sum(per_label[lab][s] for s in SPLITS)
    any_label = {lab: sum(lab in r.labels for r in all_recs) for lab in tax.label_names}
    src = Counter(r.source for r in all_recs)
    combos = Counter("+".join(r.labels) for r in all_recs if len(r.labels) > 1)
    return {
        "taxonomy_version": tax.version,
        "candidates_read": n_read,
        **dedup,
        "near_duplicate_groups": sum(len(g) > 1 for g in groups),
        "items_in_near_duplicate_groups": sum(len(g) for g in groups if len(g) > 1),
        "largest_group": max((len(g) for g in groups), default=0),
        "total": len(all_recs),
        "splits": {s: len(records[s]) for s in SPLITS},
        "primary_label_counts": per_label,
        "any_label_counts": any_label,
        "multi_label": len([r for r in all_recs if len(r.labels) > 1]),
        "multi_label_combinations": dict(sorted(combos.items())),
        "sources": {s: src.get(s, 0) for s in SOURCES},
        "source_shares": {s: round(src.get(s, 0) / max(1, len(all_recs)), 4) for s in SOURCES},
        "asr_style_share": round(sum(_asr_style(r.text) for r in all_recs) / max(1, len(all_recs)), 4),
        "words_per_utterance": _length_stats([len(r.text.split()) for r in all_recs]),
    }


def _asr_style(text: str) -> bool:
    """Lowercase without punctuation, the way a speech-to-text engine often writes."""
    return text == text.lower() and not re.search(r"[.,!?;:]", text)


def _length_stats(lengths: list[int]) -> dict:
    if not lengths:
        return {}
    s = sorted(lengths)
    return {"min": s[0], "median": s[len(s) // 2], "max": s[-1], "mean": round(sum(s) / len(s), 2)}


def card_section(stats: dict, cfg: BuildConfig) -> str:
    lines = [CARD_BEGIN, "", "### Counts per subtype (primary label) and split", ""]
    lines.append("| subtype | train | validation | test | total | with this label (any position) |")
    lines.append("|---|---:|---:|---:|---:|---:|")
    for lab, c in stats["primary_label_counts"].items():
        lines.append(
            f"| {lab} | {c['train']} | {c['validation']} | {c['test']} | {c['total']} | {stats['any_label_counts'][lab]} |"
        )
    sp = stats["splits"]
    lines.append(
        f"| **all** | **{sp['train']}** | **{sp['validation']}** | **{sp['test']}** | **{stats['total']}** | |"
    )
    lines += ["", "### Sources", "", "| source | items | share |", "|---|---:|---:|"]
    for s in SOURCES:
        lines.append(f"| {s} | {stats['sources'][s]} | {stats['source_shares'][s]:.1%} |")
    lines += [
        "",
        "### Build",
        "",
        f"- candidates read from the sources: {stats['candidates_read']}",
        f"- exact duplicates removed (identical text): {stats['exact_duplicates_removed']}",
        f"- near-duplicates removed (same text after lowercasing, dropping punctuation, apostrophes and fillers, unifying OK/okay): "
        f"{stats['near_duplicates_removed']}",
        f"- similar items kept but grouped into one split (token-set Jaccard >= {cfg.token_jaccard} or "
        f"char-trigram Jaccard >= {cfg.trigram_jaccard}): {stats['near_duplicate_groups']} groups, "
        f"{stats['items_in_near_duplicate_groups']} items (largest: {stats['largest_group']})",
        f"- extension data (`@splits train validation`: train/validation only, the test split fixed): "
        f"{stats.get('extension_items', 0)} items kept, {stats.get('extension_items_dropped', 0)} dropped as similar to a fixed item",
        f"- multi-label utterances: {stats['multi_label']} "
        f"({', '.join(f'{k}: {v}' for k, v in stats['multi_label_combinations'].items())})",
        f"- ASR-style (lowercase, no punctuation): {stats['asr_style_share']:.1%}",
        f"- words per utterance: {stats['words_per_utterance']}",
        "",
        CARD_END,
    ]
    return "\n".join(lines)


def update_card(card: Path, stats: dict, cfg: BuildConfig) -> None:
    section = card_section(stats, cfg)
    text = card.read_text(encoding="utf-8") if card.is_file() else f"# Instruction corpus\n\n{CARD_BEGIN}\n{CARD_END}\n"
    if CARD_BEGIN in text and CARD_END in text:
        head, rest = text.split(CARD_BEGIN, 1)
        _, tail = rest.split(CARD_END, 1)
        text = head + section + tail
    else:
        text = text.rstrip("\n") + "\n\n" + section + "\n"
    atomic_write_text(card, text)


def build(
    sources_dir: Path = DEFAULT_SOURCES_DIR,
    out_dir: Path = DEFAULT_DATA_DIR,
    cfg: BuildConfig | None = None,
    card: Path | None = None,
    taxonomy: Taxonomy | None = None,
) -> dict:
    """Run the whole build; returns the stats written to ``stats.json``."""
    cfg = cfg or BuildConfig()
    if len(cfg.split_fractions) != 3 or abs(sum(cfg.split_fractions) - 1) > 1e-6 or min(cfg.split_fractions) < 0:
        raise ValueError(f"split_fractions must be 3 non-negative numbers summing to 1, got {cfg.split_fractions}")
    tax = taxonomy or load_taxonomy()
    cands = read_sources(Path(sources_dir), tax, cfg.seed)
    items, dedup, removed = deduplicate(cands)
    splits, groups, dropped = assign_with_extensions(items, tax, cfg)
    removed += dropped
    dedup["extension_items"] = sum(c.splits != SPLITS for c in items) - len(dropped)
    dedup["extension_items_dropped"] = len(dropped)
    group_list = [[items[i].text for i in g] for g in groups if len(g) > 1]
    records = to_records(splits, tax)
    stats = compute_stats(records, dedup, groups, len(cands), tax)
    out_dir = Path(out_dir)
    # "file:line" relative to the sources folder, so the output is the same in every checkout
    prefix = str(Path(sources_dir).resolve()) + "/"
    removed = [
        {
            k: (v.replace(prefix, "").replace(str(sources_dir) + "/", "") if k.endswith("where") else v)
            for k, v in r.items()
        }
        for r in removed
    ]
    for s in SPLITS:
        atomic_write_jsonl(out_dir / f"{s}.jsonl", (r.to_json() for r in records[s]))
    atomic_write_text(out_dir / "stats.json", json.dumps(stats, indent=2) + "\n")
    atomic_write_json(out_dir / "duplicates.json", {"removed": removed, "near_duplicate_groups": group_list}, indent=1)
    atomic_write_text(out_dir / "build_config.json", json.dumps(cfg.to_dict(), indent=2) + "\n")
    if card is not None:
        update_card(Path(card), stats, cfg)
    return stats


def check(sources_dir: Path, out_dir: Path, cfg: BuildConfig) -> list[str]:
    """Rebuild into a temporary folder; the names of the files in ``out_dir`` that differ."""
    with tempfile.TemporaryDirectory() as tmp:
        build(sources_dir, Path(tmp), cfg)
        names = [f"{s}.jsonl" for s in SPLITS] + ["stats.json", "duplicates.json", "build_config.json"]
        return [
            n
            for n in names
            if not (out_dir / n).is_file() or (out_dir / n).read_bytes() != (Path(tmp) / n).read_bytes()
        ]


def write_report(data_dir: Path, report_dir: Path, cfg: BuildConfig, up_to_date: bool | None = None) -> Path:
    """A readable report of the corpus in ``data_dir``: Markdown + PNG plots in ``report_dir``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from corpus.instructions import load_instruction_records

    tax = load_taxonomy()
    stats = json.loads((data_dir / "stats.json").read_text(encoding="utf-8"))
    records = load_instruction_records(data_dir, tax)
    report_dir.mkdir(parents=True, exist_ok=True)
    labels = tax.label_names

    fig, ax = plt.subplots(figsize=(10, 4.5))
    bottom = [0] * len(labels)
    for split in SPLITS:
        vals = [stats["primary_label_counts"][lab][split] for lab in labels]
        ax.bar(labels, vals, bottom=bottom, label=split)
        bottom = [b + v for b, v in zip(bottom, vals)]
    ax.set_ylabel("utterances (primary label)")
    ax.set_title(f"Instruction corpus: {stats['total']} utterances per subtype and split")
    ax.legend(loc="upper left", bbox_to_anchor=(1.0, 1.0))
    plt.setp(ax.get_xticklabels(), rotation=45, ha="right")
    fig.tight_layout()
    fig.savefig(report_dir / "counts_per_subtype.png", dpi=110)
    plt.close(fig)

    all_recs = [r for sp in SPLITS for r in records[sp]]
    fig, ax = plt.subplots(figsize=(10, 4.5))
    bottom = [0] * len(labels)
    for src in SOURCES:
        vals = [sum(r.source == src and r.label == lab for r in all_recs) for lab in labels]
        ax.bar(labels, vals, bottom=bottom, label=src)
        bottom = [b + v for b, v in zip(bottom, vals)]
    ax.set_ylabel("utterances")
    ax.set_title("How each subtype was made (source)")
    ax.legend(loc="upper left", bbox_to_anchor=(1.0, 1.0))
    plt.setp(ax.get_xticklabels(), rotation=45, ha="right")
    fig.tight_layout()
    fig.savefig(report_dir / "sources_per_subtype.png", dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(8, 4))
    lengths = [[len(r.text.split()) for r in all_recs if r.source == src] for src in SOURCES]
    ax.hist(lengths, bins=range(1, max(max(x, default=1) for x in lengths) + 2), stacked=True, label=list(SOURCES))
    ax.set_xlabel("words per utterance")
    ax.set_ylabel("utterances")
    ax.set_title("Utterance length")
    ax.legend()
    fig.tight_layout()
    fig.savefig(report_dir / "lengths.png", dpi=110)
    plt.close(fig)

    lines = [
        "# Instruction corpus report",
        "",
        f"Corpus: `{data_dir}` (taxonomy {tax.name} {tax.version}); built with seed {cfg.seed}.",
    ]
    if up_to_date is not None:
        lines.append(
            "Rebuilding from the sources reproduces the shipped files byte for byte."
            if up_to_date
            else "**The shipped files differ from a rebuild of the sources: run `python -m corpus.build_instruction_corpus`.**"
        )
    lines += [
        "",
        "![counts](counts_per_subtype.png)",
        "",
        "![sources](sources_per_subtype.png)",
        "",
        "![lengths](lengths.png)",
        "",
        card_section(stats, cfg).replace(CARD_BEGIN, "").replace(CARD_END, "").strip(),
        "",
        "## Test-split examples (first three by id)",
        "",
        "| subtype | examples |",
        "|---|---|",
    ]
    for lab in labels:
        ex = [r for r in records["test"] if r.label == lab][:3]
        cells = " / ".join(f"`{r.text}`" + (f" ({'+'.join(r.labels)})" if len(r.labels) > 1 else "") for r in ex)
        lines.append(f"| {lab} | {cells.replace('|', '/')} |")
    path = report_dir / "instruction_corpus.md"
    atomic_write_text(path, "\n".join(lines) + "\n")
    return path


def check_file(
    path: Path, sources_dir: Path, cfg: BuildConfig, tax: Taxonomy | None = None
) -> tuple[Counter, list[str]]:
    """Lint one source file against the others before a build: its labels per subtype, and its problems.

    A problem names the line: a duplicate of an earlier line of the file or of an existing utterance,
    a labelling conflict with one, or (for ``@splits`` data) an item so similar to a fixed-split item
    that the build would drop it. Existing utterances are not quoted: writers of extension data stay
    blind to the held-out splits.
    """
    tax = tax or load_taxonomy()
    path = Path(path)
    own = read_source_file(path, tax)
    others = [
        c
        for c in read_sources(Path(sources_dir), tax, cfg.seed)
        if Path(c.where.split(":", 1)[0]).resolve() != path.resolve()
    ]
    for c in own + others:
        c.key = dedup_key(c.text)
    first_own: dict[str, Candidate] = {}
    other_by_key = {c.key: c for c in others}
    problems: list[str] = []
    for c in own:
        line = c.where.rsplit(":", 1)[1]
        if c.key in first_own:
            problems.append(f"line {line}: {c.text!r} duplicates line {first_own[c.key].where.rsplit(':', 1)[1]}")
            continue
        first_own[c.key] = c
        hit = other_by_key.get(c.key)
        if hit is not None and hit.labels != c.labels:
            problems.append(f"line {line}: {c.text!r} conflicts with an existing utterance labelled {list(hit.labels)}")
        elif hit is not None:
            problems.append(f"line {line}: {c.text!r} duplicates an existing utterance")
    if not problems:
        items, _, _ = deduplicate(others + own)
        _, _, dropped = assign_with_extensions(items, tax, cfg)
        for d in dropped:
            if d["where"].startswith(str(path) + ":"):
                problems.append(
                    f"line {d['where'].rsplit(':', 1)[1]}: {d['text']!r} is too similar to an existing "
                    "utterance in a split it may not enter: the build drops it"
                )
    per_label = Counter(tax.primary_label(list(c.labels)) for c in own)
    return per_label, problems


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m corpus.build_instruction_corpus", description=__doc__.split("\n\n")[0])
    p.add_argument("--sources", type=Path, default=DEFAULT_SOURCES_DIR, help="folder with *.txt and templates.toml")
    p.add_argument("--out", type=Path, default=DEFAULT_DATA_DIR, help="where the split files and stats.json go")
    p.add_argument("--seed", type=int, default=BuildConfig.seed, help="orders the groups before splitting")
    p.add_argument(
        "--token-jaccard",
        type=float,
        default=BuildConfig.token_jaccard,
        help="group items at or above this token-set Jaccard",
    )
    p.add_argument(
        "--trigram-jaccard",
        type=float,
        default=BuildConfig.trigram_jaccard,
        help="group items at or above this char-trigram Jaccard",
    )
    p.add_argument(
        "--card",
        type=Path,
        default=None,
        help="data card to refresh (default: corpus/DATA_CARD.md when --out is the default)",
    )
    p.add_argument(
        "--check", action="store_true", help="write nothing to --out; exit 1 if its files differ from a fresh build"
    )
    p.add_argument(
        "--report",
        type=Path,
        default=None,
        metavar="DIR",
        help="also write a Markdown + PNG report of the corpus into DIR",
    )
    p.add_argument(
        "--check-file",
        type=Path,
        default=None,
        metavar="FILE",
        help="lint one source file against the others (duplicates, conflicts, drops); writes nothing",
    )
    a = p.parse_args(argv)
    cfg = BuildConfig(seed=a.seed, token_jaccard=a.token_jaccard, trigram_jaccard=a.trigram_jaccard)
    if a.check_file is not None:
        try:
            per_label, problems = check_file(a.check_file, a.sources, cfg)
        except (CorpusError, ValueError, OSError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        print(
            f"{a.check_file}: {sum(per_label.values())} utterances ({', '.join(f'{k} {v}' for k, v in sorted(per_label.items()))})"
        )
        for msg in problems:
            print(f"{a.check_file}: {msg}")
        print(f"{len(problems)} problem(s)")
        return 1 if problems else 0
    card = a.card if a.card is not None else (DEFAULT_CARD if a.out.resolve() == DEFAULT_DATA_DIR.resolve() else None)
    try:
        if a.check:
            stale = check(a.sources, a.out, cfg)
            if a.report is not None:
                print(f"report: {write_report(a.out, a.report, cfg, up_to_date=not stale)}")
            if stale:
                print(
                    f"error: {a.out}: {', '.join(stale)} differ from a fresh build; run python -m corpus.build_instruction_corpus",
                    file=sys.stderr,
                )
                return 1
            print(f"{a.out}: up to date with {a.sources}")
            return 0
        stats = build(a.sources, a.out, cfg, card)
        if a.report is not None:
            print(f"report: {write_report(a.out, a.report, cfg)}")
    except (CorpusError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(
        f"wrote {stats['total']} utterances to {a.out} "
        f"(train {stats['splits']['train']}, validation {stats['splits']['validation']}, test {stats['splits']['test']}); "
        f"removed {stats['exact_duplicates_removed']} exact and {stats['near_duplicates_removed']} near duplicates; "
        f"{stats['near_duplicate_groups']} near-duplicate groups kept within one split"
    )
    for lab, c in stats["primary_label_counts"].items():
        print(f"  {lab:12s} {c['total']:5d}")
    return 0


if __name__ == "__main__":
    try:
        raise SystemExit(main())
    except BrokenPipeError:  # `... | head` closed stdout early; not an error of the build
        sys.stderr.close()
        raise SystemExit(0) from None
