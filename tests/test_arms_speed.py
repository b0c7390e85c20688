"""The fast paths of the natural arms and the fingers for many avatars
(avatar_server/solvers/natural_arms.py, fingers.py) give what the plain paths for few give."""

from __future__ import annotations

import numpy as np
import pytest

from avatar_server.skeleton import BodyDimensions, build_skeleton
from avatar_server.solvers import fingers, natural_arms
from avatar_server.solvers.arms import ArmGeometry
from avatar_server.solvers.batch import SkeletonBatch
from avatar_server.solvers.fingers import BothHands, HandGeometry, solve_both_hands
from avatar_server.solvers.natural_arms import NaturalArmParams, arm_rows, avoid_torso, solve_arms_natural, torso_shape
from avatar_server.transforms import matrix_from_rotvec, normalize

SKEL = build_skeleton()
P = NaturalArmParams()


def arm_inputs(rng: np.random.Generator, b: int):
    """vt1 frames and wrist targets around the torso (many elbows pushed out of it), hands."""
    vt1_rot = matrix_from_rotvec(rng.normal(size=(b, 3)) * 0.3)
    vt1_pos = rng.normal(size=(b, 3)) * 0.05 + [0, 1.4, 0]
    wrists = vt1_pos[:, None] + rng.normal(size=(b, 2, 3)) * rng.choice([0.15, 0.3, 1.0], (b, 2, 1))
    return vt1_rot, vt1_pos, wrists, matrix_from_rotvec(rng.normal(size=(b, 2, 3)))


@pytest.mark.parametrize("batch", [False, True])
def test_many_arms_equal_the_same_arms_solved_a_few_at_a_time(batch):
    """solve_arms_natural for 300 avatars (the many-arms torso avoidance, the products over
    all rows) equals solving them four at a time (the plain paths), to 1e-12: the stacked
    3 x 3 products round alike only to the last bit across batch sizes, as before."""
    rng = np.random.default_rng(2)
    b = 300
    skels = [build_skeleton(BodyDimensions(height=h)) for h in (1.5, 1.7, 1.95)]
    vt1_rot, vt1_pos, wrists, hands = arm_inputs(rng, b)
    many = np.zeros((b, SKEL.n_joints, 3, 3))
    if batch:
        skel = SkeletonBatch([skels[i % 3] for i in range(b)])
        reached = solve_arms_natural(arm_rows(skel, P, b), vt1_rot, vt1_pos, wrists, hands, many, P)
    else:
        reached = solve_arms_natural(arm_rows(SKEL, P, b), vt1_rot, vt1_pos, wrists, hands, many, P)
    few = np.zeros_like(many)
    few_reached = np.zeros_like(reached)
    for i in range(0, b, 4):
        s = slice(i, i + 4)
        rows = arm_rows(SkeletonBatch([skels[k % 3] for k in range(i, min(i + 4, b))]) if batch else SKEL, P,
                        len(vt1_pos[s]))
        few_reached[s] = solve_arms_natural(rows, vt1_rot[s], vt1_pos[s], wrists[s], hands[s], few[s], P)
    assert np.array_equal(reached, few_reached)
    np.testing.assert_allclose(many, few, rtol=0, atol=1e-12)


def test_avoid_torso_for_many_arms_equals_a_few_at_a_time():
    """avoid_torso with components first and only the pushed arms visited after the first
    step (many arms) gives the plain loop's directions (few arms), bit for bit, and pushes
    some of them."""
    rng = np.random.default_rng(4)
    geom = ArmGeometry(SKEL, "l")
    torso = torso_shape(geom, P)
    n_arms = 400
    sh = np.broadcast_to(natural_arms.rest_shoulder_in_vt1(geom), (n_arms, 3)) + rng.normal(size=(n_arms, 3)) * 0.02
    n = normalize(rng.normal(size=(n_arms, 3)) * [0.5, 1.0, 0.5] + [-0.3, -1.0, 0.0])
    e = normalize(np.cross(n, rng.normal(size=(n_arms, 3))))
    along = rng.uniform(0.1, 0.3, n_arms)
    radius = rng.uniform(0.0, 0.1, n_arms)
    wrist = sh + n * 0.5
    many = avoid_torso(torso, sh, wrist, n, along, radius, e, P.avoid_steps)
    assert n_arms >= natural_arms._MANY_ARMS
    few = np.concatenate([avoid_torso(torso, sh[i:i + 8], wrist[i:i + 8], n[i:i + 8], along[i:i + 8],
                                      radius[i:i + 8], e[i:i + 8], P.avoid_steps) for i in range(0, n_arms, 8)])
    assert np.abs(many - e).max(axis=-1).astype(bool).mean() > 0.05  # some elbows were pushed
    assert np.array_equal(many, few)


@pytest.mark.parametrize("batch", [False, True])
def test_fingers_of_many_avatars_equal_each_avatar_alone(batch):
    """solve_both_hands for many avatars (sines per distinct angle, runs written in place)
    equals each avatar alone (the plain way), bit for bit, NaN and out-of-range grips too;
    a local_rot whose matrices are not contiguous takes the plain way."""
    rng = np.random.default_rng(6)
    b = 3 * fingers._MANY_AVATARS
    skels = [build_skeleton(BodyDimensions(height=h)) for h in (1.55, 1.8)]
    skel = SkeletonBatch([skels[i % 2] for i in range(b)]) if batch else SKEL
    hands = BothHands((HandGeometry(skel, "l"), HandGeometry(skel, "r")))
    grip = rng.uniform(-0.2, 1.2, (b, 2))
    grip[3, 0] = np.nan
    many = np.broadcast_to(np.eye(3), (b, SKEL.n_joints, 3, 3)).copy()
    solve_both_hands(hands, grip, many)
    for i in range(b):
        one_skel = skels[i % 2] if batch else SKEL
        one_hands = BothHands((HandGeometry(one_skel, "l"), HandGeometry(one_skel, "r")))
        one = np.broadcast_to(np.eye(3), (1, SKEL.n_joints, 3, 3)).copy()
        solve_both_hands(one_hands, grip[i:i + 1], one)
        assert np.array_equal(one[0], many[i])
    strided = np.zeros((b, SKEL.n_joints, 3, 6))[..., ::2]
    strided[:] = np.eye(3)
    solve_both_hands(hands, grip, strided)
    assert np.array_equal(strided, many)
