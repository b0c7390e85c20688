"""Plain HTTP routes on the websocket port: ``GET /healthz`` and ``GET /metrics``.

websockets calls ``process_request`` before the opening handshake; returning a
response answers the request as plain HTTP, returning None goes on to the handshake.
Any other path that is not a websocket upgrade gets websockets' own 426 reply.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from http import HTTPStatus

from websockets.asyncio.server import ServerConnection
from websockets.datastructures import Headers
from websockets.http11 import Request, Response

from .metrics import Metrics

PROMETHEUS_CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"


def _response(status: HTTPStatus, body: bytes, content_type: str) -> Response:
    headers = Headers([("Content-Type", content_type), ("Content-Length", str(len(body))),
                       ("Cache-Control", "no-store"), ("Connection", "close")])
    return Response(status.value, status.phrase, headers, body)


def make_process_request(metrics: Metrics, health: Callable[[], dict]) -> Callable:
    """The ``process_request`` hook: health is a callable giving the /healthz JSON
    (with "ok": bool; a False answers 503)."""

    def process_request(connection: ServerConnection, request: Request) -> Response | None:
        path = request.path.split("?", 1)[0]
        if path == "/healthz":
            h = health()
            status = HTTPStatus.OK if h.get("ok") else HTTPStatus.SERVICE_UNAVAILABLE
            return _response(status, (json.dumps(h) + "\n").encode(), "application/json")
        if path == "/metrics":
            return _response(HTTPStatus.OK, metrics.render().encode(), PROMETHEUS_CONTENT_TYPE)
        return None

    return process_request
