"""Benchmark of the live path (issue 6). Re-runnable; writes bench_live.json / .md into --out.

1. STT stage alone on >= 20 held-out (test split) coach utterances of 1-3 s, spoken by espeak-ng:
   bare faster-whisper (``WhisperModel.transcribe``, its defaults: beam 5, 30 s window), the
   pipeline's standard engine (``corpus.speech.stt.FasterWhisperTranscriber``: beam 1, word timestamps,
   taxonomy prompt) and the short-window engine (``corpus.speech.short_window``): time per utterance
   (p50/p95) and word error rate against the text that was spoken.
2. End to end, from the end of each utterance to the command applied, with the WAV played in real
   time: (a) ``drive`` - the agent acts at the env's control rate (10 Hz, as the paper's car);
   (b) ``train`` - PPO trains while listening. Latency is measured from the VAD's speech end (what
   the system can know) and from the true end of the TTS audio (what the coach did).
3. Training throughput: Dyna-PPO+NLI env steps/s with the listener off, on (the coach track
   looping, commands applied), and off again (the machine is shared; two baselines bound drift).

    .venv/bin/python benchmarks/bench_live.py --out reports/bench_live
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")


def _words(s: str) -> str:
    return " ".join(re.findall(r"[a-z0-9']+", s.lower()))


def _pct(xs, q):
    return float(np.percentile(np.asarray(xs, dtype=np.float64), q)) if len(xs) else float("nan")


def _front_end_text(threads: int):
    from corpus.speech.frontend import load_front_end

    fe = load_front_end(cpu_threads=threads)
    return lambda a: fe.hear(a).text


def bench_stt(audios, texts, threads: int) -> dict:
    import jiwer
    from faster_whisper import WhisperModel

    from corpus.speech.stt import FasterWhisperTranscriber, default_whisper_model
    from corpus.speech.short_window import ShortWindowWhisperTranscriber

    bare = WhisperModel(default_whisper_model(), device="cpu", compute_type="int8", cpu_threads=threads)
    engines = {
        "bare faster-whisper (beam 5, 30 s window)": lambda a: " ".join(
            s.text for s in bare.transcribe(a, language="en")[0]
        ),
        "corpus.speech.stt standard (beam 1, words, prompt)": FasterWhisperTranscriber(cpu_threads=threads).transcribe,
        "short-window (corpus.speech.short_window)": ShortWindowWhisperTranscriber(cpu_threads=threads).transcribe,
        "command front end (corpus.speech.frontend: 5-best, what nli live runs)": _front_end_text(threads),
    }
    out = {}
    refs = [_words(t) for t in texts]
    for name, fn in engines.items():
        fn(audios[0])  # warm up
        times, hyps = [], []
        for a in audios:
            t0 = time.perf_counter()
            r = fn(a)
            times.append(time.perf_counter() - t0)
            hyps.append(_words(r if isinstance(r, str) else " ".join(s.text for s in r)) or "<empty>")
        out[name] = {
            "p50_ms": _pct(times, 50) * 1000,
            "p95_ms": _pct(times, 95) * 1000,
            "mean_ms": float(np.mean(times)) * 1000,
            "wer": float(jiwer.wer(refs, hyps)),
            "examples": [[r, h] for r, h in zip(refs, hyps)][:8],
        }
        print(
            f"  {name:45s} p50 {out[name]['p50_ms']:6.0f} ms  p95 {out[name]['p95_ms']:6.0f} ms  "
            f"WER {out[name]['wer']:.3f}",
            flush=True,
        )
    return out


def bench_e2e(audio, spans, mode: str, interpreter, threads: int, min_silence_ms: int, steps=None) -> dict:
    from rl_eval.live.session import LiveConfig, make_transcriber, run_live
    from corpus.speech.sources import ArraySource

    src = ArraySource(audio, realtime=True, name="coach-track")
    cfg = LiveConfig(
        source="coach-track", env="full_lap", mode=mode, stt_threads=threads, min_silence_ms=min_silence_ms, steps=steps
    )
    res = run_live(
        cfg,
        source=src,
        transcriber=make_transcriber("whisper-short", threads=threads),
        interpreter=interpreter,
        log_stream=None,
    )
    t0 = src.started_at
    applied = [r for r in res.rows if r.get("applied_step") is not None]
    true_tot, matched = [], 0
    for s, e in ((sp.start_s, sp.end_s) for sp in spans):
        mine = [r for r in applied if t0 + s <= r["stamps"]["speech_end"] <= t0 + e + 0.35]
        if mine:
            matched += 1
            true_tot.append((mine[0]["stamps"]["applied"] - (t0 + e)) * 1000)
    summ = {k: v.to_dict() for k, v in res.summary.items()}
    out = {
        "mode": mode,
        "spoken": len(spans),
        "utterances_detected": res.stats.get("utterances"),
        "applied": len(applied),
        "spoken_commands_applied": matched,
        "stages": summ,
        "true_end_to_applied_ms": {"n": len(true_tot), "p50": _pct(true_tot, 50), "p95": _pct(true_tot, 95)},
        "env_steps_per_s": res.steps_per_s,
        "failures": res.failures,
    }
    tot = summ.get("total", {})
    print(
        f"  e2e[{mode}] {matched}/{len(spans)} spoken commands applied; VAD end->applied p50 "
        f"{tot.get('p50_ms', float('nan')):.0f} ms p95 {tot.get('p95_ms', float('nan')):.0f} ms; true end->applied p50 "
        f"{out['true_end_to_applied_ms']['p50']:.0f} p95 {out['true_end_to_applied_ms']['p95']:.0f} ms",
        flush=True,
    )
    for k in ("endpoint", "stt", "classify", "apply"):
        if k in summ:
            print(f"      {k:9s} p50 {summ[k]['p50_ms']:6.1f} ms  p95 {summ[k]['p95_ms']:6.1f} ms")
    return out


def bench_throughput(audio, interpreter, steps: int, threads: int, seed: int, repeats: int = 3) -> dict:
    from rl_eval.algos.dyna_ppo import train_dyna_ppo as train  # Dyna-PPO+NLI: relabels with voice rewards
    from rl_eval.commands import InstructionQueue
    from rl_eval.envs import make_env
    from rl_eval.live.loop import LiveListener
    from rl_eval.live.session import make_transcriber, train_config
    from corpus.speech.sources import ArraySource
    from rl_eval.wrappers import InstructionWrapper

    cfg = train_config(steps, seed)

    def run(kind: str) -> float:
        """off: no listener; listen: the listener runs, its commands go to a queue nobody drains
        (the training does the same work: the cost of listening itself); apply: commands land
        (overrides and Dyna relabeling with r_h change the training's own work too)."""
        ch = InstructionQueue()
        env = InstructionWrapper(make_env("full_lap"), ch)
        lst = None
        if kind != "off":
            loops = np.tile(audio, 20)  # keep speaking for the whole run
            lst = LiveListener(
                ArraySource(loops, realtime=True),
                make_transcriber("whisper-short", threads=threads),
                interpreter,
                ch if kind == "apply" else InstructionQueue(),
            ).start()
        t0 = time.perf_counter()
        train(env, cfg)
        dt = time.perf_counter() - t0
        heard = lst.stats.utterances if lst else 0
        if lst:
            lst.stop()
        print(
            f"    Dyna-PPO {steps} steps, {kind:6s}: {steps / dt:.0f} steps/s"
            + (f" ({heard} utterances heard, {len(env.applied)} applied)" if lst else ""),
            flush=True,
        )
        return steps / dt

    runs: dict[str, list[float]] = {"off": [], "listen": [], "apply": []}
    for _ in range(repeats):  # interleaved, so drift in the machine's load hits all alike
        for kind in runs:
            runs[kind].append(run(kind))
    med = {k: float(np.median(v)) for k, v in runs.items()}
    return {
        "steps": steps,
        "repeats": repeats,
        "stt_threads": threads,
        "steps_per_s": runs,
        "median": med,
        "drop_listen_pct": 100.0 * (1 - med["listen"] / med["off"]),
        "drop_apply_pct": 100.0 * (1 - med["apply"] / med["off"]),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="reports/bench_live")
    p.add_argument("--utterances", type=int, default=24)
    p.add_argument("--gap-s", type=float, default=1.2)
    p.add_argument("--threads", type=int, default=2, help="STT threads (STT section and drive mode)")
    p.add_argument("--train-threads", type=int, default=1, help="STT threads while training (nli live's default)")
    p.add_argument("--min-silence-ms", type=int, default=250)
    p.add_argument("--train-steps", type=int, default=4096, help="Dyna-PPO steps per throughput run")
    p.add_argument("--repeats", type=int, default=3, help="alternating off/on throughput runs")
    p.add_argument(
        "--interpreter",
        default="default",
        help="'default' (the shipped model), a model folder, "
        "or 'keyword' (the keyword baseline: only when no model is trained yet)",
    )
    p.add_argument("--skip", default="", help="comma list of sections to skip: stt,drive,train,throughput")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--snr",
        type=float,
        default=None,
        help="mix car-cabin noise under the whole track at this SNR, dB (bench_real_speech.car_noise)",
    )
    a = p.parse_args(argv)
    skip = set(filter(None, a.skip.split(",")))
    import torch

    torch.set_num_threads(1)
    from rl_eval.live.coach_audio import synthesize_track, test_split_commands

    items = test_split_commands(4 * a.utterances, seed=a.seed, max_words=9)
    audio, spans = synthesize_track(items, gap_s=a.gap_s, min_s=1.0, max_s=3.0)
    spans = spans[: a.utterances]
    audio = audio[: int((spans[-1].end_s + a.gap_s) * 16000)]
    if a.snr is not None:  # the car keeps running between the commands: noise under the gaps too
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from bench_real_speech import car_noise, speech_rms

        level = float(
            np.sqrt(np.mean([speech_rms(audio[int(s.start_s * 16000) : int(s.end_s * 16000)]) ** 2 for s in spans]))
        )
        noise = car_noise(audio.size, np.random.default_rng([a.seed, 7]))
        audio = np.clip(audio + noise * level * 10 ** (-a.snr / 20), -1, 1).astype(np.float32)
        print(f"car-cabin noise at {a.snr:g} dB SNR under the whole track", flush=True)
    print(
        f"coach track: {len(spans)} test-split utterances of 1-3 s, {len(audio) / 16000:.1f} s; "
        f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores",
        flush=True,
    )
    if a.interpreter == "keyword":
        from nli_taxonomy import load_taxonomy
        from nli_taxonomy.baselines import KeywordMatcher
        from nli_taxonomy.instruction import Instruction, command_for

        tax, km = load_taxonomy(), None
        km = KeywordMatcher.from_file(tax)

        class _Kw:
            def interpret(self, text):
                s = km.predict_one(text)
                return Instruction(text, tax.type_of(s), s, 1.0, command_for(tax, s), (s,))

        interp = _Kw()
    else:
        from rl_eval.commands import load_interpreter

        interp = load_interpreter(None if a.interpreter == "default" else a.interpreter, profile="racetrack")
    res = {
        "config": vars(a),
        "load_average_1min": os.getloadavg()[0],
        "cpu_count": os.cpu_count(),
        "utterances": [[s.text, s.label, round(s.end_s - s.start_s, 2)] for s in spans],
    }
    if "stt" not in skip:
        print("STT stage alone:")
        sr = 16000
        auds = [audio[int(s.start_s * sr) : int(s.end_s * sr)] for s in spans]
        res["stt"] = bench_stt(auds, [s.text for s in spans], a.threads)
    t_int = []
    for s in spans[:20]:
        t0 = time.perf_counter()
        interp.interpret(s.text)
        t_int.append((time.perf_counter() - t0) * 1000)
    res["interpreter_ms"] = {"p50": _pct(t_int, 50), "p95": _pct(t_int, 95)}
    if "drive" not in skip:
        print("End to end, agent acting at the control rate (drive):")
        res["e2e_drive"] = bench_e2e(audio, spans, "drive", interp, a.threads, a.min_silence_ms)
    if "train" not in skip:
        print("End to end, PPO training while listening (train):")
        res["e2e_train"] = bench_e2e(audio, spans, "train", interp, a.train_threads, a.min_silence_ms)
    if "throughput" not in skip:
        print("Training throughput:")
        res["throughput"] = bench_throughput(audio, interp, a.train_steps, a.train_threads, a.seed, a.repeats)
        print(
            f"  drop while listening: {res['throughput']['drop_listen_pct']:.1f}%; "
            f"listening and applying: {res['throughput']['drop_apply_pct']:.1f}%"
        )
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    from nli_taxonomy.atomic import atomic_write_json, atomic_write_text

    atomic_write_json(out / "bench_live.json", res, default=float)
    atomic_write_text(out / "bench_live.md", _markdown(res))
    print(f"wrote {out / 'bench_live.md'}")
    return 0


def _markdown(res: dict) -> str:
    snr = res["config"].get("snr")
    noise = f"car-cabin noise under the whole track at {snr:g} dB SNR" if snr is not None else "a clean track"
    L = [
        "# bench_live (issues 6, 20)",
        "",
        f"{noise}; load average {res['load_average_1min']:.1f} on "
        f"{res['cpu_count']} cores (the machine is shared: figures under load read slow)",
        "",
    ]
    if "stt" in res:
        L += ["## STT stage alone", "", "| engine | p50 ms | p95 ms | WER |", "|---|---:|---:|---:|"]
        for k, v in res["stt"].items():
            L.append(f"| {k} | {v['p50_ms']:.0f} | {v['p95_ms']:.0f} | {v['wer']:.3f} |")
        L.append("")
    L += [f"Interpreter: p50 {res['interpreter_ms']['p50']:.1f} ms, p95 {res['interpreter_ms']['p95']:.1f} ms", ""]
    for key in ("e2e_drive", "e2e_train"):
        if key in res:
            e = res[key]
            L += [
                f"## End to end ({e['mode']})",
                "",
                f"{e['spoken_commands_applied']}/{e['spoken']} spoken commands applied "
                f"({e['utterances_detected']} utterances detected); true end of speech -> applied p50 "
                f"{e['true_end_to_applied_ms']['p50']:.0f} ms, p95 {e['true_end_to_applied_ms']['p95']:.0f} ms",
                "",
                "| stage | p50 ms | p95 ms |",
                "|---|---:|---:|",
            ]
            for k, v in e["stages"].items():
                L.append(f"| {k} | {v['p50_ms']:.1f} | {v['p95_ms']:.1f} |")
            L.append("")
    if "throughput" in res:
        t = res["throughput"]
        m = t["median"]
        L += [
            "## Training throughput (Dyna-PPO+NLI)",
            "",
            f"median of {t['repeats']} interleaved runs of {t['steps']} steps (STT threads {t['stt_threads']}): "
            f"off {m['off']:.0f} steps/s; listening {m['listen']:.0f} (drop {t['drop_listen_pct']:.1f}%); "
            f"listening and applying {m['apply']:.0f} (drop {t['drop_apply_pct']:.1f}%)",
            "",
            "runs: " + "; ".join(f"{k} {[round(x) for x in v]}" for k, v in t["steps_per_s"].items()),
            "",
        ]
    return "\n".join(L) + "\n"


if __name__ == "__main__":
    sys.exit(main())
