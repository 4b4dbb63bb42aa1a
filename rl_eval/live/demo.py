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
import time
from fractions import Fraction
from pathlib import Path

import numpy as np

from corpus.audio import SAMPLE_RATE

log = logging.getLogger("rl_eval.live")

_SHOW_S = 2.5  # how long a caption stays on screen


def _font(size: int):
    from PIL import ImageFont

    for name in ("DejaVuSans-Bold.ttf", "DejaVuSans.ttf"):
        try:
            return ImageFont.truetype(name, size)
        except OSError:
            continue
    return ImageFont.load_default()


class OverlayVideo:
    """Stream env frames into an mp4 (H.264 via PyAV) with captions; frames are timed by the wall
    clock since ``start(t0)`` so they line up with the coach audio muxed in as AAC."""

    def __init__(self, path: str | Path, *, fps: float = 10.0, audio: np.ndarray | None = None,
                 size: int = 480) -> None:
        self.path = Path(path)
        self.fps = fps
        self.audio = audio
        self.size = size
        self._container = None
        self._t0 = 0.0
        self._last_pts = -1
        self._heard: tuple[float, str] | None = None
        self._applied: tuple[float, str] | None = None
        self._font = _font(14)
        self._small = _font(13)
        self.frames = 0

    def start(self, t0: float) -> None:
        import av

        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = self.path.with_name(self.path.stem + ".tmp" + self.path.suffix)
        self._container = av.open(str(self._tmp), mode="w", format="mp4")
        self._v = self._container.add_stream("libx264", rate=int(round(self.fps)))
        self._v.width = self._v.height = self.size
        self._v.pix_fmt = "yuv420p"
        self._v.time_base = Fraction(1, 1000)
        self._v.codec_context.time_base = Fraction(1, 1000)  # pts are wall-clock milliseconds
        self._v.options = {"preset": "ultrafast", "crf": "28"}
        self._a = None
        if self.audio is not None and len(self.audio):
            self._a = self._container.add_stream("aac", rate=SAMPLE_RATE, layout="mono")
        self._t0 = t0

    def caption(self, heard: str | None = None, applied: str | None = None) -> None:
        now = time.monotonic()
        if heard is not None:
            self._heard = (now, heard)
        if applied is not None:
            self._applied = (now, applied)

    def add(self, frame: np.ndarray, env, info: dict) -> None:
        import av
        from PIL import Image, ImageDraw

        if self._container is None:
            return
        now = time.monotonic()
        pts = int((now - self._t0) * 1000)
        if self._last_pts >= 0 and pts - self._last_pts < 500.0 / self.fps:
            return  # an unpaced loop steps faster than the video's frame rate: keep <= 2x fps

        self._last_pts = pts
        for item in getattr(env, "applied", [])[-1:]:  # the newest applied instruction
            t = item.stamps.get("applied", 0.0)
            if self._applied is None or t > self._applied[0]:
                from rl_eval.live.latency import latency_s
                from rl_eval.live.loop import describe_command

                lat = latency_s(item.stamps)
                self._heard = (t, item.instruction.text)
                self._applied = (t, f"{describe_command(item.instruction)}  @step {item.applied_step}"
                                    + (f"  ({lat * 1000:.0f} ms)" if lat is not None else ""))
        img = Image.fromarray(np.ascontiguousarray(frame)).convert("RGB").resize((self.size, self.size))
        d = ImageDraw.Draw(img)
        d.rectangle([0, 0, self.size, 64], fill=(0, 0, 0))
        heard = self._heard[1] if self._heard and now - self._heard[0] < _SHOW_S else ""
        applied = self._applied[1] if self._applied and now - self._applied[0] < _SHOW_S else ""
        d.text((8, 6), f"heard: {heard}", fill=(255, 255, 120), font=self._font)
        d.text((8, 30), f"command: {applied}", fill=(120, 255, 160), font=self._font)
        over = " VOICE OVERRIDE" if info.get("overridden") else ""
        d.text((8, self.size - 20), f"t={now - self._t0:5.1f}s  step {getattr(env, 'total_steps', 0)}  "
               f"speed {info.get('speed', 0.0):4.1f} m/s{over}", fill=(255, 255, 255), font=self._small)
        vf = av.VideoFrame.from_image(img)
        vf.pts = pts
        vf.time_base = Fraction(1, 1000)
        for packet in self._v.encode(vf):
            self._container.mux(packet)
        self.frames += 1

    def close(self) -> None:
        import os

        import av

        if self._container is None:
            return
        for packet in self._v.encode():
            self._container.mux(packet)
        if self._a is not None:  # the coach audio, on the same clock as the frames (t0 = playback start)
            dur = max(self._last_pts / 1000.0, 0.0)
            a = np.asarray(self.audio[:int(dur * SAMPLE_RATE)], dtype=np.float32)
            block = 16000
            for i in range(0, a.size, block):
                af = av.AudioFrame.from_ndarray(np.ascontiguousarray(a[None, i:i + block]), format="fltp",
                                                layout="mono")
                af.sample_rate = SAMPLE_RATE
                af.pts = i
                for packet in self._a.encode(af):
                    self._container.mux(packet)
            for packet in self._a.encode():
                self._container.mux(packet)
        self._container.close()
        self._container = None
        os.replace(self._tmp, self.path)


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


def run_demo(out: str | Path, *, n_commands: int = 10, gap_s: float = 1.6, seed: int = 0,
             stt: str = "whisper-short", model: str | None = None, interpreter=None) -> dict:
    """Speak ``n_commands`` test-split commands, drive with them live, write video + report."""
    from corpus.audio import write_wav
    from rl_eval.live.coach_audio import synthesize_track, test_split_commands
    from rl_eval.live.session import LiveConfig, run_live
    from rl_eval.live.sources import ArraySource

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    items = test_split_commands(3 * n_commands, seed=seed)
    audio, spans = synthesize_track(items, gap_s=gap_s, min_s=0.8, max_s=3.0)
    spans = spans[:n_commands]
    audio = audio[:int((spans[-1].end_s + gap_s) * SAMPLE_RATE)]
    write_wav(out / "coach.wav", audio)
    cfg = LiveConfig(source=str(out / "coach.wav"), env="full_lap", mode="drive", stt=stt, seed=seed,
                     out=str(out), video=str(out / "demo.mp4"), model=model)
    src = ArraySource(audio, realtime=True, name="coach.wav")
    res = run_live(cfg, source=src, interpreter=interpreter)
    _write_index(out, spans, res, src.started_at or 0.0, keyword=interpreter is not None)
    return {"result": res, "spoken": spans}


def _write_index(out: Path, spans, res, t0: float, keyword: bool) -> None:
    """demo.md: what the coach said (the TTS text) next to what was heard and what the agent got."""
    from rl_eval.live.latency import _atomic_write

    tot = res.summary.get("total")
    lines = ["# Live coaching demo", "",
             "The agent drives `full_lap` while `coach.wav` (held-out test-split utterances, espeak-ng) plays in "
             "real time; [demo.mp4](demo.mp4) shows the words heard and the command applied. "
             "Latency report: [latency.md](latency.md).", ""]
    if keyword:
        lines += ["**Interpreter: the keyword-rule baseline** (no trained classifier was given).", ""]
    if tot:
        lines += [f"End of speech to command applied: p50 **{tot.p50_ms:.0f} ms**, p95 **{tot.p95_ms:.0f} ms** "
                  f"over {tot.n} applied instructions.", ""]
    lines += ["| said | label | heard | subtype | applied at step | ms after speech end |", "|---|---|---|---|---:|---:|"]
    for sp in spans:
        mine = [r for r in res.rows if t0 + sp.start_s - 0.2 <= r["stamps"].get("speech_end", -1) <= t0 + sp.end_s + 0.35]
        r = mine[0] if mine else {}
        total = r.get("stages_ms", {}).get("total")
        lines.append(f"| {sp.text} | {sp.label} | {r.get('text', '(not heard)')} | {r.get('subtype') or ''} | "
                     f"{'' if r.get('applied_step') is None else r['applied_step']} | "
                     f"{'' if total is None else f'{total:.0f}'} |")
    lines += ["", "![latency](latency.png)", ""]
    _atomic_write(out / "demo.md", ("\n".join(lines) + "\n").encode())


def main(argv: list[str] | None = None) -> int:
    import argparse

    p = argparse.ArgumentParser(description="nli live demo: drive while a coach WAV plays; video + latency report")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--commands", type=int, default=10, help="spoken commands (test split)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--model", default=None, help="interpreter model folder (default: the shipped one)")
    p.add_argument("--interpreter", choices=("model", "keyword"), default="model",
                   help="'keyword': the keyword-rule baseline, for a run before any classifier is trained")
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    interp = keyword_interpreter() if a.interpreter == "keyword" else None
    r = run_demo(a.out, n_commands=a.commands, seed=a.seed, model=a.model, interpreter=interp)
    res = r["result"]
    tot = res.summary.get("total")
    print(f"wrote {a.out}: {len(res.rows)} instructions heard, "
          f"{sum(1 for x in res.rows if x.get('applied_step') is not None)} applied; "
          + (f"total latency p50 {tot.p50_ms:.0f} ms p95 {tot.p95_ms:.0f} ms" if tot else "no latency measured"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
