"""``nli transcribe --ray ADDRESS``: a batch's sessions as Ray tasks, one task per session.

The pipeline has no chunks that could be done apart -- a session's sync tone, VAD and packed Whisper
windows run over the whole recording -- so the unit of work is a session, as in the local pool. The
driver (the machine running ``nli transcribe``) keeps everything else: the skip/refuse decisions, the
output folder and its records, the dataset.

* **No shared file system needed.** The driver reads each input file once (hashing it as it reads: the
  resume record), ships the bytes through Ray's object store, and the task writes them to a temporary
  folder on its node; the task returns the finished session folder's files, which the driver installs
  into ``OUT/sessions/<id>`` atomically. Rows and records name the driver's paths, so the dataset is the
  same, row for row and byte for byte, as a local run's. At most :data:`INFLIGHT_BYTES` of input (and at
  least one session) are in flight at a time.
* **Retries.** A task whose worker dies (OOM kill, segfault, a lost node) is retried
  (:data:`RAY_MAX_RETRIES`, ``retry_exceptions`` for an exception escaping the task); after the last
  attempt the session is reported failed with Ray's reason, never lost. A bad recording is not retried:
  the task reports it like the local pool does.
* ``"local"`` starts a private Ray instance on this machine (stopped at the end) that ends with this
  process even after kill -9: its processes carry a marker and a watchdog kills them
  (:class:`nli_taxonomy.processes.ProcessReaper`; Ray's own agents would wait for a minute and more on the dead
  GCS). A connected session (``ray.init`` already called, as the tests do) is used as it is.

Every node needs nli-coach installed with its models (the bundled Whisper/Silero, or the same
``--stt-model`` path). Test hook: with ``$NLI_TRANSCRIBE_FAULT_DIR`` set, a task whose session id names a
file there holding a count > 0 decrements it and kills its worker process (``os._exit``).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
from pathlib import Path, PurePosixPath
from typing import Callable

from corpus.pipeline import (
    PipelineError,
    SessionResult,
    TranscribeConfig,
    run_session,
    install_session,
    session_entry,
)
from corpus.session import Session
from nli_taxonomy.processes import ProcessReaper

RAY_MAX_RETRIES = 2
"""Retries of a session's task after its worker died (so 3 attempts in all)."""
INFLIGHT_BYTES = 2 << 30
"""Input bytes shipped to tasks that have not finished yet, at most (at least one session is in flight)."""
FAULT_ENV = "NLI_TRANSCRIBE_FAULT_DIR"


def _import_ray():
    try:
        import ray
    except ModuleNotFoundError:
        raise PipelineError("--ray needs Ray: pip install 'nli-coach[ray]'") from None
    return ray


_reaper: ProcessReaper | None = None  # the watchdog of the private instance connect("local") started


def connect(address: str) -> bool:
    """Connect to (or, for ``"local"``, start) Ray; returns whether this call started it (and must stop it)."""
    global _reaper
    ray = _import_ray()
    if ray.is_initialized():
        return False
    try:
        if address == "local":
            _reaper = ProcessReaper()  # before ray.init: a kill -9 during start-up leaves nothing either
            ray.init(num_cpus=max(os.cpu_count() or 1, 1), include_dashboard=False, log_to_driver=False)
        else:
            ray.init(address=address, log_to_driver=False)
    except (ConnectionError, RuntimeError, ValueError) as e:
        disconnect()
        raise PipelineError(f"--ray {address}: cannot connect to a Ray cluster there ({e})") from None
    return True


def disconnect() -> None:
    """Stop the Ray instance :func:`connect` started (or leave the cluster it joined)."""
    global _reaper
    try:
        _import_ray().shutdown()
    finally:
        if _reaper is not None:
            _reaper.close()
            _reaper = None


def read_input(path: Path) -> tuple[bytes, dict]:
    """A file's bytes and its resume record (:func:`corpus.pipeline.file_record`), from one read."""
    st = path.stat()
    data = path.read_bytes()
    return data, {
        "path": str(path),
        "size": st.st_size,
        "mtime_ns": st.st_mtime_ns,
        "sha256": hashlib.sha256(data).hexdigest(),
    }


def _maybe_crash(session_id: str) -> None:
    d = os.environ.get(FAULT_ENV)
    if not d:
        return
    f = Path(d) / session_id
    try:
        n = int(f.read_text().strip() or "0")
    except (OSError, ValueError):
        return
    if n > 0:
        f.write_text(str(n - 1))
        os._exit(86)


def session_task(
    session: Session, config: TranscribeConfig, fingerprint: dict, audio: bytes, video: bytes | None
) -> tuple[SessionResult, dict[str, bytes]]:
    """One session on a Ray worker: ``(result, {relative path: bytes} of the finished session folder)``."""
    _maybe_crash(session.session_id)
    with tempfile.TemporaryDirectory(prefix="nli-transcribe-") as d:
        work = Path(d)
        (work / "in").mkdir()
        audio_file = work / "in" / f"audio{session.audio_path.suffix}"
        audio_file.write_bytes(audio)
        video_file = None
        if session.video_path is not None:
            video_file = audio_file
            if video is not None:
                video_file = work / "in" / f"video{session.video_path.suffix}"
                video_file.write_bytes(video)
        r = run_session(
            session, str(work / "out"), config, fingerprint=fingerprint, audio_file=audio_file, video_file=video_file
        )
        files: dict[str, bytes] = {}
        if r.status == "done":
            root = work / "out" / "sessions" / session.session_id
            files = {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}
        return r, files


def install_files(out: Path, session_id: str, files: dict[str, bytes]) -> None:
    """Write a task's session folder into ``OUT/sessions/<id>`` (built aside, then moved in)."""
    tmp = out / "sessions" / f".{session_id}.{os.getpid()}.ray.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    for rel, data in files.items():
        rp = PurePosixPath(rel)
        if rp.is_absolute() or ".." in rp.parts:
            raise ValueError(f"session {session_id!r}: a task returned an unsafe path {rel!r}")
        p = tmp.joinpath(*rp.parts)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(data)
    install_session(tmp, out / "sessions" / session_id)


def _reason(e: Exception) -> str:
    lines = [x for x in str(e).strip().splitlines() if x.strip()]
    return f"{type(e).__name__}: {lines[0] if lines else ''}".strip()


def run_on_ray(
    todo: list[Session], out: Path, config: TranscribeConfig, on_done: Callable[[SessionResult], None]
) -> None:
    """Run ``todo`` as Ray tasks into ``out`` (after :func:`connect`); ``on_done`` gets every session's result,
    in finishing order."""
    ray = _import_ray()
    pending: dict = {}  # ObjectRef -> (session, input bytes)
    try:
        task = ray.remote(num_cpus=max(config.cpu_threads, 1), max_retries=RAY_MAX_RETRIES, retry_exceptions=True)(
            session_task
        )
        queue = list(reversed(todo))

        def submit() -> None:
            s = queue.pop()
            try:
                audio, fa = read_input(s.audio_path)
                video, inputs = None, {"audio": fa}
                if s.video_path is not None:
                    inputs["video"] = fa
                    if s.video_path != s.audio_path:
                        video, inputs["video"] = read_input(s.video_path)
            except OSError as e:
                on_done(SessionResult(s.session_id, "failed", error=f"{type(e).__name__}: {e}"))
                return
            fingerprint = {"inputs": inputs, "entry": session_entry(s), "settings": config.output_settings()}
            ref = task.remote(s, config, fingerprint, audio, video)
            pending[ref] = (s, len(audio) + len(video or b""))

        while queue or pending:
            while queue and (not pending or sum(n for _, n in pending.values()) < INFLIGHT_BYTES):
                submit()
            if not pending:
                continue
            (ref,), _ = ray.wait(list(pending), num_returns=1)
            s, _ = pending.pop(ref)
            try:
                r, files = ray.get(ref)
                if r.status == "done":
                    install_files(out, s.session_id, files)
            except ray.exceptions.RayError as e:
                r = SessionResult(
                    s.session_id, "failed", error=f"Ray task failed after {RAY_MAX_RETRIES + 1} attempts: {_reason(e)}"
                )
            except OSError as e:
                r = SessionResult(s.session_id, "failed", error=f"cannot write the session into {out}: {e}")
            on_done(r)
    except KeyboardInterrupt:
        for ref in pending:
            ray.cancel(ref, force=True)
        raise


class RaySessions:
    """``run_pipeline(..., runner=RaySessions(address))``: the sessions to do as Ray tasks (a
    :class:`corpus.pipeline.SessionRunner`). ``address``: ``"local"``, ``"auto"`` or ``HOST:PORT``."""

    def __init__(self, address: str) -> None:
        self.address = address
        self._started = False

    def open(self) -> None:
        self._started = connect(self.address)

    def run(
        self, todo: list[Session], out: Path, config: TranscribeConfig, on_done: Callable[[SessionResult], None]
    ) -> None:
        run_on_ray(todo, out, config, on_done)

    def close(self) -> None:
        if self._started:  # a cluster we only joined stays up
            disconnect()
            self._started = False
