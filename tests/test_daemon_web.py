"""The viewer's files on the daemon's port (avatar_server/daemon/web.py, http.py): a fixed
allow-list with the right content types, 404 JSON for anything else (no path leaves the
folder), and a page at / that says what to run when the files or three.js are missing."""

from __future__ import annotations

import asyncio
import json
import logging
from http import HTTPStatus
from pathlib import Path

import pytest
from test_daemon_server import http_get, make_config
from websockets.asyncio.client import connect

from avatar_server.daemon.server import running
from avatar_server.daemon.web import INSTALL_HINT, THREE_FILES, WEB_ROOT_ENV, WebFiles, default_web_root

REPO_WEB = default_web_root()
needs_three = pytest.mark.skipif(not WebFiles(REPO_WEB).three_installed,
                                 reason=f"three.js is not installed in {REPO_WEB}: run {INSTALL_HINT}")


def fake_web_root(tmp_path: Path, *, page: bool = True, three: bool = True) -> Path:
    root = tmp_path / "web"
    (root / "src" / "sub").mkdir(parents=True)
    if page:
        (root / "index.html").write_text("<!doctype html><title>viewer</title>")
    (root / "src" / "main.js").write_text("export const x = 1;\n")
    (root / "src" / "sub" / "a.css").write_text("body{}\n")
    (root / "src" / "notes.txt").write_text("not served\n")
    (tmp_path / "secret.js").write_text("secret\n")
    (root / "src" / "link.js").symlink_to(tmp_path / "secret.js")
    if three:
        for f in THREE_FILES:
            (root / "node_modules" / "three" / f).parent.mkdir(parents=True, exist_ok=True)
            (root / "node_modules" / "three" / f).write_text(f"// {f}\n")
        (root / "node_modules" / "three" / "package.json").write_text("{}")
    return root


def test_the_allow_list_and_content_types(tmp_path):
    web = WebFiles(fake_web_root(tmp_path))
    assert web.problem() is None
    page = web.get("/")
    assert page.status == HTTPStatus.OK and page.content_type == "text/html; charset=utf-8" and b"viewer" in page.body
    assert web.get("/index.html").body == page.body
    js = web.get("/src/main.js")
    assert (js.status, js.content_type) == (HTTPStatus.OK, "text/javascript; charset=utf-8")
    assert js.body == b"export const x = 1;\n"
    assert web.get("/src/sub/a.css").content_type == "text/css; charset=utf-8"
    for f in THREE_FILES:
        assert web.get(f"/vendor/three/{f}").body == f"// {f}\n".encode()
    refused = ["/src/../index.html", "/src/sub/../main.js", "/src/./main.js", "/src//main.js", "/src/notes.txt",
               "/src/link.js", "/src/missing.js", "/src/sub", "/src/", "/src/%2e%2e/x.js", "/src/a\\b.js",
               "/vendor/three/package.json", "/vendor/three/build/../package.json", "/vendor/three/",
               "/node_modules/three/build/three.module.js", "/web/index.html", "/favicon.ico", "/index.htm"]
    for path in refused:
        assert web.get(path) is None, path


def test_a_helpful_page_when_three_or_the_files_are_missing(tmp_path, caplog):
    no_three = WebFiles(fake_web_root(tmp_path / "a", three=False))
    got = no_three.get("/")
    assert got.status == HTTPStatus.SERVICE_UNAVAILABLE and got.content_type.startswith("text/html")
    assert INSTALL_HINT.encode() in got.body and b"/healthz" in got.body
    assert no_three.get("/src/main.js") is not None  # the rest of the allow-list still answers
    assert no_three.get("/vendor/three/build/three.module.js") is None
    absent = WebFiles(tmp_path / "nowhere" / "clients" / "web")
    got = absent.get("/")
    assert got.status == HTTPStatus.SERVICE_UNAVAILABLE and b"not in this installation" in got.body
    assert absent.get("/src/main.js") is None
    with caplog.at_level(logging.INFO, logger="avatar_server.daemon.web"):
        no_three.log_status()
        absent.log_status()
        WebFiles(fake_web_root(tmp_path / "b")).log_status()
    msgs = [(r.levelname, r.getMessage()) for r in caplog.records]
    assert msgs[0][0] == "WARNING" and INSTALL_HINT in msgs[0][1]
    assert msgs[1][0] == "WARNING" and "pip install -e ." in msgs[1][1]
    assert msgs[2] == ("INFO", "browser viewer at /")


def test_the_web_root_is_the_checkouts_unless_the_environment_names_one(tmp_path, monkeypatch):
    monkeypatch.delenv(WEB_ROOT_ENV, raising=False)
    assert default_web_root() == Path(__file__).resolve().parent.parent / "clients" / "web"
    root = fake_web_root(tmp_path)
    monkeypatch.setenv(WEB_ROOT_ENV, str(root))
    assert WebFiles().root == root.resolve() and WebFiles().problem() is None


@needs_three
def test_the_daemon_serves_the_viewer_and_404s_everything_else_while_websockets_still_connect():
    async def main():
        async with running(make_config()) as srv:
            status, headers, body = await http_get(srv.port, "/")
            assert status == 200 and headers["Content-Type"] == "text/html; charset=utf-8"
            assert 'type="importmap"' in body and "src/main.js" in body
            for path in ("/src/main.js", "/src/protocol.js", "/vendor/three/build/three.module.js",
                         "/vendor/three/examples/jsm/loaders/GLTFLoader.js"):
                status, headers, body = await http_get(srv.port, path)
                assert (status, headers["Content-Type"]) == (200, "text/javascript; charset=utf-8"), path
                assert int(headers["Content-Length"]) == len(body.encode()) > 1000, path
            for path in ("/src/../index.html", "/vendor/three/package.json", "/clients/web/index.html", "/nope"):
                status, headers, body = await http_get(srv.port, path)
                assert status == 404 and headers["Content-Type"] == "application/json", path
                assert json.loads(body)["error"].startswith(f"not found: {path} ")
            for path in ("/", "/anything"):  # a websocket upgrade on any path is the protocol
                async with connect(f"ws://127.0.0.1:{srv.port}{path}", compression=None) as ws:
                    assert (await asyncio.wait_for(ws.recv(), 10))[:2] == b"\x92\x00"

    asyncio.run(main())
