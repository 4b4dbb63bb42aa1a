"""The annotation web app: a FastAPI JSON API plus plain HTML/JS/CSS shipped in ``static/`` (no CDN).

Two modes. **Single user** (the default): bound to loopback, no login, the annotator types a name. **Team mode**
(``--team``, and always for a non-loopback ``--host``): each annotator logs in with their own token
(:mod:`annotation.users`) and every write is recorded under the token's name. In both modes every request goes
through :class:`annotation.security.SecurityMiddleware` (Host / DNS rebinding, request size, Origin and JSON
content type on writes, tokens and CSRF in team mode); media are served only from inside the dataset folder(s)
(anything else, ``..`` included, is a 404), and a malformed request gets a 4xx with a message saying what was wrong.
"""

from __future__ import annotations

import errno
import ipaddress
import logging
import socket
from pathlib import Path
from typing import Any, Callable

from nli_taxonomy.extras import require_extra

require_extra("annotate", what="annotation.server (the web app)", modules=("fastapi", "uvicorn"))

from fastapi import Request, Response  # noqa: E402  module level: the routes' annotations are resolved here (see the bodies below)
from pydantic import BaseModel, Field  # noqa: E402

from annotation.agreement import agreement_report
from annotation.dataset import resolve_media
from annotation.security import DEFAULT_MAX_BODY_BYTES, SecurityMiddleware, ServerSecurity, normalise_host
from annotation.session import AdjudicationError, AnnotationSession, ConflictError, Order
from annotation.store import EventConflictError, StoreError
from annotation.users import SESSION_TTL_S, csrf_for

__all__ = [
    "DEFAULT_MAX_BODY_BYTES",
    "BindError",
    "RemoteBindError",
    "ServerSecurity",
    "bind_socket",
    "check_host",
    "create_app",
    "display_url",
    "is_loopback",
    "serve",
]

log = logging.getLogger("annotation")
STATIC_DIR = Path(__file__).with_name("static")


# Request bodies (module level: pydantic resolves their annotations here).
# ``annotator``: required in single-user mode; in team mode it may be left out (the token says who), and any other
# name than the token's is refused.
class LabelBody(BaseModel):
    annotator: str | None = Field(default=None, min_length=1, max_length=64)
    labels: list[str]
    note: str | None = Field(default=None, max_length=4000)
    event_id: str | None = Field(default=None, max_length=64)


class SkipBody(BaseModel):
    annotator: str | None = Field(default=None, min_length=1, max_length=64)
    note: str | None = Field(default=None, max_length=4000)
    event_id: str | None = Field(default=None, max_length=64)


class TranscriptBody(BaseModel):
    annotator: str | None = Field(default=None, min_length=1, max_length=64)
    text: str = Field(min_length=1, max_length=4000)
    base_version: int | None = None
    event_id: str | None = Field(default=None, max_length=64)


class UndoBody(BaseModel):
    annotator: str | None = Field(default=None, min_length=1, max_length=64)
    scope: str = "annotate"
    event_id: str | None = Field(default=None, max_length=64)


class AdjudicateBody(BaseModel):
    annotator: str | None = Field(default=None, min_length=1, max_length=64)
    labels: list[str] = Field(min_length=1)
    event_id: str | None = Field(default=None, max_length=64)
    force: bool = False  # a forced review of an item without a disagreement (needs a reason; logged as such)
    reason: str | None = Field(default=None, max_length=4000)


class LoginBody(BaseModel):
    token: str = Field(min_length=1, max_length=200)


class RemoteBindError(ValueError):
    """A ``--host`` that is malformed, or not loopback while nothing enforces authentication."""


class BindError(OSError):
    """The port cannot be listened on (in use, privileged, not an address of this machine); says which and what to do."""


def is_loopback(host: str) -> bool:
    """Whether ``host`` (normalised, see :func:`check_host`) is only reachable from this machine."""
    if host.lower() == "localhost":
        return True
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        try:
            ip = ipaddress.ip_address(socket.gethostbyname(host))
        except (OSError, ValueError):
            raise RemoteBindError(f"cannot resolve host {host!r}; use 127.0.0.1") from None
    return ip.is_loopback


def check_host(host: str, allow_remote: bool = False) -> str:
    """The normalised ``host`` (``[::1]`` -> ``::1``); refuse a malformed one, and any address other than loopback
    unless ``allow_remote`` (the caller serves in team mode, with annotator tokens)."""
    try:
        host = normalise_host(host)
    except ValueError as e:
        raise RemoteBindError(str(e)) from None
    if allow_remote:
        return host
    if not is_loopback(host):
        raise RemoteBindError(
            f"refusing to serve annotations on {host} without authentication: that address is reachable from other machines. "
            "Give each annotator a token first: `nli annotate users add DATASET NAME` (it prints the token once; the annotator "
            "pastes it on the page); a non-loopback --host then serves in team mode, and every label is recorded under the "
            "token's annotator. --allow-remote no longer serves without tokens. Or keep 127.0.0.1 and use an SSH tunnel."
        )
    return host


def display_url(host: str, port: int) -> str:
    """The address to open: a wildcard bind is shown as this machine's name, an IPv6 address in brackets."""
    shown = socket.gethostname() if host in ("0.0.0.0", "::") else host
    if ":" in shown:
        shown = f"[{shown}]"
    return f"http://{shown}:{port}/"


def bind_socket(host: str, port: int) -> socket.socket:
    """Listen on ``host:port`` now (before printing any address), or raise :class:`BindError` saying why not."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    # proto=IPPROTO_TCP: asyncio sets TCP_NODELAY only on such sockets; without it every keep-alive request
    # after the first waits ~40 ms (Nagle + delayed ACK on the response's two writes)
    sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.bind((host, port))
        sock.listen(2048)
    except OSError as e:
        sock.close()
        if e.errno == errno.EADDRINUSE:
            msg = f"port {port} on {host} is already in use (another `nli annotate`?): stop it, or pick another with --port"
        elif e.errno == errno.EACCES:
            msg = f"port {port} on {host}: permission denied (ports below 1024 need root): pick another with --port"
        elif e.errno == errno.EADDRNOTAVAIL:
            msg = f"cannot listen on {host}: not an address of this machine ({e.strerror}); check --host"
        else:
            msg = f"cannot listen on {host} port {port}: {e.strerror or e}; check --host and --port"
        raise BindError(e.errno, msg) from None
    sock.set_inheritable(True)
    return sock


def create_app(session: AnnotationSession, security: ServerSecurity | None = None):
    """Build the FastAPI app over one :class:`AnnotationSession`; ``security`` defaults to the single-user
    loopback server (no login; Host, size and Origin checks as for every server)."""
    from fastapi import Body, FastAPI, HTTPException, Query
    from fastapi.exceptions import RequestValidationError
    from fastapi.responses import FileResponse, JSONResponse
    from fastapi.staticfiles import StaticFiles

    sec = security or ServerSecurity()
    app = FastAPI(
        title=f"nli-coach annotation: {session.utterances.name}", docs_url=None, redoc_url=None, openapi_url=None
    )
    app.add_middleware(SecurityMiddleware, security=sec)

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError):
        msgs = []
        for err in exc.errors():
            where = ".".join(str(p) for p in err.get("loc", ()) if p != "body") or "body"
            if err.get("type") == "json_invalid":
                msgs.append(
                    f"body is not valid JSON ({err.get('ctx', {}).get('error', 'parse error')} at position {where})"
                )
                continue
            msgs.append(f"{where}: {err.get('msg', 'invalid')}")
        return JSONResponse(status_code=422, content={"error": "malformed request: " + "; ".join(msgs), "detail": msgs})

    @app.exception_handler(HTTPException)
    async def _http(request: Request, exc: HTTPException):
        return JSONResponse(
            status_code=exc.status_code, content={"error": str(exc.detail)}, headers=getattr(exc, "headers", None)
        )

    def item_or_404(item_id: str) -> None:
        if item_id not in session.utterances:
            raise HTTPException(404, f"no utterance with id {item_id!r} in {session.utterances.name}")

    def guard(fn, *args, **kwargs) -> Any:
        try:
            return fn(*args, **kwargs)
        except (ConflictError, EventConflictError) as e:
            raise HTTPException(409, str(e)) from None
        except AdjudicationError as e:
            raise HTTPException(e.status, str(e)) from None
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

    def who(request: Request, claimed: str | None) -> str:
        """The annotator a request acts for: in team mode the token's (another name is refused), else the one given."""
        if sec.team:
            user = getattr(request.state, "annotator", None)
            if user is None:  # the middleware lets no such request through; belt and braces
                raise HTTPException(401, "team mode: log in with your annotator token")
            if claimed is not None and claimed.strip() != user:
                raise HTTPException(
                    403,
                    f"you are logged in as {user!r} (team mode): you cannot act as {claimed.strip()!r}; "
                    "each annotator uses their own token",
                )
            return user
        if claimed is None:
            raise HTTPException(422, "malformed request: annotator: Field required (the annotator's name)")
        return claimed

    @app.get("/api/session")
    def auth_session(request: Request):
        """What the page needs before anything else: the mode, and in team mode who is logged in (and the csrf value)."""
        if not sec.team:
            return {"team": False}
        token = getattr(request.state, "token", None)
        return {
            "team": True,
            "annotator": getattr(request.state, "annotator", None),
            "role": getattr(request.state, "role", None),
            "csrf": csrf_for(token) if token else None,
        }

    if sec.team:

        @app.post("/api/login")
        def login(request: Request, response: Response, body: LoginBody = Body(...)):
            """Check the token and open a server-side session: the cookie holds a session id, never the token."""
            token = body.token.strip()
            address = request.client.host if request.client else "?"
            owner = sec.users.owner_of(token)
            refused = sec.limiter.refusal(address, owner)
            if refused is not None:
                raise HTTPException(429, refused[0], headers={"Retry-After": str(refused[1])})
            acct = sec.users.identify(token)
            if acct is None:
                sec.limiter.failed(address, owner)
                raise HTTPException(
                    401,
                    "the token is not valid (mistyped, replaced, or its annotator was removed); "
                    "ask whoever runs the server for yours (`nli annotate users add DATASET NAME`)",
                )
            sid = sec.users.open_session(acct.name)
            response.set_cookie(
                sec.cookie_name,
                sid,
                httponly=True,
                samesite="strict",
                path="/",
                max_age=int(SESSION_TTL_S),
                secure=request.url.scheme == "https",
            )
            return {"annotator": acct.name, "role": acct.role, "csrf": csrf_for(sid)}

        @app.post("/api/logout")
        def logout(request: Request, response: Response):
            """End the login session on the server (its cookie stops working everywhere) and drop the cookie."""
            revoked = sec.users.close_session(request.cookies.get(sec.cookie_name))
            response.delete_cookie(sec.cookie_name, path="/", httponly=True, samesite="strict")
            return {"ok": True, "revoked": revoked}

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
    def queue(
        request: Request,
        annotator: str | None = Query(default=None, min_length=1, max_length=64),
        order: str | None = None,
    ):
        return guard(session.queue, who(request, annotator), order_of(order))

    @app.get("/api/items/{item_id}")
    def item(request: Request, item_id: str, annotator: str | None = Query(default=None, min_length=1, max_length=64)):
        annotator = who(request, annotator)
        item_or_404(item_id)
        return guard(session.item_view, item_id, annotator)

    def record(action: Callable[..., Any], item_id: str, annotator: str, *args: Any, **kwargs: Any) -> dict[str, Any]:
        """One annotator event on one item: the event, the item as it is now, and the annotator's progress."""
        item_or_404(item_id)
        ev = guard(action, item_id, annotator, *args, **kwargs)
        return {
            "event": ev.to_json(),
            "item": session.item_view(item_id, annotator),
            "progress": session.progress(annotator),
        }

    @app.post("/api/items/{item_id}/label")
    def label(request: Request, item_id: str, body: LabelBody = Body(...)):
        return record(
            session.label, item_id, who(request, body.annotator), body.labels, note=body.note, event_id=body.event_id
        )

    @app.post("/api/items/{item_id}/skip")
    def skip(request: Request, item_id: str, body: SkipBody = Body(...)):
        return record(session.skip, item_id, who(request, body.annotator), note=body.note, event_id=body.event_id)

    @app.post("/api/items/{item_id}/transcript")
    def transcript(request: Request, item_id: str, body: TranscriptBody = Body(...)):
        return record(
            session.edit_transcript,
            item_id,
            who(request, body.annotator),
            body.text,
            base_version=body.base_version,
            event_id=body.event_id,
        )

    @app.post("/api/undo")
    def undo(request: Request, body: UndoBody = Body(...)):
        annotator = who(request, body.annotator)
        ev = guard(session.undo, annotator, scope=body.scope, event_id=body.event_id)
        if ev is None:
            return {"undone": None, "item_id": None, "progress": guard(session.progress, annotator)}
        return {"undone": ev.undoes, "item_id": ev.item_id, "progress": session.progress(annotator)}

    @app.get("/api/agreement")
    def agreement():
        rep = agreement_report(session.store, session.taxonomy, session.utterances)
        rep.pop("disagreements")
        return rep

    @app.get("/api/disagreements")
    def disagreement_list():
        return {"items": session.disagreement_views()}

    @app.post("/api/items/{item_id}/adjudicate")
    def adjudicate(request: Request, item_id: str, body: AdjudicateBody = Body(...)):
        annotator = who(request, body.annotator)
        item_or_404(item_id)
        role = (
            getattr(request.state, "role", None) if sec.team else None
        )  # team mode: the account's; else the database's
        ev = guard(
            session.adjudicate,
            item_id,
            annotator,
            body.labels,
            role=role,
            force=body.force,
            reason=body.reason,
            event_id=body.event_id,
        )
        return {"event": ev.to_json(), **session.adjudication_status(item_id, annotator)}

    return app


def serve(
    session: AnnotationSession,
    host: str = "127.0.0.1",
    port: int = 8765,
    *,
    allow_remote: bool = False,
    security: ServerSecurity | None = None,
    sock: socket.socket | None = None,
    on_ready: Callable[[], None] | None = None,
) -> None:
    """Run the app with uvicorn until interrupted (every click is already committed).

    A non-loopback ``host`` needs team mode (``security.users``); ``allow_remote`` alone no longer serves
    without tokens. The port is bound first (:class:`BindError` when it cannot be), and ``on_ready`` is called
    once the server accepts connections, so an address is printed only when it works.
    """
    del allow_remote  # kept for callers of the old signature: authentication, not a flag, decides now
    host = normalise_host(host)
    security = security or ServerSecurity(bind_host=host, port=port)
    check_host(host, allow_remote=security.team)
    sock = sock or bind_socket(host, port)
    import uvicorn

    class _Server(uvicorn.Server):
        async def startup(self, sockets=None):
            await super().startup(sockets=sockets)
            if self.started and on_ready is not None:
                on_ready()

    app = create_app(session, security)
    log.info(
        "annotating %s (%d utterances) at %s  (db: %s)",
        session.utterances.name,
        len(session.utterances),
        display_url(host, port),
        session.store.path,
    )
    _Server(uvicorn.Config(app, log_level="warning", server_header=False)).run(sockets=[sock])
