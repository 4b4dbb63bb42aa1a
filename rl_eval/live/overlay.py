"""The live view's video: env frames with captions of the words heard and the command applied, and
the coach's audio on the sound track (H.264 + AAC via PyAV).

``nli live --video`` (:mod:`rl_eval.live.session`) and the live demo (:mod:`rl_eval.live.demo`) both
record through :class:`OverlayVideo`; it lives here so that neither imports the other.
"""

from __future__ import annotations

import time
from contextlib import ExitStack
from fractions import Fraction
from pathlib import Path

import numpy as np

from corpus.speech.audio import SAMPLE_RATE
from nli_taxonomy.atomic import atomic_path
from rl_eval.coach_step import CoachStep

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

    def __init__(
        self, path: str | Path, *, fps: float = 10.0, audio: np.ndarray | None = None, size: int = 480
    ) -> None:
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

        self._pending = ExitStack()  # the mp4 appears at self.path only once close() has finished it
        tmp = self._pending.enter_context(atomic_path(self.path))
        self._container = av.open(str(tmp), mode="w", format="mp4")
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
                self._applied = (
                    t,
                    f"{describe_command(item.instruction)}  @step {item.applied_step}"
                    + (f"  ({lat * 1000:.0f} ms)" if lat is not None else ""),
                )
        img = Image.fromarray(np.ascontiguousarray(frame)).convert("RGB").resize((self.size, self.size))
        d = ImageDraw.Draw(img)
        d.rectangle([0, 0, self.size, 64], fill=(0, 0, 0))
        heard = self._heard[1] if self._heard and now - self._heard[0] < _SHOW_S else ""
        applied = self._applied[1] if self._applied and now - self._applied[0] < _SHOW_S else ""
        d.text((8, 6), f"heard: {heard}", fill=(255, 255, 120), font=self._font)
        d.text((8, 30), f"command: {applied}", fill=(120, 255, 160), font=self._font)
        over = " VOICE OVERRIDE" if CoachStep.of(info).overridden else ""
        d.text(
            (8, self.size - 20),
            f"t={now - self._t0:5.1f}s  step {getattr(env, 'total_steps', 0)}  "
            f"speed {info.get('speed', 0.0):4.1f} m/s{over}",
            fill=(255, 255, 255),
            font=self._small,
        )
        vf = av.VideoFrame.from_image(img)
        vf.pts = pts
        vf.time_base = Fraction(1, 1000)
        for packet in self._v.encode(vf):
            self._container.mux(packet)
        self.frames += 1

    def close(self) -> None:
        """Flush the encoders, mux the coach audio and move the finished mp4 into place (a failure leaves none)."""
        import av

        if self._container is None:
            return
        container, self._container = self._container, None
        with self._pending:
            for packet in self._v.encode():
                container.mux(packet)
            if self._a is not None:  # the coach audio, on the same clock as the frames (t0 = playback start)
                dur = max(self._last_pts / 1000.0, 0.0)
                a = np.asarray(self.audio[: int(dur * SAMPLE_RATE)], dtype=np.float32)
                block = 16000
                for i in range(0, a.size, block):
                    af = av.AudioFrame.from_ndarray(
                        np.ascontiguousarray(a[None, i : i + block]), format="fltp", layout="mono"
                    )
                    af.sample_rate = SAMPLE_RATE
                    af.pts = i
                    for packet in self._a.encode(af):
                        container.mux(packet)
                for packet in self._a.encode():
                    container.mux(packet)
            container.close()
