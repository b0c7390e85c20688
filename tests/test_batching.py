"""The live tick path: the same result as solving the whole recording offline, and B
avatars (of one skeleton, or each with its own body, mounts and floor) solved in one call
equal each solved alone."""

from __future__ import annotations

import numpy as np
import pytest
import tick_helpers as tr

from avatar_server.calibration import Mount, stack_mounts
from avatar_server.sensors import SensorFrames
from avatar_server.solvers.batch import SkeletonBatch
from avatar_server.solvers.natural import NaturalSolver
from avatar_server.transforms import quat_from_matrix

TOL = 1e-9


@pytest.mark.parametrize("name", tr.RECORDINGS)
def test_tick_path_equals_the_offline_solve(name):
    """What the daemon shows live (one tick at a time) is what `solve` writes offline."""
    frames, skel, mounts, floor = tr.load(name)
    offline = NaturalSolver(skel, mounts, floor).solve_sequence(frames)
    live = tr.run(NaturalSolver(skel, mounts, floor), [tr.take(frames, [i]) for i in range(len(frames))], None)
    assert np.abs(live["root"][:, 0] - offline.root_pos_m).max() <= TOL
    assert np.array_equal(live["posture"][:, 0], offline.posture)
    got = live["quat"][:, 0]
    want = quat_from_matrix(offline.local_rot[:: tr.QUAT_STRIDE])
    assert np.abs(np.abs(np.sum(got * want, axis=-1)) - 1).max() <= TOL


def test_batched_equals_alone():
    """Three avatars of the walk-and-kneel recording (walking, stepping and kneeling, one
    with the firing-kneel context) in one call, and each in its own solver."""
    frames, skel, mounts, floor = tr.load(tr.RECORDINGS[0])
    starts, n = (0, 250, 500), 300
    ctx = {1: {"weapon_drawn": True}}
    batched = tr.run(NaturalSolver(skel, mounts, floor), [tr.take(frames, [s + i for s in starts]) for i in range(n)],
                     ctx)
    assert set(batched["posture"].ravel()) >= {0, 2}  # standing and knee on the ground both occur
    for k, s in enumerate(starts):
        alone = tr.run(NaturalSolver(skel, mounts, floor), [tr.take(frames, [s + i]) for i in range(n)],
                       {0: ctx[k]} if k in ctx else None)
        for key in alone:
            assert np.abs(batched[key][:, k].astype(float) - alone[key][:, 0].astype(float)).max() <= TOL, (k, key)


def _scaled(name: str, s: float, lift_m: float):
    """A bundled recording's avatar with its body and world scaled by s and lifted by
    lift_m: another skeleton, other mounts, another floor, the same motion."""
    frames, skel, mounts, floor = tr.load(name)
    pos = frames.position_m * s
    pos[..., 1] += lift_m
    frames = SensorFrames(frames.t_s, pos, frames.orientation_wxyz, frames.valid, frames.grip)
    mounts = {r: Mount(m.segment_in_sensor_m * s, m.sensor_from_segment_wxyz) for r, m in mounts.items()}
    return frames, skel.with_offsets(skel.offsets_m * s), mounts, floor * s + lift_m


def _stack(ticks: list[SensorFrames]) -> SensorFrames:
    return SensorFrames(*(np.concatenate([getattr(t, f) for t in ticks]) for f in
                          ("t_s", "position_m", "orientation_wxyz", "valid", "grip")))


def test_avatars_of_different_bodies_batched_equal_each_alone():
    """Every bundled recording, each at its own scale and floor, one of them twice (with
    the firing-kneel context), as one skeleton batch: each avatar's result is what its
    own solver gives it, over stepping, kneeling, sitting and getting up."""
    avatars = [_scaled(tr.RECORDINGS[0], 0.92, 0.0), _scaled(tr.RECORDINGS[1], 1.08, 0.3),
               _scaled(tr.RECORDINGS[2], 1.0, -0.2), _scaled(tr.RECORDINGS[0], 1.1, 1.5)]
    starts, n = (0, 0, 0, 400), 300
    ctx = {3: {"weapon_drawn": True}}
    solver = NaturalSolver(SkeletonBatch([a[1] for a in avatars]), stack_mounts([a[2] for a in avatars]),
                           np.array([a[3] for a in avatars]))
    # the short recordings loop (time steps back at the wrap: both solvers see the same)
    rows = [[(s + i) % len(a[0].t_s) for i in range(n)] for a, s in zip(avatars, starts, strict=True)]
    ticks = [_stack([tr.take(a[0], [r[i]]) for a, r in zip(avatars, rows, strict=True)]) for i in range(n)]
    batched = tr.run(solver, ticks, ctx)
    assert set(batched["posture"].ravel()) >= {0, 2}
    for k, (frames, skel, mounts, floor) in enumerate(avatars):
        alone = tr.run(NaturalSolver(skel, mounts, floor), [tr.take(frames, [r]) for r in rows[k]],
                       {0: ctx[k]} if k in ctx else None)
        for key in alone:
            assert np.abs(batched[key][:, k].astype(float) - alone[key][:, 0].astype(float)).max() <= TOL, (k, key)


def test_a_skeleton_batch_solves_exactly_its_avatars():
    frames, skel, mounts, floor = tr.load(tr.RECORDINGS[0])
    solver = NaturalSolver(SkeletonBatch([skel, skel.with_offsets(skel.offsets_m * 1.1)]),
                           stack_mounts([mounts, mounts]), np.array([floor, floor]))
    with pytest.raises(ValueError, match="2 avatars"):
        solver.solve(tr.take(frames, [0, 1, 2]))
    with pytest.raises(ValueError, match="one skeleton"):
        solver.solve_sequence(frames)
