"""The live tick path: the same result as solving the whole recording offline, and B
avatars of one skeleton solved in one call equal each solved alone."""

from __future__ import annotations

import numpy as np
import pytest
import tick_helpers as tr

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
