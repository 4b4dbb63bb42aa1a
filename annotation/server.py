"""The annotation web app: a FastAPI JSON API plus plain HTML/JS/CSS shipped in ``static/`` (no CDN).

Security on a shared machine: it binds to 127.0.0.1 unless ``--allow-remote`` is given, serves
media only from inside the dataset folder(s) (anything else, ``..`` included, is a 404), and
answers a malformed request with a 4xx and a message saying what was wrong.
"""

from __future__ import annotations

import ipaddress
import logging
import socket
from pathlib import Path
from typing import Any

from pydantic import BaseModel, Field

from annotation.agreement import agreement_report
from annotation.dataset import resolve_media
from annotation.session import AnnotationSession, ConflictError, Order
from annotation.store import StoreError

log = logging.getLogger("annotation")
STATIC_DIR = Path(__file__).with_name("static")


# Request bodies (module level: pydantic resolves their annotations here).
class LabelBody(BaseModel):
    annotator: str = Field(min_length=1, max_length=64)
    labels: list[str]
    note: str | None = Field(default=None, max_length=4000)
    event_id: str | None = Field(default=None, max_length=64)


class SkipBody(BaseModel):
    annotator: str = Field(min_length=1, max_length=64)
    note: str | None = Field(default=None, max_length=4000)
    event_id: str | None = Field(default=None, max_length=64)


class TranscriptBody(BaseModel):
    annotator: str = Field(min_length=1, max_length=64)
    text: str = Field(min_length=1, max_length=4000)
    base_version: int | None = None
    event_id: str | None = Field(default=None, max_length=64)


class UndoBody(BaseModel):
    annotator: str = Field(min_length=1, max_length=64)
    scope: str = "annotate"
    event_id: str | None = Field(default=None, max_length=64)


class AdjudicateBody(BaseModel):
    annotator: str = Field(min_length=1, max_length=64)
    labels: list[str] = Field(min_length=1)
    event_id: str | None = Field(default=None, max_length=64)


class RemoteBindError(ValueError):
    """Binding to a non-loopback address without ``--allow-remote``."""


def check_host(host: str, allow_remote: bool = False) -> str:
    """Refuse any address other than loopback unless ``allow_remote``: the app has no passwords."""
    if allow_remote:
        return host
    if host == "localhost":
        return host
    try:
        ip = ipaddress.ip_address(host.strip("[]"))
    except ValueError:
        try:
            ip = ipaddress.ip_address(socket.gethostbyname(host))
        except (OSError, ValueError):
            raise RemoteBindError(f"cannot resolve host {host!r}; use 127.0.0.1") from None
    if not ip.is_loopback:
        raise RemoteBindError(
            f"refusing to serve annotations on {host}: it is reachable from other machines and the app has no "
            "passwords. Use 127.0.0.1 (and an SSH tunnel), or pass --allow-remote if you really mean it."
        )
    return host


def create_app(session: AnnotationSession):
    """Build the FastAPI app over one :class:`AnnotationSession`."""
    from fastapi import Body, FastAPI, HTTPException, Query, Request
    from fastapi.exceptions import RequestValidationError
    from fastapi.responses import FileResponse, JSONResponse
    from fastapi.staticfiles import StaticFiles

    app = FastAPI(title=f"nli-coach annotation: {session.utterances.name}", docs_url=None, redoc_url=None, openapi_url=None)

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError):
        msgs = []
        for err in exc.errors():
            where = ".".join(str(p) for p in err.get("loc", ()) if p != "body") or "body"
            if err.get("type") == "json_invalid":
                msgs.append(f"body is not valid JSON ({err.get('ctx', {}).get('error', 'parse error')} at position {where})")
                continue
            msgs.append(f"{where}: {err.get('msg', 'invalid')}")
        return JSONResponse(status_code=422, content={"error": "malformed request: " + "; ".join(msgs), "detail": msgs})

    @app.exception_handler(HTTPException)
    async def _http(request: Request, exc: HTTPException):
        return JSONResponse(status_code=exc.status_code, content={"error": str(exc.detail)})

    def item_or_404(item_id: str) -> None:
        if item_id not in session.utterances:
            raise HTTPException(404, f"no utterance with id {item_id!r} in {session.utterances.name}")

    def guard(fn, *args, **kwargs) -> Any:
        try:
            return fn(*args, **kwargs)
        except ConflictError as e:
            raise HTTPException(409, str(e)) from None
        except (StoreError, ValueError) as e:
            raise HTTPException(400, str(e)) from None
        except KeyError as e:
            raise HTTPException(404, str(e.args[0] if e.args else e)) from None

    def order_of(order: str | None) -> Order:
        if order is None:
            return session.default_order
        try:
            return Order(order)
        except ValueError:
            raise HTTPException(400, f"unknown order {order!r}; use one of {[o.value for o in Order]}") from None

    @app.get("/", include_in_schema=False)
    def index():
        return FileResponse(STATIC_DIR / "index.html", media_type="text/html")

    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")

    @app.get("/media/{rel:path}")
    def media(rel: str):
        path = resolve_media(session.media_roots, rel)
        if path is None:  # outside the dataset folder, not a media file, or missing: all the same 404
            raise HTTPException(404, f"no media file {rel!r} in the dataset folder")
        return FileResponse(path)

    @app.get("/api/config")
    def config():
        return session.config()

    @app.get("/api/queue")
    def queue(annotator: str = Query(min_length=1, max_length=64), order: str | None = None):
        return guard(session.queue, annotator, order_of(order))

    @app.get("/api/items/{item_id}")
    def item(item_id: str, annotator: str = Query(min_length=1, max_length=64)):
        item_or_404(item_id)
        return guard(session.item_view, item_id, annotator)

    def _done(ev, item_id: str, annotator: str) -> dict[str, Any]:
        return {"event": ev.to_json(), "item": session.item_view(item_id, annotator), "progress": session.progress(annotator)}

    @app.post("/api/items/{item_id}/label")
    def label(item_id: str, body: LabelBody = Body(...)):
        item_or_404(item_id)
        ev = guard(session.label, item_id, body.annotator, body.labels, note=body.note, event_id=body.event_id)
        return _done(ev, item_id, body.annotator)

    @app.post("/api/items/{item_id}/skip")
    def skip(item_id: str, body: SkipBody = Body(...)):
        item_or_404(item_id)
        ev = guard(session.skip, item_id, body.annotator, note=body.note, event_id=body.event_id)
        return _done(ev, item_id, body.annotator)

    @app.post("/api/items/{item_id}/transcript")
    def transcript(item_id: str, body: TranscriptBody = Body(...)):
        item_or_404(item_id)
        ev = guard(session.edit_transcript, item_id, body.annotator, body.text, base_version=body.base_version, event_id=body.event_id)
        return _done(ev, item_id, body.annotator)

    @app.post("/api/undo")
    def undo(body: UndoBody = Body(...)):
        ev = guard(session.undo, body.annotator, scope=body.scope, event_id=body.event_id)
        if ev is None:
            return {"undone": None, "item_id": None, "progress": guard(session.progress, body.annotator)}
        return {"undone": ev.undoes, "item_id": ev.item_id, "progress": session.progress(body.annotator)}

    @app.get("/api/agreement")
    def agreement():
        rep = agreement_report(session.store, session.taxonomy, session.utterances)
        rep.pop("disagreements")
        return rep

    @app.get("/api/disagreements")
    def disagreement_list():
        return {"items": session.disagreement_views()}

    @app.post("/api/items/{item_id}/adjudicate")
    def adjudicate(item_id: str, body: AdjudicateBody = Body(...)):
        item_or_404(item_id)
        ev = guard(session.adjudicate, item_id, body.annotator, body.labels, event_id=body.event_id)
        return {"event": ev.to_json()}

    return app


def serve(session: AnnotationSession, host: str = "127.0.0.1", port: int = 8765, *, allow_remote: bool = False) -> None:
    """Run the app with uvicorn until interrupted (every click is already committed)."""
    check_host(host, allow_remote)
    import uvicorn

    app = create_app(session)
    log.info("annotating %s (%d utterances) at http://%s:%d/  (db: %s)", session.utterances.name, len(session.utterances), host, port, session.store.path)
    uvicorn.run(app, host=host, port=port, log_level="warning")
