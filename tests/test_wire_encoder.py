"""The batch encoder against the original one (avatar_server.wire.reference), byte for byte.

Poses are the natural solver's on the bundled recordings; several avatars replay each at
different offsets (and some with other skeletons) and go through one BatchEncoder call per
tick, while each also goes through its own ReferenceEncoder. Every section (keyframe,
delta, and deltas from older frames) must be the same bytes, over keyframes, deltas,
resets (resync), avatars joining and leaving mid-stream, and every code path of the
encoder (thresholds lowered so a few avatars take the array walk too).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from avatar_server.offline import bundled_recordings_dir, solver_inputs
from avatar_server.recording.format import read_recording
from avatar_server.sensors import SensorFrames
from avatar_server.skeleton import build_skeleton
from avatar_server.solvers import make_solver
from avatar_server.wire import AvatarFrame, BatchEncoder, StreamEncoder
from avatar_server.wire import encoder as enc_mod
from avatar_server.wire.quantize import BitWriter, Quantization, pack_rows, snap, snap_rows
from avatar_server.wire.reference import ReferenceEncoder

RECORDINGS = ("cmu_131_01_walk_kneel.avrec", "cmu_139_16_get_up.avrec", "cmu_75_17_sit.avrec")
FRAMES = 120  # ticks per recording
SOLVED = 400  # frames solved from the start of each recording

# every path for several avatars (one avatar alone is all-Python: StreamEncoder below): one avatar
# at a time with array packing, the array walk with a level's snaps one by one or on arrays
PATHS = {
    "per-avatar quantize": {"WALK_MIN_AVATARS": 1000},
    "walk, scalar snaps": {"WALK_MIN_AVATARS": 1, "SCALAR_SNAPS": 1000},
    "walk, array snaps": {"WALK_MIN_AVATARS": 1, "SCALAR_SNAPS": 0},
    "sections one by one": {"WALK_MIN_AVATARS": 1, "SECTIONS_MIN_AVATARS": 1000},
    "sections on arrays": {"SECTIONS_MIN_AVATARS": 1},
}


@pytest.fixture(scope="module")
def solved():
    cache: dict = {}

    def get(name):
        if name not in cache:
            path = bundled_recordings_dir() / name
            if not path.is_file():
                pytest.skip(f"bundled recording {name} missing")
            rec = read_recording(path)
            frames = rec.frames()
            frames = SensorFrames(*(getattr(frames, f)[:SOLVED] for f in ("t_s", "position_m", "orientation_wxyz",
                                                                           "valid", "grip")))
            skel, mounts = solver_inputs(rec.header)
            pose = make_solver("natural", skel, mounts, rec.header.floor_y_m).solve_sequence(frames)
            cache[name] = (skel, pose, frames.t_s)
        return cache[name]
    return get


def _frame(pose, lq, i: int, t_s: float, k: int) -> AvatarFrame:
    """Frame i of a solved sequence as avatar k sees it (sensor flags and ages vary with k and i)."""
    ages = (float(i % 7), 3.4 * k, math.inf if (i + k) % 11 == 0 else 300.0, 254.5)
    return AvatarFrame.from_pose(pose, i, t_s, t_s + 0.0021 + 1e-4 * k, sensor_valid=((i + k) % 3 != 0, True,
                                 k % 2 == 0, i % 5 != 0), sensor_age_ms=ages, local_quat=lq)


def _same(ref, new, back=(3, 40)) -> None:
    assert new.frame == ref.frame and new.avatar_id == ref.avatar_id
    assert new.key == ref.key
    assert new.delta == ref.delta
    for b in back:  # a client that missed frames: a delta from an older one, or the key
        assert new.bytes_for(ref.frame - b) == ref.bytes_for(ref.frame - b)


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize("name", RECORDINGS)
def test_one_call_for_all_avatars_gives_the_reference_bytes(solved, monkeypatch, name, path):
    for k, v in PATHS[path].items():
        monkeypatch.setattr(enc_mod, k, v)
    skel, pose, t_s = solved(name)
    lq = pose.local_quat()
    n = len(pose)
    tall = build_skeleton(replace(skel.dims, height=1.95))
    skels = [skel, skel, tall, skel, skel]
    batch = BatchEncoder(skel.parents, history=8)
    refs: dict[int, ReferenceEncoder] = {}
    starts = {k: (53 * k) % n for k in range(len(skels))}
    for tick in range(FRAMES):
        # membership changes mid-stream: avatar 3 joins at tick 15, avatar 1 leaves at 60 and comes
        # back at 85 with frame numbers going on, avatar 0 is reset (a resync) at 40
        if tick == 0:
            for k in (0, 1, 2, 4):
                batch.add(k, skels[k], first_frame=41)
                refs[k] = ReferenceEncoder(skels[k], k, history=8, first_frame=41)
        if tick == 15:
            batch.add(3, skels[3])
            refs[3] = ReferenceEncoder(skels[3], 3, history=8)
        if tick == 40:
            batch.reset(0)
            refs[0].reset()
        if tick == 60:
            batch.remove(1)
            last = refs.pop(1).last_frame
        if tick == 85:
            batch.add(1, skels[1], first_frame=last + 1)
            refs[1] = ReferenceEncoder(skels[1], 1, history=8, first_frame=last + 1)
        ids = sorted(refs) if tick % 4 else sorted(refs, reverse=True)  # rows not always in order
        if tick % 9 == 5:
            ids = ids[1:]  # an avatar without a new frame this tick
        idx = [(starts[k] + tick) % n for k in ids]
        frames = [_frame(pose, lq, i, float(t_s[i]) + tick, k) for i, k in zip(idx, ids, strict=True)]
        got = batch.encode_frames(ids, frames)
        for k, f, sec in zip(ids, frames, got, strict=True):
            _same(refs[k].encode(f), sec)
        assert batch.stream(ids[0]).last_frame == refs[ids[0]].last_frame


def test_fresh_avatars_together_after_a_tick_of_one(solved):
    """A tick of one avatar keeps its reconstruction as lists; a later tick where every avatar
    is new (their first frames, or all reset: the daemon after a reconnect) has no delta base."""
    skel, pose, t_s = solved("cmu_75_17_sit.avrec")
    lq = pose.local_quat()
    batch = BatchEncoder(skel.parents)
    refs = {}
    for k in (0, 1, 2):
        batch.add(k, skel)
        refs[k] = ReferenceEncoder(skel, k)
    for tick, ids in enumerate(([0], [1, 2], [0, 1, 2], [0], [1, 2])):
        if tick == 3:
            for k in (1, 2):
                batch.reset(k)
                refs[k].reset()
        frames = [_frame(pose, lq, tick, float(t_s[tick]), k) for k in ids]
        for k, f, sec in zip(ids, frames, batch.encode_frames(ids, frames), strict=True):
            _same(refs[k].encode(f), sec, back=())


def test_the_array_api_and_rotation_matrices_give_the_same_bytes(solved):
    skel, pose, t_s = solved("cmu_75_17_sit.avrec")
    a, b = BatchEncoder(skel.parents), BatchEncoder(skel.parents)
    for k in range(20):
        a.add(k, skel)
        b.add(k, skel)
    for tick in range(5):
        idx = [(7 * k + tick) % len(pose) for k in range(20)]
        frames = [AvatarFrame.from_pose(pose, i, float(t_s[i]), float(t_s[i]) + 0.002) for i in idx]
        want = a.encode_frames(range(20), frames)
        got = b.encode(range(20), pose.local_rot[idx], pose.root_pos_m[idx], t_s[idx], t_s[idx] + 0.002,
                       pose.posture[idx], pose.kneel_style[idx])
        assert [s.key for s in got] == [s.key for s in want] and [s.delta for s in got] == [s.delta for s in want]


def test_stream_encoder_is_the_reference_for_one_avatar(solved):
    skel, pose, t_s = solved("cmu_139_16_get_up.avrec")
    lq = pose.local_quat()
    one, ref = StreamEncoder(skel, 9, history=4), ReferenceEncoder(skel, 9, history=4)
    assert (one.theta_rad, one.longest_path_m, one.error_bound_m) == (ref.theta_rad, ref.longest_path_m,
                                                                       ref.error_bound_m)
    for i in range(0, 120):
        f = _frame(pose, lq, i, float(t_s[i]), 1)
        _same(ref.encode(f), one.encode(f), back=(2, 4, 5))
        assert one.delta_between(i - 1, i + 1) == ref.delta_between(i - 1, i + 1)
        if i == 60:
            one.reset()
            ref.reset()
            assert one.last_frame is None and ref.last_frame is None


def test_bad_input_names_the_avatar_and_changes_nothing(solved):
    skel, pose, t_s = solved("cmu_75_17_sit.avrec")
    lq = pose.local_quat()
    for n_avatars in (1, 3, 20):  # each path checks its input
        batch = BatchEncoder(skel.parents)
        refs = [ReferenceEncoder(skel, k) for k in range(n_avatars)]
        for k in range(n_avatars):
            batch.add(k, skel)
        ids = list(range(n_avatars))
        for tick in range(4):
            frames = [_frame(pose, lq, tick + k, float(t_s[tick]), k) for k in ids]
            if tick == 2:
                bad_q = lq[tick].copy()
                bad_q[5, 1] = np.nan
                for bad, what in ((replace(frames[-1], local_quat=bad_q), "local_quat"),
                                  (replace(frames[-1], root_pos_m=np.array([0.0, np.inf, 0.0])), "root_pos_m"),
                                  (replace(frames[-1], posture=3), "posture"),
                                  (replace(frames[-1], t_sensor_s=math.nan), "t_sensor_s")):
                    with pytest.raises(ValueError, match=f"avatar {ids[-1]}: .*{what}"):
                        batch.encode_frames(ids, frames[:-1] + [bad])
                with pytest.raises(ValueError, match="twice"):
                    batch.encode_frames([0, 0], frames[:2])
                with pytest.raises(ValueError, match="no stream"):
                    batch.encode_frames([99], frames[:1])
            for ref, f, sec in zip(refs, frames, batch.encode_frames(ids, frames), strict=True):
                _same(ref.encode(f), sec)


def test_a_skeleton_with_another_joint_tree_is_refused(solved):
    skel, _, _ = solved("cmu_75_17_sit.avrec")

    class Chain:
        parents = np.arange(-1, 4)
        offsets_m = np.full((5, 3), 0.1)

    with pytest.raises(ValueError, match="joint tree"):
        BatchEncoder(skel.parents).add(1, Chain())


# --- the vectorized pieces against their scalar twins -------------------------------------------


def test_array_snapping_equals_the_scalar_snap_bit_for_bit():
    q_ = Quantization()
    rng = np.random.default_rng(4)
    q = rng.normal(size=(20000, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    # near the index rules' edges: |q_k| about 1/2, two components about 1/sqrt(2), ties
    edge = np.array([[0.5, 0.5, 0.5, 0.5], [0.5, -0.5, 0.5, -0.5], [1, 1, 0, 0], [1, 0, 0, 1], [0, 0, 1, -1],
                     [0.5 + 1e-12, 0.5, 0.5, 0.5 - 1e-12], [1, 0, 0, 0], [0, -1, 0, 0]], dtype=float)
    edge /= np.linalg.norm(edge, axis=1, keepdims=True)
    q = np.vstack([q, edge, -edge])
    prev = rng.integers(-1, 4, len(q))
    points, quats = snap_rows(q, prev, q_.step, q_.v_max)
    for i in range(len(q)):
        p, r = snap(tuple(q[i].tolist()), q_.step, q_.v_max, int(prev[i]))
        assert tuple(points[i].tolist()) == p and tuple(quats[i].tolist()) == r, i


@settings(max_examples=80, deadline=None)
@given(st.lists(st.lists(st.tuples(st.integers(0, 2**60), st.integers(0, 60)), max_size=40), min_size=1,
                max_size=6))
def test_packing_rows_equals_the_bit_writer(rows):
    width = max(len(r) for r in rows)
    values = np.zeros((len(rows), width), dtype=np.int64)
    widths = np.zeros((len(rows), width), dtype=np.int64)
    for i, r in enumerate(rows):
        for j, (v, w) in enumerate(r):
            values[i, j], widths[i, j] = v, w
    buf, start, length = pack_rows(values, widths)
    for i, r in enumerate(rows):
        bw = BitWriter()
        for v, w in r:
            if w:
                bw.write(v, w)
        assert buf[start[i]:start[i] + length[i]] == bw.getvalue()


def test_the_daemon_encodes_a_tick_in_one_call_as_the_original_did_avatar_by_avatar(solved):
    """TickEncoder (daemon/codec.py) against what the daemon sent before, one ReferenceEncoder per avatar."""
    from types import SimpleNamespace

    from avatar_server.daemon.codec import TickEncoder
    from avatar_server.daemon.scene import SolvedAvatar
    from avatar_server.solvers.pose import Pose

    skel, pose, t_s = solved("cmu_139_16_get_up.avrec")
    avatars = [SimpleNamespace(id=k, skeleton=skel) for k in (4, 2, 7)]
    tick_enc = TickEncoder()
    refs = {}
    for a in avatars:
        tick_enc.new_stream(a)
        refs[a.id] = ReferenceEncoder(skel, a.id)
    for tick in range(12):
        if tick == 6:  # a new stream (skeleton changed): a keyframe next, frame numbers going on
            tick_enc.new_stream(avatars[1])
            refs[2] = ReferenceEncoder(skel, 2, first_frame=refs[2].last_frame + 1)
        solved_avatars = []
        for k, a in enumerate(avatars):
            i = (30 * k + tick) % len(pose)
            one = Pose(pose.root_pos_m[i:i + 1], pose.local_rot[i:i + 1], pose.posture[i:i + 1],
                       pose.kneel_style[i:i + 1], pose.reached[i:i + 1])
            sensor_t = np.array([t_s[i], t_s[i] - 0.004, -np.inf if k == 1 else t_s[i] - 0.3, t_s[i]])
            solved_avatars.append(SolvedAvatar(a, one, float(t_s[i]), sensor_t, np.array([True, True, k != 1, True])))
        t_solve = float(t_s[tick]) + 0.0031
        got = tick_enc.encode(solved_avatars, t_solve)
        for s, sec in zip(solved_avatars, got, strict=True):
            ages = tuple(1e3 * (t_solve - t) if math.isfinite(t) else math.inf for t in s.sensor_t_s.tolist())
            want = refs[s.avatar.id].encode(AvatarFrame.from_pose(s.pose, 0, s.t_sample_s, t_solve,
                                                                  tuple(s.sensor_valid.tolist()), ages))
            _same(want, sec)
    assert tick_enc.streams[7].error_bound_m == refs[7].error_bound_m


def test_section_headers_on_arrays_are_msgpacks_bytes():
    """sections.py against msgpack itself: every int form's edges, every bin length form."""
    import msgpack

    from avatar_server.wire.sections import HEADER_WIDTH, place_headers, section_headers
    rng = np.random.default_rng(7)
    edges = [0, -32, 128, 256, 2**16, 2**32, 2**53, -2**7, -2**15, -2**31, -2**53]
    ints = np.array(sorted({e + k for e in edges for k in (-1, 0, 1)}), dtype=np.int64)
    n = 3 * len(ints)
    table = np.stack([np.abs(rng.permutation(np.tile(ints, 3))) for _ in range(2)]
                     + [rng.permutation(np.tile(ints, 3)) for _ in range(4)], axis=1)
    back, flags = rng.integers(0, 128, n), rng.integers(0, 128, n)
    t_s, ages = rng.normal(size=n) * 1e4, rng.integers(0, 256, (n, 4)).astype(np.uint8)
    blob_len = rng.choice([1, 255, 256, 479, 65535, 65536], n)
    blobs = [rng.integers(0, 256, int(x)).astype(np.uint8) for x in blob_len]
    start = np.cumsum(blob_len + HEADER_WIDTH) - blob_len
    buf = np.zeros(int(start[-1] + blob_len[-1]), dtype=np.uint8)
    for s, b in zip(start, blobs, strict=True):
        buf[s:s + len(b)] = b
    first = place_headers(buf, start, *section_headers(table, back, t_s, flags, ages, blob_len))
    data, pack = buf.tobytes(), msgpack.Packer(use_bin_type=True).pack
    for i in range(n):
        a, f, su, r0, r1, r2 = table[i].tolist()
        want = pack([a, f, int(back[i]), float(t_s[i]), su, int(flags[i]), ages[i].tobytes(), [r0, r1, r2],
                     blobs[i].tobytes()])
        assert data[first[i]:start[i] + blob_len[i]] == want
