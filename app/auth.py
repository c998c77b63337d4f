"""Optional access token for a studio served beyond this machine.

Viser has no authentication, so the token is checked where viser's websocket server accepts
requests (its `process_request` hook, which serves the page and the upgrade to the websocket):
the first page load must carry `?token=T`; the reply sets an HttpOnly cookie that the browser then
sends with the assets and with the websocket upgrade. Anything else gets 403. This hooks the
`websockets` module as viser 1.1.1 (pinned) uses it; the studio's tests check it still bites.
"""
from __future__ import annotations

import hmac
import http
from urllib.parse import parse_qs, urlsplit

COOKIE = "diffphy_token"
_state = {"token": None}


class _Proxy:
    """A module stand-in that overrides some attributes and delegates the rest."""

    def __init__(self, real, **overrides):
        self._real = real
        self._overrides = overrides

    def __getattr__(self, name):
        if name in self._overrides:
            return self._overrides[name]
        return getattr(self._real, name)


def _cookie_token(headers) -> str | None:
    for part in (headers.get("Cookie") or "").split(";"):
        k, _, v = part.strip().partition("=")
        if k == COOKIE:
            return v
    return None


def _same(a: str | None, b: str) -> bool:
    return a is not None and hmac.compare_digest(a.encode(), b.encode())


def check_request(token: str, path: str, headers) -> tuple[bool, bool]:
    """(allowed, set_cookie) for a request to `path` with `headers`."""
    q = parse_qs(urlsplit(path).query).get("token", [None])[0]
    if _same(q, token):
        return True, True
    return _same(_cookie_token(headers), token), False


def _wrap_serve(real_serve):
    from websockets.datastructures import Headers
    from websockets.http11 import Response

    def serve(handler, *args, process_request=None, **kwargs):
        def gate(connection, request):
            token = _state["token"]
            if token is None:
                return process_request(connection, request) if process_request else None
            ok, set_cookie = check_request(token, request.path, request.headers)
            if not ok:
                body = b"DiffPhy Studio: access token required. Open the URL printed by diffphy-studio (...?token=...).\n"
                return Response(http.HTTPStatus.FORBIDDEN, "Forbidden",
                                Headers({"Content-Type": "text/plain", "Content-Length": str(len(body))}), body)
            resp = process_request(connection, request) if process_request else None
            if resp is not None and set_cookie:
                resp.headers["Set-Cookie"] = f"{COOKIE}={token}; HttpOnly; SameSite=Strict; Path=/"
            return resp

        return real_serve(handler, *args, process_request=gate, **kwargs)

    return serve


def require_token(token: str | None) -> None:
    """Require `token` from every browser of servers started from now on (None: no token)."""
    from viser.infra import _infra

    _state["token"] = token or None
    if not isinstance(_infra.websockets, _Proxy):
        ws = _infra.websockets
        server = _Proxy(ws.asyncio.server, serve=_wrap_serve(ws.asyncio.server.serve))
        _infra.websockets = _Proxy(ws, asyncio=_Proxy(ws.asyncio, server=server))
