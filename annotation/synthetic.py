"""A small utterance dataset in the pipeline's format, for tests, demos and trying the app.

It writes what ``nli transcribe`` writes (``utterances.parquet`` with the columns of
:data:`corpus.schema.UTTERANCE_COLUMNS`, 16 kHz mono WAV slices and PNG thumbnails at paths
relative to the folder), with texts taken from the taxonomy's own examples, so it never
restates the labels. The ``labels`` column holds the example's subtype as the known answer.
"""

from __future__ import annotations

import json
import random
import wave
from pathlib import Path

import numpy as np

from nli_taxonomy.atomic import atomic_path
from nli_taxonomy.taxonomy import Taxonomy, load_taxonomy

SAMPLE_RATE = 16_000
_LEVELS = ("non_trained", "mid_trained", "trained", "autopilot")


def _write_wav(path: Path, seconds: float, seed: int) -> None:
    """A voice-like signal (a gliding harmonic tone under a syllable-rate envelope), 16-bit mono."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(seconds * SAMPLE_RATE)) / SAMPLE_RATE
    f0 = 140 + 40 * np.sin(2 * np.pi * 0.7 * t + rng.uniform(0, 6))
    phase = 2 * np.pi * np.cumsum(f0) / SAMPLE_RATE
    x = sum(np.sin(k * phase) / k for k in range(1, 5))
    env = 0.5 * (1 + np.sin(2 * np.pi * 4.0 * t + rng.uniform(0, 6))) * np.minimum(1, np.minimum(t, seconds - t) / 0.05)
    x = 0.25 * x * env + 0.01 * rng.standard_normal(t.size)
    pcm = (np.clip(x, -1, 1) * 32767).astype("<i2")
    with atomic_path(path) as tmp, wave.open(str(tmp), "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(SAMPLE_RATE)
        w.writeframes(pcm.tobytes())


def _write_png(path: Path, level: int, frame: int, seed: int) -> None:
    """A simple top-down 'road' frame: gray road, lane marks, a car whose offset depends on the seed."""
    from PIL import Image, ImageDraw

    rng = random.Random(seed)
    w, h = 320, 200
    img = Image.new("RGB", (w, h), (92, 140, 78))
    d = ImageDraw.Draw(img)
    d.rectangle([90, 0, 230, h], fill=(70, 72, 78))
    for y in range(-20 + (frame * 7) % 40, h, 40):
        d.rectangle([157, y, 163, y + 20], fill=(235, 235, 235))
    cx = 160 + rng.randint(-50, 50) * (3 - level) // 3
    d.rectangle([cx - 12, 130, cx + 12, 170], fill=(200, 40, 40))
    d.text((6, 6), f"{_LEVELS[level]}  frame {frame}", fill=(255, 255, 255))
    with atomic_path(path) as tmp:
        img.save(tmp)


def make_fixture_dataset(
    out_dir: str | Path,
    *,
    n_sessions: int = 2,
    per_session: int = 6,
    seed: int = 0,
    taxonomy: Taxonomy | None = None,
    save_hf: bool = False,
) -> Path:
    """Write a dataset folder with ``n_sessions * per_session`` utterances; returns the folder.

    >>> make_fixture_dataset("/tmp/fx", n_sessions=1, per_session=3).name  # doctest: +SKIP
    'fx'
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    tax = taxonomy or load_taxonomy()
    out = Path(out_dir)
    (out / "audio").mkdir(parents=True, exist_ok=True)
    (out / "frames").mkdir(parents=True, exist_ok=True)
    rng = random.Random(seed)
    by_text: dict[str, list[str]] = {}
    for s in tax.subtypes:  # an example listed under two subtypes (Stop + Causal) is multi-label
        for ex in s.examples:
            by_text.setdefault(ex, []).append(s.id)
    examples = list(by_text.items())
    rng.shuffle(examples)
    rows = []
    k = 0
    for si in range(n_sessions):
        session = f"s{si:02d}"
        level = si % len(_LEVELS)
        t = 2.0
        for ui in range(per_session):
            text, labels = examples[k % len(examples)]
            k += 1
            dur = 0.6 + 0.12 * len(text.split())
            uid = f"{session}-{ui:04d}"
            start_s, end_s = t, t + dur
            fps = 10
            rf = max(0, int((start_s - 0.3) * fps))
            audio_rel = f"audio/{uid}.wav"
            thumb_rel = f"frames/{uid}.png"
            _write_wav(out / audio_rel, dur, seed * 1000 + k)
            _write_png(out / thumb_rel, level, rf, seed * 1000 + k)
            rows.append(
                {
                    "session_id": session,
                    "utterance_id": uid,
                    "participant_id": f"p{si % 3}",
                    "training_level": _LEVELS[level],
                    "start_s": start_s,
                    "end_s": end_s,
                    "start_frame": int(start_s * fps),
                    "end_frame": int(end_s * fps),
                    "reaction_frame": rf,
                    "text": text,
                    "text_source": "timing pass",
                    "words": [
                        {
                            "word": w,
                            "start_s": start_s + j * dur / max(1, len(text.split())),
                            "end_s": start_s + (j + 1) * dur / max(1, len(text.split())),
                            "probability": 0.9,
                        }
                        for j, w in enumerate(text.split())
                    ],
                    "avg_confidence": 0.9,
                    "hypotheses": [{"text": text, "logprob": -0.1}],
                    "phrases_scored": False,
                    "stt_engine": "faster-whisper",
                    "stt_model": "fixture",
                    "audio_path": audio_rel,
                    "thumbnail_path": thumb_rel,
                    "video_path": "",
                    "labels": list(labels),
                    "label": tax.primary_label(labels),
                }
            )
            t = end_s + 1.0 + rng.random() * 2
    table = pa.Table.from_pylist(rows)
    with atomic_path(out / "utterances.parquet") as tmp:
        pq.write_table(table, tmp)
    (out / "fixture.json").write_text(
        json.dumps({"seed": seed, "n_sessions": n_sessions, "per_session": per_session}), encoding="utf-8"
    )
    if save_hf:
        import datasets

        datasets.Dataset.from_list(rows).save_to_disk(str(out / "hf"))
    return out
