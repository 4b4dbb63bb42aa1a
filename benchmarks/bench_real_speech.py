"""Real human speech through both of the toolkit's speech paths (issue 12). Re-runnable.

The clips are real people (Speech Commands v0.01, Warden 2017, arXiv:1804.03209, CC BY 4.0; see
``shared/realspeech/README.md``). Each clip goes through

1. the **transcribe path**: ``nli transcribe``'s job (``corpus.pipeline.run_pipeline``: VAD ->
   Whisper -> the command front end) on the clip as an audio-only session, then what ``nli corpus
   predict`` does with each row (``Interpreter.interpret_heard`` on its scored ``hypotheses``);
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

    .venv/bin/python benchmarks/bench_real_speech.py                      # both paths, the check half, clean
    .venv/bin/python benchmarks/bench_real_speech.py --snr 10,5           # ... and in car noise at 10 and 5 dB SNR
    .venv/bin/python benchmarks/bench_real_speech.py --half tune          # the half that settings are chosen on
    .venv/bin/python benchmarks/bench_real_speech.py --clips DIR --out DIR  # any folder with a manifest.jsonl

**Which clips (issue 20).** ``benchmarks/data/realspeech_split.toml`` splits the speakers of
``shared/realspeech`` in two halves: settings are chosen on ``tune``; figures are reported on
``check`` (the default). Every report names its half. ``--half all`` takes every clip (a folder
without speakers in the split, e.g. ``--clips DIR``, is taken whole).

**Noise.** ``--snr 10,5`` also mixes every clip with car-cabin noise at each signal-to-noise ratio
(seeded by ``--seed``): brown noise and an engine hum with its harmonics, plus babble made from four
other clips of non-command words, quieter. The live path hears one continuous stream with the noise
under the gaps too, so the endpointer must find the words in it; the report gives, per condition,
the words the endpointer lost and its endpointing delay on the audio clock (end of the word ->
utterance closed).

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
ATTRIBUTION = (
    "Speech Commands v0.01 (Warden, 2017, arXiv:1804.03209), CC BY 4.0, via the sample folders of "
    "github.com/vinsis/speech-commands-recognition"
)
GAP_S = 1.2
SPLIT = ROOT / "benchmarks" / "data" / "realspeech_split.toml"


def speaker_of(path: Path) -> str:
    """Speech Commands names a clip ``<word>_<speaker>_nohash_<n>.wav``."""
    stem = path.name.split("_nohash_")[0]
    return stem.split("_", 1)[1] if "_" in stem else stem


def select_half(clips: list["Clip"], half: str) -> list["Clip"]:
    """The clips of one half of the speaker split (``all``: every clip)."""
    if half == "all":
        return clips
    split = tomllib.loads(SPLIT.read_text(encoding="utf-8"))
    if half not in split:
        raise SystemExit(f"--half: expected tune, check or all, got {half!r}")
    known = set(split["tune"]) | set(split["check"])
    if not any(speaker_of(c.file) in known for c in clips):
        return clips  # another folder: no speaker of the split in it, so no half to pick
    return [c for c in clips if speaker_of(c.file) in set(split[half])]


# --------------------------------------------------------------------------- car-cabin noise
def car_noise(n: int, rng: np.random.Generator, babble: list[np.ndarray] | None = None) -> np.ndarray:
    """Car-cabin noise, unit RMS: brown noise + an engine hum (30-40 Hz and harmonics, slowly wavering)
    + babble (other speech, 10 dB under the rest) when clips are given."""
    from corpus.speech.audio import SAMPLE_RATE

    white = rng.standard_normal(n + SAMPLE_RATE)
    brown = np.cumsum(white)
    brown -= np.convolve(brown, np.ones(400) / 400, mode="same")  # drift out; keeps the low rumble
    brown = brown[SAMPLE_RATE:]
    t = np.arange(n) / SAMPLE_RATE
    f0 = rng.uniform(30.0, 40.0) * (1.0 + 0.03 * np.sin(2 * np.pi * rng.uniform(0.05, 0.2) * t))
    phase = 2 * np.pi * np.cumsum(f0) / SAMPLE_RATE
    hum = sum(a * np.sin(k * phase + rng.uniform(0, 2 * np.pi)) for k, a in ((1, 1.0), (2, 0.6), (3, 0.35), (4, 0.2)))
    noise = brown / (np.std(brown) + 1e-9) + 0.7 * hum / (np.std(hum) + 1e-9)
    if babble:
        talk = np.zeros(n)
        for _ in range(4):
            pos = 0
            while pos < n:
                b = babble[int(rng.integers(len(babble)))]
                pos += int(rng.integers(0, SAMPLE_RATE // 2))
                k = min(b.size, n - pos)
                if k <= 0:
                    break
                talk[pos : pos + k] += b[:k]
                pos += k
        if np.std(talk) > 0:
            noise = noise / np.std(noise) + 10 ** (-10 / 20) * talk / np.std(talk)
    return (noise / (np.std(noise) + 1e-9)).astype(np.float32)


def speech_rms(audio: np.ndarray) -> float:
    """RMS over the loud part of a clip (frames within 30 dB of its loudest): the speech, not its silence."""
    frames = audio[: audio.size // 320 * 320].reshape(-1, 320).astype(np.float64)
    rms = np.sqrt((frames**2).mean(axis=1) + 1e-12)
    loud = rms[rms >= rms.max() * 10 ** (-30 / 20)]
    return float(np.sqrt((loud**2).mean()))


def with_noise(clips: list["Clip"], snr_db: float, seed: int, babble: list[np.ndarray]) -> list["Clip"]:
    """Each clip mixed with its own car noise at ``snr_db`` (speech RMS over noise RMS)."""
    out = []
    for i, c in enumerate(clips):
        a = c.load()
        rng = np.random.default_rng([seed, int(snr_db * 10) + 1000, i])
        noise = car_noise(a.size, rng, babble) * speech_rms(a) * 10 ** (-snr_db / 20)
        out.append(Clip(c.file, c.word, c.group, c.expected, np.clip(a + noise, -1, 1).astype(np.float32)))
    return out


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
            a = a[int(s0 * SAMPLE_RATE) : int(e0 * SAMPLE_RATE)]
            pad = np.zeros(int(0.3 * SAMPLE_RATE), np.float32)
            out.append(
                Clip(
                    Path(f"tts/{v.replace(':', '_')}/{word}.wav"),
                    word,
                    proto.group,
                    proto.expected,
                    np.concatenate([pad, a, pad]).astype(np.float32),
                )
            )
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
    from corpus.predict import heard_of
    from corpus.session import Manifest, Session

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
        for r in rows:  # what `nli corpus predict` does with each row
            ins.append(interpreter.interpret_heard(heard_of(r, str(f))))
        outcomes.append(_outcome(ins))
    return outcomes


# --------------------------------------------------------------------------- path 2: nli live
def live_path(
    clips: list[Clip], interpreter, noise: tuple[float, int, list] | None = None, endpointing: dict | None = None
) -> tuple[list[Outcome], list[dict]]:
    """``noise``: (snr_db, seed, babble clips): one car noise under the whole stream, gaps included, at
    that SNR against the clips' mean speech level. ``endpointing`` (a dict) receives the words the
    endpointer lost and its delays (audio clock, end of the word -> utterance closed)."""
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
    stream = np.concatenate(parts)
    if noise is not None:
        snr_db, seed, babble = noise
        level = float(np.sqrt(np.mean([speech_rms(c.load()) ** 2 for c in clips])))
        n = car_noise(stream.size, np.random.default_rng([seed, int(snr_db * 10) + 2000]), babble)
        stream = np.clip(stream + n * level * 10 ** (-snr_db / 20), -1, 1).astype(np.float32)
    heard_at: list[tuple[float, float, object]] = []
    closed: list[tuple[float, float, float]] = []  # (start_s, end_s, audio clock when closed)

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
                closed.append((utt.start_s, utt.end_s, self.stats.audio_s))
            super()._handle(utt)

    listener = NotingListener(
        ArraySource(stream, realtime=False),
        make_transcriber(threads=2),
        Recording(interpreter),
        InstructionQueue(),
        live_log=None,
    )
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
    if endpointing is not None:
        lost, delays = 0, []
        for a, b in spans:
            mine = [c for (s, e, c) in closed if s < b + 0.4 and e > a - 0.4]
            if not mine:
                lost += 1
            else:
                delays.append(max(min(mine) - b, 0.0))
        endpointing.update(
            {
                "words": len(spans),
                "lost": lost,
                "delay_ms_p50": round(1000 * float(np.median(delays)), 1) if delays else None,
                "delay_ms_p95": round(1000 * float(np.percentile(delays, 95)), 1) if delays else None,
            }
        )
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
        "command_right": sum(is_right(c, o) for c, o in cmd),
        "command_n": len(cmd),
        "false_triggers": sum(bool(o.commands) for _, o in non),
        "noncommand_n": len(non),
        "false_trigger_rate": sum(bool(o.commands) for _, o in non) / max(len(non), 1),
        "particle_triggers": sum(bool(o.commands) for _, o in par),
        "particle_n": len(par),
        "safety_inversions": sum(is_inversion(c, o) for c, o in zip(clips, outcomes)),
        "command_missed": sum(not o.commands for _, o in cmd),
        "stop_n": sum(c.expected == "stop" for c, _ in cmd),
        "stops_safe": sum(
            c.expected == "stop" and bool(o.commands) and o.commands[0] in ("stop", "slow_down") for c, o in cmd
        ),
        "command_wrong": sum(bool(o.commands) and not is_right(c, o) for c, o in cmd),
    }


def _row(name: str, s: dict) -> str:
    ep = s.get("endpointing") or {}
    ep_cell = (
        f"{ep['lost']}/{ep['words']} lost, {ep['delay_ms_p50']:.0f}/{ep['delay_ms_p95']:.0f} ms"
        if ep.get("delay_ms_p50") is not None
        else ""
    )
    return (
        f"| {name} | {100 * s['command_accuracy']:.1f}% ({s['command_right']}/{s['command_n']}) | "
        f"{s['stops_safe']}/{s['stop_n']} | "
        f"{100 * s['false_trigger_rate']:.1f}% ({s['false_triggers']}/{s['noncommand_n']}) | "
        f"{s['particle_triggers']}/{s['particle_n']} | {s['safety_inversions']} | {ep_cell} | {s['seconds']:.0f} |"
    )


def markdown(res: dict) -> str:
    lines = [
        "# Real speech through both paths (issues 12, 20)",
        "",
        f"Clips: {res['clips_dir']}, **{res['half']} half** of the speaker split ({res['n_clips']} clips, "
        f"{res['n_speakers']} speakers; `benchmarks/data/realspeech_split.toml`: settings are chosen on the "
        f"tune half, figures reported on the check half). Source: {ATTRIBUTION}.",
        "",
        f"Model: `{res['model']}`; front end: {res['front_end']}; noise: {res['noise']}; run {res['date']} on "
        f"{res['machine']}.",
        "",
        "| condition, path | command accuracy | stops -> stop/slow down | false triggers (non-command words) | "
        "bare particles (up/down/on/off) triggering | safety inversions | endpointer: words lost, delay p50/p95 "
        "| seconds |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for cond, paths in res["conditions"].items():
        for name, s in paths.items():
            lines.append(_row(f"{cond}, {name}", s))
    for name, s in res.get("synthetic", {}).items():
        lines.append(_row(f"clean, {name}, TTS voices ({', '.join(res['synthetic_voices'])})", s))
    lines += [
        "",
        "Targets (issue 20, check half): command accuracy >= 97% clean and >= 92% at 10 dB SNR, every "
        "stop gives stop or slow down, false triggers <= 2%, zero safety inversions. The rows with real "
        "voices are the figures that count; the TTS rows say the same words with synthetic voices.",
        "",
        "## Per clip",
        "",
    ]
    conds = list(res["conditions"])
    head = ["clip", "word", "expected"] + [f"{c}, {p}: heard -> command" for c in conds for p in res["conditions"][c]]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in res["clips"]:
        cells = [Path(row["file"]).name, row["word"], row["expected"] or "(none)"]
        for c in conds:
            for p in res["conditions"][c]:
                o = row[c][p]
                mark = "" if o["right"] else (" **INVERSION**" if o["inversion"] else " (wrong)")
                cells.append(f"{o['heard'] or '(nothing)'} -> {', '.join(o['commands']) or 'no command'}{mark}")
        lines.append("| " + " | ".join(c.replace("|", "/") for c in cells) + " |")
    return "\n".join(lines) + "\n"


def frontend_options():
    import corpus.speech.frontend as frontend

    return frontend.COMMAND_OPTIONS


def run_paths(names: list[str], clips: list[Clip], interpreter, noise=None) -> tuple[dict, dict, list]:
    """Every path on one set of clips: (summaries, outcomes per path, unmatched live instructions)."""
    summaries, outcomes, unmatched = {}, {}, []
    for name in names:
        t0 = time.perf_counter()
        ep: dict = {}
        if name == "transcribe":
            with tempfile.TemporaryDirectory(prefix="nli-realspeech-") as d:
                outcomes[name] = transcribe_path(clips, interpreter, Path(d))
        elif name == "live":
            outcomes[name], unmatched = live_path(clips, interpreter, noise, ep)
        else:
            raise SystemExit(f"--paths: unknown path {name!r} (transcribe, live)")
        summaries[name] = summarise(clips, outcomes[name]) | {"seconds": time.perf_counter() - t0}
        if ep:
            summaries[name]["endpointing"] = ep
    return summaries, outcomes, unmatched


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--clips", type=Path, default=DEFAULT_CLIPS, help="folder with manifest.jsonl (default: shared/realspeech)"
    )
    ap.add_argument(
        "--half",
        default="check",
        choices=["check", "tune", "all"],
        help="which half of the speaker split (benchmarks/data/realspeech_split.toml); default check",
    )
    ap.add_argument("--snr", default="", help="also in car noise at these SNRs, dB (comma-separated, e.g. 10,5)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the noise")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "real_speech")
    ap.add_argument("--model", default=None, help="classifier folder (default: the shipped model)")
    ap.add_argument("--paths", default="transcribe,live", help="comma-separated: transcribe, live")
    ap.add_argument(
        "--front-end",
        default="",
        help="ablation: change the front end's options, e.g. 'score_phrases_max_s=0,n_best=5' "
        "(corpus.speech.short_window.ShortWindowOptions fields; recorded in the report)",
    )
    ap.add_argument(
        "--synthetic-voices",
        default="espeak:en-us,espeak:en-us+f3,espeak:en-gb-x-rp+m1",
        help="TTS voices that also say every word, through the same paths ('' for none)",
    )
    args = ap.parse_args(argv)
    import platform

    from corpus.speech.frontend import describe_front_end
    from nli_taxonomy.atomic import atomic_write_text
    from nli_taxonomy.interpreter import Interpreter

    if args.front_end:
        import dataclasses

        import corpus.speech.frontend as frontend

        changes = {}
        for item in args.front_end.split(","):
            key, _, value = item.partition("=")
            kind = type(getattr(frontend.COMMAND_OPTIONS, key.strip(), None))
            if key.strip() not in {f.name for f in dataclasses.fields(frontend.COMMAND_OPTIONS)}:
                raise SystemExit(f"--front-end: {key!r} is not a ShortWindowOptions field")
            changes[key.strip()] = kind(value) if kind in (int, float) else value
        frontend.COMMAND_OPTIONS = dataclasses.replace(frontend.COMMAND_OPTIONS, **changes)
    try:
        snrs = [float(x) for x in args.snr.split(",") if x.strip()]
    except ValueError:
        raise SystemExit(f"--snr: expected numbers of dB separated by commas, got {args.snr!r}") from None
    all_clips = load_clips(args.clips)
    clips = select_half(all_clips, args.half)
    babble = [c.load() for c in all_clips if c.group == "noncommand" and c not in clips][:40] or [
        c.load() for c in all_clips if c.group == "noncommand"
    ][:40]
    names = [p.strip() for p in args.paths.split(",") if p.strip()]
    interpreter = Interpreter.from_pretrained(args.model, num_threads=2)
    res: dict = {
        "clips_dir": str(args.clips),
        "half": args.half,
        "n_clips": len(clips),
        "n_speakers": len({speaker_of(c.file) for c in clips}),
        "model": args.model or "shipped default",
        "front_end": describe_front_end(frontend_options()),
        "noise": (
            f"car cabin (brown + engine hum + babble of other speakers' clips), seed {args.seed}" if snrs else "none"
        ),
        "date": time.strftime("%Y-%m-%d %H:%M"),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
        "attribution": ATTRIBUTION,
        "conditions": {},
        "clips": [],
    }
    per_cond: dict[str, dict[str, list[Outcome]]] = {}
    for cond, snr in [("clean", None)] + [(f"{x:g} dB SNR", x) for x in snrs]:
        these = clips if snr is None else with_noise(clips, snr, args.seed, babble)
        summaries, outcomes, unmatched = run_paths(
            names, these, interpreter, None if snr is None else (snr, args.seed, babble)
        )
        res["conditions"][cond], per_cond[cond] = summaries, outcomes
        if snr is None:
            res["paths"], res["live_unmatched"] = summaries, unmatched  # the clean figures, as before issue 20
        for name, summ in summaries.items():
            print(cond, name, json.dumps(summ), flush=True)
    voices = [v.strip() for v in args.synthetic_voices.split(",") if v.strip()]
    if voices:
        synth = synthetic_clips(clips, voices)
        res["synthetic_voices"] = voices
        res["synthetic"], _, _ = run_paths(names, synth, interpreter)
        for name, summ in res["synthetic"].items():
            print(f"synthetic {name}", json.dumps(summ), flush=True)
    for i, c in enumerate(clips):
        row = {"file": str(c.file.relative_to(args.clips)), "word": c.word, "group": c.group, "expected": c.expected}
        for cond, outs in per_cond.items():
            row[cond] = {}
            for name, os_ in outs.items():
                o = os_[i]
                row[cond][name] = {
                    "heard": o.heard,
                    "commands": o.commands,
                    "reason": o.reason,
                    "right": is_right(c, o),
                    "inversion": is_inversion(c, o),
                }
        row.update(row["clean"])  # the clean outcome per path at the top level, as before issue 20
        res["clips"].append(row)
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out / "real_speech.json", json.dumps(res, indent=1))
    atomic_write_text(args.out / "real_speech.md", markdown(res))
    print(f"wrote {args.out / 'real_speech.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
