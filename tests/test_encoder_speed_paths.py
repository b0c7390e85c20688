"""The batch encoder's faster paths against the original encoder and their scalar twins, bit for bit.

Every lattice walk (one avatar at a time in plain floats, the speculative walk for a few
avatars with its snaps one by one or on arrays, the wide walk on the state arrays for many)
must give the bytes of avatar_server.wire.reference over keyframes, deltas, deltas from
older frames, resets, avatars joining and leaving, ticks of a subset in another order (index
rows) and ticks of one avatar between bigger ones; thresholds are lowered so a few avatars
take each path. The walks' pieces (the scalar snap with its world error, the snap on arrays,
the quaternion product by components) are checked against quantize.snap and the scalar formula.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest

from avatar_server.offline import bundled_recordings_dir, solve_recording
from avatar_server.wire import AvatarFrame, BatchEncoder
from avatar_server.wire import encoder as enc_mod
from avatar_server.wire.quantize import Quantization, snap
from avatar_server.wire.reference import ReferenceEncoder

RECORDINGS = ("cmu_131_01_walk_kneel.avrec", "cmu_139_16_get_up.avrec")
TICKS = 70
PATHS = {
    "one avatar at a time": {"WALK_MIN_AVATARS": 1000},
    "speculative walk, scalar snaps": {"WALK_MIN_AVATARS": 1, "SCALAR_SNAPS": 1000},
    "speculative walk, array snaps": {"WALK_MIN_AVATARS": 1, "SCALAR_SNAPS": 0},
    "wide walk": {"WALK_MIN_AVATARS": 1, "SPECULATE_AVATARS": 1},
    "wide walk, sections on arrays": {"WALK_MIN_AVATARS": 1, "SPECULATE_AVATARS": 1, "SECTIONS_MIN_AVATARS": 1},
}


@functools.cache
def _solved(name: str):
    """(skeleton, pose, local quaternions, sensor times) of a bundled recording, natural solver."""
    path = bundled_recordings_dir() / name
    if not path.is_file():
        pytest.skip(f"bundled recording {name} missing")
    r = solve_recording(path, "natural")
    return r.skeleton, r.pose, r.pose.local_quat(), r.frames.t_s


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize("name", RECORDINGS)
def test_every_walk_gives_the_reference_bytes(monkeypatch, name, path):
    for k, v in PATHS[path].items():
        monkeypatch.setattr(enc_mod, k, v)
    skel, pose, lq, t_s = _solved(name)
    n = len(pose)
    batch = BatchEncoder(skel.parents, history=6)
    refs: dict[int, ReferenceEncoder] = {}
    starts: dict[int, int] = {}
    next_id = 0
    for tick in range(TICKS):
        if tick in (0, 20):  # joining: six at the start, two more later
            for _ in range(6 if tick == 0 else 2):
                batch.add(next_id, skel, first_frame=3 + next_id)
                refs[next_id] = ReferenceEncoder(skel, next_id, history=6, first_frame=3 + next_id)
                starts[next_id] = (41 * next_id) % n
                next_id += 1
        if tick == 12:  # a resync of some
            for k in (0, 3):
                batch.reset(k)
                refs[k].reset()
        if tick == 30:  # one leaves (its row is reused by the next to join), one joins
            batch.remove(2)
            refs.pop(2)
            batch.add(next_id, skel)
            refs[next_id] = ReferenceEncoder(skel, next_id, history=6)
            starts[next_id] = 5
            next_id += 1
        ids = sorted(refs)
        if tick % 7 == 4:
            ids = ids[::-1][1:]  # a subset, rows out of order
        if tick % 10 == 6:
            ids = ids[2:3]  # a tick of one between bigger ones
        frames = []
        for k in ids:
            i = (starts[k] + tick) % n
            frames.append(AvatarFrame.from_pose(pose, i, float(t_s[i]) + tick, float(t_s[i]) + tick + 0.002,
                                                sensor_valid=(True, (i + k) % 3 != 0, True, i % 4 != 0),
                                                sensor_age_ms=(0.0, float(k), math.inf, 3.5), local_quat=lq))
        for k, f, sec in zip(ids, frames, batch.encode_frames(ids, frames), strict=True):
            ref = refs[k].encode(f)
            assert (sec.frame, sec.key, sec.delta) == (ref.frame, ref.key, ref.delta), (tick, k)
            for back in (2, 5):
                assert sec.bytes_for(ref.frame - back) == ref.bytes_for(ref.frame - back), (tick, k, back)


def _targets() -> tuple[np.ndarray, np.ndarray]:
    """Unit quaternions (m, 4), random and near the index rules' edges, and previous indices (m,)."""
    rng = np.random.default_rng(11)
    q = rng.normal(size=(6000, 4))
    edge = np.array([[0.5, 0.5, 0.5, 0.5], [0.5, -0.5, 0.5, -0.5], [1, 1, 0, 0], [1, 0, 0, 1], [0, 0, 1, -1],
                     [0.5 + 1e-12, 0.5, 0.5, 0.5 - 1e-12], [1, 0, 0, 0], [0, -1, 0, 0], [1, 1e-9, 0, 0]], dtype=float)
    q = np.vstack([q, edge, -edge])
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q, rng.integers(-1, 4, len(q))


def test_the_walks_snaps_equal_quantize_snap_bit_for_bit():
    q_ = Quantization()
    lay = enc_mod._Layout([-1, 0], q_)
    q, prev = _targets()
    values, quats = enc_mod._snap_dense(lay, np.ascontiguousarray(q.T), prev)
    values_f, quats_f = enc_mod._snap_dense(lay, np.asfortranarray(q.T), prev)  # as a gather can give it
    assert np.array_equal(values_f, values) and np.array_equal(quats_f, quats)
    for i in range(len(q)):
        tw, tx, ty, tz = q[i].tolist()
        p, r = snap((tw, tx, ty, tz), q_.step, q_.v_max, int(prev[i]))
        assert int(values[i]) == lay.value(p) and tuple(quats[:, i].tolist()) == r, i
        v, r1, e = lay.snap(tw, tx, ty, tz, int(prev[i]))  # the one-by-one snap, with E = conj(T) * R
        rw, rx, ry, rz = r
        assert v == lay.value(p) and r1 == r, i
        assert e == (tw * rw + tx * rx + ty * ry + tz * rz, tw * rx - tx * rw - ty * rz + tz * ry,
                     tw * ry + tx * rz - ty * rw - tz * rx, tw * rz - tx * ry + ty * rx - tz * rw), i


def test_the_product_by_components_is_the_scalar_formula():
    q, _ = _targets()
    a, b = np.ascontiguousarray(q[::2][:3000].T), np.ascontiguousarray(q[1::2][:3000].T)
    out = np.empty_like(a)
    enc_mod._conj_mul(a, b, out, np.empty(a.shape[1]))
    for i in range(a.shape[1]):
        ew, ex, ey, ez = a[:, i].tolist()
        lw, lx, ly, lz = b[:, i].tolist()
        want = (ew * lw + ex * lx + ey * ly + ez * lz, ew * lx - ex * lw - ey * lz + ez * ly,
                ew * ly + ex * lz - ey * lw - ez * lx, ew * lz - ex * ly + ey * lx - ez * lw)
        assert tuple(out[:, i].tolist()) == want, i
