"""The annotation demo (``nli annotate demo --out DIR``): every part of annotation, end to end, in < 1 min.

1. writes a small utterance dataset in the pipeline's format (WAV slices, PNG frames, parquet);
2. three simulated annotators label it through the same session API the web app uses, with the
   classifier's suggestion recorded beside each label (when the classifier is available);
3. the agreement report; 4. disagreements adjudicated to gold; 5. gold exported as training
   splits and as Label Studio tasks; 6. ``nli corpus stats`` on the annotated dataset and on the
   shipped instruction corpus. Everything lands in DIR with a README.md that links it all.
"""

from __future__ import annotations

import json
import random
import shutil
import time
from pathlib import Path
from typing import Any

from nli_taxonomy.taxonomy import load_taxonomy

from annotation.agreement import agreement_report, write_agreement_report
from annotation.dataset import load_utterances
from annotation.export import ExportConfig, export_splits
from annotation.interop import export_label_studio
from annotation.session import AnnotationSession
from annotation.store import AnnotationStore
from annotation.suggest import InterpreterSuggester, SuggestionService
from annotation.synthetic import make_fixture_dataset

# (name, how often they pick a wrong label, how much of the data they label)
_ANNOTATORS = (("ana", 0.08, 1.0), ("ben", 0.18, 1.0), ("cho", 0.12, 0.5))


def run_demo(
    out_dir: str | Path, *, seed: int = 0, use_model: bool = True, model_dir: str | Path | None = None
) -> dict[str, Any]:
    t0 = time.perf_counter()
    out = Path(out_dir)
    if (out / "dataset").exists():
        shutil.rmtree(out / "dataset")  # the demo always starts from a fresh dataset and log
    out.mkdir(parents=True, exist_ok=True)
    tax = load_taxonomy()
    ds_dir = make_fixture_dataset(out / "dataset", n_sessions=4, per_session=10, seed=seed)
    utts = load_utterances(ds_dir)
    store = AnnotationStore(utts.default_db_path(), dataset=str(utts.source))
    sugg = SuggestionService(
        store,
        [(it.item_id, it.text) for it in utts.items],
        lambda: InterpreterSuggester(str(model_dir) if model_dir else None),
        enabled=use_model,
    )
    sugg.start(background=False)
    session = AnnotationSession(utts, store, tax, sugg)

    rng = random.Random(seed)
    names = tax.label_names
    for who, err, coverage in _ANNOTATORS:
        for it in utts.items:
            if rng.random() > coverage:
                continue
            labels = list(it.labels)
            if rng.random() < err:  # a plausible slip: another subtype of the same type, else any
                same = [s for s in names if tax.type_of(s) == tax.type_of(labels[0]) and s != labels[0]]
                labels = [rng.choice(same or names)]
            session.label(it.item_id, who, labels, source="demo")
        session.skip(
            utts.items[-1].item_id, who, note="simulated: unclear audio", source="demo"
        ) if who == "cho" else None

    rep = agreement_report(store, tax, utts)
    paths = write_agreement_report(rep, out / "agreement")
    n_adj = 0
    for d in session.disagreement_views():  # the lead adjudicates with the known answer
        session.adjudicate(d["item_id"], "lead", list(utts.get(d["item_id"]).labels), source="demo")
        n_adj += 1
    exp = export_splits(store, utts, tax, out / "export", ExportConfig(seed=seed))
    ls = export_label_studio(
        store, utts, tax, out / "label_studio" / "label_studio_tasks.json", model=getattr(sugg.model, "name", None)
    )

    from annotation.stats import write_stats_report

    ds_stats = write_stats_report(ds_dir, out / "dataset-stats")
    try:
        corpus_stats = write_stats_report("shipped", out / "corpus-stats")
        corpus_line = (
            f"- [shipped instruction corpus statistics](corpus-stats/stats.md): {corpus_stats['n_utterances']} utterances, "
            f"action or reward {100 * (corpus_stats['share_action_or_reward'] or 0):.1f}%"
        )
    except (ValueError, OSError) as e:
        corpus_stats = None
        corpus_line = f"- shipped instruction corpus statistics: not available ({e})"

    o = rep["overall"]
    elapsed = time.perf_counter() - t0
    summary = {
        "n_items": len(utts),
        "annotators": [a["annotator"] for a in rep["annotators"]],
        "fleiss_kappa": o["fleiss_kappa"],
        "krippendorff_alpha": o["krippendorff_alpha"],
        "pairwise_cohen_kappa": {"/".join(p["annotators"]): p["cohen_kappa"] for p in rep["pairwise"]},
        "model": sugg.status,
        "model_vs_gold_accuracy": agreement_report(store, tax, utts)["model_vs_gold"]["accuracy"],
        "n_disagreements": rep["n_disagreements"],
        "n_adjudicated": n_adj,
        "export_splits": exp["splits"],
        "label_studio_tasks": ls["n_tasks"],
        "dataset_action_or_reward_share": ds_stats["share_action_or_reward"],
        "corpus_action_or_reward_share": corpus_stats["share_action_or_reward"] if corpus_stats else None,
        "elapsed_s": round(elapsed, 1),
        "seed": seed,
    }
    pair_lines = "\n".join(f"  - {k}: {v}" for k, v in summary["pairwise_cohen_kappa"].items())
    readme = f"""# Annotation demo

Seed {seed}; {len(utts)} utterances in `dataset/` (pipeline format: `utterances.parquet`, WAV slices, PNG frames),
labeled by three simulated annotators through the annotation session API (the web app's code path).
Model suggestions: {sugg.status}. Took {elapsed:.1f} s.

- [agreement report]({paths["markdown"].relative_to(out)}): Fleiss' kappa {o["fleiss_kappa"]}, Krippendorff's alpha {o["krippendorff_alpha"]},
  {rep["n_disagreements"]} disagreements; Cohen's kappa per pair:
{pair_lines}
- adjudication: {n_adj} disagreements resolved to gold by `lead`
- [training splits](export/export_config.json) for `nli train --data {out / "export"}`: {exp["splits"]}
- [Label Studio tasks](label_studio/label_studio_tasks.json) ({ls["n_predictions"]} with predictions) and [labeling config](label_studio/label_config.xml)
- [annotated dataset statistics](dataset-stats/stats.md): action or reward {100 * (ds_stats["share_action_or_reward"] or 0):.1f}%
{corpus_line}

Try the app on this dataset: `nli annotate {ds_dir}` and open http://127.0.0.1:8765/
"""
    (out / "README.md").write_text(readme, encoding="utf-8")
    (out / "demo_config.json").write_text(
        json.dumps({"seed": seed, "use_model": use_model, "annotators": _ANNOTATORS}, indent=2), encoding="utf-8"
    )
    (out / "summary.json").write_text(json.dumps(summary, indent=2), encoding="utf-8")
    store.close()
    return summary
