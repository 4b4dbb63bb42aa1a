"""Pipeline quality against gold (``nli corpus report``): how much do segmentation, speech-to-text,
sync and alignment cost, down to the classifier's accuracy?

Metrics (issue 3, "Pipeline quality report"):

* WER (jiwer) per session on the whole transcript, lower-cased, punctuation stripped;
* utterance boundary error: |predicted - gold| start and end, ms (median, p90), over matched utterances;
* segmentation precision / recall: a predicted and a gold utterance match when they overlap by at least
  half of the shorter one (one-to-one, greedy by overlap);
* frame alignment error: |predicted - gold| start/end frame, with the detected offset and with the gold
  offset substituted ("once the offset is known"); reaction-frame error vs the frame of the event the
  scripted coach reacted to (how well a fixed lag models the coach);
* sync-offset error, ms;
* classification accuracy end to end: the interpreter on gold text vs on ASR text of matched utterances,
  and counting missed utterances as errors.
"""

from __future__ import annotations

import json
import logging
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

log = logging.getLogger("corpus")

TARGETS = {"wer": 0.10, "boundary_median_ms": 150.0, "frame_error_known_offset_p90": 1.0}
"""Issue 3's targets. The frame target is checked on the 90th percentile: the max is dominated by the odd
segmentation disagreement (a coach's "See? That's how it's done!" cut in two at the pause), which is a
boundary, not an alignment, error; mean and max are reported beside it."""


class QualityError(ValueError):
    """The dataset or gold folder is missing or inconsistent."""


def normalize_text(text: str) -> str:
    t = text.lower().replace("’", "'")
    t = re.sub(r"[^a-z0-9' ]+", " ", t)
    return re.sub(r"\s+", " ", t).strip()


def _overlap(a0: float, a1: float, b0: float, b1: float) -> float:
    return max(0.0, min(a1, b1) - max(a0, b0))


def match_utterances(pred: list[dict], gold: list[dict], min_frac: float = 0.5) -> list[tuple[int, int]]:
    """One-to-one (pred index, gold index) pairs overlapping >= ``min_frac`` of the shorter, by overlap."""
    cands = []
    for i, p in enumerate(pred):
        for j, g in enumerate(gold):
            ov = _overlap(p["start_s"], p["end_s"], g["start_s"], g["end_s"])
            shorter = min(p["end_s"] - p["start_s"], g["end_s"] - g["start_s"])
            if shorter > 0 and ov >= min_frac * shorter:
                cands.append((ov, i, j))
    used_p, used_g, pairs = set(), set(), []
    for _ov, i, j in sorted(cands, reverse=True):
        if i not in used_p and j not in used_g:
            used_p.add(i)
            used_g.add(j)
            pairs.append((i, j))
    return sorted(pairs)


def _gold_docs(gold: Path) -> dict[str, dict]:
    docs: dict[str, dict] = {}
    if gold.is_file():
        data = json.loads(gold.read_text())
        base = gold.parent
        for s in data.get("sessions", []):
            if s.get("gold"):
                p = base / s["gold"]
                docs[s["session_id"]] = json.loads(p.read_text())
    elif gold.is_dir():
        for p in sorted(gold.glob("*/gold.json")):
            d = json.loads(p.read_text())
            docs[d["session_id"]] = d
    if not docs:
        raise QualityError(f"{gold}: no gold found (expected a manifest with 'gold' fields or */gold.json)")
    return docs


@dataclass
class SessionEval:
    session_id: str
    training_level: str
    n_gold: int
    n_pred: int
    n_matched: int
    wer: float
    sync_error_ms: float | None
    sync_method: str


def evaluate(dataset: str | os.PathLike, gold: str | os.PathLike, classify: bool = True) -> dict:
    """Compute all metrics; returns a JSON-able dict (also used by the benchmark)."""
    import jiwer

    from corpus.align import frame_at
    from corpus.export import read_session_rows

    ds, gold = Path(dataset), Path(gold)
    if not (ds / "sessions").is_dir():
        raise QualityError(f"{ds}: not a dataset folder written by `nli transcribe` (no sessions/)")
    rows = read_session_rows(ds, QualityError)
    docs = _gold_docs(gold)
    by_sess: dict[str, list[dict]] = {}
    for r in rows:
        by_sess.setdefault(r["session_id"], []).append(r)
    sessions: list[SessionEval] = []
    starts, ends, fr_det, fr_known, fr_react = [], [], [], [], []
    pairs_text: list[tuple[str, str, str]] = []  # (gold text, asr text, gold label)
    missed_gold: list[tuple[str, str]] = []
    by_voice: dict[str, list[tuple[str, str]]] = {}
    examples: list[dict] = []
    refs, hyps = [], []
    timeline = None
    for sid, g in docs.items():
        info_p = ds / "sessions" / sid / "session.json"
        if not info_p.exists():
            log.warning("session %s has gold but no transcription in %s", sid, ds)
            continue
        info = json.loads(info_p.read_text())
        pred = sorted(by_sess.get(sid, []), key=lambda r: r["start_s"])
        gu = g["utterances"]
        pairs = match_utterances(pred, gu)
        det_off = float(info["sync"]["offset_s"])
        sync_err = abs(det_off - g["offset_s"]) * 1000.0 if info["sync"]["method"] != "audio_only" else None
        fps = g["fps"]
        frame_times = np.arange(g["n_frames"]) / fps
        for i, j in pairs:
            p, q = pred[i], gu[j]
            starts.append(abs(p["start_s"] - q["start_s"]) * 1000.0)
            ends.append(abs(p["end_s"] - q["end_s"]) * 1000.0)
            if p["start_frame"] >= 0:
                fr_det += [abs(p["start_frame"] - q["start_frame"]), abs(p["end_frame"] - q["end_frame"])]
                # the same utterance placed with the true offset
                s_known = p["start_s"] + det_off - g["offset_s"]
                e_known = p["end_s"] + det_off - g["offset_s"]
                fr_known += [
                    abs(frame_at(s_known, frame_times) - q["start_frame"]),
                    abs(frame_at(e_known, frame_times) - q["end_frame"]),
                ]
                fr_react.append(abs(p["reaction_frame"] - q["event_frame"]))
            pairs_text.append((q["text"], p["text"], q["label"]))
            if len(examples) < 4 and p.get("thumbnail_path") and len(examples) <= len(sessions) * 2:
                examples.append(
                    {
                        "utterance_id": p["utterance_id"],
                        "thumbnail": p["thumbnail_path"],
                        "asr": p["text"],
                        "gold": q["text"],
                        "label": q["label"],
                        "event": q.get("event", ""),
                        "start_s": p["start_s"],
                        "reaction_frame": p["reaction_frame"],
                    }
                )
            by_voice.setdefault(q.get("voice", "?"), []).append((q["text"], p["text"]))
        matched_g = {j for _, j in pairs}
        missed_gold += [(q["text"], q["label"]) for j, q in enumerate(gu) if j not in matched_g]
        ref = normalize_text(" ".join(q["text"] for q in gu))
        hyp = normalize_text(" ".join(p["text"] for p in pred))
        refs.append(ref)
        hyps.append(hyp)
        w = float(jiwer.wer(ref, hyp)) if ref else float(bool(hyp))
        sessions.append(
            SessionEval(
                sid, g.get("training_level", ""), len(gu), len(pred), len(pairs), w, sync_err, info["sync"]["method"]
            )
        )
        if timeline is None:
            timeline = {
                "session_id": sid,
                "gold": [(q["start_s"], q["end_s"]) for q in gu],
                "pred": [(p["start_s"], p["end_s"]) for p in pred],
            }
    if not sessions:
        raise QualityError(f"no session of {gold} was transcribed in {ds}")
    n_gold = sum(s.n_gold for s in sessions)
    n_pred = sum(s.n_pred for s in sessions)
    n_match = sum(s.n_matched for s in sessions)
    bound = starts + ends
    pct = lambda xs, q: float(np.percentile(xs, q)) if xs else None  # noqa: E731
    wer_all = float(jiwer.wer([r for r in refs if r], [h for r, h in zip(refs, hyps) if r])) if any(refs) else None
    metrics = {
        "n_sessions": len(sessions),
        "n_gold_utterances": n_gold,
        "n_pred_utterances": n_pred,
        "n_matched": n_match,
        "text_sources": _count(
            f"{r.get('stt_engine', '?')} ({r.get('text_source', 'front end or timing pass')})" for r in rows
        ),
        "wer": wer_all,
        "wer_matched": float(
            jiwer.wer([normalize_text(a) for a, _, _ in pairs_text], [normalize_text(b) for _, b, _ in pairs_text])
        )
        if pairs_text
        else None,
        "segmentation_precision": n_match / n_pred if n_pred else 0.0,
        "segmentation_recall": n_match / n_gold if n_gold else 0.0,
        "boundary_median_ms": pct(bound, 50),
        "boundary_p90_ms": pct(bound, 90),
        "start_median_ms": pct(starts, 50),
        "end_median_ms": pct(ends, 50),
        "frame_error_mean": float(np.mean(fr_det)) if fr_det else None,
        "frame_error_max": int(np.max(fr_det)) if fr_det else None,
        "frame_error_known_offset_mean": float(np.mean(fr_known)) if fr_known else None,
        "frame_error_known_offset_max": int(np.max(fr_known)) if fr_known else None,
        "frame_error_known_offset_p90": pct(fr_known, 90),
        "reaction_frame_error_median": pct(fr_react, 50),
        "sync_error_ms_max": max((s.sync_error_ms for s in sessions if s.sync_error_ms is not None), default=None),
        "wer_by_voice": {
            v: {
                "wer": float(jiwer.wer([normalize_text(a) for a, _ in ps], [normalize_text(b) for _, b in ps])),
                "n": len(ps),
            }
            for v, ps in sorted(by_voice.items())
        },
        "sessions": [s.__dict__ for s in sessions],
        "_boundary_ms": bound,
        "_timeline": timeline,
        "_examples": examples,
    }
    metrics["classification"] = _classification(pairs_text, missed_gold) if classify else {"skipped": "--no-classify"}
    return metrics


def _count(keys) -> dict[str, int]:
    out: dict[str, int] = {}
    for k in keys:
        out[k] = out.get(k, 0) + 1
    return out


def _classification(pairs_text, missed_gold) -> dict:
    try:
        from nli_taxonomy.interpreter import Interpreter

        interp = Interpreter.from_pretrained()
    except Exception as e:  # the classifier is another engineer's part; the report must not die with it
        return {"skipped": f"classifier not available ({e.__class__.__name__}: {e})"}
    if not pairs_text:
        return {"skipped": "no matched utterances"}
    gold_texts = [a for a, _, _ in pairs_text] + [t for t, _ in missed_gold]
    asr_texts = [b for _, b, _ in pairs_text]
    labels = [c for _, _, c in pairs_text] + [lab for _, lab in missed_gold]
    on_gold = [i.subtype for i in interp.interpret_batch(gold_texts)]
    on_asr = [i.subtype for i in interp.interpret_batch(asr_texts)]
    n_m = len(pairs_text)
    acc_gold_all = float(np.mean([p == y for p, y in zip(on_gold, labels)]))
    acc_gold_m = float(np.mean([p == y for p, y in zip(on_gold[:n_m], labels[:n_m])]))
    acc_asr_m = float(np.mean([p == y for p, y in zip(on_asr, labels[:n_m])]))
    acc_e2e = float(sum(p == y for p, y in zip(on_asr, labels[:n_m])) / len(labels))
    return {
        "accuracy_gold_text": acc_gold_all,
        "accuracy_gold_text_matched": acc_gold_m,
        "accuracy_asr_text_matched": acc_asr_m,
        "accuracy_end_to_end": acc_e2e,
        "stt_cost_points": 100.0 * (acc_gold_m - acc_asr_m),
        "n_matched": n_m,
        "n_gold": len(labels),
    }


def _fmt(v, unit="", digits=3) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float):
        return f"{v:.{digits}f}{unit}"
    return f"{v}{unit}"


def write_report(
    dataset: str | os.PathLike, gold: str | os.PathLike, out: str | os.PathLike, classify: bool = True
) -> Path:
    """Write ``report.md``, ``metrics.json`` and PNG plots into ``out``; returns the report path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from nli_taxonomy.atomic import atomic_write_json, atomic_write_text

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    m = evaluate(dataset, gold, classify=classify)
    bound, tl, examples = m.pop("_boundary_ms"), m.pop("_timeline"), m.pop("_examples")
    atomic_write_json(out / "metrics.json", m, strict=True)

    fig, ax = plt.subplots(figsize=(6, 3.2))
    ax.hist(bound, bins=30, color="#4477aa")
    ax.axvline(TARGETS["boundary_median_ms"], color="red", ls="--", label="target median 150 ms")
    ax.set_xlabel("utterance boundary error (ms)")
    ax.set_ylabel("boundaries")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "boundary_error.png", dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6, 3.2))
    ss = m["sessions"]
    ax.bar(range(len(ss)), [s["wer"] * 100 for s in ss], color="#228833")
    ax.axhline(TARGETS["wer"] * 100, color="red", ls="--", label="target 10 %")
    ax.set_xticks(range(len(ss)), [s["session_id"] for s in ss], rotation=20, ha="right", fontsize=7)
    ax.set_ylabel("WER (%)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "wer_by_session.png", dpi=110)
    plt.close(fig)

    if tl:
        fig, ax = plt.subplots(figsize=(9, 1.8))
        for s, e in tl["gold"]:
            ax.broken_barh([(s, e - s)], (1.1, 0.8), color="#228833")
        for s, e in tl["pred"]:
            ax.broken_barh([(s, e - s)], (0.1, 0.8), color="#4477aa")
        ax.set_yticks([0.5, 1.5], ["pipeline", "gold"])
        ax.set_xlabel(f"video time (s), session {tl['session_id']}")
        fig.tight_layout()
        fig.savefig(out / "timeline.png", dpi=110)
        plt.close(fig)

    c = m["classification"]
    ok = lambda v, t: "n/a" if v is None else ("yes" if v <= t else "**no**")  # noqa: E731
    lines = [
        "# Corpus pipeline quality report",
        "",
        f"Dataset `{Path(dataset)}` vs gold `{Path(gold)}`: {m['n_sessions']} sessions, "
        f"{m['n_gold_utterances']} gold / {m['n_pred_utterances']} predicted utterances, {m['n_matched']} matched.",
        "",
        "Who wrote each row's text: "
        + ", ".join(f"{k}: {v}" for k, v in m.get("text_sources", {}).items())
        + " (the command front end's scored readings are in `hypotheses`).",
        "",
        "| metric | value | target | met |",
        "|---|---|---|---|",
        f"| WER (all text) | {_fmt(m['wer'] * 100 if m['wer'] is not None else None, ' %', 1)} | <= 10 % | "
        f"{ok(m['wer'], TARGETS['wer'])} |",
        f"| WER (matched utterances) | {_fmt(m['wer_matched'] * 100 if m['wer_matched'] is not None else None, ' %', 1)} | | |",
        f"| boundary error median | {_fmt(m['boundary_median_ms'], ' ms', 0)} | <= 150 ms | "
        f"{ok(m['boundary_median_ms'], TARGETS['boundary_median_ms'])} |",
        f"| boundary error p90 | {_fmt(m['boundary_p90_ms'], ' ms', 0)} | | |",
        f"| start / end error median | {_fmt(m['start_median_ms'], ' ms', 0)} / {_fmt(m['end_median_ms'], ' ms', 0)} | | |",
        f"| segmentation precision | {_fmt(m['segmentation_precision'])} | | |",
        f"| segmentation recall | {_fmt(m['segmentation_recall'])} | | |",
        f"| frame error, offset known (p90 / mean / max) | {_fmt(m['frame_error_known_offset_p90'], '', 1)} / "
        f"{_fmt(m['frame_error_known_offset_mean'], '', 2)} / {_fmt(m['frame_error_known_offset_max'])} frames | "
        f"<= 1 frame (p90) | {ok(m['frame_error_known_offset_p90'], TARGETS['frame_error_known_offset_p90'])} |",
        f"| frame error, detected offset (max / mean) | {_fmt(m['frame_error_max'])} / {_fmt(m['frame_error_mean'], '', 2)} frames | | |",
        f"| reaction frame vs event frame (median) | {_fmt(m['reaction_frame_error_median'], ' frames', 1)} | | |",
        f"| sync offset error (max) | {_fmt(m['sync_error_ms_max'], ' ms', 1)} | | |",
        "",
        "## Classification end to end (the interpreter on gold vs ASR text)",
        "",
    ]
    if "skipped" in c:
        lines.append(f"Skipped: {c['skipped']}.")
    else:
        lines += [
            "| input | accuracy |",
            "|---|---|",
            f"| gold text, all gold utterances | {c['accuracy_gold_text']:.3f} |",
            f"| gold text, matched utterances | {c['accuracy_gold_text_matched']:.3f} |",
            f"| ASR text, matched utterances | {c['accuracy_asr_text_matched']:.3f} |",
            f"| ASR end to end (missed utterances count as wrong) | {c['accuracy_end_to_end']:.3f} |",
            "",
            f"Speech-to-text costs {c['stt_cost_points']:.1f} accuracy points on matched utterances.",
        ]
    if m.get("wer_by_voice"):
        lines += ["", "## WER by TTS voice (matched utterances)", "", "| voice | utterances | WER |", "|---|---|---|"]
        lines += [f"| {v} | {d['n']} | {d['wer'] * 100:.1f} % |" for v, d in m["wer_by_voice"].items()]
    lines += [
        "",
        "## Per session",
        "",
        "| session | level | gold | pred | matched | WER | sync | sync error |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for s in m["sessions"]:
        lines.append(
            f"| {s['session_id']} | {s['training_level']} | {s['n_gold']} | {s['n_pred']} | {s['n_matched']} | "
            f"{s['wer'] * 100:.1f} % | {s['sync_method']} | {_fmt(s['sync_error_ms'], ' ms', 1)} |"
        )
    lines += ["", "![boundary error](boundary_error.png)", "", "![WER by session](wer_by_session.png)", ""]
    if tl:
        lines += ["![timeline](timeline.png)", ""]
    if examples:
        import shutil

        (out / "examples").mkdir(exist_ok=True)
        lines += [
            "## Examples: the frame the coach reacted to, and what was heard",
            "",
            "| reaction frame | utterance | ASR | gold (label, event) |",
            "|---|---|---|---|",
        ]
        for e in examples:
            src = Path(dataset) / e["thumbnail"]
            if src.exists():
                shutil.copy(src, out / "examples" / src.name)
            lines.append(
                f"| ![](examples/{src.name}) #{e['reaction_frame']} | {e['utterance_id']} @ {e['start_s']:.2f} s | "
                f"{e['asr']} | {e['gold']} ({e['label']}, {e['event']}) |"
            )
        lines.append("")
    lines += [
        "Definitions: see `corpus/quality.py`. Frame error 'offset known' re-places each predicted utterance "
        "with the gold audio/video offset; 'detected' uses the sync tone the pipeline found."
    ]
    return atomic_write_text(out / "report.md", "\n".join(lines) + "\n")
