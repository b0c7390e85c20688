"""The natural head and spine: the skull base on its target, a spine-like distribution."""

from __future__ import annotations

import numpy as np
import pytest

from avatar_server.skeleton import BodyDimensions, build_skeleton, forward_kinematics
from avatar_server.solvers.natural_spine import N_LUMBAR, SpineModel, solve_spine_natural
from avatar_server.solvers.spine import LUMBAR_THORACIC
from avatar_server.transforms import axis_rotation, matrix_from_rotvec, rotvec_from_matrix


@pytest.fixture(scope="module")
def model():
    return SpineModel(build_skeleton(BodyDimensions(height=1.7)))


def _solve(model, head_rot, head_pos, root_rot=None, hands_pos=None):
    skel = model.skeleton
    b = len(head_pos)
    root_rot = np.broadcast_to(np.eye(3), (b, 3, 3)).copy() if root_rot is None else root_rot
    root_pos = np.tile(skel.offsets_m[0], (b, 1))
    local = np.broadcast_to(np.eye(3), (b, skel.n_joints, 3, 3)).copy()
    local[:, 0] = root_rot
    vt1_rot, vt1_pos = solve_spine_natural(model, root_rot, root_pos, head_rot, head_pos, local, hands_pos)
    world_rot, world_pos = forward_kinematics(skel, local, root_pos)
    return local, world_rot, world_pos, vt1_rot, vt1_pos


def test_skull_base_lands_on_reachable_targets_with_the_sensors_orientation(model):
    """Reachable: the rest vl5 -> skull base chord turned up to 30 degrees (lateral and
    sagittal bends, a little twist) and shortened up to 5 % (a slouch)."""
    skel = model.skeleton
    rng = np.random.default_rng(3)
    n = 400
    vl5 = skel.rest_positions_m[skel.index("vl5")]
    chord = skel.rest_positions_m[skel.index("skullbase")] - vl5
    axis = rng.normal(size=(n, 3)) * [1.0, 0.2, 1.0]
    turn = axis / np.linalg.norm(axis, axis=1, keepdims=True) * rng.uniform(0, np.radians(30), (n, 1))
    target = vl5 + np.einsum("nij,j->ni", matrix_from_rotvec(turn), chord) * rng.uniform(0.95, 1.0, (n, 1))
    head_rot = matrix_from_rotvec(rng.normal(scale=0.35, size=(n, 3)))
    _, world_rot, world_pos, vt1_rot, vt1_pos = _solve(model, head_rot, target)
    sb = skel.index("skullbase")
    err = np.linalg.norm(world_pos[:, sb] - target, axis=-1)
    assert np.percentile(err, 99) < 0.005 and err.max() < 0.01
    assert np.abs(world_rot[:, sb] - head_rot).max() < 1e-9
    vt1 = skel.index("vt1")
    assert np.abs(world_rot[:, vt1] - vt1_rot).max() < 1e-9
    assert np.abs(world_pos[:, vt1] - vt1_pos).max() < 1e-9


def _reachable_path(skel, n):
    t = np.linspace(0, 1, n)
    vl5 = skel.rest_positions_m[skel.index("vl5")]
    chord = skel.rest_positions_m[skel.index("skullbase")] - vl5
    turn = np.stack([0.45 * np.sin(2 * np.pi * t), 0.1 * np.sin(4 * np.pi * t), 0.3 * np.sin(4 * np.pi * t)], 1)
    shrink = 1.0 - 0.03 * (1 - np.cos(2 * np.pi * t))
    return vl5 + np.einsum("nij,j->ni", matrix_from_rotvec(turn), chord) * shrink[:, None], t


def test_a_forward_bend_is_mostly_lumbar(model):
    skel = model.skeleton
    vl5 = skel.rest_positions_m[skel.index("vl5")]
    chord = skel.rest_positions_m[skel.index("skullbase")] - vl5
    bend = vl5 + axis_rotation("x", np.array([0.4]))[0] @ chord
    local, *_ = _solve(model, axis_rotation("x", np.array([0.5])), bend[None])
    angles = np.linalg.norm(rotvec_from_matrix(local[0, skel.indices(*LUMBAR_THORACIC)]), axis=-1)
    assert angles[:N_LUMBAR].mean() > 1.5 * angles[N_LUMBAR:].mean()


def test_a_head_nod_with_the_trunk_still_stays_in_the_neck(model):
    """Looking down with the trunk still: the skull base moves where the neck's own
    flexion takes it, and the solver leaves the trunk alone."""
    skel = model.skeleton
    nod = axis_rotation("x", np.linspace(0.0, 0.7, 8))
    # forward model: trunk at rest, the nod spread over the neck as the solver spreads it
    local = np.broadcast_to(np.eye(3), (8, skel.n_joints, 3, 3)).copy()
    rv = rotvec_from_matrix(nod)
    local[:, model.cervical_index] = matrix_from_rotvec(rv[:, None, :] * model.cervical_weights[None, :, None])
    local[:, model.skullbase] = matrix_from_rotvec(rv * (1 - model.cervical_weights.sum()))
    _, world = forward_kinematics(skel, local, np.tile(skel.offsets_m[0], (8, 1)))
    target = world[:, model.skullbase]
    assert np.linalg.norm(target[-1] - target[0]) > 0.02  # the skull base really moves
    solved, *_ = _solve(model, nod, target)
    trunk = np.degrees(np.linalg.norm(rotvec_from_matrix(solved[:, skel.indices(*LUMBAR_THORACIC)]), axis=-1))
    assert trunk.max() < 0.5


def test_twist_goes_more_to_the_thoracic_spine_than_the_lumbar(model):
    skel = model.skeleton
    rest = skel.rest_positions_m[skel.index("skullbase")]
    local, *_ = _solve(model, axis_rotation("y", np.array([0.8])), rest[None])
    yaw = rotvec_from_matrix(local[0, skel.indices(*LUMBAR_THORACIC)])[:, 1]
    assert np.all(yaw > 0)
    assert yaw[N_LUMBAR:].sum() > 2 * yaw[:N_LUMBAR].sum()


def test_the_shoulders_turn_towards_the_hand_that_is_ahead(model):
    """Head straight ahead, hands at the hips' height: level hands leave the thorax square
    (as with no hands given); the left hand 40 cm ahead of the right turns the thoracic
    spine by hand_twist_rad_per_m x 0.4 m, the left shoulder forward, with the same turn
    whichever way the pelvis faces; the head keeps the sensor's orientation."""
    skel = model.skeleton
    rest = skel.rest_positions_m[skel.index("skullbase")]
    gain = model.params.hand_twist_rad_per_m
    assert gain > 0
    for yaw in (0.0, 2.0):
        root = axis_rotation("y", np.array([yaw] * 3))
        origin = skel.offsets_m[0]
        head = root @ np.eye(3)
        target = origin + root[0] @ (rest - origin)
        hands = np.array([[[0.2, 0.0, 0.0], [-0.2, 0.0, 0.0]],  # level
                          [[0.2, 0.0, 0.2], [-0.2, 0.0, -0.2]],  # the left 0.4 m ahead
                          [[0.2, 0.0, -0.2], [-0.2, 0.0, 0.2]]])  # the right ahead
        hands = origin + np.einsum("ij,hkj->hki", root[0], hands)
        local, world_rot, _, vt1_rot, _ = _solve(model, head, np.tile(target, (3, 1)), root, hands)
        alone, *_ = _solve(model, head[:1], target[None], root[:1])
        np.testing.assert_allclose(local[0], alone[0], atol=1e-12)
        turn = rotvec_from_matrix(root.transpose(0, 2, 1) @ vt1_rot)[:, 1]  # vt1 against the pelvis, about +Y
        assert abs(turn[0]) < 1e-9
        np.testing.assert_allclose(turn[1:], [-0.4 * gain, 0.4 * gain], rtol=0.02)
        left, right = skel.index("l_shoulder"), skel.index("r_shoulder")
        _, world = forward_kinematics(skel, local, np.tile(origin, (3, 1)))
        ahead = np.einsum("hi,i->h", world[:, left] - world[:, right], root[0][:, 2])
        assert ahead[1] > 0.03 and ahead[2] < -0.03
        assert np.abs(world_rot[:, skel.index("skullbase")] - head).max() < 1e-9


def test_a_smooth_head_path_gives_a_smooth_spine(model):
    skel = model.skeleton
    steps = {}
    for n in (600, 1200):
        target, t = _reachable_path(skel, n)
        head_rot = matrix_from_rotvec(np.stack([0.4 * np.sin(2 * np.pi * t), 0.9 * np.sin(6 * np.pi * t),
                                                0.2 * np.cos(2 * np.pi * t)], 1))
        local, _, world, *_ = _solve(model, head_rot, target)
        assert np.linalg.norm(world[:, model.skullbase] - target, axis=-1).max() < 0.01
        rel = np.swapaxes(local[:-1], -1, -2) @ local[1:]
        steps[n] = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=-2, axis2=-1) - 1) / 2, -1, 1))).max()
    assert steps[600] < 3.0
    assert steps[1200] < 0.6 * steps[600]  # halving the step halves the turn: no jumps


@pytest.mark.parametrize("beyond", [1.05, 1.10])
def test_a_head_path_just_out_of_reach_gives_a_smooth_thorax(model, beyond):
    """A skull-base target 5 or 10 % beyond the rest chord (a floor clip's head is 1.5-4 cm
    beyond our chain's reach): the spine stretches towards it and vt1 moves continuously,
    halving its largest step when the path's step halves. With nearly undamped steps (1e-5)
    vt1 jumped 17 mm between neighbouring targets 5 % beyond, against a median step of
    1.8 mm; with a constant damping and refused steps, 10 mm 10 % beyond."""
    skel = model.skeleton
    vl5 = skel.rest_positions_m[skel.index("vl5")]
    chord = skel.rest_positions_m[skel.index("skullbase")] - vl5
    largest = {}
    for n in (400, 800):
        t = np.linspace(0, 1, n)
        turn = np.stack([0.3 * np.sin(2 * np.pi * t), 0.2 * np.sin(4 * np.pi * t), 0.25 * np.sin(2 * np.pi * t + 1)], 1)
        target = vl5 + np.einsum("nij,j->ni", matrix_from_rotvec(turn), chord) * beyond
        head_rot = matrix_from_rotvec(np.stack([0.2 * np.sin(2 * np.pi * t), 0.3 * np.sin(4 * np.pi * t), 0 * t], 1))
        _, _, world, _, vt1_pos = _solve(model, head_rot, target)
        reach = np.linalg.norm(world[:, model.skullbase] - target, axis=-1).max()
        assert reach < 0.9 * (beyond - 1) * np.linalg.norm(chord)  # nearer than the straight chain gets
        largest[n] = np.linalg.norm(np.diff(vt1_pos, axis=0), axis=-1).max()
    assert largest[800] < 0.6 * largest[400], largest


@pytest.mark.parametrize("scale", [0.0, 1e-9, 0.05, 0.4])
def test_closed_form_chain_equals_the_matrix_chain(model, scale):
    """The solver's closed-form chain (shared-axis Rodrigues sums, quaternions) gives the
    skull base, vt1 and the neck rotation the explicit 24-matrix chain gives, for one
    skeleton and for a batch of different ones, from zero bend to large ones."""
    from avatar_server.solvers.batch import SkeletonBatch
    from avatar_server.solvers.natural_spine import _chain_rotations, _skull_base, _trunk_points
    from avatar_server.transforms import matrix_from_quat, quat_from_matrix

    rng = np.random.default_rng(11)
    tall = SpineModel(SkeletonBatch([build_skeleton(BodyDimensions(height=h)) for h in (1.5, 1.7, 1.95)]))
    for m in (model, tall):
        lum, tho = rng.normal(size=(2, 5, 3, 3)) * scale
        head_rel = matrix_from_rotvec(rng.normal(size=(5, 3, 3)))
        chain = _chain_rotations(m, lum, tho)
        skull, neck = _skull_base(m, chain, head_rel)
        f_skull, to_vt1, q_vt1, f_neck = _trunk_points(m, np.stack([lum, tho], axis=-2), quat_from_matrix(head_rel))
        vt1_rot = matrix_from_quat(q_vt1)
        vt1 = to_vt1 - (vt1_rot @ m.vc7_offset[..., None])[..., 0]
        vt1_ref = np.einsum("...kij,...kj->...i", chain[..., :-1, :, :], m.offsets[..., :16, :])
        np.testing.assert_allclose(f_skull, skull, atol=1e-12)
        np.testing.assert_allclose(f_neck, neck, atol=1e-12)
        np.testing.assert_allclose(vt1, vt1_ref, atol=1e-12)
        np.testing.assert_allclose(vt1_rot, chain[..., -1, :, :], atol=1e-12)


@pytest.mark.parametrize("scale", [0.0, 1e-9, 0.05, 0.4])
def test_both_rodrigues_paths_give_the_same_sums(model, scale, monkeypatch):
    """Few points take the sine path, many the phasor path: the same sums, for one
    skeleton and for a batch of different ones."""
    from avatar_server.solvers import natural_spine as ns
    from avatar_server.solvers.batch import SkeletonBatch

    rng = np.random.default_rng(5)
    tall = SpineModel(SkeletonBatch([build_skeleton(BodyDimensions(height=h)) for h in (1.5, 1.7, 1.95)]))
    for m in (model, tall):
        r = rng.normal(size=(40, 3, 3, 3)) * scale  # 40 candidates x 3 avatars x 3 chains
        monkeypatch.setattr(ns, "_PHASOR_MIN", 10**9)
        sine = ns._rodrigues_sums(m, r)
        monkeypatch.setattr(ns, "_PHASOR_MIN", 1)
        phasor = ns._rodrigues_sums(m, r)
        np.testing.assert_allclose(phasor, sine, rtol=0, atol=1e-14)


def test_the_spine_solve_is_close_to_its_converged_solution_on_real_motion():
    """Too few steps leave the solve short of convergence, and by how much changes from one
    frame to the next: the thorax then jumps (1-2 cm at four steps in the dev clips, which
    the elbows amplify). On the bundled sitting clip the default three steps put vt1 within
    1.8 mm of the converged solve in 99 % of the frames (two steps: 2.8 mm, one: 18 mm)."""
    from avatar_server.offline import bundled_recordings_dir, solver_inputs
    from avatar_server.recording.format import read_recording
    from avatar_server.solvers.natural import NaturalSolver
    from avatar_server.solvers.natural_spine import NaturalSpineParams

    rec = read_recording(bundled_recordings_dir() / "cmu_75_17_sit.avrec")
    frames = rec.frames()
    skel, mounts = solver_inputs(rec.header)
    vt1 = {}
    for it in (NaturalSpineParams().iterations, 30):
        pose = NaturalSolver(skel, mounts, rec.header.floor_y_m,
                             spine_params=NaturalSpineParams(iterations=it)).solve_sequence(frames)
        vt1[it] = pose.world(skel)[1][:, skel.index("vt1")]
    off = np.linalg.norm(vt1[NaturalSpineParams().iterations] - vt1[30], axis=-1)
    assert np.percentile(off, 99) < 0.0025, np.percentile(off, 99)


@pytest.mark.parametrize("scale_m", [0.0, 1e-6, 0.1, 10.0, 1e6])
def test_targets_anywhere_give_finite_rotations_and_the_sensors_head(model, scale_m):
    """Every step of the solve is taken (none is refused), so nothing but the damping keeps
    it in bounds: skull-base targets from on the rest chord to 1,000 km away, with any head
    turn, give finite rotations and the head exactly the sensor's orientation."""
    rng = np.random.default_rng(17)
    n = 200
    rest = model.skeleton.rest_positions_m[model.skullbase]
    target = rest + rng.normal(size=(n, 3)) * scale_m
    head_rot = matrix_from_rotvec(rng.normal(size=(n, 3)) * 3.0)
    local, world_rot, world_pos, vt1_rot, vt1_pos = _solve(model, head_rot, target)
    assert np.isfinite(local).all() and np.isfinite(world_pos).all() and np.isfinite(vt1_pos).all()
    assert np.abs(world_rot[:, model.skullbase] - head_rot).max() < 1e-9
