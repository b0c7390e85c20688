"""The natural arm solver (avatar_server/solvers/natural_arms.py): reach, hand
orientation, continuity over the reachable shell, torso avoidance, where elbows
go, and the clavicles."""

from __future__ import annotations

import numpy as np
import pytest
from solver_helpers import rotation_steps_deg

from avatar_server.skeleton import build_skeleton, forward_kinematics
from avatar_server.solvers.arms import ArmGeometry
from avatar_server.solvers.natural_arms import (
    NaturalArmParams,
    arm_length,
    rest_shoulder_in_vt1,
    solve_arm_natural,
    torso_depth,
    torso_shape,
)
from avatar_server.transforms import matrix_from_rotvec, normalize

SKEL = build_skeleton()
ARMS = {s: ArmGeometry(SKEL, s) for s in "lr"}
VT1 = SKEL.index("vt1")
REST_ROT, REST_POS = forward_kinematics(SKEL, np.eye(3)[None].repeat(SKEL.n_joints, 0)[None], SKEL.offsets_m[0][None])


def solve(side: str, targets: np.ndarray, hand_rot: np.ndarray | None = None,
          vt1_rot: np.ndarray | None = None, params: NaturalArmParams | None = None):
    """Solve one arm for world wrist targets (B, 3) with the torso at rest (or turned by
    vt1_rot about vt1); returns (local_rot, world_rot, world_pos, reached)."""
    b = len(targets)
    geom = ARMS[side]
    local = np.broadcast_to(np.eye(3), (b, SKEL.n_joints, 3, 3)).copy()
    r_vt1 = np.broadcast_to(np.eye(3), (b, 3, 3)) if vt1_rot is None else vt1_rot
    p_vt1 = np.broadcast_to(REST_POS[0, VT1], (b, 3)).copy()
    hand = np.broadcast_to(np.eye(3), (b, 3, 3)) if hand_rot is None else hand_rot
    reached = solve_arm_natural(geom, r_vt1, p_vt1, targets, hand, local, params or NaturalArmParams())
    # world frames of the arm's chain from vt1
    sc, ac, sh, el, wr = geom.joints
    rot = r_vt1
    pos = p_vt1
    out_rot, out_pos = {}, {}
    for j in (sc, ac, sh, el, wr):
        pos = pos + np.einsum("bij,j->bi", rot, SKEL.offsets_m[j])
        rot = rot @ local[:, j]
        out_rot[j], out_pos[j] = rot, pos
    return local, out_rot, out_pos, reached


def shoulder_of(side: str) -> np.ndarray:
    return REST_POS[0, VT1] + rest_shoulder_in_vt1(ARMS[side])


def random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    return matrix_from_rotvec(normalize(rng.normal(size=(n, 3))) * rng.uniform(0, np.pi, (n, 1)))


def shell_targets(side: str, dirs: np.ndarray, frac: float) -> np.ndarray:
    out = 1.0 if side == "l" else -1.0
    d = dirs * np.array([out, 1.0, 1.0])
    return shoulder_of(side) + frac * arm_length(ARMS[side]) * d


@pytest.mark.parametrize("side", "lr")
def test_wrist_on_target_and_hand_orientation_exact(side):
    rng = np.random.default_rng(7)
    n = 400
    dirs = normalize(rng.normal(size=(n, 3)))
    targets = shoulder_of(side) + dirs * rng.uniform(0.1, 0.85, (n, 1)) * arm_length(ARMS[side])
    hand = random_rotations(rng, n)
    local, rot, pos, reached = solve(side, targets, hand)
    geom = ARMS[side]
    wr = geom.joints[4]
    assert np.all(np.isfinite(local))
    ok = reached
    assert ok.mean() > 0.8
    err = np.linalg.norm(pos[wr] - targets, axis=-1)
    # the clavicle moves the shoulder, so a few near-full-reach targets may fall out of reach
    assert err[ok].max() < 1e-3
    np.testing.assert_allclose(rot[wr][ok], hand[ok], atol=1e-9)
    np.testing.assert_allclose(rot[wr], hand, atol=1e-9)  # the hand's orientation is exact everywhere


@pytest.mark.parametrize("side", "lr")
def test_out_of_reach_points_straight_without_nan(side):
    rng = np.random.default_rng(3)
    n = 100
    dirs = normalize(rng.normal(size=(n, 3)))
    targets = shoulder_of(side) + dirs * rng.uniform(1.2, 3.0, (n, 1)) * arm_length(ARMS[side])
    local, _, pos, reached = solve(side, targets, random_rotations(rng, n))
    sc, _, sh, el, wr = ARMS[side].joints
    assert not reached.any()
    assert np.all(np.isfinite(local))
    arm = normalize(pos[wr] - pos[sh])
    want = normalize(targets - pos[sh])
    ang = np.degrees(np.arccos(np.clip(np.sum(arm * want, -1), -1, 1)))
    assert ang.max() < 0.5
    # straight as the bones allow: the wrist at full reach from the shoulder
    reach = np.linalg.norm(pos[wr] - pos[sh], axis=-1)
    assert reach.min() > 0.99 * arm_length(ARMS[side])


def sweep(side: str, n_steps: int) -> np.ndarray:
    """A smooth path over the reachable shell: hanging, forward, overhead, straight
    sideways (the paper's singular direction), across the chest and back down, at
    varying distance, with the hand turning slowly."""
    t = np.linspace(0.0, 1.0, n_steps)
    keys = np.array([  # left-space directions from the shoulder
        [0.0, -1.0, 0.05], [0.1, -0.6, 0.8], [0.2, 0.3, 0.93], [0.1, 1.0, 0.1], [1.0, 0.3, 0.0],
        [1.0, -0.05, 0.0], [0.6, -0.2, -0.75], [0.3, -0.7, -0.5], [-0.6, -0.2, 0.8], [-0.9, 0.2, 0.5],
        [0.0, -1.0, 0.05]])
    s = t * (len(keys) - 1)
    k = np.minimum(s.astype(int), len(keys) - 2)
    f = (s - k)[:, None]
    f = f * f * (3 - 2 * f)
    dirs = normalize((1 - f) * keys[k] + f * keys[k + 1])
    frac = 0.55 + 0.3 * np.sin(2 * np.pi * 3 * t)
    return shell_targets(side, dirs, frac[:, None])


def input_steps_deg(side: str, targets: np.ndarray, hand: np.ndarray) -> float:
    """Largest per-step turn of the input: target direction seen from the shoulder plus hand."""
    d = normalize(targets - shoulder_of(side))
    turn = np.degrees(np.arccos(np.clip(np.sum(d[1:] * d[:-1], -1), -1, 1)))
    return float((turn + rotation_steps_deg(hand[:, None])[:, 0]).max())


@pytest.mark.parametrize("side", "lr")
def test_sweep_over_the_reachable_shell_is_continuous(side):
    maxima = []
    for n in (2000, 4000):
        targets = sweep(side, n)
        t = np.linspace(0, 1, n)[:, None]
        hand = matrix_from_rotvec(np.array([0.3, 1.0, 0.2]) * np.sin(2 * np.pi * t) * 1.2)
        local, _, _, reached = solve(side, targets, hand)
        assert reached.all()
        steps = rotation_steps_deg(local[:, ARMS[side].joints])
        maxima.append(steps.max(axis=0))
        # bounded: a few times the input's own turn per step (the forearm-roll term can
        # amplify by up to 1 / (1 - roll_weight) where the hand is turned against the elbow,
        # the hand-axis turn by up to 1 + 0.7 hand_axis_weight; on this path 6.9x at most)
        assert steps.max() < 8.0 * input_steps_deg(side, targets, hand)
    # and halving the step halves the largest change: no jump anywhere on the path
    ratio = maxima[1] / np.maximum(maxima[0], 1e-9)
    assert np.all(ratio[maxima[0] > 1e-6] < 0.6), (maxima, ratio)


def test_paper_singular_direction_is_smooth_here():
    # straight sideways (where the paper's elevation is undefined), swept up through
    # horizontal and forward through the coronal plane, nearly straight and bent
    maxima = []
    for n in (400, 800):
        ang = np.linspace(-0.5, 0.5, n)
        for dirs in (np.stack([np.cos(ang), np.sin(ang), 0.02 * np.ones(n)], 1),
                     np.stack([np.cos(ang), 0.02 * np.ones(n), np.sin(ang)], 1)):
            for frac in (0.95, 0.6):
                targets = shell_targets("l", normalize(dirs), frac)
                local, _, _, _ = solve("l", targets)
                steps = rotation_steps_deg(local[:, ARMS["l"].joints]).max()
                assert steps < 3.0 * input_steps_deg("l", targets, np.broadcast_to(np.eye(3), (n, 3, 3)))
                maxima.append(steps)
    np.testing.assert_allclose(np.array(maxima[4:]) / np.array(maxima[:4]), 0.5, atol=0.05)


@pytest.mark.parametrize("side", "lr")
def test_elbow_and_forearm_never_inside_the_torso(side):
    geom = ARMS[side]
    torso = torso_shape(geom, NaturalArmParams(torso_margin_m=0.0))
    out = geom.outward
    vt1 = REST_POS[0, VT1]
    # a grid of hand targets in front of and beside the body, incl. across the chest and belly
    xs = np.linspace(-0.35, 0.45, 17) * out
    ys = np.linspace(-0.65, 0.3, 15)
    zs = np.linspace(0.12, 0.5, 8)
    g = np.stack(np.meshgrid(xs, ys, zs, indexing="ij"), -1).reshape(-1, 3)
    targets = vt1 + g
    hand_depth, _ = torso_depth(torso, g * np.array([out, 1.0, 1.0]))
    targets = targets[hand_depth < -0.15]  # the hand itself clear of the torso (by 2 cm or more)
    _, _, pos, reached = solve(side, targets)
    _, _, _, arm_reaches = solve(side, targets, params=NaturalArmParams(reach_clavicle_deg=0.0))
    assert reached[arm_reaches].all() and reached.sum() > arm_reaches.sum() + 50  # the clavicle adds reach
    el, wr = geom.joints[3], geom.joints[4]
    m = np.array([out, 1.0, 1.0])
    depth, _ = torso_depth(torso, (pos[el] - vt1) * m)
    assert np.mean(depth[reached] > 0.0) < 0.002  # one grid target of ~1400 grazes (below)
    # elbow and forearm's middle: at most grazing (a tenth of the semi-axes, about 1.5 cm)
    # where the hand itself is just in front of the lower belly; a fifth (about 2.5 cm) for
    # a hand reached only with the clavicle's help, low across the belly (the arm almost
    # straight, its line from the shoulder grazing the capsule's front)
    mid, _ = torso_depth(torso, (0.5 * (pos[el] + pos[wr]) - vt1) * m)
    for d in (depth, mid):
        assert d[arm_reaches].max() <= 0.1
        assert d[reached].max() <= 0.2


def test_elbows_hang_down_and_out_and_rise_with_the_hand():
    for side in "lr":
        geom = ARMS[side]
        out = geom.outward
        sh = shoulder_of(side)
        el = geom.joints[3]
        # hand in front of the hip, forearm forward (a rest-like pose with the elbow bent)
        low = sh + np.array([[0.02 * out, -0.45, 0.2]])
        _, _, pos, _ = solve(side, low)
        e = pos[el][0] - sh
        mid = 0.5 * (low[0] - sh)
        assert e[1] < -0.2  # the elbow hangs below the shoulder
        assert (e - mid)[0] * out > 0.0  # and out from the shoulder-wrist line
        heights = []
        for y in (-0.3, -0.1, 0.1, 0.3):
            tgt = sh + np.array([[0.15 * out, y, 0.3]])
            _, _, pos, _ = solve(side, tgt)
            heights.append(pos[el][0, 1])
        assert np.all(np.diff(heights) > 0.0)  # raising the hand raises the elbow


def test_clavicle_elevates_overhead_and_protracts_forward():
    geom = ARMS["l"]
    sh = shoulder_of("l")
    length = arm_length(geom)
    up = sh + np.array([[0.05, 0.95 * length, 0.05]])
    fwd = sh + np.array([[0.0, 0.0, 0.95 * length]])
    down = sh + np.array([[0.0, -0.8 * length, 0.05]])
    res = {}
    for name, tgt in (("up", up), ("fwd", fwd), ("down", down)):
        _, _, pos, _ = solve("l", tgt)
        res[name] = pos[geom.joints[2]][0] - sh
    assert np.linalg.norm(res["down"]) < 0.005  # at rest when the hand hangs
    assert res["up"][1] > 0.03  # elevated overhead
    assert res["fwd"][2] > 0.02  # protracted reaching forward
    # bounded: never more than the clavicle's length times sin(30 degrees)
    clav = np.linalg.norm(rest_shoulder_in_vt1(geom) - SKEL.offsets_m[geom.joints[0]])
    for v in res.values():
        assert np.linalg.norm(v) < clav * 0.6


def test_turning_the_torso_turns_the_arm_solution():
    # the rules live in the vt1 frame: turn the torso and the targets with it, same locals
    rng = np.random.default_rng(1)
    n = 50
    dirs = normalize(rng.normal(size=(n, 3)))
    targets = shoulder_of("l") + dirs * 0.4
    hand = random_rotations(rng, n)
    local0, *_ = solve("l", targets, hand)
    r = matrix_from_rotvec(np.array([0.3, 0.8, -0.2]))
    vt1 = REST_POS[0, VT1]
    t_r = vt1 + (targets - vt1) @ r.T
    local1, *_ = solve("l", t_r, r @ hand, vt1_rot=np.broadcast_to(r, (n, 3, 3)))
    j = ARMS["l"].joints
    np.testing.assert_allclose(local1[:, j[:4]], local0[:, j[:4]], atol=1e-9)


def test_left_and_right_are_mirror_images():
    rng = np.random.default_rng(5)
    n = 50
    g = rng.normal(size=(n, 3)) * 0.2 + np.array([0.25, -0.2, 0.15])
    vt1 = REST_POS[0, VT1]
    m = np.diag([-1.0, 1.0, 1.0])
    hand = random_rotations(rng, n)
    local_l, *_ = solve("l", vt1 + g, hand)
    local_r, *_ = solve("r", vt1 + g @ m, m @ hand @ m)
    for jl, jr in zip(ARMS["l"].joints[:4], ARMS["r"].joints[:4], strict=True):
        np.testing.assert_allclose(local_r[:, jr], m @ local_l[:, jl] @ m, atol=1e-9)


def test_both_arms_in_one_call_equal_each_arm_alone_also_for_different_skeletons():
    """solve_arms_natural (2B rows, each with its own geometry) gives every arm of every
    avatar what solving that arm of that avatar alone gives (1e-9), for one skeleton and
    for a batch of skeletons of different heights."""
    from avatar_server.skeleton import BodyDimensions
    from avatar_server.solvers.batch import SkeletonBatch
    from avatar_server.solvers.natural_arms import arm_rows, solve_arms_natural

    rng = np.random.default_rng(5)
    skels = [build_skeleton(BodyDimensions(height=h)) for h in (1.52, 1.71, 1.93)]
    b = len(skels)
    vt1_rot = matrix_from_rotvec(rng.normal(size=(b, 3)) * 0.3)
    vt1_pos = rng.normal(size=(b, 3)) * 0.1 + [0, 1.4, 0]
    wrists = vt1_pos[:, None] + rng.normal(size=(b, 2, 3)) * 0.35
    hands = matrix_from_rotvec(rng.normal(size=(b, 2, 3)))
    p = NaturalArmParams()
    for batch in (SkeletonBatch(skels), skels[1]):
        alone = [skels[i] if batch is not skels[1] else skels[1] for i in range(b)]
        local = np.broadcast_to(np.eye(3), (b, SKEL.n_joints, 3, 3)).copy()
        reached = solve_arms_natural(arm_rows(batch, p, b), vt1_rot, vt1_pos, wrists, hands, local, p)
        for i, skel in enumerate(alone):
            for k, side in enumerate("lr"):
                geom = ArmGeometry(skel, side)
                one = np.broadcast_to(np.eye(3), (1, SKEL.n_joints, 3, 3)).copy()
                r = solve_arm_natural(geom, vt1_rot[i:i + 1], vt1_pos[i:i + 1], wrists[i:i + 1, k],
                                      hands[i:i + 1, k], one, p)
                assert r[0] == reached[i, k]
                np.testing.assert_allclose(local[i, geom.joints], one[0, geom.joints], atol=1e-9)


@pytest.mark.parametrize("side", "lr")
def test_the_hand_axis_turns_the_elbow_so_the_wrist_bends_less(side):
    rng = np.random.default_rng(11)
    n = 400
    dirs = normalize(rng.normal(size=(n, 3)) + np.array([0.3, 0.0, 1.0]))  # in front, off the torso
    targets = shell_targets(side, dirs, rng.uniform(0.4, 0.9, (n, 1)))
    hand = random_rotations(rng, n)
    el, wr = ARMS[side].joints[3], ARMS[side].joints[4]

    def wrist_bend_deg(params):
        _, _, pos, reached = solve(side, targets, hand, params=params)
        assert reached.all()
        forearm = normalize(pos[wr] - pos[el])
        along_hand = -hand[:, :, 1]  # the hand's long axis, its segment's -Y
        return np.degrees(np.arccos(np.clip(np.sum(forearm * along_hand, -1), -1, 1)))

    without = wrist_bend_deg(NaturalArmParams(hand_axis_weight=0.0))
    with_term = wrist_bend_deg(NaturalArmParams())
    # the elbow moves along its circle towards the one that lines the forearm up with the
    # hand, so no wrist bends more (the torso push aside), and on average clearly less
    assert np.mean(with_term <= without + 1e-6) > 0.95
    assert with_term.mean() < without.mean() - 5.0, (with_term.mean(), without.mean())


@pytest.mark.parametrize("side", "lr")
def test_the_clavicle_brings_a_hand_just_out_of_reach_into_reach_smoothly(side):
    geom = ARMS[side]
    sc, _, sh, _, wr = geom.joints
    rng = np.random.default_rng(5)
    n = 300
    dirs = normalize(rng.normal(size=(n, 3)) * np.array([1.0, 1.0, 0.5]) + np.array([0.6, -0.3, 0.4]))
    targets = shell_targets(side, dirs, 1.0) + dirs * np.array([geom.outward, 1, 1]) * rng.uniform(0.005, 0.03, (n, 1))
    off = NaturalArmParams(reach_clavicle_deg=0.0)
    _, _, pos_before, reached_before = solve(side, targets, params=off)
    local, _, pos, reached = solve(side, targets)
    short = ~reached_before
    assert short.mean() > 0.5  # most of these were beyond the arm alone
    err_before = np.linalg.norm(pos_before[wr] - targets, axis=-1)
    err = np.linalg.norm(pos[wr] - targets, axis=-1)
    assert err[reached].max() < 1e-3
    # the shoulder comes towards each of them (within the turn's bound and its fade where
    # the arm points along the clavicle): a third reached, the misses more than halved
    assert reached[short].mean() > 0.3
    assert np.all(err[short] <= err_before[short] + 1e-9)
    assert err[short].mean() < 0.5 * err_before[short].mean()
    # the extra clavicle turn stays within its bound
    local_off, _, _, _ = solve(side, targets, params=off)
    extra = rotation_steps_deg(np.stack([local_off[:, sc], local[:, sc]], axis=0))[0]
    assert extra.max() <= NaturalArmParams().reach_clavicle_deg + 1e-6 and extra[short].mean() > 1.0
    # continuous through the edge of reach: a target drawn slowly out past full reach and back.
    # A straightening elbow turns as the square root of the distance to full reach (so does
    # the plain two-bone IK's): 4x finer steps, the largest step about halves (a jump would
    # stay put)
    maxima = []
    for k in (1000, 4000):
        t = np.linspace(0.0, 1.0, k)
        frac = 0.9 + 0.25 * np.sin(np.pi * t) ** 2
        path = shell_targets(side, np.broadcast_to(normalize(np.array([0.5, -0.6, 0.6])), (k, 3)), frac[:, None])
        loc, _, _, _ = solve(side, path)
        maxima.append(rotation_steps_deg(loc[:, geom.joints]).max(axis=0))
    ratio = maxima[1] / np.maximum(maxima[0], 1e-9)
    assert np.all(ratio[maxima[0] > 1e-6] < 0.65), (maxima, ratio)
