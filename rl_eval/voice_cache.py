"""Voice-channel transcripts, computed once per (utterance, voice, STT engine) and cached as JSON.

The voice channel is TTS -> STT -> classifier. Synthesising and transcribing at every coach
remark would make RL runs crawl, and the result depends only on the utterance, the voice and the
engine, so :class:`VoiceTranscriptCache` computes each transcript once (``corpus.tts.synthesize`` ->
``corpus.speech.stt.load_transcriber(...).transcribe``) and keeps it in
``<cache_dir>/<voice>__<engine>__<front end>.json``.

The front end is what a microphone recording has and a bare TTS clip lacks: ``pad_s`` of silence
before and after the words (Whisper drops the first consonant of a clip that starts at its first
sample: "Stop" -> "Top", "slow" -> "so"), and optionally the STT's taxonomy prompt (``bias``, Whisper's
``initial_prompt`` in the coaching register, :func:`corpus.speech.stt.whisper_prompt`).
"""

from __future__ import annotations

import json
import logging
import os
import re
from pathlib import Path

log = logging.getLogger("rl_eval")

DEFAULT_CACHE = Path(os.environ.get("NLI_CACHE_DIR", Path.home() / ".cache" / "nli-coach")) / "voice"


def _default_voice() -> str:
    from corpus.tts import DEFAULT_VOICE, espeak_cli_available

    return DEFAULT_VOICE if espeak_cli_available() else "espeaklib:en-us"


STT_ENGINES = ("whisper-short", "faster-whisper", "vosk")
"""the STT engines a voice transcript can come from, named as everywhere in the toolkit"""


class VoiceTranscriptCache:
    def __init__(
        self,
        voice: str = "default",
        stt_engine: str = "faster-whisper",
        cache_dir: str | os.PathLike | None = None,
        pad_s: float = 0.5,
        bias: bool = True,
    ) -> None:
        if pad_s < 0:
            raise ValueError(f"VoiceTranscriptCache: pad_s must be >= 0, got {pad_s}")
        self.voice = _default_voice() if voice in ("default", "", None) else voice
        if stt_engine not in STT_ENGINES:
            raise ValueError(f"VoiceTranscriptCache: unknown STT engine {stt_engine!r}; expected one of {STT_ENGINES}")
        self.engine = stt_engine
        self.pad_s = float(pad_s)
        self.bias = bool(bias) and self.engine == "faster-whisper"  # the prompt is Whisper's; Vosk has none
        self.dir = Path(cache_dir) if cache_dir else DEFAULT_CACHE
        front = f"pad{self.pad_s:g}" + ("+prompt" if self.bias else "")
        if self.engine == "whisper-short":  # keyed by every option that changes what it hears
            from corpus.speech.frontend import front_end_key

            front += "+" + front_end_key(sep="+")
        safe = re.sub(r"[^A-Za-z0-9_.+-]", "_", f"{self.voice}__{self.engine}__{front}")
        self.path = self.dir / f"{safe}.json"
        self._data: dict[str, dict[str, str]] = {}
        if self.path.is_file():
            try:
                self._data = json.loads(self.path.read_text(encoding="utf-8"))
            except json.JSONDecodeError:
                log.warning("%s: corrupt voice cache, recomputing", self.path)

    @classmethod
    def for_coach(cls, cfg, cache_dir: str | os.PathLike | None = None) -> "VoiceTranscriptCache":
        """The cache a :class:`~rl_eval.coach.CoachConfig` describes (``cache_dir`` when it names none)."""
        return cls(cfg.voice, cfg.stt_engine, cfg.cache_dir or cache_dir, pad_s=cfg.stt_pad_s, bias=cfg.stt_prompt)

    def ensure(self, items: list[tuple[str, str]]) -> int:
        """Compute transcripts for the (id, text) pairs not cached yet; returns how many were computed."""
        todo = [(u, t) for u, t in items if self._data.get(u, {}).get("text") != t]
        if not todo:
            return 0
        import numpy as np

        from corpus.speech.audio import SAMPLE_RATE
        from corpus.speech.stt import load_transcriber
        from corpus.tts import synthesize

        if self.engine == "whisper-short":
            from corpus.speech.frontend import load_front_end

            stt = load_front_end()
        else:
            stt = load_transcriber(self.engine, bias=self.bias)
        silence = np.zeros(int(round(self.pad_s * SAMPLE_RATE)), np.float32)
        log.info(
            "voice channel: synthesising and transcribing %d utterances (%s, %s, %s)",
            len(todo),
            self.voice,
            self.engine,
            self.path.stem.rsplit("__", 1)[-1],
        )
        for uid, text in todo:
            try:
                audio = np.concatenate([silence, synthesize(text, voice=self.voice), silence])
                if self.engine == "whisper-short":
                    heard = stt.hear(audio)
                    hyp, readings = heard.text, [h.to_dict() for h in heard.hypotheses]
                else:
                    hyp, readings = " ".join(s.text.strip() for s in stt.transcribe(audio)).strip(), None
            except Exception as e:  # one bad utterance: record it as heard-nothing, keep going
                log.warning("voice channel: %s (%r) failed: %s", uid, text, e)
                hyp, readings = "", ([] if self.engine == "whisper-short" else None)
            self._data[uid] = {"text": text, "transcript": hyp}
            if readings is not None:
                self._data[uid]["hypotheses"] = readings
        from nli_taxonomy.atomic import atomic_write_text

        atomic_write_text(self.path, json.dumps(self._data, indent=1, ensure_ascii=False))
        return len(todo)

    @property
    def has_readings(self) -> bool:
        """Whether the engine keeps n-best readings (the command front end), not one transcript."""
        return self.engine == "whisper-short"

    def heard(self, uid: str, text: str):
        """The front end's readings of one utterance, as a :class:`~nli_taxonomy.heard.Heard`."""
        from nli_taxonomy.heard import Heard, Hypothesis

        self.get(uid, text)  # raises KeyError when not computed
        hyps = tuple(Hypothesis(h["text"], h["logprob"]) for h in self._data[uid].get("hypotheses", []))
        return Heard(hyps, engine="whisper-short")

    def get(self, uid: str, text: str) -> str:
        rec = self._data.get(uid)
        if rec is None or rec.get("text") != text:
            raise KeyError(f"voice cache {self.path}: no transcript for {uid!r}; call ensure() first")
        return rec["transcript"]
