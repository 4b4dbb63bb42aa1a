"""Benchmark the corpus pipeline (issue 3, "What to measure"): speed and quality on synthetic sessions.

Measures, on the same audio:
* bare faster-whisper ``tiny.en`` int8 (one process, ``--threads`` threads, whole recording in one call,
  word timestamps, greedy, its VAD off): ``bare_rtf`` = transcription time / audio duration;
* the whole pipeline (``run_pipeline``: decode, sync, Silero VAD, STT, alignment, slices, thumbnails,
  subtitles, dataset export) with ``--workers`` processes of one thread each: ``pipeline_rtf_wall`` =
  wall time / audio duration (includes process start-up and model loading), and
  ``pipeline_rtf_steady`` = the same without the one-off start-up (per-session work only, summed over
  workers and divided by the number of workers);
* quality against gold: WER, boundary error, segmentation P/R, frame error, sync error;
* **does the pipeline lose words its own recogniser hears?** (issue 20) The same audio through bare
  faster-whisper with the same model and its *default* settings (beam 5, its 30 s windows, whole
  recording) against the pipeline's rows (``text`` joined in order): the word difference rate with
  the bare transcript as reference, and the share of the bare transcript's words the pipeline
  deletes. ``--manifest`` runs it on any recordings (e.g. real long-form speech).

Targets: pipeline RTF <= 0.10 and <= 1.3x bare; WER <= 10 %, median boundary error <= 150 ms, frame error
<= 1 frame at 10 fps once the offset is known. Re-runnable; writes ``--out``/bench_pipeline.json (+ .md).

    .venv/bin/python benchmarks/bench_pipeline.py --sessions 4 --duration 60 --out reports/bench_pipeline
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sessions", type=int, default=4)
    ap.add_argument("--duration", type=float, default=60.0, help="seconds per session")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2, help="CTranslate2 threads for the bare baseline")
    ap.add_argument("--manifest", type=Path, default=None, help="use these sessions instead of synthesizing")
    ap.add_argument("--out", type=Path, default=Path("reports/bench_pipeline"))
    args = ap.parse_args(argv)

    import numpy as np

    from corpus.speech.audio import SAMPLE_RATE, load_audio
    from corpus.pipeline import TranscribeConfig, run_pipeline
    from corpus.quality import evaluate
    from corpus.session import Manifest
    from corpus.synth import SynthConfig, synth_sessions

    args.out.mkdir(parents=True, exist_ok=True)
    load_before = os.getloadavg()
    if args.manifest is None:
        t = time.perf_counter()
        manifest_path = synth_sessions(
            SynthConfig(sessions=args.sessions, duration_s=args.duration, seed=args.seed), args.out / "sessions"
        )
        print(f"synthesized {args.sessions} x {args.duration:.0f} s in {time.perf_counter() - t:.1f} s", flush=True)
    else:
        manifest_path = args.manifest
    manifest = Manifest.load(manifest_path)
    audios = [load_audio(s.audio_path) for s in manifest.sessions]
    audio_s = sum(len(a) for a in audios) / SAMPLE_RATE

    # --- bare faster-whisper on the same audio
    from faster_whisper import WhisperModel

    from corpus.speech.stt import default_whisper_model

    model = WhisperModel(default_whisper_model(), device="cpu", compute_type="int8", cpu_threads=args.threads)
    model.transcribe(np.zeros(SAMPLE_RATE, np.float32), language="en")  # warm-up
    t = time.perf_counter()
    for a in audios:
        segs, _ = model.transcribe(
            a, language="en", beam_size=1, word_timestamps=True, vad_filter=False, condition_on_previous_text=False
        )
        list(segs)
    bare_s = time.perf_counter() - t
    bare_default = []  # the recogniser on its own defaults: what the pipeline must not lose
    for a in audios:
        segs, _ = model.transcribe(a, language="en")
        bare_default.append(" ".join(x.text.strip() for x in segs))
    del model
    print(f"bare faster-whisper: {bare_s:.1f} s for {audio_s:.0f} s audio (RTF {bare_s / audio_s:.3f})", flush=True)

    # --- the whole pipeline
    ds = args.out / "dataset"
    shutil.rmtree(ds, ignore_errors=True)
    cfg = TranscribeConfig(workers=args.workers, cpu_threads=1)
    t = time.perf_counter()
    results = run_pipeline(manifest, ds, cfg)
    wall_s = time.perf_counter() - t
    failed = [r for r in results if r.status == "failed"]
    work_s = sum(r.seconds for r in results if r.status == "done")
    steady_s = work_s / max(min(args.workers, len(results)), 1)
    loads = [
        json.loads((ds / "sessions" / r.session_id / "session.json").read_text())["timings_s"]
        for r in results
        if r.status == "done"
    ]
    stage = {k: sum(x[k] for x in loads) for k in loads[0]} if loads else {}
    print(
        f"pipeline: {wall_s:.1f} s wall (RTF {wall_s / audio_s:.3f}), steady RTF {steady_s / audio_s:.3f}", flush=True
    )

    import jiwer

    def norm(text: str) -> str:
        import re

        return " ".join(re.findall(r"[a-z0-9']+", text.lower()))

    refs, hyps = [], []
    for sess, bare in zip(manifest.sessions, bare_default):
        f = ds / "sessions" / sess.session_id / "utterances.jsonl"
        rows = [json.loads(x) for x in f.read_text().splitlines()] if f.is_file() else []
        refs.append(norm(bare) or "-")
        hyps.append(norm(" ".join(r["text"] for r in rows)))
    diff = jiwer.process_words(refs, hyps)
    n_ref = sum(len(r.split()) for r in refs)
    vs_bare = {
        "word_diff_rate": diff.wer,
        "deleted_share": diff.deletions / max(n_ref, 1),
        "inserted_share": diff.insertions / max(n_ref, 1),
        "bare_words": n_ref,
        "text_sources": {},
    }
    for sess in manifest.sessions:
        f = ds / "sessions" / sess.session_id / "utterances.jsonl"
        for x in f.read_text().splitlines() if f.is_file() else []:
            src = json.loads(x).get("text_source", "?")
            vs_bare["text_sources"][src] = vs_bare["text_sources"].get(src, 0) + 1
    print(
        f"pipeline vs bare faster-whisper (default settings): {100 * diff.wer:.1f}% of words differ, "
        f"{100 * vs_bare['deleted_share']:.1f}% deleted",
        flush=True,
    )

    m = {}
    if args.manifest is None or any(s.gold_path for s in manifest.sessions):
        m = evaluate(ds, manifest_path, classify=False)
        m.pop("_boundary_ms", None)
        m.pop("_timeline", None)
    res = {
        "audio_s": audio_s,
        "n_sessions": len(audios),
        "workers": args.workers,
        "bare_threads": args.threads,
        "bare_s": bare_s,
        "bare_rtf": bare_s / audio_s,
        "pipeline_wall_s": wall_s,
        "pipeline_rtf_wall": wall_s / audio_s,
        "pipeline_rtf_steady": steady_s / audio_s,
        "ratio_wall_vs_bare": wall_s / bare_s,
        "ratio_steady_vs_bare": steady_s / bare_s,
        "stage_seconds_summed": stage,
        "failed": [r.session_id for r in failed],
        "pipeline_vs_bare_default": vs_bare,
        "quality": {
            k: m.get(k)
            for k in (
                "wer",
                "wer_matched",
                "boundary_median_ms",
                "boundary_p90_ms",
                "segmentation_precision",
                "segmentation_recall",
                "frame_error_known_offset_mean",
                "frame_error_known_offset_p90",
                "frame_error_known_offset_max",
                "frame_error_mean",
                "sync_error_ms_max",
            )
        },
        "loadavg_before": load_before,
        "loadavg_after": os.getloadavg(),
        "cpu_count": os.cpu_count(),
        "note": "measured under load" if load_before[0] > 0.5 * (os.cpu_count() or 1) else "quiet machine",
        "args": {k: str(v) for k, v in vars(args).items()},
    }
    (args.out / "bench_pipeline.json").write_text(json.dumps(res, indent=2))
    q = res["quality"]
    fmt = lambda v, d=3: "n/a" if v is None else f"{v:.{d}f}"  # noqa: E731
    md = [
        f"# Corpus pipeline benchmark ({res['note']}, load {load_before[0]:.1f} on {os.cpu_count()} cores)",
        "",
        f"{len(audios)} sessions, {audio_s:.0f} s of audio.",
        "",
        "| figure | value | target |",
        "|---|---|---|",
        f"| bare faster-whisper tiny.en RTF ({args.threads} threads) | {res['bare_rtf']:.3f} | |",
        f"| pipeline RTF, wall incl. start-up ({args.workers} workers) | {res['pipeline_rtf_wall']:.3f} | <= 0.10 |",
        f"| pipeline RTF, steady state | {res['pipeline_rtf_steady']:.3f} | <= 0.10 |",
        f"| pipeline / bare (wall) | {res['ratio_wall_vs_bare']:.2f}x | <= 1.3x |",
        f"| pipeline / bare (steady) | {res['ratio_steady_vs_bare']:.2f}x | <= 1.3x |",
        f"| WER | {fmt(q['wer'])} | <= 0.10 |",
        f"| boundary error median / p90 (ms) | {fmt(q['boundary_median_ms'], 0)} / {fmt(q['boundary_p90_ms'], 0)} | <= 150 |",
        f"| segmentation P / R | {fmt(q['segmentation_precision'])} / {fmt(q['segmentation_recall'])} | |",
        f"| frame error, offset known: mean / p90 / max | {fmt(q['frame_error_known_offset_mean'], 2)} / "
        f"{fmt(q['frame_error_known_offset_p90'], 1)} / {q['frame_error_known_offset_max']} | <= 1 |",
        f"| sync offset error max (ms) | {fmt(q['sync_error_ms_max'], 1)} | |",
        f"| words differing from bare faster-whisper's default transcript (same audio) | "
        f"{100 * vs_bare['word_diff_rate']:.1f}% ({100 * vs_bare['deleted_share']:.1f}% deleted, "
        f"{100 * vs_bare['inserted_share']:.1f}% inserted, of {vs_bare['bare_words']} words) | pipeline loses "
        f"no word its recogniser hears |",
        f"| rows by text source | {', '.join(f'{k}: {v}' for k, v in vs_bare['text_sources'].items())} | |",
        "",
        "Stage seconds (summed over sessions): " + ", ".join(f"{k} {v:.1f}" for k, v in stage.items()),
    ]
    (args.out / "bench_pipeline.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
