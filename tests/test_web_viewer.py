"""The browser viewer (clients/web) in a real browser: Debian's chromium, headless, driven by Playwright.

The daemon runs a config file with two replayed recordings, in a thread of this process
(tests/daemon_thread.py), so the solve loop's observers give the server's own solve of
every frame. The page is opened at the daemon's port; what it decoded (its test hook,
``window.avatarViewer``) and its posed body meshes must put the wrists, elbows, knees and
head where the server's solve of the same frame (same frame number and sensor time) puts
them, within 1 cm. A daemon restart on the same port must bring the page back by itself.
The replay control's buttons pause, seek, speed up and play the server's replay. Screenshots are kept
in the test's tmp dir and, when AVATAR_ARTIFACTS names a folder, there too.
"""

from __future__ import annotations

import os
import shutil
import threading
import time
from collections import OrderedDict
from pathlib import Path

import numpy as np
import pytest
from daemon_thread import Daemon

from avatar_server.daemon import bodymesh
from avatar_server.daemon.config import load_config
from avatar_server.offline import bundled_recordings_dir
from avatar_server.skeleton import forward_kinematics

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]
JOINTS = ("l_radiocarpal", "r_radiocarpal", "l_elbow", "r_elbow", "l_knee", "r_knee", "skullbase")
TOLERANCE_M = 0.01
TOKEN = "viewer-test-token"
PAGE_TIMEOUT_MS = 90_000  # the machine's two cores are shared: first frames can take a while

playwright_api = pytest.importorskip("playwright.sync_api", reason="the playwright package is not installed "
                                     "(pip install -e '.[dev]')")
pytestmark = pytest.mark.skipif(not CHROMIUM.is_file(), reason=f"{CHROMIUM} is missing (apt-get install chromium)")


def write_config(folder: Path, port: int = 0) -> Path:
    rec = bundled_recordings_dir()
    cfg = folder / "viewer-test.toml"
    cfg.write_text(f"""
[server]
port = {port}
shutdown_timeout_s = 2.0
[tick]
rate_hz = 60
[auth]
token = "{TOKEN}"
[[avatar]]
name = "walker"
solver = "natural"
[avatar.source]
recording = "{rec / 'cmu_131_01_walk_kneel.avrec'}"
[[avatar]]
name = "sitter"
solver = "paper"
[avatar.source]
recording = "{rec / 'cmu_75_17_sit.avrec'}"
""")
    return cfg


class ServerSolves:
    """The server's solved pose of each recent frame, by (avatar id, frame number), from the solve loop."""

    def __init__(self, daemon: Daemon, keep: int = 20_000) -> None:
        self.skeletons = {a.id: a.skeleton for a in daemon.srv.scene.avatars.values()}
        self.poses: OrderedDict[tuple[int, int], tuple] = OrderedDict()
        self.keep = keep
        self.lock = threading.Lock()
        daemon.call(daemon.srv.loop.observers.append, self.observe)

    def observe(self, tick, solved) -> None:
        with self.lock:
            for f, s in zip(tick.frames, solved, strict=True):
                self.poses[(f.avatar_id, f.section.frame)] = (s.pose.local_rot[0].copy(), s.pose.root_pos_m[0].copy(),
                                                              float(s.t_sample_s))
            while len(self.poses) > self.keep:
                self.poses.popitem(last=False)

    def positions(self, avatar_id: int, frame: int) -> tuple[dict[str, np.ndarray], float]:
        """World positions of JOINTS in the server's solve of that frame, and its sensor time."""
        with self.lock:
            rot, root, t_sensor = self.poses[(avatar_id, frame)]
        skel = self.skeletons[avatar_id]
        _, world = forward_kinematics(skel, rot, root)
        return {j: world[skel.names.index(j)] for j in JOINTS}, t_sensor


def start_daemon(folder: Path, port: int = 0) -> Daemon:
    return Daemon(load_config(write_config(folder, port))).start()


@pytest.fixture
def daemon(tmp_path):
    d = start_daemon(tmp_path)
    yield d
    d.close()


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    """One chromium for the module, with a fresh user data dir."""
    with playwright_api.sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(
            str(tmp_path_factory.mktemp("chromium-profile")), executable_path=str(CHROMIUM), args=CHROMIUM_ARGS,
            headless=True, viewport={"width": 1024, "height": 576})
        try:
            yield ctx
        finally:
            ctx.close()


@pytest.fixture
def page(browser):
    pg = browser.new_page()
    errors: list[str] = []
    pg.on("pageerror", lambda e: errors.append(str(e)))
    pg.errors = errors
    yield pg
    pg.close()


def save_screenshot(pg, tmp_path: Path, name: str) -> Path:
    out = tmp_path / name
    pg.screenshot(path=str(out))
    folder = os.environ.get("AVATAR_ARTIFACTS")
    if folder:
        Path(folder).mkdir(parents=True, exist_ok=True)
        shutil.copy(out, Path(folder) / name)
    return out


def open_viewer(pg, port: int) -> list[dict]:
    pg.goto(f"http://127.0.0.1:{port}/?token={TOKEN}&aa=0")  # no antialiasing: software rendering here
    pg.wait_for_function("() => window.avatarViewer && avatarViewer.connected && avatarViewer.avatars().length > 0 "
                         "&& avatarViewer.avatars().every(a => a.frames > 5)", timeout=PAGE_TIMEOUT_MS)
    return pg.evaluate("() => avatarViewer.avatars()")


def compare_with_server(pg, solves: ServerSolves, avatars: list[dict], rounds: int = 4) -> float:
    """The page's newest decoded frame of each avatar against the server's solve of that frame; the worst error, m."""
    worst = 0.0
    for _ in range(rounds):
        for a in avatars:
            got = pg.evaluate("id => avatarViewer.worldPositions(id)", a["id"])
            want, t_sensor = solves.positions(a["id"], got["frame"])
            assert got["t_sensor_s"] == pytest.approx(t_sensor, abs=1e-9), "not the same frame"
            views = [("decoded", got["positions"]), ("mesh", got["mesh"])]
            for what, positions in views:
                for joint in JOINTS:
                    err = float(np.linalg.norm(np.array(positions[joint]) - want[joint]))
                    assert err <= TOLERANCE_M, f"{a['name']} {joint} ({what}): {err * 100:.2f} cm off the server's"
                    worst = max(worst, err)
        time.sleep(0.25)
    return worst


def test_the_page_shows_the_servers_solve_of_each_frame_within_a_centimetre(page, daemon, tmp_path):
    solves = ServerSolves(daemon)
    avatars = open_viewer(page, daemon.srv.port)
    assert {a["name"] for a in avatars} == {"walker", "sitter"}
    # the body meshes (GET /avatars/<id>/body.glb) load and are posed: checked below like the decoded joints
    page.wait_for_function("() => avatarViewer.avatars().every(a => a.mesh)", timeout=PAGE_TIMEOUT_MS)
    worst = compare_with_server(page, solves, avatars)
    assert 0 < worst <= TOLERANCE_M  # really compared: quantization leaves a little error
    rows = [page.evaluate("id => avatarViewer.row(id)", a["id"]) for a in avatars]
    assert all(r["rateHz"] > 0 and r["posture"] and r["pipelineS"] > 0 and r["e2eS"] > 0 for r in rows), rows
    assert page.evaluate("() => avatarViewer.hasWebGL") and page.evaluate("() => avatarViewer.renders") > 0
    assert page.locator("#avatar-rows tr").count() == 2
    assert page.locator(".avatar-label", has_text="walker").count() == 1
    assert page.errors == []
    shot = save_screenshot(page, tmp_path, "viewer.png")
    assert shot.stat().st_size > 10_000


def test_the_page_reconnects_by_itself_after_a_daemon_restart_on_the_same_port(page, tmp_path):
    daemon = start_daemon(tmp_path)
    port = daemon.srv.port
    try:
        open_viewer(page, port)
    finally:
        daemon.close()
    page.wait_for_function("() => !avatarViewer.connected", timeout=PAGE_TIMEOUT_MS)
    assert page.locator("#status").get_attribute("data-state") != "open"
    time.sleep(1.0)  # the page retries, with backoff, while nothing listens
    assert page.evaluate("() => avatarViewer.stats.connects") >= 2
    daemon = start_daemon(tmp_path, port)
    try:
        solves = ServerSolves(daemon)
        page.wait_for_function("() => avatarViewer.connected && avatarViewer.stats.hellos >= 2",
                               timeout=PAGE_TIMEOUT_MS)
        before = {a["id"]: a["frames"] for a in page.evaluate("() => avatarViewer.avatars()")}
        page.wait_for_function("b => avatarViewer.avatars().every(a => a.frames > b[a.id] + 5)", arg=before,
                               timeout=PAGE_TIMEOUT_MS)
        page.wait_for_function("() => avatarViewer.avatars().every(a => a.mesh)", timeout=PAGE_TIMEOUT_MS)
        # the new daemon's frames are decoded against the hello it sent: the new solve, within 1 cm
        assert compare_with_server(page, solves, page.evaluate("() => avatarViewer.avatars()"), rounds=2) <= TOLERANCE_M
        assert page.locator("#status").get_attribute("data-state") == "open"
        assert page.errors == []
        save_screenshot(page, tmp_path, "viewer-after-restart.png")
    finally:
        daemon.close()


def test_a_mesh_request_cut_off_by_a_daemon_restart_is_made_again_to_the_new_daemon(page, tmp_path, monkeypatch):
    """The first daemon stops while it is still building the body mesh the page asked for:
    the page keeps its avatars (same ids and skeletons) and gets the mesh from the next one."""
    release = threading.Event()
    real_build = bodymesh._build

    def stalled_build(skeleton):
        release.wait(10.0)
        raise RuntimeError("the first daemon never finishes this build")

    monkeypatch.setattr(bodymesh, "_build", stalled_build)
    daemon = start_daemon(tmp_path)
    port = daemon.srv.port
    try:
        open_viewer(page, port)
        assert daemon.srv.body_meshes.builds >= 1
        assert not any(a["mesh"] for a in page.evaluate("() => avatarViewer.avatars()"))
    finally:
        threading.Timer(1.0, release.set).start()  # after the daemon stopped
        daemon.close()
    monkeypatch.setattr(bodymesh, "_build", real_build)
    daemon = start_daemon(tmp_path, port)
    try:
        page.wait_for_function("() => avatarViewer.connected && avatarViewer.stats.hellos >= 2",
                               timeout=PAGE_TIMEOUT_MS)
        page.wait_for_function("() => avatarViewer.avatars().every(a => a.mesh)", timeout=PAGE_TIMEOUT_MS)
        assert daemon.srv.body_meshes.builds >= 1
        assert page.errors == []
    finally:
        daemon.close()


def test_the_replay_control_pauses_seeks_and_plays_the_servers_replay(page, daemon, tmp_path):
    avatars = {a["name"]: a for a in open_viewer(page, daemon.srv.port)}
    walker, sitter = avatars["walker"]["id"], avatars["sitter"]["id"]
    assert all(a["replay"] and a["replay"]["duration_s"] > 1 for a in avatars.values())  # both are replays
    assert page.locator("#replay").is_visible()
    page.select_option("#replay-avatar", label="walker")

    def replay(aid: int) -> dict:
        return page.evaluate("id => avatarViewer.avatars().find(a => a.id === id).replay", aid)

    def frames(aid: int) -> int:
        return page.evaluate("id => avatarViewer.avatars().find(a => a.id === id).frames", aid)

    page.click("#replay-play")  # pause
    page.wait_for_function(f"() => avatarViewer.avatars().find(a => a.id === {walker}).replay.paused",
                           timeout=PAGE_TIMEOUT_MS)
    for _ in range(10):  # frames solved before the pause may still be on their way (a loaded machine)
        paused_at = page.evaluate("id => avatarViewer.worldPositions(id)", walker)
        n_walker, n_sitter = frames(walker), frames(sitter)
        time.sleep(1.5)
        if frames(walker) == n_walker:
            break
    assert frames(walker) == n_walker, "a paused replay keeps getting new frames"
    assert frames(sitter) > n_sitter, "the other replay stopped too"
    assert page.evaluate("id => avatarViewer.worldPositions(id)", walker)["t_sensor_s"] == paused_at["t_sensor_s"]
    assert replay(sitter)["paused"] is False and daemon.srv.replay_state(walker).paused is True
    assert page.locator("#replay-play").get_attribute("title") == "play"

    page.locator("#replay-seek").fill("2.5")  # seek, still paused
    page.wait_for_function(f"() => Math.abs(avatarViewer.avatars().find(a => a.id === {walker}).replay.position_s"
                           " - 2.5) < 1e-6", timeout=PAGE_TIMEOUT_MS)
    assert replay(walker)["paused"] is True
    page.select_option("#replay-rate", "2")
    page.wait_for_function(f"() => avatarViewer.avatars().find(a => a.id === {walker}).replay.rate === 2",
                           timeout=PAGE_TIMEOUT_MS)
    page.click("#replay-play")  # play again: new frames, later sensor times, the position moves on from 2.5
    page.wait_for_function(f"t => avatarViewer.worldPositions({walker}).t_sensor_s > t",
                           arg=paused_at["t_sensor_s"], timeout=PAGE_TIMEOUT_MS)
    resumed = page.evaluate("id => avatarViewer.worldPositions(id)", walker)
    page.wait_for_function(f"f => avatarViewer.worldPositions({walker}).frame > f + 10", arg=resumed["frame"],
                           timeout=PAGE_TIMEOUT_MS)
    assert page.evaluate("id => avatarViewer.worldPositions(id)", walker)["t_sensor_s"] > resumed["t_sensor_s"]
    r = replay(walker)

    def moved_on(position_s: float) -> float:  # from the seek at 2.5 s, across a loop's wrap on a slow machine
        return (position_s - 2.5) % r["duration_s"]

    assert r["paused"] is False and r["rate"] == 2 and 0.05 < moved_on(r["position_s"])
    server = daemon.srv.replay_state(walker)  # the server's own replay agrees
    assert server.paused is False and server.rate == 2 and 0.05 < moved_on(server.position_s)
    assert page.errors == []
    save_screenshot(page, tmp_path, "viewer-replay.png")


def test_the_replay_control_without_the_token_shows_the_servers_refusal(page, daemon):
    page.goto(f"http://127.0.0.1:{daemon.srv.port}/?aa=0")  # no token
    page.wait_for_function("() => window.avatarViewer && avatarViewer.connected && avatarViewer.avatars().length",
                           timeout=PAGE_TIMEOUT_MS)
    page.click("#replay-play")
    page.wait_for_selector("#errors:not([hidden])", timeout=PAGE_TIMEOUT_MS)
    text = page.locator("#errors").inner_text()
    assert "unauthorized" in text and "?token=" in text, text
    assert all(not a["replay"]["paused"] for a in page.evaluate("() => avatarViewer.avatars()"))
