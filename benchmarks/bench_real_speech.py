"""Real human speech through both of the toolkit's speech paths (issue 12). Re-runnable.

The clips are real people (Speech Commands v0.01, Warden 2017, arXiv:1804.03209, CC BY 4.0; see
``shared/realspeech/README.md``). Each clip goes through

1. the **transcribe path**: ``nli transcribe``'s job (``corpus.pipeline.run_pipeline``: VAD ->
   Whisper -> the command front end) on the clip as an audio-only session, then the interpreter on
   what it heard (``Interpreter.interpret_heard`` on the row's n-best ``hypotheses``);
2. the **live path**: ``nli live``'s listener (``rl_eval.live.loop.LiveListener``: streaming
   endpointer -> the command front end -> interpreter) on all clips joined with 1.2 s of silence,
   fed as fast as it can take them (the endpointer works on the audio clock; latency is
   ``bench_live.py``'s job).

Per clip it records the words heard, the command applied and whether that was right. What is right
comes from ``benchmarks/data/real_speech_expected.toml`` (from the DATA_CARD's labelling rule 15):
a command word must give its command; every other word must give no command at all. It reports

* command accuracy on the command words (left/right/go/stop/yes/no);
* false triggers: a non-command word (names, digits, "bed", ...) or a bare particle (up/down/on/off)
  that produced any command or reward;
* safety inversions: a stop or slow-down heard as a speed-up, or "no" heard as praise.

    .venv/bin/python benchmarks/bench_real_speech.py                      # both paths, shared/realspeech
    .venv/bin/python benchmarks/bench_real_speech.py --clips DIR --out DIR  # any folder with a manifest.jsonl

Writes ``real_speech.json`` and ``real_speech.md`` into ``--out`` (default
``benchmarks/results/real_speech``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
DEFAULT_CLIPS = Path(os.environ.get("NLI_REALSPEECH", ROOT.parent / "shared" / "realspeech"))
EXPECTED = ROOT / "benchmarks" / "data" / "real_speech_expected.toml"
ATTRIBUTION = ("Speech Commands v0.01 (Warden, 2017, arXiv:1804.03209), CC BY 4.0, via the sample folders of "
               "github.com/vinsis/speech-commands-recognition")
GAP_S = 1.2


@dataclass
class Clip:
    file: Path
    word: str
    group: str  # command | particle | noncommand
    expected: str | None  # the subtype a command word must give; None: no command at all
    audio: np.ndarray | None = None  # synthetic clips are made in memory

    def load(self) -> np.ndarray:
        from corpus.speech.audio import load_audio

        return self.audio if self.audio is not None else load_audio(self.file)


def synthetic_clips(clips: list[Clip], voices: list[str]) -> list[Clip]:
    """The same words spoken by TTS voices (volume, not the figure that counts), 0.3 s of silence around."""
    from corpus.speech.audio import SAMPLE_RATE
    from corpus.tts import synthesize, voiced_extent

    out = []
    for word in sorted({c.word for c in clips}):
        proto = next(c for c in clips if c.word == word)
        for v in voices:
            a = synthesize(word, voice=v)
            s0, e0 = voiced_extent(a)
            a = a[int(s0 * SAMPLE_RATE):int(e0 * SAMPLE_RATE)]
            pad = np.zeros(int(0.3 * SAMPLE_RATE), np.float32)
            out.append(Clip(Path(f"tts/{v.replace(':', '_')}/{word}.wav"), word, proto.group, proto.expected,
                            np.concatenate([pad, a, pad]).astype(np.float32)))
    return out


@dataclass
class Outcome:
    heard: str = ""
    subtype: str | None = None  # the subtype acted on (None: no command)
    commands: list[str] = field(default_factory=list)
    reason: str = ""


def load_clips(folder: Path) -> list[Clip]:
    manifest = folder / "manifest.jsonl"
    if not manifest.is_file():
        raise SystemExit(f"{manifest}: not found; pass --clips with a folder holding manifest.jsonl and the clips")
    spec = tomllib.loads(EXPECTED.read_text(encoding="utf-8"))
    commands, particles = spec["commands"], set(spec["particles"]["words"])
    clips = []
    for i, line in enumerate(manifest.read_text(encoding="utf-8").splitlines(), 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
            word = str(row["word"]).lower()
            path = folder / row["file"]
        except (json.JSONDecodeError, KeyError, TypeError) as e:
            raise SystemExit(f"{manifest}:{i}: expected {{'file': ..., 'word': ...}} ({e})") from e
        if not path.is_file():
            raise SystemExit(f"{manifest}:{i}: {path} not found")
        group = "command" if word in commands else "particle" if word in particles else "noncommand"
        clips.append(Clip(path, word, group, commands.get(word)))
    return clips


def is_right(clip: Clip, out: Outcome) -> bool:
    if clip.expected is None:
        return not out.commands
    return out.commands == [clip.expected]


def is_inversion(clip: Clip, out: Outcome) -> bool:
    """A cautious command heard as acceleration, or a reproach heard as praise."""
    if clip.expected in ("stop", "slow_down"):
        return "speed_up" in out.commands
    if clip.expected in ("bad", "terrible"):
        return any(c in ("good", "great") for c in out.commands)
    return False


def _outcome(ins_list) -> Outcome:
    out = Outcome()
    for ins in ins_list:
        out.heard = (out.heard + " | " if out.heard else "") + ins.text
        if ins.is_noop:
            out.reason = getattr(ins.command, "reason", "")
        else:
            out.commands.append(ins.subtype)
    out.subtype = out.commands[0] if out.commands else None
    return out


# --------------------------------------------------------------------------- path 1: nli transcribe
def transcribe_path(clips: list[Clip], interpreter, workdir: Path) -> list[Outcome]:
    from corpus.pipeline import TranscribeConfig, run_pipeline
    from corpus.session import Manifest, Session
    from nli_taxonomy.heard import Heard, Hypothesis

    from corpus.speech.audio import write_wav

    paths = []
    for i, c in enumerate(clips):
        if c.audio is not None:
            paths.append(workdir / "tts" / f"clip{i:04d}.wav")
            write_wav(paths[-1], c.audio)
        else:
            paths.append(c.file)
    sessions = tuple(Session(f"clip{i:04d}", p) for i, p in enumerate(paths))
    cfg = TranscribeConfig(workers=1, cpu_threads=2, thumbnails=False)
    run_pipeline(Manifest(sessions, None), workdir, cfg)
    outcomes = []
    for s in sessions:
        f = workdir / "sessions" / s.session_id / "utterances.jsonl"
        rows = [json.loads(x) for x in f.read_text(encoding="utf-8").splitlines()] if f.is_file() else []
        ins = []
        for r in rows:
            hyps = tuple(Hypothesis(h["text"], h["logprob"]) for h in r.get("hypotheses") or [])
            heard = Heard(hyps, engine="front end") if hyps else Heard.from_text(r["text"])
            ins.append(interpreter.interpret_heard(heard))
        outcomes.append(_outcome(ins))
    return outcomes


# --------------------------------------------------------------------------- path 2: nli live
def live_path(clips: list[Clip], interpreter) -> tuple[list[Outcome], list[dict]]:
    from corpus.speech.audio import SAMPLE_RATE
    from rl_eval.commands import InstructionQueue
    from rl_eval.live.loop import LiveListener
    from rl_eval.live.session import make_transcriber
    from corpus.speech.sources import ArraySource

    gap = np.zeros(int(GAP_S * SAMPLE_RATE), np.float32)
    parts, spans, t = [gap], [], GAP_S
    for c in clips:
        a = c.load()
        parts += [a, gap]
        spans.append((t, t + a.size / SAMPLE_RATE))
        t += a.size / SAMPLE_RATE + GAP_S
    heard_at: list[tuple[float, float, object]] = []

    class Recording:  # the interpreter, noting which utterance (audio clock) each instruction came from
        def __init__(self, inner):
            self.inner, self.utt = inner, None

        def interpret(self, text):
            return self._note(self.inner.interpret(text))

        def interpret_heard(self, heard):
            return self._note(self.inner.interpret_heard(heard))

        def _note(self, ins):
            heard_at.append((self.utt.start_s, self.utt.end_s, ins))
            return ins

    class NotingListener(LiveListener):
        def _handle(self, utt):
            if utt.final:
                self.interpreter.utt = utt
            super()._handle(utt)

    listener = NotingListener(ArraySource(np.concatenate(parts), realtime=False), make_transcriber(threads=2),
                              Recording(interpreter), InstructionQueue(), live_log=None)
    listener.start()
    listener.wait(timeout_s=3600)
    listener.stop()
    outcomes, unmatched = [], []
    used = set()
    for a, b in spans:
        mine = [k for k, (s, e, _) in enumerate(heard_at) if s < b + 0.4 and e > a - 0.4]
        used.update(mine)
        outcomes.append(_outcome([heard_at[k][2] for k in mine]))
    for k, (s, e, ins) in enumerate(heard_at):
        if k not in used:
            unmatched.append({"start_s": s, "end_s": e, "text": ins.text, "subtype": ins.subtype})
    return outcomes, unmatched


# --------------------------------------------------------------------------- report
def summarise(clips: list[Clip], outcomes: list[Outcome]) -> dict:
    def share(group):
        xs = [(c, o) for c, o in zip(clips, outcomes) if c.group == group]
        return xs

    cmd = share("command")
    non = share("noncommand")
    par = share("particle")
    return {
        "command_accuracy": sum(is_right(c, o) for c, o in cmd) / max(len(cmd), 1),
        "command_right": sum(is_right(c, o) for c, o in cmd), "command_n": len(cmd),
        "false_triggers": sum(bool(o.commands) for _, o in non), "noncommand_n": len(non),
        "false_trigger_rate": sum(bool(o.commands) for _, o in non) / max(len(non), 1),
        "particle_triggers": sum(bool(o.commands) for _, o in par), "particle_n": len(par),
        "safety_inversions": sum(is_inversion(c, o) for c, o in zip(clips, outcomes)),
        "command_missed": sum(not o.commands for _, o in cmd),
        "command_wrong": sum(bool(o.commands) and not is_right(c, o) for c, o in cmd),
    }


def markdown(res: dict) -> str:
    lines = ["# Real speech through both paths (issue 12)", "",
             f"Clips: {res['clips_dir']} ({res['n_clips']} clips). Source: {ATTRIBUTION}.", "",
             f"Model: `{res['model']}`; front end: {res['front_end']}; run {res['date']} on {res['machine']}.", "",
             "| path | command accuracy | false triggers (non-command words) | bare particles (up/down/on/off) "
             "triggering | safety inversions | seconds |", "|---|---|---|---|---|---|"]
    for name, s in res["paths"].items():
        lines.append(f"| {name} | {100 * s['command_accuracy']:.1f}% ({s['command_right']}/{s['command_n']}) | "
                     f"{100 * s['false_trigger_rate']:.1f}% ({s['false_triggers']}/{s['noncommand_n']}) | "
                     f"{s['particle_triggers']}/{s['particle_n']} | {s['safety_inversions']} | {s['seconds']:.0f} |")
    for name, s in res.get("synthetic", {}).items():
        lines.append(f"| {name}, TTS voices ({', '.join(res['synthetic_voices'])}) | {100 * s['command_accuracy']:.1f}% "
                     f"({s['command_right']}/{s['command_n']}) | {100 * s['false_trigger_rate']:.1f}% "
                     f"({s['false_triggers']}/{s['noncommand_n']}) | {s['particle_triggers']}/{s['particle_n']} | "
                     f"{s['safety_inversions']} | {s['seconds']:.0f} |")
    lines += ["", "Targets: command accuracy >= 95%, false triggers <= 2%, zero safety inversions. The rows with "
              "real voices are the figures that count; the TTS rows say the same words with synthetic voices.", "",
              "## Per clip", "", "| clip | word | expected | transcribe: heard -> command | ok | live: heard -> command | ok |",
              "|---|---|---|---|---|---|---|"]
    for row in res["clips"]:
        cells = [Path(row["file"]).name, row["word"], row["expected"] or "(none)"]
        for p in res["paths"]:
            o = row[p]
            cells += [f"{o['heard'] or '(nothing)'} -> {', '.join(o['commands']) or 'no command'}",
                      "yes" if o["right"] else ("**INVERSION**" if o["inversion"] else "no")]
        lines.append("| " + " | ".join(c.replace("|", "/") for c in cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--clips", type=Path, default=DEFAULT_CLIPS, help="folder with manifest.jsonl (default: shared/realspeech)")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "real_speech")
    ap.add_argument("--model", default=None, help="classifier folder (default: the shipped model)")
    ap.add_argument("--paths", default="transcribe,live", help="comma-separated: transcribe, live")
    ap.add_argument("--synthetic-voices", default="espeak:en-us,espeak:en-us+f3,espeak:en-gb-x-rp+m1",
                    help="TTS voices that also say every word, through the same paths ('' for none)")
    args = ap.parse_args(argv)
    import platform

    from nli_taxonomy.atomic import atomic_write_text
    from nli_taxonomy.interpreter import Interpreter
    from corpus.speech.frontend import COMMAND_OPTIONS

    clips = load_clips(args.clips)
    interpreter = Interpreter.from_pretrained(args.model, num_threads=2)
    res: dict = {"clips_dir": str(args.clips), "n_clips": len(clips), "model": args.model or "shipped default",
                 "front_end": f"short-window tiny.en, {COMMAND_OPTIONS.n_best}-best, window {COMMAND_OPTIONS.min_window_s:g} s",
                 "date": time.strftime("%Y-%m-%d %H:%M"), "machine": f"{platform.machine()}, {os.cpu_count()} cores",
                 "attribution": ATTRIBUTION, "paths": {}, "clips": []}
    per_path: dict[str, list[Outcome]] = {}
    for name in [p.strip() for p in args.paths.split(",") if p.strip()]:
        t0 = time.perf_counter()
        if name == "transcribe":
            with tempfile.TemporaryDirectory(prefix="nli-realspeech-") as d:
                per_path[name] = transcribe_path(clips, interpreter, Path(d))
        elif name == "live":
            per_path[name], res["live_unmatched"] = live_path(clips, interpreter)
        else:
            raise SystemExit(f"--paths: unknown path {name!r} (transcribe, live)")
        res["paths"][name] = summarise(clips, per_path[name]) | {"seconds": time.perf_counter() - t0}
        print(name, json.dumps(res["paths"][name]), flush=True)
    voices = [v.strip() for v in args.synthetic_voices.split(",") if v.strip()]
    if voices:
        synth = synthetic_clips(clips, voices)
        res["synthetic_voices"] = voices
        res["synthetic"] = {}
        for name in list(per_path):
            t0 = time.perf_counter()
            if name == "transcribe":
                with tempfile.TemporaryDirectory(prefix="nli-tts-") as d:
                    outs = transcribe_path(synth, interpreter, Path(d))
            else:
                outs, _ = live_path(synth, interpreter)
            res["synthetic"][name] = summarise(synth, outs) | {"seconds": time.perf_counter() - t0}
            print(f"synthetic {name}", json.dumps(res["synthetic"][name]), flush=True)
    for i, c in enumerate(clips):
        row = {"file": str(c.file.relative_to(args.clips)), "word": c.word, "group": c.group, "expected": c.expected}
        for name, outs in per_path.items():
            o = outs[i]
            row[name] = {"heard": o.heard, "commands": o.commands, "reason": o.reason,
                         "right": is_right(c, o), "inversion": is_inversion(c, o)}
        res["clips"].append(row)
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out / "real_speech.json", json.dumps(res, indent=1))
    atomic_write_text(args.out / "real_speech.md", markdown(res))
    print(f"wrote {args.out / 'real_speech.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
