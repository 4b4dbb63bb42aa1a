"""The session -> utterances job behind ``nli transcribe``.

Per session (one worker process each, in parallel):
load audio (any container, 16 kHz mono) -> video frame times -> audio/video offset (``--offset``,
the manifest, or the sync tone) -> Silero speech regions -> speech-to-text of the regions packed
into <= 28 s windows (one Whisper encoder pass per window, not per utterance) -> words mapped back to
the recording -> long regions split at word pauses -> frames (real timestamps, reaction lag) ->
audio slices, thumbnails, SRT/WebVTT, ``utterances.jsonl``.

Each session is built in a temporary folder and renamed into ``OUT/sessions/<id>`` when complete, so a
crash never leaves half a session. A failing session is reported in ``OUT/failures.json`` and the
others go on.

**Resume.** A finished session records what made it in its ``session.json`` (``fingerprint``): the
sha256 of every input file's bytes (streamed; with the file's path, size and mtime, so a re-run hashes
a file again only when its path, size or mtime changed), the manifest metadata that reaches the rows
(participant, training level, offset) and :meth:`TranscribeConfig.output_settings` (every setting that
changes the output; ``workers``/``cpu_threads`` only change the speed). A re-run skips a session only
when all of it matches. Other settings than those of the finished sessions refuse the run up front
(:class:`SettingsConflict`: nothing is touched); a session whose input or metadata changed -- or a
*different* recording with the same session id, e.g. ``other/good.wav`` after ``good.wav`` -- fails
by name and is not transcribed. ``--overwrite`` redoes the run's sessions. ``OUT/transcribe_config.json``
is rewritten after every finished session from these records, so it never claims settings that did
not produce the data (``sessions_with_other_settings`` lists any that differ, ``partial`` says whether
the run is complete).

**Stopping.** Ctrl-C or SIGTERM cancels the queued sessions, stops the workers, removes their
half-built folders and writes the dataset, ``failures.json`` and ``summary.json`` (``partial: true``)
for what is finished; :class:`PipelineInterrupted` is raised (the CLI exits 130 and says how to resume:
run the same command again). Workers die with the main process even on ``kill -9`` (Linux
``PR_SET_PDEATHSIG``, and a parent-pid watchdog thread everywhere), and one ``OUT`` has one writer at a
time (a lock file), so nothing races a re-run.

Nothing non-finite reaches a JSON file: options are validated, and every JSON/JSONL the job writes is
written with ``allow_nan=False`` (a NaN is an error naming the session and field).
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import shutil
import signal
import tempfile
import threading
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Protocol

import numpy as np

from corpus.align import DEFAULT_REACTION_LAG_S, NO_VIDEO, align_to_frames
from corpus.speech.audio import SAMPLE_RATE, AudioError, load_audio, write_wav
from corpus.export import to_srt, to_vtt, write_dataset
from corpus.rows import HypothesisRecord, UtteranceRow, WordRecord
from corpus.session import Manifest, Session, is_session_id
from corpus.speech.stt import Segment, Transcriber, Word, load_transcriber
from corpus.sync import SyncResult, detect_sync_tone
from corpus.speech.vad import SileroVad, SpeechRegion, VadOptions, refine_to_energy, split_at_word_pauses
from nli_taxonomy.atomic import atomic_write_text
from nli_taxonomy.config_base import ConfigBase
from nli_taxonomy.processes import die_with_parent

log = logging.getLogger("corpus")

SILENCE_PEAK = 1e-3
"""A recording whose absolute peak stays below this (-60 dBFS) is treated as silent."""


class NoSpeechError(ValueError):
    """A session's recording is silent or the VAD found no speech in it."""


class PipelineError(ValueError):
    """The run cannot start; nothing was written."""


class OutputFolderError(PipelineError):
    """``OUT`` is a file, cannot be created or written, or another run is writing it."""


class SettingsConflict(PipelineError):
    """``OUT`` holds finished sessions made with other settings than this run's."""


class PipelineInterrupted(KeyboardInterrupt):
    """The run was stopped (Ctrl-C, SIGTERM) after writing the finished part; re-run to resume."""

    def __init__(self, results: list["SessionResult"], signum: int = signal.SIGINT) -> None:
        super().__init__(f"interrupted by signal {signum}")
        self.results = results
        self.signum = int(signum)


@dataclass(frozen=True)
class TranscribeConfig(ConfigBase):
    """Everything ``nli transcribe`` can be told; written to ``OUT/transcribe_config.json``."""

    stt_engine: str = "faster-whisper"
    """Speech-to-text engine: faster-whisper | vosk."""
    stt_model: str | None = None
    """Model folder or name (default: bundled tiny.en for faster-whisper; $NLI_VOSK_MODEL for vosk)."""
    bias: bool = False
    """Bias recognition towards the taxonomy vocabulary (Whisper initial prompt). Off by default: on the
    synthetic sessions the prompt raised tiny.en's WER (it makes the model skip or rewrite speech)."""
    vosk_grammar: bool = False
    """Vosk: restrict recognition to the taxonomy's words (needs a model with a dynamic graph)."""
    beam_size: int = 1
    """Whisper beam width (1 = greedy)."""
    cpu_threads: int = 1
    """CTranslate2 threads per worker."""
    workers: int = 2
    """Parallel worker processes (one session each)."""
    vad: VadOptions = field(default_factory=VadOptions)
    """Segmentation options."""
    reaction_lag_s: float = DEFAULT_REACTION_LAG_S
    """Reaction frame = the frame shown this long before the utterance starts."""
    offset_s: float | None = None
    """Override every session's audio/video offset (seconds; audio-clock time of video t=0)."""
    sync_search_s: float = 15.0
    """Search the first N seconds of audio for the sync tone."""
    stt_pad_ms: int = 150
    """Extra audio each side of a region given to the recogniser (context; not in the boundaries)."""
    window_s: float = 28.0
    """Regions are packed into windows of at most this much audio per recogniser call."""
    thumbnails: bool = True
    """Save a JPEG of each utterance's reaction frame."""
    command_front_end: bool = True
    """Re-hear every utterance of up to ``corpus.speech.frontend.COMMAND_MAX_S`` with the shared command front end
    (the one ``nli live`` and the voice channel use): its readings, scored, go in ``hypotheses``, so
    ``nli corpus predict`` gives the same answer as live (issues 12, 20). ``words`` keep the timing
    pass's words and times; ``text`` follows ``text_from``."""
    text_from: str = "timing"
    """``timing``: ``text`` is the timing pass's transcript (the recogniser over the VAD region);
    ``best``: the reading the front end's recogniser scores highest, where it scored both (issue 20
    measured both on ``nli corpus demo``: see ``corpus/speech/frontend.py``)."""

    def validate(self) -> None:
        for name in ("reaction_lag_s", "offset_s", "sync_search_s", "window_s"):  # NaN passes every comparison
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)):
                raise ValueError(f"{name} must be a finite number, got {v!r}")
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")
        if self.text_from not in ("timing", "best"):
            raise ValueError(f"text_from must be 'timing' or 'best', got {self.text_from!r}")
        if self.beam_size < 1:
            raise ValueError(f"beam_size must be >= 1, got {self.beam_size}")
        if self.cpu_threads < 0:
            raise ValueError(f"cpu_threads must be >= 0, got {self.cpu_threads}")
        if self.stt_pad_ms < 0:
            raise ValueError(f"stt_pad_ms must be >= 0, got {self.stt_pad_ms}")
        if self.reaction_lag_s < 0:
            raise ValueError(f"reaction_lag_s must be >= 0, got {self.reaction_lag_s}")
        if self.sync_search_s <= 0:
            raise ValueError(f"sync_search_s must be > 0, got {self.sync_search_s}")
        if not 1.0 <= self.window_s <= 30.0:
            raise ValueError(f"window_s must be in [1, 30] (Whisper's window), got {self.window_s}")

    def output_settings(self) -> dict:
        """The settings that change what a session's output holds (the resume key, with the input's content):
        all fields but :data:`SPEED_ONLY`, plus the command front end's decoding options when it is on."""
        d = {k: v for k, v in self.to_dict().items() if k not in SPEED_ONLY}
        d["front_end"] = _front_end_key() if self.command_front_end else None
        folder = self.model_folder()
        if folder is not None:  # a retrained model in the same folder is another model: its bytes are the key
            d["stt_model_sha256"] = folder_digest(folder)
        return d

    def model_folder(self) -> Path | None:
        """The local speech-to-text model folder this config reads (``None``: the bundled model or a model name)."""
        ref = self.stt_model
        if ref is None and self.stt_engine == "vosk":
            ref = os.environ.get("NLI_VOSK_MODEL")
        if not ref:
            return None
        p = Path(ref).expanduser()
        return p.resolve() if p.is_dir() else None


SPEED_ONLY = ("workers", "cpu_threads")
""":class:`TranscribeConfig` fields that change how fast a session is done, not what it gives."""

_DIGESTS: dict[tuple, str] = {}


def folder_digest(folder: Path) -> str:
    """sha256 over every file of ``folder`` (relative path and bytes, in path order). Cached by the files'
    paths, sizes and mtimes, so the many calls of one run read a model folder once."""
    files = sorted(p for p in folder.rglob("*") if p.is_file())
    stats = tuple((str(p.relative_to(folder)), st.st_size, st.st_mtime_ns) for p in files for st in (p.stat(),))
    key = (str(folder), stats)
    if key not in _DIGESTS:
        h = hashlib.sha256()
        for p, (rel, size, _) in zip(files, stats):
            h.update(f"{rel}\0{size}\0{sha256_file(p)}\n".encode())
        _DIGESTS[key] = h.hexdigest()
    return _DIGESTS[key]


def _front_end_key() -> str:
    from corpus.speech.frontend import COMMAND_MAX_S, CONTEXT_AFTER_S, CONTEXT_BEFORE_S, front_end_key

    return f"{front_end_key()}:max{COMMAND_MAX_S:g}:ctx{CONTEXT_BEFORE_S:g}/{CONTEXT_AFTER_S:g}"


@dataclass
class SessionResult:
    session_id: str
    status: str  # done | skipped | failed | not_run (the run was interrupted first)
    n_utterances: int = 0
    audio_s: float = 0.0
    seconds: float = 0.0
    error: str = ""


# --------------------------------------------------------------------------- pure steps (tested)
def pack_regions(
    regions: list[SpeechRegion], total_s: float, pad_s: float, window_s: float, gap_s: float = 0.3
) -> list[list[tuple[int, float, float]]]:
    """Group regions into recogniser windows: lists of ``(region index, slice start, slice end)`` on the
    audio clock, each window's slices plus gaps at most ``window_s`` long (a longer region is cut)."""
    windows: list[list[tuple[int, float, float]]] = []
    cur: list[tuple[int, float, float]] = []
    used = 0.0
    for k, r in enumerate(regions):
        a, b = max(r.start_s - pad_s, 0.0), min(r.end_s + pad_s, total_s)
        while b - a > window_s:  # a monologue longer than a window: cut it
            if cur:
                windows.append(cur)
                cur, used = [], 0.0
            windows.append([(k, a, a + window_s)])
            a += window_s
        need = (b - a) + (gap_s if cur else 0.0)
        if cur and used + need > window_s:
            windows.append(cur)
            cur, used, need = [], 0.0, b - a
        cur.append((k, a, b))
        used += need
    if cur:
        windows.append(cur)
    return windows


def transcribe_regions(
    audio: np.ndarray,
    regions: list[SpeechRegion],
    stt: Transcriber,
    *,
    pad_s: float,
    window_s: float,
    gap_s: float = 0.3,
) -> list[list[Word]]:
    """Words of each region (audio-clock times), from one recogniser call per packed window."""
    per_region: list[list[Word]] = [[] for _ in regions]
    total_s = len(audio) / SAMPLE_RATE
    gap = np.zeros(int(gap_s * SAMPLE_RATE), np.float32)
    for window in pack_regions(regions, total_s, pad_s, window_s, gap_s):
        parts, placed, t = [], [], 0.0  # placed: (region, concat start, concat end, audio start)
        for j, (k, a, b) in enumerate(window):
            if j:
                parts.append(gap)
                t += gap_s
            seg = audio[int(a * SAMPLE_RATE) : int(b * SAMPLE_RATE)]
            parts.append(seg)
            placed.append((k, t, t + len(seg) / SAMPLE_RATE, a))
            t += len(seg) / SAMPLE_RATE
        segments: list[Segment] = stt.transcribe(np.concatenate(parts))
        for w in (w for s in segments for w in s.words):
            mid = 0.5 * (w.start_s + w.end_s)
            k, c0, c1, a = min(
                placed, key=lambda p: 0.0 if p[1] <= mid <= p[2] else min(abs(mid - p[1]), abs(mid - p[2]))
            )
            s = a + min(max(w.start_s, c0), c1) - c0
            e = a + min(max(w.end_s, c0), c1) - c0
            per_region[k].append(Word(w.word, s, max(e, s), w.probability))
    # Whisper sometimes drops a short exclamation ("Awesome!") inside a packed window: give each region
    # that came back empty one more, solo, pass (rare, so the extra encoder passes cost little)
    for k, r in enumerate(regions):
        if not per_region[k] and r.duration_s >= 0.25:
            a = max(r.start_s - pad_s, 0.0)
            seg = audio[int(a * SAMPLE_RATE) : int(min(r.end_s + pad_s, total_s) * SAMPLE_RATE)]
            c1 = len(seg) / SAMPLE_RATE
            for w in (w for s in stt.transcribe(seg) for w in s.words):
                st = a + min(max(w.start_s, 0.0), c1)
                per_region[k].append(Word(w.word, st, max(a + min(max(w.end_s, 0.0), c1), st), w.probability))
    for ws in per_region:
        ws.sort(key=lambda w: w.start_s)
    return per_region


def region_utterances(
    region: SpeechRegion, words: list[Word], vad: VadOptions
) -> list[tuple[float, float, list[Word]]]:
    """``(start_s, end_s, words)`` per utterance of one region; a region without words gives none.

    A whole region keeps the VAD's boundaries (more precise than Whisper's word times); where a long region
    is split, the cut points come from the words, padded like the VAD pads.
    """
    if not words:
        return []
    pieces = split_at_word_pauses(words, vad.max_utterance_s, vad.min_word_pause_ms)
    pad = vad.speech_pad_ms / 1000.0
    out = []
    for i, ws in enumerate(pieces):
        s = region.start_s if i == 0 else max(ws[0].start_s - pad, out[-1][1])
        e = region.end_s if i == len(pieces) - 1 else min(ws[-1].end_s + pad, region.end_s)
        e = max(e, s)
        # Whisper's word times are +-100 ms; keep them inside their utterance so every consumer can rely on it
        ws = [Word(w.word, min(max(w.start_s, s), e), min(max(w.end_s, s), e), w.probability) for w in ws]
        out.append((s, e, ws))
    return out


def join_words(words: list[Word]) -> str:
    return " ".join(w.word for w in words).strip()


# --------------------------------------------------------------------------- one session
_WORKER: dict = {}


def _models(config: TranscribeConfig):
    key = (config.stt_engine, config.stt_model, config.bias, config.beam_size, config.cpu_threads, config.vosk_grammar)
    if _WORKER.get("key") != key:
        _WORKER["stt"] = load_transcriber(
            config.stt_engine,
            config.stt_model,
            bias=config.bias,
            cpu_threads=config.cpu_threads,
            beam_size=config.beam_size,
            vosk_grammar_words=config.vosk_grammar,
        )
        _WORKER["vad"] = _WORKER.get("vad") or SileroVad()
        _WORKER["key"] = key
    if config.command_front_end and "front_end" not in _WORKER:
        from corpus.speech.frontend import load_front_end

        _WORKER["front_end"] = load_front_end(cpu_threads=config.cpu_threads)
    return _WORKER["vad"], _WORKER["stt"]


def hear_command(audio: np.ndarray, start_s: float, end_s: float, config: TranscribeConfig, timing_text: str = ""):
    """The command front end's :class:`~nli_taxonomy.heard.Heard` for a short utterance, else ``None``
    (the timing pass's transcript is scored with its readings)."""
    from corpus.speech.frontend import COMMAND_MAX_S, CONTEXT_AFTER_S, CONTEXT_BEFORE_S

    if not config.command_front_end or end_s - start_s > COMMAND_MAX_S:
        return None
    a = max(int((start_s - CONTEXT_BEFORE_S) * SAMPLE_RATE), 0)
    heard = _WORKER["front_end"].hear(
        audio[a : int((end_s + CONTEXT_AFTER_S) * SAMPLE_RATE)], also=[timing_text] if timing_text else []
    )
    return heard if heard.hypotheses else None


def row_text(heard, timing_text: str, config: TranscribeConfig) -> tuple[str, str]:
    """The row's ``text`` and which reading it is (``text_source``).

    ``text_from="timing"``: the timing pass's transcript, always (the front end's readings are in
    ``hypotheses``). ``"best"``: the reading the recogniser itself scores highest, when the front end
    scored the timing pass's transcript with its readings (short utterances), else the timing pass's.
    """
    if (
        config.text_from == "best"
        and heard is not None
        and any(h.source == "timing" or h.text == timing_text for h in heard.hypotheses)
    ):
        best = heard.hypotheses[0]
        if best.source != "phrase":
            return best.text, "timing pass" if best.text == timing_text else "front end"
    return timing_text, "timing pass"


def resolve_offset(session: Session, audio: np.ndarray, has_video: bool, config: TranscribeConfig) -> SyncResult:
    """``--offset`` beats the manifest beats the sync tone; with none of them the offset is assumed 0."""
    tone = detect_sync_tone(audio, SAMPLE_RATE, search_s=config.sync_search_s)
    if config.offset_s is not None:
        return SyncResult(config.offset_s, "cli", 1.0, tone.tone_end_s if tone else None)
    if session.offset_s is not None:
        return SyncResult(session.offset_s, "manifest", 1.0, tone.tone_end_s if tone else None)
    if tone is not None:
        return tone
    if has_video:
        log.warning(
            "session %s: no sync tone found in the first %.0f s and no offset given: assuming the audio "
            "and video start together (offset 0); pass --offset to set it",
            session.session_id,
            config.sync_search_s,
        )
    return SyncResult(0.0, "assumed" if has_video else "audio_only", 0.0)


# --------------------------------------------------------------------------- strict JSON
def _first_non_finite(obj: Any, path: str = "") -> str | None:
    if isinstance(obj, float) and not math.isfinite(obj):
        return f"{path or 'value'} is {obj}"
    if isinstance(obj, dict):
        items = ((f"{path}.{k}" if path else str(k), v) for k, v in obj.items())
    elif isinstance(obj, (list, tuple)):
        items = ((f"{path}[{i}]", v) for i, v in enumerate(obj))
    else:
        return None
    for p, v in items:
        found = _first_non_finite(v, p)
        if found:
            return found
    return None


def dumps_strict(obj: Any, where: str, **kw) -> str:
    """``json.dumps`` that refuses NaN/Infinity (which strict JSON readers reject), naming ``where`` and the field."""
    try:
        return json.dumps(obj, allow_nan=False, **kw)
    except ValueError:
        bad = _first_non_finite(obj)
        if bad is None:
            raise
        raise ValueError(f"{where}: {bad}, not a finite number (JSON cannot hold it)") from None


# --------------------------------------------------------------------------- what made a session
HASH_CHUNK = 1 << 20


def sha256_file(path: str | os.PathLike) -> str:
    """sha256 of a file's bytes, streamed in 1 MiB chunks (about 1 GB/s: a small share of transcribing it)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(HASH_CHUNK), b""):
            h.update(block)
    return h.hexdigest()


def file_record(path: str | os.PathLike, known: dict | None = None) -> dict:
    """``{path, size, mtime_ns, sha256}`` of an input file. The hash of ``known`` (an earlier record) is reused
    when path, size and mtime are unchanged, so resuming a large batch does not re-read every recording."""
    p = Path(path)
    st = p.stat()
    rec: dict = {"path": str(p), "size": st.st_size, "mtime_ns": st.st_mtime_ns}
    if known and known.get("sha256") and all(known.get(k) == rec[k] for k in ("path", "size", "mtime_ns")):
        rec["sha256"] = known["sha256"]
    else:
        rec["sha256"] = sha256_file(p)
    return rec


def session_entry(session: Session) -> dict:
    """The manifest metadata that reaches a session's rows."""
    return {
        "participant_id": session.participant_id,
        "training_level": session.training_level,
        "offset_s": session.offset_s,
    }


def input_records(session: Session, known: dict | None = None) -> dict:
    """``{"audio": file_record, "video": file_record}`` (no ``video`` for an audio-only session)."""
    known = known or {}
    inputs = {"audio": file_record(session.audio_path, known.get("audio"))}
    if session.video_path is not None:
        inputs["video"] = (
            inputs["audio"]
            if session.video_path == session.audio_path
            else file_record(session.video_path, known.get("video"))
        )
    return inputs


def session_fingerprint(session: Session, config: TranscribeConfig, inputs: dict | None = None) -> dict:
    """What a session's output is made from: its inputs' content, its metadata, the output settings."""
    return {
        "inputs": inputs if inputs is not None else input_records(session),
        "entry": session_entry(session),
        "settings": config.output_settings(),
    }


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def settings_diff(old: Any, new: dict) -> list[str]:
    """``["beam_size: 1 there, 3 now", ...]``: how a finished session's settings differ from ``new``."""
    if not isinstance(old, dict):
        return ["settings: not recorded (the session was written by an older nli transcribe)"]
    fo, fn = _flat(old), _flat(new)
    missing = object()
    return [
        f"{k}: {json.dumps(fo[k]) if k in fo else '(not recorded)'} there, "
        f"{json.dumps(fn[k]) if k in fn else '(none)'} now"
        for k in sorted(set(fo) | set(fn))
        if fo.get(k, missing) != fn.get(k, missing)
    ]


def _describe(rec: dict | None) -> str:
    if not rec:
        return "none"
    return f"{rec.get('path')} (sha256 {str(rec.get('sha256'))[:12]}..., {rec.get('size')} bytes)"


def input_conflict(out: Path, info: dict, session: Session) -> str | None:
    """Why the finished ``OUT/sessions/<id>`` was not made from ``session``'s input and metadata (``None``: it was)."""
    fp = info.get("fingerprint") or {}
    old_inputs = fp.get("inputs") or {}
    inputs = input_records(session, known=old_inputs)
    problems = []
    for role in ("audio", "video"):
        a, b = old_inputs.get(role), inputs.get(role)
        if (a or {}).get("sha256") != (b or {}).get("sha256"):
            problems.append(
                f"its {role} is a different recording: {_describe(a)} when it was transcribed, {_describe(b)} now"
            )
    a, b = old_inputs.get("video"), inputs.get("video")
    if a and b and a.get("sha256") == b.get("sha256") and a.get("path") != b.get("path"):
        problems.append(
            f"its video is {b.get('path')} now, {a.get('path')} when it was transcribed (the rows "
            "name the video they were aligned to)"
        )
    old_entry = fp.get("entry") or {}
    for k, v in session_entry(session).items():
        if k not in old_entry or old_entry[k] != v:
            problems.append(f"{k} {json.dumps(old_entry.get(k))} when it was transcribed, {json.dumps(v)} now")
    if not problems:
        return None
    return (
        f"{out / 'sessions' / session.session_id} was transcribed from other input than session "
        f"{session.session_id!r} of this run: {'; '.join(problems)}. Not transcribed: use --overwrite to redo "
        f"it, give this input another session id (its session_id in a manifest; a bare file's name), or use a "
        f"new output folder (-o)"
    )


def scan_finished(out: Path) -> dict[str, dict]:
    """``{session_id: session.json}`` of every finished session under ``OUT/sessions``."""
    found: dict[str, dict] = {}
    d = out / "sessions"
    if not d.is_dir():
        return found
    for p in sorted(d.iterdir()):
        f = p / "session.json"
        if p.name.startswith(".") or not f.is_file():
            continue
        try:
            found[p.name] = json.loads(f.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            found[p.name] = {}  # unreadable: its settings are unknown, so it is never taken as matching
    return found


def _names(ids: list[str], n: int = 6) -> str:
    return ", ".join(ids[:n]) + (f" and {len(ids) - n} more" if len(ids) > n else "")


def check_settings(
    out: Path, finished: dict[str, dict], manifest: Manifest, config: TranscribeConfig, overwrite: bool
) -> None:
    """Refuse (:class:`SettingsConflict`) a run whose output settings differ from finished sessions it would keep."""
    current = config.output_settings()
    redo = {s.session_id for s in manifest.sessions} if overwrite else set()
    groups: dict[tuple[str, ...], list[str]] = {}
    for sid, info in finished.items():
        if sid in redo:
            continue
        diff = settings_diff((info.get("fingerprint") or {}).get("settings"), current)
        if diff:
            groups.setdefault(tuple(diff), []).append(sid)
    if not groups:
        return
    ids = sorted(sid for g in groups.values() for sid in g)
    lines = [
        f"{out} holds {len(ids)} finished session(s) transcribed with other settings than this run's; "
        "nothing was changed:"
    ]
    for diff, sids in groups.items():
        lines.append(f"  session(s) {_names(sorted(sids))}:")
        lines += [f"    {d}" for d in diff]
    if overwrite:
        lines.append(
            f"These sessions are not in this run, so --overwrite cannot redo them: use a new output folder "
            f"(-o), or remove {out / 'sessions'}/<id> for each."
        )
    else:
        lines.append(
            "Use --overwrite to redo the run's sessions with the new settings, or a new output folder (-o) "
            "to keep both."
        )
    raise SettingsConflict("\n".join(lines))


class ConfigRecord:
    """``OUT/transcribe_config.json``: the run's config and the settings that made the finished sessions.

    Rewritten after every finished session, from the per-session records, so it never claims settings
    that did not produce the data: finished sessions made with other settings (only possible while an
    ``--overwrite`` run with new settings is redoing them, or after one was stopped) are listed under
    ``sessions_with_other_settings``; ``partial`` is true until a run ends without being interrupted.
    """

    def __init__(self, out: Path, manifest: Manifest, config: TranscribeConfig, finished: dict[str, dict]) -> None:
        self.path = out / "transcribe_config.json"
        self.config = config
        self.current = config.output_settings()
        self.manifest = str(manifest.path) if manifest.path else None
        self.settings_of = {sid: (info.get("fingerprint") or {}).get("settings") for sid, info in finished.items()}

    def finished(self, session_id: str) -> None:
        self.settings_of[session_id] = self.current
        self.write(partial=True)

    def write(self, partial: bool) -> None:
        doc: dict = {
            "config": self.config.to_dict(),
            "output_settings": self.current,
            "manifest": self.manifest,
            "partial": partial,
            "n_finished_sessions": len(self.settings_of),
        }
        other = {sid: settings_diff(s, self.current) for sid, s in sorted(self.settings_of.items())}
        other = {sid: d for sid, d in other.items() if d}
        if other:
            doc["sessions_with_other_settings"] = other
        atomic_write_text(self.path, dumps_strict(doc, str(self.path), indent=2))


# --------------------------------------------------------------------------- the output folder
def prepare_output(out: Path) -> None:
    """Create ``OUT`` (and ``OUT/sessions``) and check it is writable, or raise :class:`OutputFolderError`."""
    if out.exists() and not out.is_dir():
        raise OutputFolderError(f"{out}: is a file, not a folder")
    try:
        (out / "sessions").mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=out, prefix=".write-probe-")
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        where = f" ({e.filename})" if e.filename and str(e.filename) != str(out) else ""
        raise OutputFolderError(f"{out}: cannot create or write the output folder: {e.strerror or e}{where}") from None


@contextmanager
def output_lock(out: Path) -> Iterator[None]:
    """One writer per ``OUT`` at a time (``OUT/.transcribe.lock``, released by the OS even on kill -9; the
    lock ``nli rl compare`` takes too: :func:`nli_taxonomy.outdir.folder_lock`)."""
    from nli_taxonomy.outdir import FolderBusyError, folder_lock

    lock = folder_lock(out, ".transcribe.lock", "nli transcribe")
    try:
        lock.__enter__()
    except FolderBusyError as e:
        raise OutputFolderError(str(e)) from None
    try:
        yield
    finally:
        lock.__exit__(None, None, None)


def clean_stale(out: Path) -> None:
    """Remove what a stopped or killed run left half-written (under the lock, so none of it is live)."""
    for p in (out / "sessions").glob(".*"):
        if p.is_dir() and (p.name.endswith(".tmp") or ".old." in p.name):
            shutil.rmtree(p, ignore_errors=True)
    for p in out.glob(".hf-*.tmp"):
        shutil.rmtree(p, ignore_errors=True)
    for p in list(out.glob(".*.tmp.*")) + list((out / "sessions").glob(".*.tmp.*")):
        if p.is_file():
            p.unlink(missing_ok=True)


def install_session(tmp: Path, final: Path) -> None:
    """Move a complete session folder into place; an old one (``--overwrite``) is swapped out only now.

    ``final`` must be a session folder beside ``tmp`` (``OUT/sessions/<id>``): a path that is not -- ``sessions/.``
    is ``sessions`` itself -- would swap out every other session, so it is refused before anything moves."""
    if final.parent != tmp.parent or not is_session_id(final.name):
        raise ValueError(
            f"{final}: not a session folder of {tmp.parent} (session id {final.name!r}); nothing was moved"
        )
    if final.exists():
        trash = final.with_name(f".{final.name}.old.{os.getpid()}")
        os.replace(final, trash)
        os.replace(tmp, final)
        shutil.rmtree(trash, ignore_errors=True)
    else:
        os.replace(tmp, final)


def _tmp_dir(out: Path, session_id: str) -> Path:
    return out / "sessions" / f".{session_id}.{os.getpid()}.tmp"


# --------------------------------------------------------------------------- one session
def process_session(
    session: Session,
    out_dir: str | os.PathLike,
    config: TranscribeConfig,
    *,
    fingerprint: dict | None = None,
    audio_file: str | os.PathLike | None = None,
    video_file: str | os.PathLike | None = None,
) -> SessionResult:
    """Transcribe and align one session into ``OUT/sessions/<id>`` (atomically). Raises on bad input.

    numpy's BLAS runs on one thread throughout (:mod:`corpus.speech.threads`), so the rows are the same
    bits locally, on Ray and under any ``OMP_NUM_THREADS`` (issue 21)."""
    from corpus.speech.threads import one_blas_thread

    with one_blas_thread():
        return _process_session(
            session, out_dir, config, fingerprint=fingerprint, audio_file=audio_file, video_file=video_file
        )


def _process_session(
    session: Session,
    out_dir: str | os.PathLike,
    config: TranscribeConfig,
    *,
    fingerprint: dict | None = None,
    audio_file: str | os.PathLike | None = None,
    video_file: str | os.PathLike | None = None,
) -> SessionResult:
    """:func:`process_session`'s work.

    ``audio_file``/``video_file`` read the media from elsewhere (a Ray worker's local copy) while the rows and
    records name the session's own paths; ``fingerprint`` is then the record of those bytes.
    """
    from corpus.video import read_frame_times, save_frames

    t0 = time.perf_counter()
    out = Path(out_dir)
    final = out / "sessions" / session.session_id
    tmp = _tmp_dir(out, session.session_id)
    if tmp.exists():
        shutil.rmtree(tmp)
    fp = fingerprint or session_fingerprint(session, config)  # the bytes about to be read
    audio_src = Path(audio_file) if audio_file is not None else session.audio_path
    video_src = None
    if session.video_path is not None:
        video_src = Path(video_file) if video_file is not None else session.video_path
    audio = load_audio(audio_src)
    audio_s = len(audio) / SAMPLE_RATE
    frame_times = read_frame_times(video_src) if video_src is not None else None
    sync = resolve_offset(session, audio, frame_times is not None, config)
    speech = audio
    if sync.tone_end_s is not None:  # the beep is not speech: mute it before VAD/STT
        speech = audio.copy()
        a = max(int((sync.tone_end_s - 0.3) * SAMPLE_RATE), 0)
        speech[a : int((sync.tone_end_s + 0.05) * SAMPLE_RATE)] = 0.0
    if float(np.max(np.abs(speech))) < SILENCE_PEAK:
        raise NoSpeechError(f"{session.audio_path}: the recording is silent (peak < -60 dBFS)")
    t_load = time.perf_counter()
    vad, stt = _models(config)  # once per worker process (bad input fails before it); timed apart
    load_s = time.perf_counter() - t_load
    t0 += load_s  # the session's own time excludes the one-off model load
    t_vad = time.perf_counter()
    regions = vad.regions(speech, config.vad)
    # the recogniser gets the VAD's (generous) regions; the utterance boundaries the tightened ones
    bounds = refine_to_energy(speech, regions, config.vad)
    t_stt = time.perf_counter()
    if not regions:
        raise NoSpeechError(
            f"{session.audio_path}: no speech found by the VAD ({audio_s:.1f} s of audio; "
            f"threshold {config.vad.threshold})"
        )
    words = transcribe_regions(speech, regions, stt, pad_s=config.stt_pad_ms / 1000.0, window_s=config.window_s)
    t_align = time.perf_counter()
    if not any(words):
        raise NoSpeechError(
            f"{session.audio_path}: the VAD found {len(regions)} speech region(s) but "
            f"{stt.engine} recognised no words in them (noise only?)"
        )
    tmp.mkdir(parents=True)
    rows: list[UtteranceRow] = []
    thumbs: list[tuple[int, Path]] = []
    rel = Path("sessions") / session.session_id
    for region, ws in zip(bounds, words):
        for start_a, end_a, uws in region_utterances(region, ws, config.vad):
            uid = f"{session.session_id}-{len(rows):04d}"
            start_v, end_v = start_a - sync.offset_s, end_a - sync.offset_s
            span = (
                align_to_frames(start_v, end_v, frame_times, config.reaction_lag_s)
                if frame_times is not None
                else NO_VIDEO
            )
            write_wav(tmp / "audio" / f"{uid}.wav", audio[int(start_a * SAMPLE_RATE) : int(end_a * SAMPLE_RATE)])
            thumb = ""
            if frame_times is not None and config.thumbnails:
                thumb = str(rel / "thumbs" / f"{uid}.jpg")
                thumbs.append((span.reaction_frame, tmp / "thumbs" / f"{uid}.jpg"))
            timing_text = join_words(uws)
            heard = hear_command(speech, start_a, end_a, config, timing_text)
            text, text_source = row_text(heard, timing_text, config)
            rows.append(
                UtteranceRow(
                    session_id=session.session_id,
                    utterance_id=uid,
                    participant_id=session.participant_id,
                    training_level=session.training_level,
                    start_s=round(start_v, 4),
                    end_s=round(end_v, 4),
                    start_frame=span.start_frame,
                    end_frame=span.end_frame,
                    reaction_frame=span.reaction_frame,
                    text=text,
                    text_source=text_source,
                    hypotheses=tuple(HypothesisRecord(**h.to_dict()) for h in heard.hypotheses) if heard else (),
                    phrases_scored=bool(heard.phrases_scored) if heard else False,
                    words=tuple(WordRecord(**w.shifted(-sync.offset_s).as_dict()) for w in uws),
                    avg_confidence=float(np.mean([w.probability for w in uws])),
                    stt_engine=stt.engine,
                    stt_model=stt.model_name,
                    audio_path=str(rel / "audio" / f"{uid}.wav"),
                    thumbnail_path=thumb,
                    video_path=str(session.video_path) if session.video_path else "",
                    labels=(),
                    label="",
                )
            )
    if thumbs:
        save_frames(video_src, [i for i, _ in thumbs], [p for _, p in thumbs])
    records = [r.to_dict() for r in rows]
    (tmp / "utterances.jsonl").write_text(
        "".join(
            dumps_strict(r, f"session {session.session_id!r}: utterance {r['utterance_id']}") + "\n" for r in records
        ),
        encoding="utf-8",
    )
    (tmp / f"{session.session_id}.srt").write_text(to_srt(records), encoding="utf-8")
    (tmp / f"{session.session_id}.vtt").write_text(to_vtt(records), encoding="utf-8")
    t_end = time.perf_counter()
    info = {
        "session": session.as_json(),
        "audio_s": audio_s,
        "n_utterances": len(rows),
        "n_regions": len(regions),
        "sync": asdict(sync),
        "n_frames": int(len(frame_times)) if frame_times is not None else 0,
        "stt_engine": stt.engine,
        "stt_model": stt.model_name,
        "timings_s": {
            "model_load": load_s,
            "load_sync": t_load - (t0 - load_s),
            "vad": t_stt - t_vad,
            "stt": t_align - t_stt,
            "align_write": t_end - t_align,
            "total": t_end - t0,
        },
        "fingerprint": fp,
    }
    (tmp / "session.json").write_text(
        dumps_strict(info, f"session {session.session_id!r}: session.json", indent=2), encoding="utf-8"
    )
    install_session(tmp, final)
    return SessionResult(session.session_id, "done", len(rows), audio_s, t_end - t0)


def run_session(session: Session, out_dir: str, config: TranscribeConfig, **read) -> SessionResult:
    """One session into ``out_dir`` (a worker's entry point, local or remote): never raises for a bad session,
    so one cannot stop the batch."""
    t0 = time.perf_counter()
    tmp = _tmp_dir(Path(out_dir), session.session_id)
    try:
        return process_session(session, out_dir, config, **read)
    except Exception as e:  # noqa: BLE001 - reported per session, the batch goes on
        shutil.rmtree(tmp, ignore_errors=True)
        known = isinstance(e, (AudioError, NoSpeechError, ValueError, RuntimeError, OSError))
        msg = f"{e.__class__.__name__}: {e}" if known else "".join(traceback.format_exception_only(e)).strip()
        for local, own in ((read.get("audio_file"), session.audio_path), (read.get("video_file"), session.video_path)):
            if local is not None and own is not None:  # name the recording, not a worker's copy of it
                msg = msg.replace(str(local), str(own))
        return SessionResult(session.session_id, "failed", seconds=time.perf_counter() - t0, error=msg)
    except BaseException:  # Ctrl-C in the one-process path: leave no half-built folder behind
        shutil.rmtree(tmp, ignore_errors=True)
        raise


# --------------------------------------------------------------------------- workers
def _worker_init(parent_pid: int) -> None:
    """Pool worker start: Ctrl-C is the parent's to handle, and the worker dies with the parent."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    die_with_parent(parent_pid)
    try:  # tqdm's default lock is a multiprocessing lock: a worker stopped by SIGTERM would "leak" it (a warning)
        from tqdm.std import TqdmDefaultWriteLock

        TqdmDefaultWriteLock.mp_lock = None
    except ImportError:
        pass


@contextmanager
def _sigint_ignored() -> Iterator[None]:
    """Child processes started inside inherit an ignored SIGINT (a terminal's Ctrl-C reaches the whole group)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


class _StopSignals:
    """While a batch runs, the first SIGINT or SIGTERM raises ``KeyboardInterrupt`` in the main thread (and is
    remembered); later ones are ignored while the finished part is written. Off the main thread: nothing."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self._old: dict[int, Any] = {}

    def _handle(self, signum, frame) -> None:
        if self.signum is None:
            self.signum = signum
            raise KeyboardInterrupt
        log.warning("stopping already: writing the finished sessions' dataset")

    def __enter__(self) -> "_StopSignals":
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                old = signal.getsignal(sig)
                if old is signal.SIG_IGN or (sig == signal.SIGTERM and old not in (signal.SIG_DFL, None)):
                    continue  # ignored on purpose (nohup, &), or someone else's handler
                self._old[sig] = old
                signal.signal(sig, self._handle)
        return self

    def reinstall(self) -> None:
        """Take the signals back from a library that set its own (``ray.init`` sets a SIGTERM handler)."""
        for sig in self._old:
            signal.signal(sig, self._handle)

    def __exit__(self, *exc) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)


def _stop_pool(ex: ProcessPoolExecutor) -> None:
    """Cancel the queued sessions and end the workers now (their sessions are redone on the next run)."""
    procs = list((getattr(ex, "_processes", None) or {}).values())  # CPython keeps its workers here
    manager = getattr(ex, "_executor_manager_thread", None)
    ex.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        if p.is_alive():
            p.terminate()
    for p in procs:
        p.join(5)
        if p.is_alive():
            p.kill()
            p.join(1)
    if manager is not None:  # it sees the workers gone and closes the queues (no leaked semaphores at exit)
        manager.join(5)


def _run_pool(
    todo: list[Session], out: Path, config: TranscribeConfig, on_done: Callable[[SessionResult], None]
) -> None:
    import multiprocessing as mp

    ex = ProcessPoolExecutor(
        max_workers=min(config.workers, len(todo)),
        mp_context=mp.get_context("spawn"),
        initializer=_worker_init,
        initargs=(os.getpid(),),
    )
    try:
        with _sigint_ignored():
            futs = {ex.submit(run_session, s, str(out), config): s for s in todo}
        for f in as_completed(futs):
            try:
                r = f.result()
            except Exception as e:  # a worker died (OOM, segfault in a codec)
                r = SessionResult(futs[f].session_id, "failed", error=f"worker crashed: {e!r}")
            on_done(r)
    except BaseException:
        _stop_pool(ex)
        raise
    ex.shutdown(wait=True)


# --------------------------------------------------------------------------- the batch
def preflight(
    manifest: Manifest, out_dir: str | os.PathLike, config: TranscribeConfig, *, overwrite: bool = False
) -> None:
    """The checks :func:`run_pipeline` starts with (``OUT`` usable, no settings conflict), for a caller that
    wants them before it shows progress; raises :class:`OutputFolderError` / :class:`SettingsConflict`."""
    out = Path(out_dir)
    prepare_output(out)
    check_settings(out, scan_finished(out), manifest, config, overwrite)


class SessionRunner(Protocol):
    """Somewhere else to run the sessions to do (:class:`corpus.cluster.RaySessions`: Ray tasks).

    Passed in by the caller, so the pipeline knows no backend: without one, sessions run here, in
    ``config.workers`` processes."""

    def open(self) -> None:
        """Connect (a bad address fails here, before anything is written); raises :class:`PipelineError`."""

    def run(
        self, todo: list[Session], out: Path, config: TranscribeConfig, on_done: Callable[[SessionResult], None]
    ) -> None:
        """Run ``todo`` into ``out``; ``on_done`` gets every session's result, in finishing order."""

    def close(self) -> None:
        """Let go of what :meth:`open` took (called even when :meth:`run` raised)."""


def run_pipeline(
    manifest: Manifest,
    out_dir: str | os.PathLike,
    config: TranscribeConfig,
    *,
    overwrite: bool = False,
    invalid: list[tuple[str, str]] | None = None,
    on_result: Callable[[SessionResult], None] | None = None,
    runner: SessionRunner | None = None,
) -> list[SessionResult]:
    """Process every session of ``manifest`` into ``out_dir``; returns one result per session.

    Finished sessions made from the same input and settings are skipped unless ``overwrite`` (see the module
    docstring for what is refused); sessions run in ``config.workers`` processes, or on ``runner``
    (``runner=RaySessions("local")``: Ray tasks, :mod:`corpus.cluster`); afterwards the dataset
    (HF + Parquet) is rebuilt from all finished sessions, including earlier runs'.

    Raises :class:`OutputFolderError` / :class:`SettingsConflict` before anything is written, and
    :class:`PipelineInterrupted` (after writing the finished part) when stopped by SIGINT/SIGTERM.
    """
    out = Path(out_dir)
    prepare_output(out)
    with output_lock(out):
        clean_stale(out)
        finished = scan_finished(out)
        check_settings(out, finished, manifest, config, overwrite)
        record = ConfigRecord(out, manifest, config, finished)
        results: list[SessionResult] = []

        def on_done(r: SessionResult) -> None:
            results.append(r)
            if r.status == "done":
                record.finished(r.session_id)
            on_result and on_result(r)

        todo: list[Session] = []
        with _StopSignals() as stop:
            try:
                for sid, msg in invalid or []:
                    on_done(SessionResult(sid, "failed", error=msg))
                for s in manifest.sessions:
                    info = finished.get(s.session_id)
                    if info is None or overwrite:
                        todo.append(s)
                        continue
                    try:
                        problem = input_conflict(out, info, s)
                    except OSError as e:
                        problem = f"cannot read the input to check it against the finished session: {e}"
                    on_done(
                        SessionResult(s.session_id, "failed", error=problem)
                        if problem
                        else SessionResult(s.session_id, "skipped")
                    )
                remote = runner if todo else None
                if remote is not None:
                    remote.open()  # a bad address fails here, before anything is written
                    stop.reinstall()
                try:
                    record.write(partial=True)
                    if remote is not None:
                        remote.run(todo, out, config, on_done)
                    elif todo and (config.workers == 1 or len(todo) == 1):
                        for s in todo:
                            on_done(run_session(s, str(out), config))
                    elif todo:
                        _run_pool(todo, out, config, on_done)
                finally:
                    if remote is not None:
                        remote.close()
            except KeyboardInterrupt:
                stop.signum = stop.signum or signal.SIGINT
            if stop.signum is not None:
                clean_stale(out)  # the stopped workers' half-built folders
            seen = {r.session_id for r in results}
            if stop.signum is not None:  # a worker can install its session just before the stop reaches the parent
                results += _installed_unreported(out, todo, seen, finished)
                seen = {r.session_id for r in results}
            results += [SessionResult(s.session_id, "not_run") for s in manifest.sessions if s.session_id not in seen]
            partial = stop.signum is not None
            _write_summary(out, results, partial)
            record.write(partial=partial)
    if partial:
        raise PipelineInterrupted(results, stop.signum)
    return results


def _installed_unreported(
    out: Path, todo: list[Session], seen: set[str], before: dict[str, dict]
) -> list[SessionResult]:
    """``done`` results, read back from their ``session.json``, for sessions of ``todo`` that a worker installed in
    this run (a ``session.json`` that was not there, or not this one, when the run began) but whose result the
    interrupted parent never received: the summary then agrees with the folder (a resume skips them either way)."""
    now = scan_finished(out)
    late = []
    for s in todo:
        info = now.get(s.session_id)
        if s.session_id in seen or not info or info == before.get(s.session_id):
            continue
        total = float(info.get("timings_s", {}).get("total", 0.0))
        late.append(
            SessionResult(
                s.session_id, "done", int(info.get("n_utterances", 0)), float(info.get("audio_s", 0.0)), total
            )
        )
    return late


def _write_summary(out: Path, results: list[SessionResult], partial: bool) -> None:
    n_rows = write_dataset(out)
    failures = [asdict(r) for r in results if r.status == "failed"]
    atomic_write_text(out / "failures.json", dumps_strict(failures, "failures.json", indent=2))
    done = [r for r in results if r.status == "done"]
    atomic_write_text(
        out / "summary.json",
        dumps_strict(
            {
                "n_sessions": len(results),
                "done": len(done),
                "skipped": sum(r.status == "skipped" for r in results),
                "failed": len(failures),
                "not_run": sum(r.status == "not_run" for r in results),
                "partial": partial,
                "n_utterances_in_dataset": n_rows,
                "audio_s_this_run": sum(r.audio_s for r in done),
                "seconds_this_run": sum(r.seconds for r in done),
                "results": [asdict(r) for r in results],
            },
            "summary.json",
            indent=2,
        ),
    )
