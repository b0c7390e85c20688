"""The daemon as a real process: ``avatar-server record`` and ``serve``, signals, pid file, logs."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from avatar_server.offline import bundled_recordings_dir
from avatar_server.recording.format import read_recording

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")

WALK = bundled_recordings_dir() / "cmu_131_01_walk_kneel.avrec"


def start(args: list[str], log: Path) -> subprocess.Popen:
    with open(log, "wb") as err:
        return subprocess.Popen([sys.executable, "-m", "avatar_server.cli", *args], stdout=subprocess.DEVNULL,
                                stderr=err, cwd=Path(__file__).resolve().parent.parent)


def wait_for(cond, timeout: float, what: str, proc: subprocess.Popen, log: Path):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got = cond()
        if got:
            return got
        if proc.poll() is not None:
            break
        time.sleep(0.05)
    proc.kill()
    proc.wait()
    pytest.fail(f"{what} did not happen; exit {proc.returncode}; log:\n{log.read_text()}")


def test_sigterm_while_recording_exits_0_and_leaves_a_complete_recording(tmp_path):
    cfg = tmp_path / "s.toml"
    cfg.write_text(f"""
[server]
log_format = "json"
[tick]
rate_hz = 60
[[avatar]]
name = "walker"
solver = "paper"
[avatar.source]
recording = "{WALK}"
""")
    out, pid, log = tmp_path / "session.avrec", tmp_path / "d.pid", tmp_path / "log.jsonl"
    proc = start(["record", str(out), "--config", str(cfg), "--port", "0", "--pid-file", str(pid)], log)
    try:
        wait_for(lambda: pid.is_file() and out.is_file() and out.stat().st_size > 20_000, 20,
                 "recording started", proc, log)
        assert int(pid.read_text()) == proc.pid
        proc.send_signal(signal.SIGHUP)  # reload from the unchanged file: nothing to do, still serving
        wait_for(lambda: '"reloaded"' in log.read_text(), 10, "SIGHUP reload", proc, log)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(timeout=15)
        assert time.monotonic() - t0 < 10
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert code == 0, log.read_text()
    assert not pid.exists()
    rec = read_recording(out)  # a damaged or truncated file would warn
    assert rec.warnings == [] and rec.dropped_bytes == 0
    assert len(rec.arrays) > 100 and rec.header.source["avatar"] == "walker"
    records = [json.loads(line) for line in log.read_text().splitlines()]  # structured logs: JSON lines
    msgs = [r["msg"] for r in records]
    assert "serving" in msgs and "recording closed" in msgs and msgs[-1] == "stopped"
    closed = next(r for r in records if r["msg"] == "recording closed")
    assert closed["samples"] == len(rec.arrays)
    # the recording replays: solved offline like any other
    from avatar_server.offline import solve_recording

    assert len(solve_recording(out, "paper").pose) > 20


def test_serve_without_config_runs_the_default_scene_and_stops_on_sigint(tmp_path):
    log = tmp_path / "log.txt"
    proc = start(["serve", "--port", "0"], log)
    try:
        m = wait_for(lambda: re.search(r"serving host=127\.0\.0\.1 port=(\d+)", log.read_text()), 30, "serving",
                     proc, log)
        port = int(m.group(1))
        deadline = time.monotonic() + 20
        while True:  # the first ticks need every sensor once
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=5) as r:
                health = json.loads(r.read())
            if health["ticks"] > 0 or time.monotonic() > deadline:
                break
            time.sleep(0.2)
        assert health["ok"] and len(health["avatars"]) >= 3 and health["ticks"] > 0
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=15) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert "stopped" in log.read_text()


def test_a_bad_config_is_a_one_line_error_naming_the_file_and_key(tmp_path):
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[server]\nport = \"eighty\"\n")
    r = subprocess.run([sys.executable, "-m", "avatar_server.cli", "serve", "--config", str(cfg)],
                       capture_output=True, text=True, timeout=60, env={**os.environ})
    assert r.returncode == 1
    assert r.stderr.strip().count("\n") == 0
    assert f"{cfg}: server.port: expected an integer from 0 to 65535" in r.stderr
