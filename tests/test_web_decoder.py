"""The browser viewer's JavaScript decoder (clients/web/src) under node's own test runner.

``node --test clients/web/test/`` checks every golden vector of protocol/vectors/. This
test also writes the fixture of its stream test: a bundled recording solved by the
natural solver, encoded by the Python codec as a keyframe then deltas, with the world
joint positions the Python client (avatar_client) computes from its own decode and the
server's solved positions; the JS decoder and FK must give the same.
"""

from __future__ import annotations

import base64
import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest
from avatar_client.kinematics import Rig

from avatar_server.offline import bundled_recordings_dir, solve_recording
from avatar_server.skeleton import forward_kinematics
from avatar_server.wire import (
    AvatarFrame,
    AvatarInfo,
    ClientDecoder,
    Hello,
    StreamEncoder,
    assemble_frame_message,
    encode_hello,
)

ROOT = Path(__file__).resolve().parent.parent
WEB_TESTS = ROOT / "clients" / "web" / "test"
NODE = shutil.which("node")

pytestmark = pytest.mark.skipif(NODE is None, reason="node (Node.js >= 20) is not installed; the JS decoder tests "
                                                     "in clients/web/test need it")


def _b64(data: bytes) -> str:
    return base64.b64encode(data).decode("ascii")


def write_stream_fixture(path: Path, n_frames: int = 90, stride: int = 3) -> int:
    """The stream fixture of clients/web/test/sequence.test.js; returns the number of frames."""
    res = solve_recording(bundled_recordings_dir() / "cmu_131_01_walk_kneel.avrec", "natural")
    skel = res.skeleton
    info = AvatarInfo.from_skeleton(7, "walker", skel)
    hello = encode_hello(Hello("fixture", 0.0, (info,)))
    enc = StreamEncoder(skel, info.avatar_id)
    dec = ClientDecoder()
    dec.decode(hello)
    rig = Rig.from_info(info)
    frames = []
    for seq, i in enumerate(range(0, n_frames * stride, stride), start=1):  # every 3rd frame: bigger deltas
        t = float(res.frames.t_s[i])
        section = enc.encode(AvatarFrame.from_pose(res.pose, i, t, t + 0.002))
        message = assemble_frame_message(seq, t + 0.003, [section.delta or section.key])
        state = dec.decode(message).avatars[0]
        _, world = rig.forward(state.local_quat, state.root_pos_m)
        _, server = forward_kinematics(skel, res.pose.local_rot[i], res.pose.root_pos_m[i])
        frames.append({"frame": state.frame, "message": _b64(message),
                       "key": _b64(assemble_frame_message(seq, t + 0.003, [section.key])),
                       "world_positions_m": world.tolist(), "server_world_positions_m": server.tolist()})
    path.write_text(json.dumps({"hello": _b64(hello), "error_bound_m": enc.error_bound_m, "frames": frames}))
    return len(frames)


def test_the_js_decoder_passes_its_node_tests_on_every_vector_and_a_real_stream(tmp_path):
    fixture = tmp_path / "stream.json"
    write_stream_fixture(fixture)
    files = sorted(str(p) for p in WEB_TESTS.glob("*.test.js"))
    assert files, f"no node tests in {WEB_TESTS}"
    env = {**os.environ, "AVATAR_WEB_FIXTURE": str(fixture), "NO_COLOR": "1"}
    r = subprocess.run([NODE, "--test", "--test-reporter=tap", *files], cwd=ROOT, env=env, capture_output=True,
                       text=True, timeout=300)
    out = r.stdout + r.stderr
    assert r.returncode == 0, out[-8000:]
    counts = {k: int(v) for k, v in re.findall(r"^# (pass|fail|skipped|cancelled|todo) (\d+)$", out, re.M)}
    assert counts.get("fail") == 0 and counts.get("cancelled", 0) == 0, out[-4000:]
    assert counts.get("skipped") == 0, "a node test was skipped:\n" + out[-4000:]
    vectors = len(list((ROOT / "protocol" / "vectors").glob("*.bin")))
    assert counts.get("pass", 0) > vectors, counts  # one test per vector, and the rest
