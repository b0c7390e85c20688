"""The live tick path: unchanged against the reference recorded before the batching
work (tests/tick_reference.py), and B avatars of one skeleton solved in one call equal
each solved alone."""

from __future__ import annotations

import numpy as np
import pytest

import tick_reference as tr
from avatar_server.solvers.natural import NaturalSolver

TOL = 1e-9


@pytest.fixture(scope="module")
def reference():
    return np.load(tr.REFERENCE)


@pytest.mark.parametrize("scenario", [*tr.RECORDINGS, "batch3"])
def test_tick_path_matches_reference(reference, scenario):
    name, solver, ticks, ctx = next(s for s in tr.scenarios() if s[0] == scenario)
    got = tr.run(solver, ticks, ctx)
    for key, value in got.items():
        want = reference[f"{name}/{key}"]
        assert value.shape == want.shape, key
        assert np.abs(value.astype(float) - want.astype(float)).max() <= TOL, (name, key)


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
