"""Unit tests of the live path (rl_eval.live): endpointing, sources, the listener's failure
handling, the env wrapper's exactly-once delivery, keyboard shortcuts, the latency report, the CLI.

Fast: Silero VAD (a tiny ONNX) and highway-env are real; speech-to-text and the classifier are
replaced by small doubles here (the real ones run in tests/test_live_e2e.py, marked integration).
"""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from corpus.speech.audio import SAMPLE_RATE
from corpus.speech.stt import Segment
from nli_taxonomy import load_taxonomy
from nli_taxonomy.instruction import Instruction, command_for
from nli_taxonomy.keymap import Keymap
from rl_eval.coach_step import CoachStep
from rl_eval.commands import InstructionQueue, TimedInstruction
from corpus.speech.endpointing import FRAME_S, EndpointerOptions, StreamingEndpointer
from rl_eval.live.latency import STAGE_NAMES, stage_ms, summarize, write_report
from rl_eval.live.loop import KeyboardShortcuts, LiveListener, keymap
from corpus.speech.sources import ArraySource, AudioSource, MicrophoneSource, SourceEnded, SourceError, silence_source

# the default TTS voice (espeak:) is the Debian espeak-ng that `make sysdeps` installs: missing = a failure
needs_espeak = pytest.mark.usefixtures("espeak_ng")


def _missing_input_devices() -> list:
    """Input devices that do not exist on this machine, through the real PortAudio lookup: an index past the
    last device always; and the system default too when this machine has no input device at all."""
    import sounddevice as sd

    missing = [str(len(sd.query_devices()) + 7)]
    try:
        sd.query_devices(kind="input")
    except sd.PortAudioError:
        missing.append(None)
    return missing


# --------------------------------------------------------------------------- doubles
class KeywordInterpreter:
    """The taxonomy's keyword-rule baseline as an interpreter (the real BERT one is integration-tested)."""

    def __init__(self) -> None:
        from nli_taxonomy.baselines import KeywordMatcher

        self.tax = load_taxonomy()
        self.m = KeywordMatcher.from_file(self.tax)

    def interpret(self, text: str) -> Instruction:
        s = self.m.predict_one(text)
        return Instruction(text, self.tax.type_of(s), s, 1.0, command_for(self.tax, s), (s,))


class ScriptedTranscriber:
    """Returns the next scripted transcript for each utterance, and counts calls."""

    engine = "scripted"
    model_name = "scripted"

    def __init__(self, texts: list[str]) -> None:
        self.texts = list(texts)
        self.calls = 0

    def transcribe(self, audio: np.ndarray) -> list[Segment]:
        self.calls += 1
        text = self.texts.pop(0) if self.texts else ""
        return [Segment(0.0, len(audio) / SAMPLE_RATE, text)] if text else []


class NeverCalledTranscriber(ScriptedTranscriber):
    def transcribe(self, audio):
        raise AssertionError("speech-to-text ran on audio that has no speech")


def _tts_track(texts, gap_s=1.0, lead_s=0.6):
    from corpus.tts import synthesize, voiced_extent

    parts, spans, pos = [np.zeros(int(lead_s * SAMPLE_RATE), np.float32)], [], lead_s
    for t in texts:
        a = synthesize(t)
        s, e = voiced_extent(a)
        a = a[int(s * SAMPLE_RATE) : int(e * SAMPLE_RATE)]
        spans.append((pos, pos + a.size / SAMPLE_RATE))
        parts += [a, np.zeros(int(gap_s * SAMPLE_RATE), np.float32)]
        pos += a.size / SAMPLE_RATE + gap_s
    return np.concatenate(parts), spans


def _env():
    from rl_eval.envs import make_env

    return make_env("lane_following")


# --------------------------------------------------------------------------- endpointing
@needs_espeak
def test_endpointer_finds_each_utterance_and_closes_after_min_silence():
    audio, spans = _tts_track(["take a left", "you need to slow down", "good job"])
    opts = EndpointerOptions(min_silence_ms=250)
    ep = StreamingEndpointer(opts)
    utts = []
    for i in range(0, audio.size, 480):  # 30 ms chunks, not aligned with the 32 ms frames
        utts += ep.feed(audio[i : i + 480], t_end=(i + 480) / SAMPLE_RATE)
    utts += ep.flush(audio.size / SAMPLE_RATE)
    tentative = [u for u in utts if not u.final]
    utts = [u for u in utts if u.final]
    assert len(utts) == len(spans)
    # each final utterance was announced once, speculate_ms into its silence, with the same audio
    spec = opts.speculate_ms / 1000.0
    assert [t.key for t in tentative] == [u.key for u in utts]
    for t, u in zip(tentative, utts):
        np.testing.assert_array_equal(t.audio, u.audio)
        assert spec - 1e-6 <= t.t_closed - t.t_speech_end <= spec + 2 * FRAME_S and t.t_closed < u.t_closed
    for u, (s, e) in zip(utts, spans):
        assert abs(u.start_s - s) < 0.15 and abs(u.end_s - e) < 0.2, (u.start_s, u.end_s, s, e)
        # the close decision comes min_silence_ms (+ < 2 frames) after the last speech frame
        wait = u.t_closed - u.t_speech_end
        assert 0.25 <= wait <= 0.25 + 2 * FRAME_S + 1e-6, wait
        assert not u.forced
        assert u.audio.size / SAMPLE_RATE >= e - s - 0.1  # the whole utterance is kept (pre-roll included)
    assert [u.index for u in utts] == [0, 1, 2]


@needs_espeak
def test_endpointer_force_closes_long_speech():
    audio, _ = _tts_track(
        ["keep going straight and keep going straight and keep going straight and do not stop keep going straight"],
        gap_s=0.5,
    )
    ep = StreamingEndpointer(EndpointerOptions(max_utterance_s=2.0))
    utts = [u for u in ep.feed(audio, t_end=audio.size / SAMPLE_RATE) + ep.flush(0.0) if u.final]
    assert len(utts) >= 2
    assert utts[0].forced and utts[0].duration_s <= 2.0 + 1e-6


def test_endpointer_ignores_silence_and_white_noise():
    ep = StreamingEndpointer()
    assert ep.feed(np.zeros(SAMPLE_RATE * 20, np.float32), 0.0) == []
    noise = (np.random.default_rng(0).standard_normal(SAMPLE_RATE * 20) * 0.05).astype(np.float32)
    assert ep.feed(noise, 0.0) + ep.flush(0.0) == []


@pytest.mark.parametrize(
    "kw,match",
    [
        ({"threshold": 1.5}, "threshold must be in"),
        ({"min_silence_ms": 10}, "min_silence_ms must be >= one VAD frame"),
        ({"max_utterance_s": 0.1}, "max_utterance_s must be > 0.5"),
        ({"pre_roll_ms": -1}, "pre_roll_ms must be >= 0"),
        ({"speculate_ms": 300}, "speculate_ms must be in"),
    ],
)
def test_endpointer_options_are_validated(kw, match):
    with pytest.raises(ValueError, match=match):
        EndpointerOptions(**kw)


# --------------------------------------------------------------------------- sources
def test_array_source_realtime_paces_chunks_and_stamps_capture_time():
    audio = np.zeros(int(0.5 * SAMPLE_RATE), np.float32)
    src = ArraySource(audio, realtime=True, chunk_s=0.1)
    src.open()
    t0 = time.monotonic()
    got = []
    with pytest.raises(SourceEnded):
        while True:
            c = src.read(timeout_s=1.0)
            if c is not None:
                got.append(c)
                assert time.monotonic() >= c.t_end - 1e-3  # never delivered before it was "spoken"
    assert len(got) == 5
    assert time.monotonic() - t0 >= 0.49
    assert np.allclose(np.diff([c.t_end for c in got]), 0.1, atol=1e-6)
    assert [round(c.start_s, 3) for c in got] == [0.0, 0.1, 0.2, 0.3, 0.4]


def test_array_source_overrun_drops_oldest_audio_and_reports_it():
    audio = np.arange(SAMPLE_RATE, dtype=np.float32)  # 1 s; sample value = index
    src = ArraySource(audio, realtime=True, chunk_s=0.05, max_buffer_s=0.2)
    src.open()
    time.sleep(0.7)  # a consumer stuck for 0.7 s with a 0.2 s buffer
    first = src.read()
    assert src.overrun_events == 1
    assert 0.4 <= src.overrun_s <= 0.6
    assert first.samples[0] == int(round(src.overrun_s * SAMPLE_RATE))  # what's left starts after the gap
    delivered = first.samples.size
    with pytest.raises(SourceEnded):
        while True:
            c = src.read()
            delivered += 0 if c is None else c.samples.size
    assert delivered + round(src.overrun_s * SAMPLE_RATE) == audio.size  # nothing duplicated, loss counted


def test_microphone_without_input_device_says_so():
    for device in _missing_input_devices():
        with pytest.raises(SourceError, match="no audio input device.*--source FILE.wav"):
            MicrophoneSource(device).open()


def test_microphone_lost_mid_run_raises_source_error():
    mic = MicrophoneSource()
    mic._finished()  # what PortAudio calls when the stream dies (device unplugged)
    with pytest.raises(SourceError, match="device unplugged"):
        mic.read(timeout_s=0.01)


def test_microphone_overflow_drops_oldest_block_and_counts_it():
    mic = MicrophoneSource(chunk_s=0.1, max_buffer_s=0.2)  # room for 2 blocks
    blocks = [np.full((1600, 1), float(i), np.float32) for i in range(4)]
    for b in blocks:
        mic._callback(b, 1600, None, None)
    assert mic.overrun_events == 2 and abs(mic.overrun_s - 0.2) < 1e-6
    assert [mic.read().samples[0] for _ in range(2)] == [2.0, 3.0]  # the newest survive, in order


# --------------------------------------------------------------------------- the listener
class _RaisingSource(AudioSource):
    """Delivers ``n_ok`` chunks of silence, then fails like an unplugged device."""

    name = "flaky-mic"
    realtime = False

    def __init__(self, n_ok: int) -> None:
        super().__init__()
        self.n_ok = n_ok

    def read(self, timeout_s=0.5):
        if self.n_ok <= 0:
            raise SourceError("device unplugged")
        self.n_ok -= 1
        time.sleep(0.01)
        return type("C", (), {"samples": np.zeros(512, np.float32), "t_end": time.monotonic(), "start_s": 0.0})()


def test_hours_of_silence_cost_no_speech_to_text_and_end_cleanly():
    src = silence_source(2 * 3600.0, chunk_s=10.0)  # two hours, delivered as fast as read
    listener = LiveListener(src, NeverCalledTranscriber([]), KeywordInterpreter(), InstructionQueue()).start()
    assert listener.wait(60.0), "two hours of silence should be consumed in seconds"
    assert listener.state == "ended" and listener.failures == []
    assert listener.stats.utterances == 0 and listener.stats.audio_s == pytest.approx(7200.0)


def test_noise_only_sends_nothing():
    src = silence_source(120.0, noise_rms=0.08, seed=1)
    stt = ScriptedTranscriber([])  # whatever closes as an "utterance" transcribes to no words
    channel = InstructionQueue()
    listener = LiveListener(src, stt, KeywordInterpreter(), channel).start()
    assert listener.wait(60.0)
    assert channel.drain() == [] and listener.stats.sent == 0 and listener.failures == []


def test_device_lost_mid_run_is_reported_and_training_keeps_stepping():
    from rl_eval.live.session import LiveConfig, run_live

    # the device dies after ~20 ms; 3,000 unpaced steps take ~0.4 s (the env runs ~8,000 steps/s), so the run
    # outlives the microphone whatever the machine's load (300 steps once did, before the env got faster)
    res = run_live(
        LiveConfig(source="flaky", env="lane_following", steps=3000, pace=False),
        source=_RaisingSource(n_ok=2),
        transcriber=ScriptedTranscriber([]),
        interpreter=KeywordInterpreter(),
        log_stream=None,
    )
    assert res.steps == 3000  # the env kept running after the microphone died
    assert res.listener_state == "failed"
    assert any("audio source lost mid-run: device unplugged" in f for f in res.failures)


def test_stt_error_on_one_utterance_is_reported_and_listening_continues():
    class FlakyStt(ScriptedTranscriber):
        def transcribe(self, audio):
            self.calls += 1
            if self.calls == 1:
                raise RuntimeError("decoder exploded")
            return [Segment(0.0, 1.0, "turn left")]

    ep = StreamingEndpointer()
    stt = FlakyStt([])
    channel = InstructionQueue()
    lst = LiveListener(
        ArraySource(np.zeros(16, np.float32), realtime=False), stt, KeywordInterpreter(), channel, endpointer=ep
    )
    from corpus.speech.endpointing import Utterance

    for i in range(2):
        lst._handle(Utterance(np.zeros(8000, np.float32), 0.0, 0.5, 0.0, 0.5, 0.75, index=i))
    assert len(lst.failures) == 1 and "decoder exploded" in lst.failures[0]
    [item] = channel.drain()
    assert item.instruction.subtype == "turn_left"
    assert list(item.stamps) == [
        "speech_start",
        "speech_end",
        "utterance_closed",
        "stt_start",
        "transcript_ready",
        "stt_end",
        "classified",
    ]


# --------------------------------------------------------------------------- the wrapper
def _timed(subtype: str, lat_s: float = 0.3) -> TimedInstruction:
    tax = load_taxonomy()
    ins = Instruction(subtype, tax.type_of(subtype), subtype, 1.0, command_for(tax, subtype), (subtype,))
    t = time.monotonic() - lat_s
    return TimedInstruction(ins, stamps={"speech_end": t, "classified": t}, source="test")


def test_wrapper_applies_each_instruction_once_in_order():
    from rl_eval.wrappers import InstructionWrapper  # the one wrapper `nli live` and the RL harness share

    channel = InstructionQueue()
    env = InstructionWrapper(_env(), channel)
    env.reset(seed=0)
    a, b = _timed("turn_left"), _timed("great")
    channel.put(a)
    channel.put(b)
    channel.put(a)  # delivered twice by a buggy producer
    _, _, _, _, info = env.step(np.array([0.0, 0.5, 0.0]))
    assert [it.instruction.subtype for it in env.applied] == ["turn_left", "great"]
    assert env.duplicates == 1
    assert a.applied_step == 0 and b.applied_step == 0 and "applied" in a.stamps
    coach = CoachStep.of(info)
    assert coach.overridden and coach.override_subtype == "turn_left"
    np.testing.assert_allclose(coach.human_action, [-0.2, 0.5, 0.0])  # what the car executed (inside the box)
    for _ in range(5):
        env.step(np.zeros(3))
    assert len(env.applied) == 2  # nothing re-applied on later steps


def test_override_lasts_t_d_and_voice_reward_uses_measured_latency():
    from rl_eval.wrappers import InstructionWrapper

    channel = InstructionQueue()
    env = InstructionWrapper(_env(), channel)
    env.reset(seed=0)
    tax = load_taxonomy()
    t_d = tax.subtype("stop").implementation.duration_s
    channel.put(_timed("stop"))
    flags = [CoachStep.of(env.step(np.array([0.0, 0.5, 0.0]))[4]).overridden for _ in range(int(t_d * env.fps) + 3)]
    assert flags == [True] * int(round(t_d * env.fps)) + [False] * 3
    item = _timed("bad", lat_s=0.7)
    channel.put(item)
    _, reward, _, _, info = env.step(np.zeros(3))
    [event] = CoachStep.of(info).voice_rewards
    r_h, back = event.reward, event.steps_back
    lat = item.stamps["applied"] - item.stamps["speech_end"]
    assert r_h == tax.subtype("bad").implementation.reward
    assert back == round(lat * env.fps) and back >= 7  # 0.7 s at 10 Hz, measured not preset
    assert event.latency_s == pytest.approx(lat) and event.text == "bad"


def test_immediate_reward_mode_adds_r_h_to_the_step_reward():
    from rl_eval.wrappers import InstructionWrapper

    ch1, ch2 = InstructionQueue(), InstructionQueue()
    e1, e2 = InstructionWrapper(_env(), ch1), InstructionWrapper(_env(), ch2, reward_mode="immediate")
    e1.reset(seed=0)
    e2.reset(seed=0)
    ch1.put(_timed("great"))
    ch2.put(_timed("great"))
    r1 = e1.step(np.array([0.0, 0.5, 0.0]))[1]
    r2 = e2.step(np.array([0.0, 0.5, 0.0]))[1]
    assert r2 - r1 == pytest.approx(load_taxonomy().subtype("great").implementation.reward)


# --------------------------------------------------------------------------- keyboard
def test_keymap_covers_every_actionable_subtype_with_distinct_keys():
    tax = load_taxonomy()
    keys = keymap(tax)
    assert sorted(keys.values()) == sorted(tax.actionable_ids())
    assert len(set(keys)) == len(keys) and all(len(k) == 1 for k in keys)
    labels = Keymap.of(tax).labels  # the annotation app's keys too: one keymap
    assert keys[labels["turn_left"]] == "turn_left" and keys[labels["turn_right"]] == "turn_right"


def test_keyboard_shortcuts_send_the_taxonomy_command():
    import io

    tax = load_taxonomy()
    channel = InstructionQueue()
    inv = {v: k for k, v in keymap(tax).items()}
    kb = KeyboardShortcuts(tax, channel, stream=io.StringIO(f"{inv['turn_left']}\nzz{inv['great']}\n"))
    kb._run()
    items = channel.drain()
    assert [i.instruction.subtype for i in items] == ["turn_left", "great"]
    assert items[0].instruction.command == command_for(tax, "turn_left")
    assert items[0].source == "keyboard" and stage_ms(items[0].stamps) == {"endpoint": 0.0, "stt": 0.0, "classify": 0.0}


# --------------------------------------------------------------------------- latency report
def test_stage_ms_and_summary():
    st = stage_ms(
        {"speech_end": 1.0, "utterance_closed": 1.25, "transcript_ready": 1.30, "classified": 1.31, "applied": 1.40}
    )
    assert st == pytest.approx({"endpoint": 250, "stt": 50, "classify": 10, "apply": 90, "total": 400})
    s = summarize([{"total": float(v)} for v in range(1, 101)])
    assert (
        s["total"].n == 100 and s["total"].p50_ms == pytest.approx(50.5) and s["total"].p95_ms == pytest.approx(95.05)
    )


def test_write_report_writes_json_markdown_and_plot(tmp_path):
    rows = [
        {
            "text": "turn left",
            "subtype": "turn_left",
            "command": "action",
            "applied_step": 3,
            "stages_ms": {"endpoint": 250.0, "stt": 60.0, "classify": 5.0, "apply": 40.0, "total": 355.0},
        },
        {"text": "hmm", "subtype": "none", "command": "noop", "applied_step": None, "stages_ms": {}},
    ]
    paths = write_report(tmp_path, rows, meta={"stt": "whisper-short"}, failures=["audio overrun: 0.5 s"])
    doc = json.loads(paths["json"].read_text())
    assert doc["summary"]["total"]["p95_ms"] == 355.0 and doc["meets_target"] is True
    md = paths["md"].read_text()
    assert "p95 **355 ms**" in md and "audio overrun" in md and "| turn left |" in md
    assert paths["png"].stat().st_size > 1000
    assert set(doc["summary"]) <= set(STAGE_NAMES)


# --------------------------------------------------------------------------- CLI
def _nli(app, *args):
    from typer.testing import CliRunner

    return CliRunner().invoke(app, ["live", *args])


def test_cli_missing_file_is_a_clear_error(nli_app, tmp_path):
    r = _nli(nli_app, "--source", str(tmp_path / "nope.wav"), "--out", str(tmp_path / "o"))
    assert r.exit_code == 1
    assert "nope.wav: no such file" in r.output


def test_cli_rejects_unknown_stt_engine(nli_app):
    r = _nli(nli_app, "--stt", "bogus")
    assert r.exit_code == 2
    assert "bogus" in r.output and "whisper-short" in r.output  # names the bad value and the choices


def test_live_refuses_a_foreign_out_folder_before_anything_runs(nli_app, tmp_path):
    """`nli live --out` (and run_live for a library caller) writes its report, log and config.json only into a new,
    empty or nli-coach folder: someone else's folder is refused before the source opens, and left as it was."""
    from rl_eval.live.session import LiveConfig, run_live
    from nli_taxonomy.outdir import ForeignOutputError

    theirs = tmp_path / "theirs"
    theirs.mkdir()
    (theirs / "config.json").write_text('{"mine": true}')
    r = _nli(nli_app, "--source", str(tmp_path / "nope.wav"), "--out", str(theirs))
    assert r.exit_code == 2 and "not written by nli-coach" in r.output and "config.json" in r.output, r.output
    with pytest.raises(ForeignOutputError, match="not written by nli-coach"):
        run_live(LiveConfig(source=str(tmp_path / "nope.wav"), out=str(theirs)))  # the source is never opened
    assert [p.name for p in theirs.iterdir()] == ["config.json"]
    assert (theirs / "config.json").read_text() == '{"mine": true}'


def test_cli_mic_without_device_exits_nonzero(nli_app, tmp_path):
    for device in _missing_input_devices():
        r = _nli(nli_app, "--source", "mic", "--out", str(tmp_path / "o"), *(["--device", device] if device else []))
        assert r.exit_code == 1 and "no audio input device" in r.output, r.output
        assert not (tmp_path / "o").exists()  # refused before any model was loaded or report written


def test_speculative_transcript_is_used_only_when_the_speech_did_not_resume():
    from corpus.speech.endpointing import Utterance

    stt = ScriptedTranscriber(["turn left", "turn left and then right", "slow down"])
    channel = InstructionQueue()
    lst = LiveListener(ArraySource(np.zeros(16, np.float32), realtime=False), stt, KeywordInterpreter(), channel)
    a = np.zeros(8000, np.float32)
    # tentative then final with the same key: one STT call, the tentative transcript is used
    lst._handle(Utterance(a, 0.0, 0.5, 0.0, 0.5, 0.6, final=False, key=(0, 15)))
    lst._handle(Utterance(a, 0.0, 0.5, 0.0, 0.5, 0.75, final=True, key=(0, 15)))
    # tentative, then the coach went on: the final (longer) utterance is transcribed again
    lst._handle(Utterance(a, 1.0, 1.5, 1.0, 1.5, 1.6, final=False, key=(30, 45)))
    lst._handle(Utterance(a, 1.0, 2.0, 1.0, 2.0, 2.25, final=True, key=(30, 60)))
    items = channel.drain()
    assert stt.calls == 3
    assert [i.instruction.text for i in items] == ["turn left", "slow down"]
    assert lst.stats.speculative_hits == 1 and lst.stats.speculative_misses == 1 and lst.stats.utterances == 2


@pytest.mark.parametrize(
    "text,loop",
    [
        ("last year in last year in last year in last", True),
        ("brake brake brake brake brake", True),
        ("take left take left left", False),
        ("stop stop stop", False),
        ("you need to slow down you need to", False),
    ],
)
def test_decoding_loop_detector(text, loop):
    from corpus.speech.short_window import looks_like_a_loop

    assert looks_like_a_loop(text.split()) is loop


def test_listener_reopens_a_lost_source_and_keeps_listening():
    class Flaky(AudioSource):
        name = "usb-mic"
        realtime = False

        def __init__(self):
            super().__init__()
            self.opens, self.reads = 0, 0

        def open(self):
            self.opens += 1
            if self.opens == 2:
                raise SourceError("still unplugged")

        def read(self, timeout_s=0.5):
            self.reads += 1
            if self.reads == 3:
                raise SourceError("device unplugged")
            if self.reads > 6:
                raise SourceEnded("done")
            return type("C", (), {"samples": np.zeros(512, np.float32), "t_end": time.monotonic(), "start_s": 0.0})()

    src = Flaky()
    lst = LiveListener(
        src, NeverCalledTranscriber([]), KeywordInterpreter(), InstructionQueue(), reconnect_s=0.01
    ).start()
    assert lst.wait(10)
    assert src.opens == 3 and lst.reconnects == 1  # one failed reopen, then it came back
    assert lst.state == "ended" and len(lst.failures) == 1 and "device unplugged" in lst.failures[0]


@needs_espeak
def test_train_mode_trains_while_commands_land():
    from rl_eval.live.session import LiveConfig, run_live

    texts = ["turn left", "that was great, a really great job, well done"]
    audio, spans = _tts_track(texts, gap_s=0.6)

    class ByLength(ScriptedTranscriber):  # the text whose spoken length is closest to the audio's
        def transcribe(self, a):
            self.calls += 1
            d = a.size / SAMPLE_RATE
            i = int(np.argmin([abs((e - s) - d) for s, e in spans]))
            return [Segment(0.0, d, texts[i])]

    src = ArraySource(audio, realtime=False)
    res = run_live(
        LiveConfig(source="t", env="lane_following", mode="train", steps=256),
        source=src,
        transcriber=ByLength([]),
        interpreter=KeywordInterpreter(),
        log_stream=None,
    )
    assert res.steps == 256 and res.failures == []
    assert [r["subtype"] for r in res.rows if r.get("applied_step") is not None] == ["turn_left", "great"]
