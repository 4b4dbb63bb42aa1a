"""Choose the acoustic safety margins and the phrase scoring on the tune half only (issue 20). Re-runnable.

Hears every clip of the **tune** half of ``shared/realspeech`` (``benchmarks/data/realspeech_split.toml``)
and the same words in synthetic voices, clean and in car noise (``bench_real_speech.car_noise``), once,
with the command front end (:func:`corpus.speech.frontend.load_front_end`); then replays the
interpreter over those readings for every candidate setting of ``[safety]``'s ``heard_near_nats``
(stop) and ``heard_support_nats`` (speed up), and reports command accuracy, stops kept safe, false
triggers and inversions per setting. The check half is never read.

    .venv/bin/python benchmarks/tune_heard_rules.py                 # writes benchmarks/results/real_speech/tuning.md
    .venv/bin/python benchmarks/tune_heard_rules.py --snr 10,5 --voices espeak:en-us,espeak:en-us+f3
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import bench_real_speech as bench  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--clips", type=Path, default=bench.DEFAULT_CLIPS)
    ap.add_argument("--snr", default="10,5", help="noise conditions besides clean (dB, comma-separated)")
    ap.add_argument(
        "--voices",
        default="espeak:en-us,espeak:en-us+f3,espeak:en-gb-x-rp+m1,espeak:en-us+m3",
        help="TTS voices that also say every word ('' for none)",
    )
    ap.add_argument("--near", default="0,1,1.5,2,2.5,3,4", help="heard_near_nats candidates for stop")
    ap.add_argument("--support", default="0,0.5,1,1.5,2", help="heard_support_nats candidates for speed_up")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "real_speech")
    args = ap.parse_args(argv)

    from corpus.speech.frontend import describe_front_end, load_front_end
    from nli_taxonomy.atomic import atomic_write_text
    from nli_taxonomy.interpreter import Interpreter

    all_clips = bench.load_clips(args.clips)
    tune = bench.select_half(all_clips, "tune")
    babble = [c.load() for c in all_clips if c.group == "noncommand" and c in tune][:40]
    voices = [v for v in args.voices.split(",") if v.strip()]
    sets = {"real": tune}
    if voices:
        sets["tts"] = bench.synthetic_clips(tune, voices)
    fe = load_front_end(cpu_threads=2)
    interp = Interpreter.from_pretrained(num_threads=2)
    heard: list[tuple[str, str, bench.Clip, object]] = []  # (set, condition, clip, Heard)
    t0 = time.perf_counter()
    for (name, clips), snr in itertools.product(sets.items(), [None] + [float(x) for x in args.snr.split(",") if x]):
        these = clips if snr is None else bench.with_noise(clips, snr, args.seed, babble)
        cond = "clean" if snr is None else f"{snr:g} dB"
        for c in these:
            heard.append((name, cond, c, fe.hear(c.load())))
        print(f"heard {name} {cond}: {len(these)} clips ({time.perf_counter() - t0:.0f} s)", flush=True)

    tax = interp.taxonomy
    rows = []
    for near, lead in itertools.product(
        [float(x) for x in args.near.split(",")], [float(x) for x in args.support.split(",")]
    ):
        safety = dict(tax.safety)
        safety["stop"] = replace(safety["stop"], heard_near_nats=near)
        safety["speed_up"] = replace(safety["speed_up"], heard_support_nats=lead)
        interp.taxonomy = replace(tax, safety=safety)
        per: dict[tuple[str, str], list] = {}
        for name, cond, c, h in heard:
            per.setdefault((name, cond), []).append((c, bench._outcome([interp.interpret_heard(h)])))
        for (name, cond), pairs in per.items():
            s = bench.summarise([c for c, _ in pairs], [o for _, o in pairs])
            rows.append({"near": near, "lead": lead, "set": name, "condition": cond} | s)
    interp.taxonomy = tax
    lines = [
        "# Tuning the acoustic safety margins (tune half only)",
        "",
        f"Clips: tune half of {args.clips} ({len(tune)} clips) + TTS voices {', '.join(voices) or '(none)'}; "
        f"front end: {describe_front_end()}; noise seed {args.seed}. Source: {bench.ATTRIBUTION}.",
        "",
        "| stop heard_near_nats | speed_up heard_support_nats | set | condition | command accuracy | stops safe | "
        "false triggers | particles | inversions |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['near']:g} | {r['lead']:g} | {r['set']} | {r['condition']} | "
            f"{100 * r['command_accuracy']:.1f}% ({r['command_right']}/{r['command_n']}) | "
            f"{r['stops_safe']}/{r['stop_n']} | {r['false_triggers']}/{r['noncommand_n']} | "
            f"{r['particle_triggers']}/{r['particle_n']} | {r['safety_inversions']} |"
        )
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out / "tuning.md", "\n".join(lines) + "\n")
    atomic_write_text(args.out / "tuning.json", json.dumps(rows, indent=1))
    print(f"wrote {args.out / 'tuning.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
