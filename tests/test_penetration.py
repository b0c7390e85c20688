"""The penetration counter: its geometry on made-up poses, then the natural solver on
every dev mocap clip against the clip's own truth.

Bounds (measured on the 33 dev clips, 17,079 frames; benchmarks/penetration.py prints the
table): the natural solver puts an elbow, wrist or hand centre inside the torso in 45
frames, all in cmu_131_03 where the truth itself has 34 (a hand held against the
belly: the capsule is the solver's, not that performer's); a sole or toe tip more than
1 cm below the floor in 5 frames (two clips, 1.5% and 1.2% of their frames, while
kneeling down). The test allows, per clip, the larger of 1% of its frames and 1.5 x
the truth's count for the torso and 2% of its frames for the floor, and 0.5% / 0.2%
over all clips: a regression that lets elbows through the chest or feet through the
floor in a whole movement breaks it, the measured numbers pass with room.
"""

from __future__ import annotations

import numpy as np
import pytest

from avatar_server.evaluate import penetrations, solve_actor
from avatar_server.evaluation.penetration import NEEDED, count_penetrations, foot_points, foot_points_from_pose
from avatar_server.mesh.torso import rest_torso
from avatar_server.mocap.actor import actor_from_clip
from avatar_server.mocap.bvh import load_bvh
from avatar_server.skeleton import build_skeleton, forward_kinematics
from avatar_server.transforms import axis_rotation, matrix_from_rotvec, normalize, quat_from_matrix


def rest_points(skel, n: int = 1) -> dict[str, np.ndarray]:
    rest = skel.rest_positions_m
    names = {"neck": "vc7", "l_wrist": "l_radiocarpal", "r_wrist": "r_radiocarpal", "l_ankle": "l_talocrural",
             "r_ankle": "r_talocrural", "l_toe": "l_metatarsophalangeal", "r_toe": "r_metatarsophalangeal"}
    out = {k: np.repeat(rest[skel.index(names.get(k, k))][None], n, axis=0) for k in NEEDED if k != "pelvis"}
    out["pelvis"] = np.repeat(0.5 * (rest[skel.index("l_hip")] + rest[skel.index("r_hip")])[None], n, axis=0)
    return out


def identity_hands(n: int) -> dict[str, np.ndarray]:
    return {s: np.repeat(np.eye(3)[None], n, axis=0) for s in "lr"}


def test_rest_pose_has_no_penetration_and_a_hand_in_the_chest_does():
    skel = build_skeleton()
    pts = rest_points(skel, 3)
    c = count_penetrations(skel, pts, identity_hands(3), floor_y_m=0.0)
    assert (c.torso, c.floor, c.frames) == (0, 0, 3)
    # frame 1: the left elbow on the torso's axis; every frame: the floor 5 cm above the soles
    chest = rest_torso(skel).points[1]
    pts["l_elbow"][1] = chest
    c = count_penetrations(skel, pts, identity_hands(3), floor_y_m=0.05)
    assert c.torso == 1 and c.torso_by_point["l_elbow"] == 1 and c.torso_depth == pytest.approx(1.0)
    assert c.floor == 3 and c.floor_depth_m == pytest.approx(0.05, abs=2e-4)  # the toe tip is 0.1 mm low
    assert count_penetrations(skel, pts, identity_hands(3), floor_y_m=0.009).floor == 0  # within 1 cm
    # the same torso moves with the thorax: turn and shift the whole body, the elbow stays inside
    rot = axis_rotation("y", 1.0) @ axis_rotation("x", 0.4)
    moved = {k: v @ rot.T + np.array([1.0, 0.3, -2.0]) for k, v in pts.items()}
    c = count_penetrations(skel, moved, {s: np.repeat(rot[None], 3, axis=0) for s in "lr"}, floor_y_m=-10)
    assert c.torso == 1 and c.floor == 0


def test_the_rigid_foot_and_the_posed_foot_agree_for_a_rigid_foot():
    skel = build_skeleton()
    rng = np.random.default_rng(5)
    rest = skel.rest_positions_m
    q = np.tile([1.0, 0, 0, 0], (4, skel.n_joints, 1))
    for f in range(4):  # pitch the ankles about the foot's level lateral axis: the foot stays rigid
        for s in "lr":
            along = rest[skel.index(f"{s}_metatarsophalangeal")] - rest[skel.index(f"{s}_talocrural")]
            lateral = normalize(np.cross([0.0, 1.0, 0.0], along))
            q[f, skel.index(f"{s}_talocrural")] = quat_from_matrix(matrix_from_rotvec(lateral * rng.uniform(-.6, .6)))
        q[f, 0] = quat_from_matrix(axis_rotation("y", rng.uniform(-3, 3)))
    rot, pos = forward_kinematics(skel, q, np.tile(skel.offsets_m[0], (4, 1)))
    posed = foot_points_from_pose(skel, rot, pos)
    for s in "lr":
        sole, tip = foot_points(skel, pos[:, skel.index(f"{s}_talocrural")],
                                pos[:, skel.index(f"{s}_metatarsophalangeal")], s)
        assert np.abs(sole - posed[f"{s}_sole"]).max() < 1e-9
        assert np.abs(tip - posed[f"{s}_toe_tip"]).max() < 1e-9
    at_rest = foot_points_from_pose(skel, np.tile(np.eye(3), (1, skel.n_joints, 1, 1)), rest[None])
    assert all(abs(p[0, 1]) < 2e-4 for p in at_rest.values())  # on the sole at rest


def test_natural_solver_keeps_arms_out_of_the_torso_and_feet_above_the_floor(mocap_dev):
    clip_counts = {}
    for path in sorted(mocap_dev.glob("*.bvh")):
        actor = actor_from_clip(load_bvh(path), name=path.stem)
        clip_counts[path.stem] = (penetrations(actor, solve_actor(actor, "natural")), penetrations(actor))
    assert len(clip_counts) >= 30
    for clip, (solved, truth) in clip_counts.items():
        assert solved.torso <= max(0.01 * solved.frames, 1.5 * truth.torso), (clip, solved, truth)
        assert solved.floor <= 0.02 * solved.frames, (clip, solved)
    frames = sum(s.frames for s, _ in clip_counts.values())
    assert sum(s.torso for s, _ in clip_counts.values()) <= 0.005 * frames
    assert sum(s.floor for s, _ in clip_counts.values()) <= 0.002 * frames
