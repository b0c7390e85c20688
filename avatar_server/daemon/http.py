"""Plain HTTP routes on the websocket port: ``GET /healthz``, ``GET /metrics``,
``GET /avatars/<id>/body.glb`` (the avatar's posable body mesh, protocol/SPEC.md section 13)
and the browser viewer's files (``/``, ``/src/...``, ``/vendor/three/...``; :mod:`.web`).

websockets calls ``process_request`` before the opening handshake; returning a
response answers the request as plain HTTP, returning None goes on to the handshake.
A websocket upgrade on any path goes on to the handshake; any other path gets a 404
with a JSON body.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Awaitable, Callable
from http import HTTPStatus

from websockets.asyncio.server import ServerConnection
from websockets.datastructures import Headers
from websockets.http11 import Request, Response

from .metrics import Metrics
from .web import WebFiles

PROMETHEUS_CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"


log = logging.getLogger("avatar_server.daemon.http")

GLB_CONTENT_TYPE = "model/gltf-binary"
BodyMesh = Callable[[int], Awaitable[tuple[str, bytes] | None]]
"""avatar id -> (cache key, glb bytes), or None for an avatar the server does not have."""


def _response(status: HTTPStatus, body: bytes, content_type: str, cache: str = "no-store",
              extra: tuple[tuple[str, str], ...] = ()) -> Response:
    headers = Headers([("Content-Type", content_type), ("Content-Length", str(len(body))),
                       ("Cache-Control", cache), *extra, ("Connection", "close")])
    return Response(status.value, status.phrase, headers, body)


def _json_error(status: HTTPStatus, message: str) -> Response:
    return _response(status, (json.dumps({"error": message}) + "\n").encode(), "application/json")


def _is_upgrade(request: Request) -> bool:
    return "websocket" in request.headers.get("Upgrade", "").lower()


async def _body_glb(path: str, request: Request, body_mesh: BodyMesh) -> Response:
    """``/avatars/<id>/body.glb``: 200 with the mesh (ETag = the skeleton's key; 304 on
    a matching If-None-Match), 404 with a JSON error for an id the server does not serve."""
    text = path[len("/avatars/"):-len("/body.glb")]
    try:
        got = await body_mesh(int(text)) if text.isascii() and text.isdigit() else None
    except Exception as e:  # a mesh that cannot be built must not take the daemon down
        log.exception("body mesh failed", extra={"path": path})
        return _json_error(HTTPStatus.INTERNAL_SERVER_ERROR, f"cannot build the body mesh: {e}")
    if got is None:
        return _json_error(HTTPStatus.NOT_FOUND, f"no avatar {text!r} on this server (ids are in the hello)")
    key, data = got
    etag = f'"{key}"'
    if request.headers.get("If-None-Match") == etag:
        return _response(HTTPStatus.NOT_MODIFIED, b"", GLB_CONTENT_TYPE, "no-cache", (("ETag", etag),))
    return _response(HTTPStatus.OK, data, GLB_CONTENT_TYPE, "no-cache", (("ETag", etag),))


def make_process_request(metrics: Metrics, health: Callable[[], dict], body_mesh: BodyMesh | None = None,
                         web: WebFiles | None = None, in_flight: set[ServerConnection] | None = None) -> Callable:
    """The ``process_request`` hook: health is a callable giving the /healthz JSON
    (with "ok": bool; a False answers 503); body_mesh serves the avatars' meshes; web
    the viewer's files (None: no viewer). in_flight, when given, holds the connections
    whose request is being answered (a stopping daemon aborts them: websockets does not
    close a connection still in its HTTP phase)."""

    async def process_request(connection: ServerConnection, request: Request) -> Response | None:
        if in_flight is None:
            return await answer(request)
        in_flight.add(connection)
        try:
            return await answer(request)
        finally:
            in_flight.discard(connection)

    async def answer(request: Request) -> Response | None:
        path = request.path.split("?", 1)[0]
        if body_mesh is not None and path.startswith("/avatars/") and path.endswith("/body.glb"):
            return await _body_glb(path, request, body_mesh)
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
        return _json_error(HTTPStatus.NOT_FOUND, f"not found: {path} (the viewer is at /; the websocket, "
                                                 "/healthz, /metrics and /avatars/<id>/body.glb are on this port)")

    return process_request
