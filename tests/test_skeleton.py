"""The H-Anim skeleton: joint table, rest pose, body dimensions, forward kinematics."""

from __future__ import annotations

import csv
import math
from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest

from avatar_server.joints import joint_table
from avatar_server.skeleton import (
    DEFAULT_HEIGHT_M,
    OFFSET_DIMENSIONS,
    BodyDimensions,
    build_skeleton,
    forward_kinematics,
)
from avatar_server.transforms import (
    axis_rotation,
    matrix_from_quat,
    quat_from_axis_angle,
    quat_normalize,
)

REPO = Path(__file__).resolve().parent.parent
SKEL = build_skeleton()
LUMBAR_THORACIC = ["vl5", "vl4", "vl3", "vl2", "vl1"] + [f"vt{i}" for i in range(12, 0, -1)]
CERVICAL = [f"vc{i}" for i in range(7, 0, -1)]
SOLE_POINTS = [f"{s}_{n}" for s in "lr" for n in ("metatarsophalangeal", "tarsometatarsal")]
DIM_FIELDS = [f.name for f in fields(BodyDimensions)]
LENGTH_FIELDS = [n for n in DIM_FIELDS if n not in OFFSET_DIMENSIONS]


def csv_names() -> list[str]:
    """Joint names of protocol/joints.csv, read with the csv module alone."""
    text = (REPO / "protocol" / "joints.csv").read_text(encoding="utf-8")
    lines = [ln for ln in text.splitlines() if ln and not ln.startswith("#")]
    return [row["name"] for row in csv.DictReader(lines)]


def skull_top(skel) -> np.ndarray:
    return skel.rest_positions_m[skel.index("skullbase")] + skel.head_top_m


# --- joints -------------------------------------------------------------------------------


def test_87_joints_parents_first_named_as_the_protocol_table():
    assert SKEL.n_joints == 87
    assert list(SKEL.names) == csv_names()
    assert SKEL.names == joint_table().names
    assert SKEL.parents[0] == -1 and SKEL.names[0] == "humanoid_root"
    assert np.count_nonzero(SKEL.parents < 0) == 1
    assert np.all(SKEL.parents[1:] < np.arange(1, SKEL.n_joints))
    assert len(set(SKEL.names)) == 87


def test_the_loa3_spine_is_present_in_order():
    assert len(LUMBAR_THORACIC) == 17 and len(CERVICAL) == 7
    chain = ["humanoid_root", *LUMBAR_THORACIC, *CERVICAL, "skullbase"]
    idx = SKEL.indices(*chain)
    assert np.all(np.diff(idx) > 0)
    for parent, child in zip(chain, chain[1:], strict=False):
        assert SKEL.names[SKEL.parents[SKEL.index(child)]] == parent


def test_index_of_an_unknown_joint_is_a_clear_keyerror():
    with pytest.raises(KeyError, match="no joint named 'l_wing'"):
        SKEL.index("l_wing")


def test_skeleton_arrays_are_read_only():
    for arr in (SKEL.parents, SKEL.offsets_m, SKEL.head_top_m, SKEL.rest_positions_m):
        with pytest.raises(ValueError):
            arr[0] = 0


def test_descendants_and_levels():
    wrist = SKEL.index("l_radiocarpal")
    below = SKEL.descendants(wrist)
    assert len(below) == 19 and all(SKEL.names[j].startswith("l_") for j in below)
    levels = SKEL.levels
    assert levels[0].tolist() == [0]
    assert sorted(np.concatenate(levels).tolist()) == list(range(SKEL.n_joints))
    for depth, idx in enumerate(levels[1:], start=1):
        assert all(SKEL.parents[j] in levels[depth - 1] for j in idx)


# --- rest pose --------------------------------------------------------------------------------


def test_default_build_stands_on_the_floor_and_is_175_cm():
    rest = SKEL.rest_positions_m
    assert rest[SKEL.indices(*SOLE_POINTS), 1].min() == pytest.approx(0.0, abs=1e-12)
    assert rest[:, 1].min() > -1e-3  # nothing below the floor (toe tips within 0.1 mm)
    assert skull_top(SKEL)[1] == pytest.approx(1.75, abs=2e-3)
    assert SKEL.dims.height == pytest.approx(skull_top(SKEL)[1], abs=1e-12)
    assert SKEL.dims.height == pytest.approx(DEFAULT_HEIGHT_M, abs=1e-3)


def test_rest_pose_is_the_hanim_default_figure():
    rest = SKEL.rest_positions_m
    # facing +Z with +X the figure's left, arms straight down beside the body
    assert rest[SKEL.index("l_shoulder"), 0] > 0.1 and rest[SKEL.index("r_shoulder"), 0] < -0.1
    toe = rest[SKEL.index("l_metatarsophalangeal")] - rest[SKEL.index("l_talocrural")]
    assert toe[2] > 0.05
    arm = rest[SKEL.index("l_radiocarpal")] - rest[SKEL.index("l_shoulder")]
    assert arm[1] < -0.5 and np.hypot(arm[0], arm[2]) < 0.05
    assert rest[SKEL.index("skullbase"), 1] > rest[SKEL.index("vc7"), 1] > rest[SKEL.index("vl5"), 1]


def test_left_and_right_are_mirror_images():
    for dims in (BodyDimensions(), BodyDimensions(height=1.62, shoulder_width=0.44, foot=0.15, hand=0.2)):
        skel = build_skeleton(dims)
        rest = skel.rest_positions_m
        pairs = [(i, skel.index("r_" + n[2:])) for i, n in enumerate(skel.names) if n.startswith("l_")]
        assert len(pairs) == 30  # 27 joints on the midline, 30 a side
        for li, ri in pairs:
            np.testing.assert_allclose(rest[ri], rest[li] * np.array([-1.0, 1.0, 1.0]), atol=1e-9)
        middle = [j for j, n in enumerate(skel.names) if not n.startswith(("l_", "r_"))]
        np.testing.assert_allclose(rest[middle, 0], 0.0, atol=1e-12)


def test_height_scales_every_length():
    for height in (1.40, 1.62, 1.95):
        skel = build_skeleton(BodyDimensions(height=height))
        assert skel.dims.height == pytest.approx(height, abs=1e-3)
        k = skel.dims.height / SKEL.dims.height
        np.testing.assert_allclose(skel.offsets_m, SKEL.offsets_m * k, atol=1e-12)
        np.testing.assert_allclose(skel.rest_positions_m, SKEL.rest_positions_m * k, atol=1e-12)
        np.testing.assert_allclose(skel.head_top_m, SKEL.head_top_m * k, atol=1e-12)
        for name in LENGTH_FIELDS:
            assert getattr(skel.dims, name) == pytest.approx(getattr(SKEL.dims, name) * k, rel=1e-9), name
        # and it still stands on the floor
        assert skel.rest_positions_m[skel.indices(*SOLE_POINTS), 1].min() == pytest.approx(0.0, abs=1e-12)


# --- body dimensions ------------------------------------------------------------------------------


def test_default_dims_fill_in_every_field():
    assert all(getattr(SKEL.dims, name) is not None for name in DIM_FIELDS)


def _values(name: str) -> list[float]:
    if name in OFFSET_DIMENSIONS:
        return [0.04, -0.035, 0.0]
    default = getattr(SKEL.dims, name)
    return [default * 1.12, default * 0.88]


@pytest.mark.parametrize(
    ("name", "value"), [(n, v) for n in DIM_FIELDS for v in _values(n)], ids=lambda x: str(x)[:8]
)
def test_an_overridden_dimension_comes_back_within_a_millimetre(name, value):
    skel = build_skeleton(BodyDimensions(**{name: value}))
    assert getattr(skel.dims, name) == pytest.approx(value, abs=1e-3)


def test_segment_lengths_together_come_back_within_a_millimetre():
    rng = np.random.default_rng(0)
    for _ in range(5):
        dims = {n: getattr(SKEL.dims, n) * rng.uniform(0.85, 1.15) for n in LENGTH_FIELDS if n != "height"}
        skel = build_skeleton(BodyDimensions(**dims))
        for name, value in dims.items():
            assert getattr(skel.dims, name) == pytest.approx(value, abs=1e-3), name


def test_every_dimension_together_comes_back_within_a_millimetre():
    # the posture offsets move joints along z after the neck and spine lengths are set;
    # the lengths must still come back (actor.measure_body gives all of them at once)
    rng = np.random.default_rng(1)
    for _ in range(5):
        dims = {n: getattr(SKEL.dims, n) * rng.uniform(0.85, 1.15) for n in LENGTH_FIELDS if n != "height"}
        dims |= {n: rng.uniform(-0.05, 0.06) for n in OFFSET_DIMENSIONS}
        skel = build_skeleton(BodyDimensions(**dims))
        for name, value in dims.items():
            assert getattr(skel.dims, name) == pytest.approx(value, abs=1e-3), name


def test_a_rebuild_from_the_resolved_dimensions_of_a_scaled_figure_is_the_same_skeleton():
    for height in (None, 1.55, 1.9):
        skel = build_skeleton(BodyDimensions(height=height))
        again = build_skeleton(skel.dims)
        np.testing.assert_allclose(again.rest_positions_m, skel.rest_positions_m, atol=1e-4)


@pytest.mark.parametrize("name", DIM_FIELDS)
def test_a_rebuild_from_the_resolved_dimensions_is_the_same_skeleton(name):
    # recordings store skeleton.dims and solving rebuilds from them beside mounts made for
    # the first skeleton, so the rebuild must be that skeleton
    for value in _values(name):
        skel = build_skeleton(BodyDimensions(**{name: value}))
        again = build_skeleton(skel.dims)
        np.testing.assert_allclose(again.rest_positions_m, skel.rest_positions_m, atol=1e-4)


def test_a_rebuild_of_a_fully_measured_body_is_the_same_skeleton():
    rng = np.random.default_rng(2)
    for height in (None, 1.7):
        dims = {n: getattr(SKEL.dims, n) * rng.uniform(0.85, 1.15) for n in LENGTH_FIELDS if n != "height"}
        dims |= {n: rng.uniform(-0.05, 0.06) for n in OFFSET_DIMENSIONS}
        dims.pop("proportions_height", None)
        skel = build_skeleton(BodyDimensions(height=height, **dims))
        again = build_skeleton(skel.dims)
        np.testing.assert_allclose(again.rest_positions_m, skel.rest_positions_m, atol=1e-4)


def test_to_dict_and_from_dict_round_trip():
    d = SKEL.dims.to_dict()
    assert set(d) == set(DIM_FIELDS)
    assert BodyDimensions.from_dict(d) == SKEL.dims
    assert BodyDimensions().to_dict() == {}
    assert BodyDimensions.from_dict({"height": 1.8, "thigh": None}) == BodyDimensions(height=1.8)
    assert BodyDimensions.from_dict({"neck_forward": -0.05}).neck_forward == -0.05


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"hieght": 1.8}, r"unknown body dimension\(s\) \['hieght'\]"),
        ({"thigh": -0.4}, r"'thigh' = -0\.4 m is not a plausible length"),
        ({"thigh": 0.0}, r"'thigh' = 0\.0 m"),
        ({"height": float("nan")}, r"'height' = nan m"),
        ({"forearm": float("inf")}, r"'forearm' = inf m"),
        ({"height": 17.5}, r"'height' = 17\.5 m"),
        ({"head_forward": float("nan")}, r"'head_forward' = nan m is not within"),
        ({"neck_forward": -0.5}, r"'neck_forward' = -0\.5 m is not within"),
    ],
)
def test_from_dict_rejects_bad_values_with_a_clear_message(data, message):
    with pytest.raises(ValueError, match=message):
        BodyDimensions.from_dict(data)


# --- forward kinematics ------------------------------------------------------------------------------


def identity_rot(shape: tuple[int, ...]) -> np.ndarray:
    return np.broadcast_to(np.eye(3), shape + (SKEL.n_joints, 3, 3)).copy()


def random_local(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    return quat_normalize(rng.normal(size=shape + (SKEL.n_joints, 4)))


def test_identity_rotations_give_the_rest_pose():
    rot, pos = forward_kinematics(SKEL, identity_rot(()), SKEL.rest_positions_m[0])
    np.testing.assert_allclose(pos, SKEL.rest_positions_m, atol=1e-12)
    np.testing.assert_allclose(rot, identity_rot(()), atol=0)
    q = np.tile([1.0, 0.0, 0.0, 0.0], (SKEL.n_joints, 1))
    _, pos_q = forward_kinematics(SKEL, q, SKEL.rest_positions_m[0])
    np.testing.assert_allclose(pos_q, SKEL.rest_positions_m, atol=1e-12)


def test_root_position_translates_everything():
    shift = np.array([0.3, -0.2, 5.0])
    _, pos = forward_kinematics(SKEL, identity_rot(()), SKEL.rest_positions_m[0] + shift)
    np.testing.assert_allclose(pos, SKEL.rest_positions_m + shift, atol=1e-12)


@pytest.mark.parametrize("batch", [(5,), (3, 4)], ids=["F", "A,F"])
def test_batch_shapes_and_quaternions_agree_with_matrices(batch):
    rng = np.random.default_rng(2)
    q = random_local(rng, batch)
    root = rng.normal(size=batch + (3,))
    rot_q, pos_q = forward_kinematics(SKEL, q, root)
    rot_m, pos_m = forward_kinematics(SKEL, matrix_from_quat(q), root)
    assert rot_q.shape == batch + (SKEL.n_joints, 3, 3) and pos_q.shape == batch + (SKEL.n_joints, 3)
    np.testing.assert_allclose(rot_q, rot_m, atol=1e-12)
    np.testing.assert_allclose(pos_q, pos_m, atol=1e-12)
    # every batch entry equals the unbatched solve; q and -q are the same pose
    flat_q, flat_root = q.reshape(-1, SKEL.n_joints, 4), root.reshape(-1, 3)
    for n in (0, len(flat_q) - 1):
        r1, p1 = forward_kinematics(SKEL, -flat_q[n], flat_root[n])
        np.testing.assert_allclose(p1, pos_q.reshape(-1, SKEL.n_joints, 3)[n], atol=1e-12)
        np.testing.assert_allclose(r1, rot_q.reshape(-1, SKEL.n_joints, 3, 3)[n], atol=1e-12)


def test_fk_of_many_poses_batch_last_equals_the_level_order_path():
    """From _FK_LARGE poses on forward_kinematics works batch-last, in chunks of
    _FK_CHUNK: the same frames as the level-order path of few poses (1e-12), also for a
    batch of skeletons of different sizes."""
    from avatar_server import skeleton as sk
    from avatar_server.solvers.batch import SkeletonBatch

    rng = np.random.default_rng(4)
    n = sk._FK_CHUNK + 7
    assert n >= sk._FK_LARGE
    local = matrix_from_quat(random_local(rng, (n,)))
    root = rng.normal(size=(n, 3))
    many = forward_kinematics(SKEL, local, root)
    for a, b in zip(many, sk._fk_level_order(SKEL, local, root), strict=True):
        np.testing.assert_allclose(a, b, atol=1e-12)
    skels = [build_skeleton(BodyDimensions(height=1.5 + 0.5 * k / n)) for k in range(n)]
    batch = SkeletonBatch(skels)
    mixed = sk._fk_batch_last(batch, local, root)
    for a, b in zip(mixed, sk._fk_level_order(batch, local, root), strict=True):
        np.testing.assert_allclose(a, b, atol=1e-12)
    for k in (0, n - 1):
        np.testing.assert_allclose(mixed[1][k], forward_kinematics(skels[k], local[k], root[k])[1], atol=1e-12)


def test_fk_keeps_bone_lengths():
    rng = np.random.default_rng(3)
    _, pos = forward_kinematics(SKEL, random_local(rng, (10,)), rng.normal(size=(10, 3)))
    child = np.arange(1, SKEL.n_joints)
    lengths = np.linalg.norm(pos[:, child] - pos[:, SKEL.parents[child]], axis=-1)
    np.testing.assert_allclose(lengths, np.broadcast_to(np.linalg.norm(SKEL.offsets_m[child], axis=-1),
                                                        lengths.shape), atol=1e-12)


def test_hand_computed_two_joint_chain():
    # hip flexed 90 deg about +X (thigh swings forward... and up), knee flexed back -90 deg
    hip, knee, ankle = SKEL.indices("l_hip", "l_knee", "l_talocrural")
    local = identity_rot(())
    local[hip] = axis_rotation("x", -np.pi / 2)
    local[knee] = axis_rotation("x", np.pi / 2)
    root = SKEL.rest_positions_m[0]
    rot, pos = forward_kinematics(SKEL, local, root)
    rest = SKEL.rest_positions_m
    knee_off, ankle_off = SKEL.offsets_m[knee], SKEL.offsets_m[ankle]
    # Rx(-90) maps (x, y, z) to (x, z, -y): the thigh, pointing down (-y), now points forward (+z)
    expected_knee = rest[hip] + np.array([knee_off[0], knee_off[2], -knee_off[1]])
    expected_ankle = expected_knee + ankle_off  # hip and knee rotations cancel below the knee
    np.testing.assert_allclose(pos[hip], rest[hip], atol=1e-12)
    np.testing.assert_allclose(pos[knee], expected_knee, atol=1e-12)
    np.testing.assert_allclose(pos[ankle], expected_ankle, atol=1e-12)
    assert pos[knee, 2] - rest[hip, 2] == pytest.approx(np.linalg.norm(knee_off), abs=0.05)
    np.testing.assert_allclose(rot[knee], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(rot[hip], axis_rotation("x", -np.pi / 2), atol=1e-12)
    # the other leg does not move
    r_ankle = SKEL.index("r_talocrural")
    np.testing.assert_allclose(pos[r_ankle], rest[r_ankle], atol=1e-12)


def test_root_rotation_turns_the_whole_figure_about_the_root():
    turn = quat_from_axis_angle(np.array([0.0, 1.0, 0.0]), math.radians(30))
    q = np.tile([1.0, 0.0, 0.0, 0.0], (SKEL.n_joints, 1))
    q[0] = turn
    root = SKEL.rest_positions_m[0]
    _, pos = forward_kinematics(SKEL, q, root)
    expected = root + (SKEL.rest_positions_m - root) @ matrix_from_quat(turn).T
    np.testing.assert_allclose(pos, expected, atol=1e-12)
