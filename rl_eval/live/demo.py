"""The live demo: the agent drives while a WAV of coach speech plays; an mp4 with an overlay of
the words heard and the command applied (and the coach's audio on its sound track), plus the
latency report. No display is needed.

    python -m rl_eval.live.demo --out reports/live

runs in about a minute: it speaks held-out (test split) coach utterances with espeak-ng, plays them
in real time into ``nli live``'s loop, and writes ``demo.mp4``, ``coach.wav``, ``latency.md``/``.json``
/``.png``, ``live_log.jsonl`` and ``config.json`` into ``--out``.
"""

from __future__ import annotations

import logging
from pathlib import Path

from corpus.speech.audio import SAMPLE_RATE
from nli_taxonomy.atomic import atomic_write_text


def keyword_interpreter():
    """The taxonomy's keyword-rule baseline as an interpreter: for a demo run before any classifier
    is trained (``--interpreter keyword``); the report says so."""
    from nli_taxonomy import load_taxonomy
    from nli_taxonomy.baselines import KeywordMatcher
    from nli_taxonomy.instruction import Instruction, command_for

    tax = load_taxonomy()
    km = KeywordMatcher.from_file(tax)

    class KeywordInterpreter:
        def interpret(self, text: str) -> Instruction:
            s = km.predict_one(text)
            return Instruction(text, tax.type_of(s), s, 1.0, command_for(tax, s), (s,))

    return KeywordInterpreter()


def run_demo(
    out: str | Path,
    *,
    n_commands: int = 10,
    gap_s: float = 1.6,
    seed: int = 0,
    stt: str = "whisper-short",
    model: str | None = None,
    interpreter=None,
) -> dict:
    """Speak ``n_commands`` test-split commands, drive with them live, write video + report."""
    from corpus.speech.audio import write_wav
    from rl_eval.live.coach_audio import synthesize_track, test_split_commands
    from rl_eval.live.session import LiveConfig, run_live
    from corpus.speech.sources import ArraySource

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    items = test_split_commands(3 * n_commands, seed=seed)
    audio, spans = synthesize_track(items, gap_s=gap_s, min_s=0.8, max_s=3.0)
    spans = spans[:n_commands]
    audio = audio[: int((spans[-1].end_s + gap_s) * SAMPLE_RATE)]
    write_wav(out / "coach.wav", audio)
    cfg = LiveConfig(
        source=str(out / "coach.wav"),
        env="full_lap",
        mode="drive",
        stt=stt,
        seed=seed,
        out=str(out),
        video=str(out / "demo.mp4"),
        model=model,
    )
    src = ArraySource(audio, realtime=True, name="coach.wav")
    res = run_live(cfg, source=src, interpreter=interpreter)
    _write_index(out, spans, res, src.started_at or 0.0, keyword=interpreter is not None)
    return {"result": res, "spoken": spans}


def _write_index(out: Path, spans, res, t0: float, keyword: bool) -> None:
    """demo.md: what the coach said (the TTS text) next to what was heard and what the agent got."""
    tot = res.summary.get("total")
    lines = [
        "# Live coaching demo",
        "",
        "The agent drives `full_lap` while `coach.wav` (held-out test-split utterances, espeak-ng) plays in "
        "real time; [demo.mp4](demo.mp4) shows the words heard and the command applied. "
        "Latency report: [latency.md](latency.md).",
        "",
    ]
    if keyword:
        lines += ["**Interpreter: the keyword-rule baseline** (no trained classifier was given).", ""]
    if tot:
        lines += [
            f"End of speech to command applied: p50 **{tot.p50_ms:.0f} ms**, p95 **{tot.p95_ms:.0f} ms** "
            f"over {tot.n} applied instructions.",
            "",
        ]
    lines += [
        "| said | label | heard | subtype | applied at step | ms after speech end |",
        "|---|---|---|---|---:|---:|",
    ]
    for sp in spans:
        mine = [
            r for r in res.rows if t0 + sp.start_s - 0.2 <= r["stamps"].get("speech_end", -1) <= t0 + sp.end_s + 0.35
        ]
        r = mine[0] if mine else {}
        total = r.get("stages_ms", {}).get("total")
        lines.append(
            f"| {sp.text} | {sp.label} | {r.get('text', '(not heard)')} | {r.get('subtype') or ''} | "
            f"{'' if r.get('applied_step') is None else r['applied_step']} | "
            f"{'' if total is None else f'{total:.0f}'} |"
        )
    lines += ["", "![latency](latency.png)", ""]
    atomic_write_text(out / "demo.md", "\n".join(lines) + "\n")


def main(argv: list[str] | None = None) -> int:
    import argparse

    p = argparse.ArgumentParser(description="nli live demo: drive while a coach WAV plays; video + latency report")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--commands", type=int, default=10, help="spoken commands (test split)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--model", default=None, help="interpreter model folder (default: the shipped one)")
    p.add_argument(
        "--interpreter",
        choices=("model", "keyword"),
        default="model",
        help="'keyword': the keyword-rule baseline, for a run before any classifier is trained",
    )
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    interp = keyword_interpreter() if a.interpreter == "keyword" else None
    r = run_demo(a.out, n_commands=a.commands, seed=a.seed, model=a.model, interpreter=interp)
    res = r["result"]
    tot = res.summary.get("total")
    print(
        f"wrote {a.out}: {len(res.rows)} instructions heard, "
        f"{sum(1 for x in res.rows if x.get('applied_step') is not None)} applied; "
        + (f"total latency p50 {tot.p50_ms:.0f} ms p95 {tot.p95_ms:.0f} ms" if tot else "no latency measured")
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
