"""What the annotation server checks on every request, before the app sees it (one ASGI middleware).

1. **Host** (DNS rebinding): a web page whose name is re-pointed to 127.0.0.1 becomes same-origin with the
   server, so the ``Host`` header must be one of the server's own names: ``localhost``, a loopback address,
   the bound address, and in team mode any IP literal (an IP cannot be rebound) when bound to a wildcard or
   public address, this machine's host name, and the ``--allowed-host`` names. Anything else: 421.
2. **Size**: a body over ``max_body_bytes`` (1 MB by default) is refused with 413, from ``Content-Length``
   before reading anything, and while streaming for a chunked body.
3. **Writes** (any method but GET/HEAD/OPTIONS): an ``Origin`` header, when present, must be this server
   (same host and port as the request's ``Host``, or an ``--allowed-host`` name): otherwise 403; and the body
   must be ``application/json`` (415), which a foreign page cannot send without a CORS preflight, and this
   server never answers a preflight with CORS headers.
4. **Team mode** (:mod:`annotation.users`): every request but the page, its static files and the
   session/login/logout calls needs a token as ``Authorization: Bearer TOKEN``, or the login cookie (a
   server-side session id that logout revokes): 401 otherwise. A write that relies on the cookie must also
   carry ``X-CSRF-Token``: 403 otherwise. The account's name and role are put in ``request.state.annotator``
   and ``request.state.role``; the routes record every write under that name.
5. **Failed logins** (a wrong token at ``/api/login`` or as a Bearer header) are counted per client address
   and per account (the token's key id names it): after :data:`LOGIN_FAILURES_ALLOWED` in
   :data:`LOGIN_WINDOW_S` seconds, every login or Bearer request from that address or for that account gets
   429 with ``Retry-After`` until the oldest failure is a window old. Behind a reverse proxy every client has
   the proxy's address, so the per-address limit is shared there.

Every answer also gets ``X-Frame-Options: DENY`` (no clickjacking of the label buttons),
``Cross-Origin-Resource-Policy: same-origin`` (no embedding the audio or frames elsewhere),
``X-Content-Type-Options: nosniff`` and ``Referrer-Policy: no-referrer``.
"""

from __future__ import annotations

import hmac
import ipaddress
import json
import math
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Awaitable, Callable
from urllib.parse import urlsplit

from annotation.users import CSRF_HEADER, UserStore, csrf_for

DEFAULT_MAX_BODY_BYTES = 1_000_000
LOGIN_FAILURES_ALLOWED = 5
LOGIN_WINDOW_S = 60.0
_MAX_TRACKED = 10_000  # addresses / accounts with recent failures kept in memory; older ones are dropped first
LOOPBACK_NAMES = frozenset({"localhost", "127.0.0.1", "::1"})
SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
# Reachable without a token in team mode: the page and its code (to show the login box), and the login itself.
PUBLIC_PATHS = frozenset({"/", "/api/session", "/api/login", "/api/logout", "/favicon.ico"})
PUBLIC_PREFIXES = ("/static/",)
_WILDCARDS = frozenset({"0.0.0.0", "::"})
_PROTECTIVE_HEADERS = (
    (b"x-content-type-options", b"nosniff"),
    (b"x-frame-options", b"DENY"),
    (b"cross-origin-resource-policy", b"same-origin"),
    (b"referrer-policy", b"no-referrer"),
)


def normalise_host(host: str) -> str:
    """``--host`` as uvicorn and :mod:`socket` want it: ``[::1]`` -> ``::1``, ``[127.0.0.1]`` -> ``127.0.0.1``;
    a URL, a port or unbalanced brackets are refused with a message saying what to give instead."""
    h = (host or "").strip()
    if h.startswith("[") or h.endswith("]"):
        if not (h.startswith("[") and h.endswith("]")):
            raise ValueError(f"--host {host!r}: unbalanced brackets; give an address such as 127.0.0.1 or ::1")
        inner = h[1:-1].strip()
        try:
            ipaddress.ip_address(inner)
        except ValueError:
            raise ValueError(
                f"--host {host!r}: brackets are only for an IP address (e.g. [::1]); give a host name without them"
            ) from None
        h = inner
    if not h:
        raise ValueError("--host is empty: give an address such as 127.0.0.1")
    if "/" in h or any(c.isspace() for c in h) or h.count(":") == 1:
        raise ValueError(
            f"--host {host!r} is not a host name or IP address: no scheme, port or path (e.g. 127.0.0.1; the port goes in --port)"
        )
    return h


def _ip(h: str) -> ipaddress.IPv4Address | ipaddress.IPv6Address | None:
    try:
        return ipaddress.ip_address(h)
    except ValueError:
        return None


def split_host_header(value: str) -> tuple[str, int | None] | None:
    """``Host`` header -> (lower-case host name without brackets, port or None); None when malformed."""
    v = value.strip()
    if not v:
        return None
    if v.startswith("["):
        end = v.find("]")
        if end < 0:
            return None
        name, rest = v[1:end], v[end + 1 :]
        if rest and not rest.startswith(":"):
            return None
        port = rest[1:] if rest else ""
        if _ip(name) is None:
            return None
    else:
        if v.count(":") > 1:
            return None
        name, _, port = v.partition(":")
    if not name or (port and not port.isdigit()) or any(c.isspace() or c in "/\\@" for c in name):
        return None
    return name.lower(), int(port) if port else None


def _clock() -> float:
    return time.monotonic()


class LoginLimiter:
    """Failed logins in a sliding window, per client address and per account, kept in the server's memory (a
    restart forgets them, which costs a guesser nothing: a token's secret has 256 random bits)."""

    def __init__(self, limit: int = LOGIN_FAILURES_ALLOWED, window_s: float = LOGIN_WINDOW_S) -> None:
        self.limit, self.window_s = limit, window_s
        self._fails: dict[str, deque[float]] = {}
        self._lock = threading.Lock()

    @staticmethod
    def _keys(address: str, account: str | None) -> list[tuple[str, str]]:
        keys = [(f"addr:{address}", f"address {address}")]
        if account is not None:
            keys.insert(0, (f"user:{account}", f"annotator {account!r}"))
        return keys

    def wait(self, address: str, account: str | None) -> tuple[int, str] | None:
        """(seconds to wait, what is held) when this address or account used up its failures, else None."""
        now = _clock()
        with self._lock:
            for key, what in self._keys(address, account):
                q = self._fails.get(key)
                while q and q[0] <= now - self.window_s:
                    q.popleft()
                if q is not None and not q:
                    del self._fails[key]
                elif q is not None and len(q) >= self.limit:
                    return max(1, math.ceil(q[0] + self.window_s - now)), what
        return None

    def failed(self, address: str, account: str | None) -> None:
        now = _clock()
        with self._lock:
            for key, _ in self._keys(address, account):
                self._fails.setdefault(key, deque()).append(now)
            if len(self._fails) > _MAX_TRACKED:
                for k in [k for k, q in self._fails.items() if q[-1] <= now - self.window_s]:
                    del self._fails[k]

    def refusal(self, address: str, account: str | None) -> tuple[str, int] | None:
        """The 429 message and Retry-After seconds when held, else None."""
        held = self.wait(address, account)
        if held is None:
            return None
        secs, what = held
        return (
            f"too many failed logins for {what}: try again in {secs} s (at most {self.limit} wrong tokens per "
            f"{int(self.window_s)} s per annotator and per address)",
            secs,
        )


@dataclass(frozen=True)
class ServerSecurity:
    """How one server checks requests. The default is the single-user loopback server (no login)."""

    bind_host: str = "127.0.0.1"
    port: int | None = None
    users: UserStore | None = None  # team mode when set
    allowed_hosts: tuple[str, ...] = ()
    max_body_bytes: int = DEFAULT_MAX_BODY_BYTES
    limiter: LoginLimiter = field(default_factory=LoginLimiter, repr=False, compare=False)
    _names: frozenset[str] = field(default=frozenset(), init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.allowed_hosts and self.users is None:
            raise ValueError(
                "--allowed-host makes the app reachable under other names: it needs team mode (--team and annotator tokens)"
            )
        if self.max_body_bytes < 1:
            raise ValueError("the request size limit must be at least 1 byte")
        names = (
            set(LOOPBACK_NAMES)
            | {normalise_host(self.bind_host).lower()}
            | {h.strip().lower() for h in self.allowed_hosts}
        )
        if self.team and not self.loopback_bind:  # reached by the machine's own name too
            for n in (socket.gethostname(), socket.getfqdn()):
                if n:
                    names.add(n.lower())
        names.discard("0.0.0.0")
        names.discard("::")
        object.__setattr__(self, "_names", frozenset(names))

    @property
    def team(self) -> bool:
        return self.users is not None

    @property
    def loopback_bind(self) -> bool:
        h = normalise_host(self.bind_host)
        ip = _ip(h)
        return h.lower() == "localhost" or (ip is not None and ip.is_loopback)

    @property
    def cookie_name(self) -> str:
        # cookies ignore ports: two servers on one machine (two datasets) must not share the login
        return f"nli_annotate_{self.port or 'session'}"

    @property
    def allowed_names(self) -> list[str]:
        return sorted(self._names)

    def host_ok(self, name: str) -> bool:
        if name in self._names:
            return True
        ip = _ip(name)
        if ip is None:
            return False
        if ip.is_loopback:
            return True
        return self.team and normalise_host(self.bind_host) in _WILDCARDS  # any of this machine's addresses

    def origin_ok(self, origin: str, host: tuple[str, int | None]) -> bool:
        if origin == "null":
            return False
        try:
            u = urlsplit(origin)
            port = u.port
        except ValueError:
            return False
        if u.scheme not in ("http", "https") or not u.hostname:
            return False
        name = u.hostname.lower()
        if name in {h.strip().lower() for h in self.allowed_hosts}:
            return True  # a configured name (behind a reverse proxy the Host may be rewritten)
        default = 443 if u.scheme == "https" else 80
        return name == host[0] and (port or default) == (host[1] or default)


def _json_type(content_type: str) -> bool:
    mt = content_type.split(";", 1)[0].strip().lower()
    return mt == "application/json" or (mt.startswith("application/") and mt.endswith("+json"))


class SecurityMiddleware:
    """The checks of this module's docstring, as plain ASGI (so a streamed body can be cut off)."""

    def __init__(self, app: Callable[..., Awaitable[None]], security: ServerSecurity) -> None:
        self.app = app
        self.sec = security

    @staticmethod
    async def _reply(send, status: int, message: str, headers: list[tuple[bytes, bytes]] = ()) -> None:
        body = json.dumps({"error": message}).encode()
        await send(
            {
                "type": "http.response.start",
                "status": status,
                "headers": [
                    (b"content-type", b"application/json"),
                    (b"content-length", str(len(body)).encode()),
                    *headers,
                ],
            }
        )
        await send({"type": "http.response.body", "body": body})

    def _too_large(self) -> str:
        return (
            f"request body too large: at most {self.sec.max_body_bytes} bytes are accepted "
            "(a label is a few hundred; the server's --max-body-kb sets the limit)"
        )

    async def __call__(self, scope: dict[str, Any], receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        sec = self.sec
        path = scope.get("path", "")
        started = False

        async def send_secured(msg: dict[str, Any]) -> None:
            nonlocal started
            if msg["type"] == "http.response.start":
                started = True
                have = {k.lower() for k, _ in msg.get("headers", [])}
                extra = [(k, v) for k, v in _PROTECTIVE_HEADERS if k not in have]
                if path.startswith("/api/") and b"cache-control" not in have:
                    extra.append((b"cache-control", b"no-store"))
                if msg.get("status") == 413 and b"connection" not in have:
                    extra.append((b"connection", b"close"))  # the rest of the body is never read
                msg = {**msg, "headers": [*msg.get("headers", []), *extra]}
            await send(msg)

        headers: dict[str, str] = {}
        for k, v in scope.get("headers", []):
            key = k.decode("latin-1").lower()
            val = v.decode("latin-1")
            if key == "cookie" and key in headers:
                headers[key] += "; " + val
            else:
                headers.setdefault(key, val)

        raw_host = headers.get("host")
        host = split_host_header(raw_host) if raw_host is not None else None
        if host is None:
            await self._reply(send_secured, 400, f"missing or malformed Host header ({raw_host!r})")
            return
        if not sec.host_ok(host[0]):
            hint = " (team mode: add a name with --allowed-host NAME)" if sec.team else ""
            await self._reply(
                send_secured,
                421,
                f"Host {raw_host!r} is not a name of this server (allowed: {', '.join(sec.allowed_names)})"
                f"{hint}; refused so that a page on another site re-pointed to this address (DNS rebinding) cannot use it",
            )
            return

        length = headers.get("content-length")
        if length is not None:
            if not length.strip().isdigit():
                await self._reply(send_secured, 400, f"malformed Content-Length {length!r}")
                return
            if int(length) > sec.max_body_bytes:
                await self._reply(send_secured, 413, self._too_large())
                return

        method = scope.get("method", "GET").upper()
        write = method not in SAFE_METHODS
        if write:
            origin = headers.get("origin")
            if origin is not None and not sec.origin_ok(origin, host):
                await self._reply(
                    send_secured,
                    403,
                    f"cross-origin write refused: Origin {origin!r} is not this server ({raw_host}); "
                    "labels can only be written from the annotation page itself",
                )
                return
            if not _json_type(headers.get("content-type", "")):
                await self._reply(
                    send_secured,
                    415,
                    f"writes take a JSON body: send Content-Type: application/json "
                    f"(got {headers.get('content-type', 'none')!r})",
                )
                return

        if sec.team:
            state = scope.setdefault("state", {})
            token, via, acct = None, None, None
            auth = headers.get("authorization")
            if auth is not None:
                scheme, _, value = auth.partition(" ")
                if scheme.lower() != "bearer" or not value.strip():
                    await self._reply(
                        send_secured,
                        401,
                        "Authorization header must be 'Bearer TOKEN' (your annotator token)",
                        [(b"www-authenticate", b'Bearer realm="nli annotate"')],
                    )
                    return
                token, via = value.strip(), "header"
                address = (scope.get("client") or ("?",))[0]
                owner = sec.users.owner_of(token)
                refused = sec.limiter.refusal(address, owner)
                if refused is not None:
                    await self._reply(send_secured, 429, refused[0], [(b"retry-after", str(refused[1]).encode())])
                    return
                acct = sec.users.identify(token)
                if acct is None:
                    sec.limiter.failed(address, owner)
            else:
                token = _cookie(headers.get("cookie", ""), sec.cookie_name)  # a session id (see annotation.users)
                via = "cookie" if token else None
                acct = sec.users.session(token) if token else None
            user = acct.name if acct else None
            state["annotator"], state["role"], state["token"] = (
                user,
                (acct.role if acct else None),
                (token if acct else None),
            )
            public = path in PUBLIC_PATHS or path.startswith(PUBLIC_PREFIXES)
            if not public:
                challenge = [(b"www-authenticate", b'Bearer realm="nli annotate"')]
                if token is None:
                    await self._reply(
                        send_secured,
                        401,
                        "team mode: this server needs your annotator token. In the browser, open the "
                        "page and paste it in the login box; from a script, send 'Authorization: Bearer TOKEN'. "
                        "The server's owner creates tokens with `nli annotate users add DATASET NAME`.",
                        challenge,
                    )
                    return
                if user is None:
                    await self._reply(
                        send_secured,
                        401,
                        "the token is not valid (mistyped, replaced, or its annotator was removed "
                        "with `nli annotate users remove`), or the login session ended (logged out or expired: "
                        "log in again); ask for a new token if it keeps failing",
                        challenge,
                    )
                    return
                if write and via == "cookie":
                    sent = headers.get(CSRF_HEADER.lower(), "")
                    if not hmac.compare_digest(sent.encode(), csrf_for(token).encode()):
                        await self._reply(
                            send_secured,
                            403,
                            f"missing or wrong {CSRF_HEADER} header: a write with the login cookie "
                            "must carry the csrf value /api/login returned (the page does this); scripts should "
                            "send 'Authorization: Bearer TOKEN' instead",
                        )
                        return

        seen = 0
        limit = sec.max_body_bytes
        too_large = self._too_large()

        async def capped_receive() -> dict[str, Any]:
            nonlocal seen
            msg = await receive()
            if msg.get("type") == "http.request":
                seen += len(msg.get("body", b""))
                if seen > limit:
                    from fastapi import HTTPException

                    raise HTTPException(413, too_large)
            return msg

        try:
            await self.app(scope, capped_receive, send_secured)
        except Exception as e:  # the body overflowed outside FastAPI's handler (which turns it into the 413 itself)
            if getattr(e, "status_code", None) == 413 and not started:
                await self._reply(send_secured, 413, too_large)
                return
            raise


def _cookie(header: str, name: str) -> str | None:
    for part in header.split(";"):
        k, _, v = part.strip().partition("=")
        if k == name and v:
            return v.strip().strip('"')
    return None
