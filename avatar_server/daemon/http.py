"""Plain HTTP routes on the websocket port: ``GET /healthz``, ``GET /metrics`` and the
browser viewer's files (``/``, ``/src/...``, ``/vendor/three/...``; :mod:`.web`).

websockets calls ``process_request`` before the opening handshake; returning a
response answers the request as plain HTTP, returning None goes on to the handshake.
A websocket upgrade on any path goes on to the handshake; any other path gets a 404
with a JSON body.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from http import HTTPStatus

from websockets.asyncio.server import ServerConnection
from websockets.datastructures import Headers
from websockets.http11 import Request, Response

from .metrics import Metrics
from .web import WebFiles

PROMETHEUS_CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"


def _response(status: HTTPStatus, body: bytes, content_type: str) -> Response:
    headers = Headers([("Content-Type", content_type), ("Content-Length", str(len(body))),
                       ("Cache-Control", "no-store"), ("Connection", "close")])
    return Response(status.value, status.phrase, headers, body)


def _json_error(status: HTTPStatus, message: str) -> Response:
    return _response(status, (json.dumps({"error": message}) + "\n").encode(), "application/json")


def _is_upgrade(request: Request) -> bool:
    return "websocket" in request.headers.get("Upgrade", "").lower()


def make_process_request(metrics: Metrics, health: Callable[[], dict], web: WebFiles | None = None) -> Callable:
    """The ``process_request`` hook: health is a callable giving the /healthz JSON
    (with "ok": bool; a False answers 503); web serves the viewer's files (None: no viewer)."""

    def process_request(connection: ServerConnection, request: Request) -> Response | None:
        path = request.path.split("?", 1)[0]
        if path == "/healthz":
            h = health()
            status = HTTPStatus.OK if h.get("ok") else HTTPStatus.SERVICE_UNAVAILABLE
            return _response(status, (json.dumps(h) + "\n").encode(), "application/json")
        if path == "/metrics":
            return _response(HTTPStatus.OK, metrics.render().encode(), PROMETHEUS_CONTENT_TYPE)
        if _is_upgrade(request):
            return None
        found = web.get(path) if web is not None else None
        if found is not None:
            return _response(found.status, found.body, found.content_type)
        return _json_error(HTTPStatus.NOT_FOUND, f"not found: {path} (the viewer is at /; the websocket, /healthz "
                                                 "and /metrics are on this port too)")

    return process_request
