"""The browser viewer's files (``clients/web``), answered on the daemon's port by :mod:`.http`.

A fixed allow-list, nothing else on disk is reachable:

- ``/`` (and ``/index.html``): the viewer page;
- ``/src/<path>``: the viewer's own modules and styles under ``clients/web/src``;
- ``/vendor/three/<path>``: the few three.js files the page imports (:data:`THREE_FILES`),
  from ``clients/web/node_modules/three``, which ``npm ci --prefix clients/web`` installs.

The folder is found beside the package (a checkout, or an editable install), or where
the environment variable ``AVATAR_SERVER_WEB_ROOT`` says. A non-editable install does
not ship it; then, or while three.js is not installed, ``/`` is a short HTML page that
says what to run. Paths with ``..``, backslashes, odd
characters or an unknown file type are refused (the caller answers 404).
Blocking file reads, no sockets: the files are small and read per request, so an edited
page shows on reload.
"""

from __future__ import annotations

import html
import logging
import os
import re
from dataclasses import dataclass
from http import HTTPStatus
from pathlib import Path

log = logging.getLogger("avatar_server.daemon.web")

CONTENT_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".json": "application/json",
    ".png": "image/png",
    ".svg": "image/svg+xml",
}

THREE_FILES = frozenset({
    "build/three.module.js",
    "build/three.core.js",
    "examples/jsm/controls/OrbitControls.js",
    "examples/jsm/loaders/GLTFLoader.js",
    "examples/jsm/renderers/CSS2DRenderer.js",
    "examples/jsm/utils/BufferGeometryUtils.js",
    "examples/jsm/utils/SkeletonUtils.js",
})
"""What the viewer imports from the three package (its import map and GLTFLoader's own imports)."""

INSTALL_HINT = "npm ci --prefix clients/web"
WEB_ROOT_ENV = "AVATAR_SERVER_WEB_ROOT"
_SAFE_PATH = re.compile(r"[A-Za-z0-9_\-][A-Za-z0-9_.\-]*(/[A-Za-z0-9_\-][A-Za-z0-9_.\-]*)*")


@dataclass(frozen=True)
class StaticFile:
    """One answer: HTTP status, body bytes and content type."""

    status: HTTPStatus
    body: bytes
    content_type: str


def default_web_root() -> Path:
    """``$AVATAR_SERVER_WEB_ROOT`` if set, else ``clients/web`` of the checkout this package
    was imported from (either may not exist)."""
    env = os.environ.get(WEB_ROOT_ENV)
    return Path(env) if env else Path(__file__).resolve().parents[2] / "clients" / "web"


class WebFiles:
    """The viewer's files under ``root`` (``clients/web``); :meth:`get` answers one URL path."""

    def __init__(self, root: Path | None = None) -> None:
        self.root = (root if root is not None else default_web_root()).resolve()
        self._three = self.root / "node_modules" / "three"

    @property
    def page_present(self) -> bool:
        return (self.root / "index.html").is_file()

    @property
    def three_installed(self) -> bool:
        return all((self._three / f).is_file() for f in THREE_FILES)

    def problem(self) -> str | None:
        """Why the viewer cannot be served, or None when it can."""
        if not self.page_present:
            return (f"the browser viewer's files are not in this installation ({self.root} is missing); "
                    f"install avatar-server from a checkout (pip install -e .) and run {INSTALL_HINT}")
        if not self.three_installed:
            return f"the browser viewer needs three.js: run {INSTALL_HINT} (from the repository's root)"
        return None

    def log_status(self) -> None:
        """One log line at startup: where the viewer is, or what is missing."""
        why = self.problem()
        if why is None:
            log.info("browser viewer at /", extra={"web_root": str(self.root)})
        else:
            log.warning("browser viewer unavailable: " + why)

    def get(self, path: str) -> StaticFile | None:
        """The file for a URL path (no query), or None: not one of the viewer's files."""
        if path in ("/", "/index.html"):
            why = self.problem()
            if why is not None:
                return StaticFile(HTTPStatus.SERVICE_UNAVAILABLE, _help_page(why), CONTENT_TYPES[".html"])
            return self._read(self.root / "index.html")
        if path.startswith("/src/"):
            return self._under(self.root / "src", path[len("/src/"):])
        if path.startswith("/vendor/three/"):
            rel = path[len("/vendor/three/"):]
            return self._read(self._three / rel) if rel in THREE_FILES else None
        return None

    def _under(self, base: Path, rel: str) -> StaticFile | None:
        if not _SAFE_PATH.fullmatch(rel) or ".." in rel.split("/"):
            return None
        target = (base / rel).resolve()
        if not target.is_relative_to(base.resolve()):
            return None  # a symlink out of the folder
        return self._read(target)

    @staticmethod
    def _read(target: Path) -> StaticFile | None:
        content_type = CONTENT_TYPES.get(target.suffix)
        if content_type is None:
            return None
        try:
            return StaticFile(HTTPStatus.OK, target.read_bytes(), content_type)
        except (FileNotFoundError, IsADirectoryError, NotADirectoryError):
            return None


def _help_page(why: str) -> bytes:
    text = html.escape(why)
    hint = html.escape(INSTALL_HINT)
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>avatar-server: viewer not installed</title>
<style>body{{font:16px/1.5 system-ui,sans-serif;max-width:42rem;margin:3rem auto;padding:0 1rem;color:#222}}
code{{background:#eee;padding:.1em .3em;border-radius:3px}}</style></head>
<body><h1>The viewer is not installed</h1>
<p>{text}.</p>
<p>From the repository's root: <code>{hint}</code>, then reload this page. The daemon itself is running:
websocket frames on this port, <a href="/healthz">/healthz</a> and <a href="/metrics">/metrics</a>.</p>
</body></html>
""".encode()
