"""The 1 mm bound and the size budget on real mocap-driven poses (protocol/SPEC.md section 4).

Poses come from the natural solver on the bundled recordings and, when
../shared/mocap/dev is there, on dev clips. Every frame goes through a
StreamEncoder and a ClientDecoder as deltas (keyframe first), and the decoded
joints' world positions are compared with the server's solve by FK.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import MOCAP_DEV

from avatar_server.offline import bundled_recordings_dir, solve_recording
from avatar_server.skeleton import build_skeleton, forward_kinematics
from avatar_server.wire import (
    AvatarFrame,
    AvatarInfo,
    ClientDecoder,
    Hello,
    StreamEncoder,
    assemble_frame_message,
    encode_hello,
)

DEV_CLIPS = ("bandai1_dash_happy_001.bvh", "accad_male1_a7_crouch.bvh")


def _solved(name: str):
    if name.endswith(".avrec"):
        path = bundled_recordings_dir() / name
        if not path.is_file():
            pytest.skip(f"bundled recording {name} missing")
        r = solve_recording(path, "natural")
        return r.skeleton, r.pose, r.frames.t_s
    path = MOCAP_DEV / name
    if not path.is_file():
        pytest.skip(f"needs ../shared/mocap/dev/{name}")
    from avatar_server.mocap.actor import actor_from_clip
    from avatar_server.mocap.bvh import load_bvh
    from avatar_server.solvers import make_solver
    actor = actor_from_clip(load_bvh(path))
    skel = build_skeleton(actor.body)
    pose = make_solver("natural", skel, actor.mounts, actor.floor_y_m).solve_sequence(actor.frames)
    return skel, pose, actor.frames.t_s


def replay(skel, pose, t_s, order=None):
    """Stream a solved sequence as one client sees it: (max error m, key sizes, delta sizes, encoder,
    decoder, the last section)."""
    order = np.arange(len(pose)) if order is None else order
    lq = pose.local_quat()
    enc = StreamEncoder(skel, 7)
    dec = ClientDecoder()
    dec.decode(encode_hello(Hello("t", 0.0, (AvatarInfo.from_skeleton(7, "a", skel),))))
    keys, deltas, quats, roots = [], [], [], []
    for n, i in enumerate(order):
        sec = enc.encode(AvatarFrame.from_pose(pose, i, float(t_s[n % len(t_s)]), float(t_s[n % len(t_s)]) + 0.002,
                                               local_quat=lq))
        keys.append(len(sec.key))
        data = sec.key if sec.delta is None else sec.delta
        if sec.delta is not None:
            deltas.append(len(sec.delta))
        st = dec.decode(assemble_frame_message(n, 0.0, [data])).avatars[0]
        quats.append(st.local_quat)
        roots.append(st.root_pos_m)
    _, want = forward_kinematics(skel, lq[order], pose.root_pos_m[order])
    _, got = forward_kinematics(skel, np.array(quats), np.array(roots))
    return float(np.linalg.norm(got - want, axis=-1).max()), keys, deltas, enc, dec, sec


CASES = ["cmu_75_17_sit.avrec", "cmu_139_16_get_up.avrec", *DEV_CLIPS]


@pytest.fixture(scope="module")
def solved():
    cache: dict = {}

    def get(name):
        if name not in cache:
            cache[name] = _solved(name)
        return cache[name]
    return get


@pytest.mark.parametrize("name", CASES)
def test_every_decoded_joint_is_within_1_mm_and_frames_fit_the_budget(solved, name):
    skel, pose, t_s = solved(name)
    err, keys, deltas, enc, _, _ = replay(skel, pose, t_s)
    assert enc.error_bound_m <= 1e-3 + 1e-12
    assert err <= enc.error_bound_m, f"{name}: {err * 1e3:.3f} mm"
    assert max(keys) <= 600
    assert np.mean(deltas) <= 300, f"{name}: mean delta {np.mean(deltas):.0f} B"


def test_a_long_replay_does_not_drift_and_deltas_equal_keyframes(solved):
    skel, pose, t_s = solved("cmu_131_01_walk_kneel.avrec")  # 994 frames at 120 Hz
    order = np.concatenate([np.arange(len(pose)), np.arange(len(pose))[::-1]])  # there and back
    err, keys, deltas, enc, dec, last = replay(skel, pose, np.concatenate([t_s, t_s + t_s[-1]]), order)
    assert err <= 1e-3
    assert np.mean(deltas) <= 300
    # the last frame as a keyframe gives the very state the delta chain built
    fresh = ClientDecoder()
    fresh.decode(encode_hello(Hello("t", 0.0, (AvatarInfo.from_skeleton(7, "a", skel),))))
    assert last.frame == enc.last_frame
    got = fresh.decode(assemble_frame_message(0, 0.0, [last.key])).avatars[0]
    frame, _, quat = dec.state(7)
    assert frame == got.frame and np.array_equal(quat, got.local_quat)
