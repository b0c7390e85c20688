"""The paper's solvers: reach, orientation, continuity, the kneeling state machine."""

from __future__ import annotations

import numpy as np
import pytest
from solver_helpers import frames_from_segments, rest_frames, rotation_steps_deg

from avatar_server.calibration import SEGMENT_JOINT, segment_frames, typical_mounts
from avatar_server.sensors import Role
from avatar_server.skeleton import BodyDimensions, build_skeleton, forward_kinematics
from avatar_server.solvers import make_solver
from avatar_server.solvers.arms import ArmGeometry, elevation_azimuth
from avatar_server.solvers.legs import KneelParams
from avatar_server.solvers.paper import PaperSolver, hold_invalid
from avatar_server.solvers.pose import Posture
from avatar_server.solvers.spine import SpineGeometry, solve_spine_paper
from avatar_server.transforms import axis_rotation

FINGERS_AND_TOES = ("carpometacarpal", "metacarpophalangeal", "interphalangeal")


@pytest.fixture(scope="module")
def body():
    skel = build_skeleton(BodyDimensions(height=1.8))
    return skel, typical_mounts()


def _rest_segments(skel, mounts, n):
    seg_rot, seg_pos = segment_frames(rest_frames(skel, mounts, 1), mounts)
    return np.repeat(seg_rot, n, 0), np.repeat(seg_pos, n, 0)


def test_rest_pose_is_reproduced(body):
    skel, mounts = body
    pose = PaperSolver(skel, mounts).solve_sequence(rest_frames(skel, mounts, 3))
    _, world = pose.world(skel)
    # fingers curl a little when relaxed; the elbows take the paper's constant 45-degree
    # swivel out of the rest plane even at rest (the rest arm is slightly bent)
    elbows = skel.indices("l_elbow", "r_elbow")
    body_joints = [j for j, n in enumerate(skel.names)
                   if not any(k in n for k in FINGERS_AND_TOES) and j not in elbows]
    err = np.linalg.norm(world[:, body_joints] - skel.rest_positions_m[body_joints], axis=-1)
    assert err.max() < 1e-9
    assert np.all(world[:, elbows[0], 0] > skel.rest_positions_m[elbows[0], 0])
    assert np.all(world[:, elbows[1], 0] < skel.rest_positions_m[elbows[1], 0])
    assert np.all(pose.posture == Posture.STANDING)


def test_wrist_reaches_reachable_targets_and_hand_takes_sensor_orientation(body):
    skel, mounts = body
    rng = np.random.default_rng(1)
    n = 3000
    seg_rot, seg_pos = _rest_segments(skel, mounts, n)
    for role in (Role.LEFT_HAND, Role.RIGHT_HAND):
        seg_pos[:, role] += rng.uniform(-0.45, 0.45, (n, 3))
        axis = rng.normal(size=(n, 3))
        from avatar_server.transforms import matrix_from_rotvec, normalize

        seg_rot[:, role] = matrix_from_rotvec(normalize(axis) * rng.uniform(0, np.pi, (n, 1)))
    pose = PaperSolver(skel, mounts).solve_sequence(frames_from_segments(mounts, seg_rot, seg_pos))
    world_rot, world = pose.world(skel)
    assert np.all(np.isfinite(world))
    for k, role in enumerate((Role.LEFT_HAND, Role.RIGHT_HAND)):
        j = skel.index(SEGMENT_JOINT[role])
        err = np.linalg.norm(world[:, j] - seg_pos[:, role], axis=-1)
        reached = pose.reached[:, k]
        assert 0.2 < reached.mean() < 0.95  # the sample has both kinds
        assert err[reached].max() < 1e-3
        assert np.abs(world_rot[:, j] - seg_rot[:, role]).max() < 1e-9
        # out of reach: the arm points straight at the target
        side = "l" if role == Role.LEFT_HAND else "r"
        sh = world[~reached, skel.index(f"{side}_shoulder")]
        to_target = seg_pos[~reached, role] - sh
        to_wrist = world[~reached, j] - sh
        norms = np.linalg.norm(to_target, axis=-1) * np.linalg.norm(to_wrist, axis=-1)
        cos = np.sum(to_target * to_wrist, -1) / norms
        assert np.degrees(np.arccos(np.clip(cos, -1, 1))).max() < 0.5


def test_an_evenly_bent_spine_that_falls_short_straightens_and_turns_at_vl5(body):
    skel, _ = body
    geom = SpineGeometry(skel)
    n = 400
    eye = np.broadcast_to(np.eye(3), (n, 3, 3))
    vl5 = skel.rest_positions_m[skel.index("vl5")] - skel.rest_positions_m[0]
    rest_chord = skel.rest_positions_m[skel.index("skullbase")] - skel.rest_positions_m[skel.index("vl5")]
    dist = np.linspace(0.85, 1.02, n) * np.linalg.norm(rest_chord)  # ever farther from vl5
    lt, sb = geom.lt_index, geom.skullbase

    def solve(target, reach):
        local = np.broadcast_to(np.eye(3), (n, skel.n_joints, 3, 3)).copy()
        solve_spine_paper(geom, eye, np.zeros((n, 3)), eye, target, local, reach=reach)
        world = forward_kinematics(skel, local, np.zeros((n, 3)))[1]
        return local, np.linalg.norm(world[:, sb] - target, axis=-1), np.linalg.norm(world[:, sb] - vl5, axis=-1)

    not_short = []
    for bow_deg in (30.0, 70.0):  # the head this far forward of the rest chord
        bow = axis_rotation("x", np.radians(bow_deg)) @ rest_chord
        target = vl5 + dist[:, None] * bow / np.linalg.norm(bow)
        local, err, _ = solve(target, True)
        paper_local, paper_err, paper_chord = solve(target, False)
        within = dist < 0.99 * np.linalg.norm(rest_chord)  # nearer than the straightest chain
        short = paper_chord < dist - 1e-6
        if bow_deg == 70.0:  # the even bend alone falls short by 12 to 22 cm
            assert short.all() and paper_err.min() > 0.1
        assert err[within & short].max() < 1e-3  # straightened, it reaches
        assert (err <= paper_err + 1e-9).all()
        # vl4..vt1 keep one rotation between them; vl5 adds the turn; where the even bend
        # is not short (the 30-degree bow's nearest targets: too long) it is the paper's
        assert np.abs(local[:, lt[2:]] - local[:, lt[1:2]]).max() < 1e-12
        assert np.abs(local[~short][:, lt] - paper_local[~short][:, lt]).max(initial=0.0) < 1e-12
        assert rotation_steps_deg(local)[:, lt].max() < 1.0  # no jump where it first falls short
        not_short.append(int((~short).sum()))
    assert not_short[0] > 20 and not_short[1] == 0


def test_a_clavicle_turns_only_for_hands_beyond_the_straight_arm(body):
    skel, mounts = body
    n = 400
    seg_rot, seg_pos = _rest_segments(skel, mounts, n)
    sh = skel.rest_positions_m[skel.index("l_shoulder")]
    out = np.array([0.6, -0.2, 0.77])
    out /= np.linalg.norm(out)  # out to the side, forward and a little down
    length = ArmGeometry(skel, "l").length
    reach = np.linspace(0.8, 1.3, n) * length  # from well in reach to 30 % beyond the arm
    seg_pos[:, Role.LEFT_HAND] = sh + reach[:, None] * out
    frames = frames_from_segments(mounts, seg_rot, seg_pos)
    pose = PaperSolver(skel, mounts).solve_sequence(frames)
    fixed = PaperSolver(skel, mounts, reach_clavicle_deg=0.0).solve_sequence(frames)
    _, world = pose.world(skel)
    _, world_fixed = fixed.world(skel)
    wrist, sc = skel.index("l_radiocarpal"), skel.index("l_sternoclavicular")
    err = np.linalg.norm(world[:, wrist] - seg_pos[:, Role.LEFT_HAND], axis=-1)
    err_fixed = np.linalg.norm(world_fixed[:, wrist] - seg_pos[:, Role.LEFT_HAND], axis=-1)
    turn = np.degrees(np.arccos(np.clip((np.trace(pose.local_rot[:, sc], axis1=1, axis2=2) - 1) / 2, -1, 1)))
    in_reach = reach < length - 1e-3
    assert (turn[in_reach] == 0).all() and err[in_reach].max() < 1e-3  # the paper's arm alone
    beyond = ~in_reach & (err_fixed > 0.02)
    assert beyond.sum() > 50 and (err[beyond] < err_fixed[beyond] - 0.02).all()
    assert err[(reach > length) & (reach < 1.04 * length)].max() < 2e-3  # a shrug brings these in
    assert turn.max() <= 45.0 + 1e-9 and turn.max() > 40.0  # then it stops at its limit
    # and never jumps on the way (steepest, 3.3 degrees per 0.7 mm step, just before the cap,
    # where the target's sphere turns tangent to the shoulder's circle)
    assert np.abs(np.diff(turn)).max() < 4.5


def test_elevation_azimuth_maps_rest_axis_onto_target(body):
    skel, _ = body
    arm = ArmGeometry(skel, "l")
    rng = np.random.default_rng(2)
    w = rng.normal(size=(500, 3))
    r = elevation_azimuth(arm, w)
    got = r @ arm.rest_axis
    want = w / np.linalg.norm(w, axis=-1, keepdims=True)
    assert np.abs(got - want).max() < 1e-9


def test_swivel_brings_the_elbow_out_away_from_the_body(body):
    skel, mounts = body
    n = 2
    seg_rot, seg_pos = _rest_segments(skel, mounts, n)
    # hands in front of the belly: elbows bend, and the 45 degree swivel puts them outside
    for role, sign in ((Role.LEFT_HAND, 1), (Role.RIGHT_HAND, -1)):
        seg_pos[:, role] = skel.rest_positions_m[skel.index(f"{'l' if sign > 0 else 'r'}_shoulder")] + [
            0.05 * sign, -0.35, 0.3]
    pose = PaperSolver(skel, mounts).solve_sequence(frames_from_segments(mounts, seg_rot, seg_pos))
    _, world = pose.world(skel)
    for side, sign in (("l", 1), ("r", -1)):
        sh, el, wr = (world[0, skel.index(f"{side}_{j}")] for j in ("shoulder", "elbow", "radiocarpal"))
        mid = 0.5 * (sh + wr)
        assert sign * (el[0] - mid[0]) > 0.05


def test_hand_sweep_through_the_workspace_is_continuous(body):
    """A smooth spiral of the hand target over the whole reachable shell: every joint
    turns a bounded amount per step. The paper's elevation/azimuth angles are singular
    where the arm points straight out sideways (docs/solvers.md); the spiral passes
    near but not through that direction, where the shoulder turns fastest."""
    skel, mounts = body
    n = 4000
    seg_rot, seg_pos = _rest_segments(skel, mounts, n)
    t = np.linspace(0, 1, n)
    theta, phi = np.pi * t, 2 * np.pi * 8 * t + 0.3
    radius = 0.35 + 0.2 * np.sin(2 * np.pi * 3 * t)
    d = np.stack([np.sin(theta) * np.sin(phi), -np.cos(theta), np.sin(theta) * np.cos(phi)], -1)
    for role, side in ((Role.LEFT_HAND, "l"), (Role.RIGHT_HAND, "r")):
        seg_pos[:, role] = skel.rest_positions_m[skel.index(f"{side}_shoulder")] + radius[:, None] * d
    pose = PaperSolver(skel, mounts).solve_sequence(frames_from_segments(mounts, seg_rot, seg_pos))
    steps = rotation_steps_deg(pose.local_rot)
    target_step_deg = np.degrees(np.max(np.linalg.norm(np.diff(d, axis=0), axis=-1)))
    assert target_step_deg < 1.0
    for name in ("shoulder", "elbow", "radiocarpal"):
        for side in "lr":
            assert steps[:, skel.index(f"{side}_{name}")].max() < 12.0, name
    # away from the singular sideways direction the arm follows at the target's pace
    lateral = np.abs(d[1:, 0]) > 0.9
    assert steps[~lateral][:, skel.index("l_shoulder")].max() < 3.0


def _kneel_sweep(skel, mounts, depth=0.6, n=2000):
    seg_rot, seg_pos = _rest_segments(skel, mounts, n)
    drop = depth * np.sin(np.pi * np.linspace(0, 1, n))
    seg_pos[:, :, 1] -= drop[:, None]
    return frames_from_segments(mounts, seg_rot, seg_pos), drop


@pytest.mark.parametrize("follow_m", [np.inf, KneelParams().follow_m])
def test_kneel_sweep_goes_down_through_the_states_and_back_without_chatter(body, follow_m):
    skel, mounts = body
    frames, _ = _kneel_sweep(skel, mounts)
    params = KneelParams(follow_m=follow_m)
    pose = PaperSolver(skel, mounts, kneel=params).solve_sequence(frames)
    changes = np.flatnonzero(np.diff(pose.posture))
    path = [int(pose.posture[0])] + [int(pose.posture[i + 1]) for i in changes]
    assert path == [Posture.STANDING, Posture.KNEE_BENDING, Posture.KNEE_ON_GROUND, Posture.KNEE_BENDING,
                    Posture.STANDING]
    _, world = pose.world(skel)
    kneel = pose.posture != Posture.STANDING
    sensor_root = segment_frames(frames, mounts)[1][:, Role.PELVIS]
    drift = np.linalg.norm((pose.root_pos_m - sensor_root)[:, [0, 2]], axis=-1)
    for side in "lr":
        ball = world[kneel, skel.index(f"{side}_metatarsophalangeal")]
        assert abs(ball[:, 1]).max() < 1e-6  # on the floor
        moved = np.linalg.norm(np.diff(ball, axis=0), axis=-1) > 1e-12
        if np.isinf(follow_m):  # pinned, as in the paper, while the root drifts from the user
            assert not moved.any()
            assert drift.max() > 0.2
        else:  # the avatar stays with the user: the balls slide only once the root is follow_m away
            assert drift.max() < follow_m + 1e-9
            assert moved.any() and (drift[kneel][1:][moved] > follow_m - 1e-9).all()
    # knees come down onto the floor, never through it
    knees = world[:, skel.indices("l_knee", "r_knee"), 1]
    assert knees.min() > 0.0 and knees.min() < 0.06
    # continuous inside each state: halving the step halves the largest turn per step
    steps = rotation_steps_deg(pose.local_rot)
    inside = np.ones(len(steps), dtype=bool)
    inside[changes] = False
    fine, _ = _kneel_sweep(skel, mounts, n=4000)
    fine_pose = PaperSolver(skel, mounts, kneel=params).solve_sequence(fine)
    fine_steps = rotation_steps_deg(fine_pose.local_rot)
    fine_inside = np.ones(len(fine_steps), dtype=bool)
    fine_inside[np.flatnonzero(np.diff(fine_pose.posture))] = False
    assert steps[inside].max() < 6.0
    # (legs and trunk: the hanging arms are near full extension, where the elbow angle
    # goes like the square root of the reach and so halves more slowly)
    legs = np.array([j for j, n in enumerate(skel.names) if "_" not in n or n[2:] in (
        "hip", "knee", "talocrural", "metatarsophalangeal")])
    assert fine_steps[fine_inside][:, legs].max() < 0.6 * steps[inside][:, legs].max()
    # the paper's state changes are not blended (the natural solver blends): the ankle
    # snaps from flat-footed to its fixed 90 degrees on entering knee bending
    assert steps[changes].max() < 60.0


def test_a_user_who_shuffles_sideways_on_their_knees_keeps_their_avatar(body):
    skel, mounts = body
    n = 2000
    seg_rot, seg_pos = _rest_segments(skel, mounts, n)
    t = np.linspace(0, 1, n)
    seg_pos[:, :, 1] -= 0.6 * np.sin(np.pi * t)[:, None]
    side = 0.3 * np.clip((t - 0.35) / 0.3, 0.0, 1.0)  # 30 cm to the left, on the knees
    seg_pos[:, :, 0] += side[:, None]
    frames = frames_from_segments(mounts, seg_rot, seg_pos)
    sensor_root = segment_frames(frames, mounts)[1][:, Role.PELVIS]
    drift = {}
    for follow_m in (np.inf, KneelParams().follow_m):
        pose = PaperSolver(skel, mounts, kneel=KneelParams(follow_m=follow_m)).solve_sequence(frames)
        ground = pose.posture == Posture.KNEE_ON_GROUND
        assert ground[(t > 0.4) & (t < 0.6)].all()
        drift[follow_m] = np.linalg.norm((pose.root_pos_m - sensor_root)[ground][:, [0, 2]], axis=-1)
        _, world = pose.world(skel)
        knees = world[ground][:, skel.indices("l_knee", "r_knee")]
        assert np.ptp(knees[..., 1], axis=0).max() < 1e-9  # on the floor throughout
        if np.isfinite(follow_m):  # the knees shuffle along with the user
            assert np.ptp(knees[..., 0], axis=0).min() > 0.25
    assert drift[np.inf].max() > 0.29  # the paper's avatar stays where the knees came down
    assert drift[KneelParams().follow_m].max() < KneelParams().follow_m + 1e-9


def test_on_the_ground_the_thighs_turn_by_the_papers_angle_and_sink_with_the_hips(body):
    skel, mounts = body
    solver = PaperSolver(skel, mounts)
    seg_rot, seg_pos = _rest_segments(skel, mounts, 1)

    def tick(pelvis_shift):
        pos = seg_pos.copy()
        pos[:, :] += pelvis_shift
        pose = solver.solve(frames_from_segments(mounts, seg_rot, pos))
        return pose, pose.world(skel)[1][0]

    for drop in np.linspace(0.0, 0.6, 600):  # down until a knee is on the ground
        pose, world = tick([0.0, -drop, 0.0])
        if pose.posture[0] == Posture.KNEE_ON_GROUND:
            break
    assert pose.posture[0] == Posture.KNEE_ON_GROUND
    hip, knee = world[skel.index("l_hip")], world[skel.index("l_knee")]
    phi0 = np.arctan2(hip[2] - knee[2], hip[1] - knee[1])  # the thigh from upright on contact
    u = np.hypot(hip[2] - knee[2], hip[1] - knee[1])  # seen from the side
    # the sensor's hip moved on the thigh's circle about the knee: the thigh points at it
    for phi in np.radians(np.linspace(-40.0, 40.0, 81)):
        target = knee + axis_rotation("x", -phi) @ (hip - knee)  # (forward: +Z)
        pose, world = tick(np.array([0.0, -drop, 0.0]) + (target - hip))
        assert np.abs(world[skel.index("l_hip")] - target).max() < 1e-9
    # sitting back towards the heels, inside that circle: the hips come down near the sensor's,
    # where the paper's a4 = arcsin(K/u) alone keeps them on the circle, high above
    back, down = 0.2, 0.12
    pose, world = tick(np.array([0.0, -drop - down, -back]))
    sensor_hip_y = hip[1] - down
    paper_hip_y = knee[1] + u * np.cos(phi0 + np.arcsin(-back / u))
    ours = abs(world[skel.index("l_hip")][1] - sensor_hip_y)
    assert ours < 0.3 * abs(paper_hip_y - sensor_hip_y)


def test_a_user_who_sits_back_on_their_heels_takes_the_avatars_hips_down(body):
    skel, mounts = body
    seg_rot, seg_pos = _rest_segments(skel, mounts, 1)
    solvers = {"paper": PaperSolver(skel, mounts), "as written": make_solver("paper-as-written", skel, mounts)}

    def tick(solver, drop):
        pos = seg_pos.copy()
        pos[:, :, 1] -= drop
        frames = frames_from_segments(mounts, seg_rot, pos)
        pose = solver.solve(frames)
        return pose, pose.root_pos_m[0] - segment_frames(frames, mounts)[1][0, Role.PELVIS]

    for name, solver in solvers.items():
        for drop in np.linspace(0.0, 0.6, 600):  # down until a knee is on the ground
            pose, _ = tick(solver, drop)
            if pose.posture[0] == Posture.KNEE_ON_GROUND:
                break
        steps, last = [], pose.local_rot[0]
        for sink in np.linspace(0.0, 0.2, 201):  # then 20 cm straight down, onto the heels
            pose, drift = tick(solver, drop + sink)
            assert pose.posture[0] == Posture.KNEE_ON_GROUND
            steps.append(rotation_steps_deg(np.stack([last, pose.local_rot[0]]))[0].max())
            last = pose.local_rot[0]
        if name == "paper":  # the thighs lean back, the knees slide forward: hips with the user's
            assert abs(drift[1]) < 0.02 and np.hypot(drift[0], drift[2]) < 0.02 + 1e-9
            assert max(steps) < 3.0  # (1 mm steps: 1.6 degrees at most, as the hips first sink below upright thighs)
        else:  # the paper's thighs stay upright: the avatar kneels on, 20 cm above its user
            assert drift[1] > 0.15


def test_sequence_solve_equals_tick_by_tick(body):
    skel, mounts = body
    frames, _ = _kneel_sweep(skel, mounts, n=600)
    seq = PaperSolver(skel, mounts).solve_sequence(frames)
    tick = PaperSolver(skel, mounts)
    out = [tick.solve(frames.frame(i)) for i in range(len(frames))]
    assert np.abs(np.concatenate([p.local_rot for p in out]) - seq.local_rot).max() < 1e-12
    assert np.abs(np.concatenate([p.root_pos_m for p in out]) - seq.root_pos_m).max() < 1e-12
    assert np.array_equal(np.concatenate([p.posture for p in out]), seq.posture)


def test_batched_avatars_match_solving_each_alone(body):
    skel, mounts = body
    frames, _ = _kneel_sweep(skel, mounts, n=200)
    sel = [10, 60, 100, 150]
    joint = PaperSolver(skel, mounts)
    together = joint.solve(_stack_frames(frames, sel))
    for k, i in enumerate(sel):
        alone = PaperSolver(skel, mounts).solve(frames.frame(i))
        assert np.abs(alone.local_rot[0] - together.local_rot[k]).max() < 1e-12


def _stack_frames(frames, rows):
    from avatar_server.sensors import SensorFrames

    rows = np.array(rows)
    return SensorFrames(frames.t_s[rows], frames.position_m[rows], frames.orientation_wxyz[rows],
                        frames.valid[rows], frames.grip[rows])


def test_invalid_and_nan_samples_hold_the_last_good_one(body):
    skel, mounts = body
    frames = rest_frames(skel, mounts, 5)
    frames.position_m[2, Role.LEFT_HAND] = np.nan
    frames.valid[3, Role.HEAD] = False
    frames.position_m[3, Role.HEAD] += 5.0  # garbage flagged invalid must not be used
    held = hold_invalid(frames)
    assert np.all(np.isfinite(held.position_m))
    pose = PaperSolver(skel, mounts).solve_sequence(frames)
    assert np.all(np.isfinite(pose.local_rot))
    assert np.abs(pose.local_rot[3] - pose.local_rot[1]).max() < 1e-12
    frames.valid[:, Role.PELVIS] = False
    with pytest.raises(ValueError, match="pelvis"):
        hold_invalid(frames)


def test_grip_curls_the_fingers(body):
    skel, mounts = body
    frames = rest_frames(skel, mounts, 2)
    frames.grip[1] = (1.0, 0.0)
    pose = PaperSolver(skel, mounts).solve_sequence(frames)
    _, world = pose.world(skel)
    tip = skel.index("l_carpal_distal_interphalangeal_3")
    wrist = skel.index("l_radiocarpal")
    open_len = np.linalg.norm(world[0, tip] - world[0, wrist])
    fist_len = np.linalg.norm(world[1, tip] - world[1, wrist])
    assert fist_len < 0.8 * open_len
    # curling goes towards the palm, which faces the thigh (-X for the left hand)
    assert world[1, tip, 0] < world[0, tip, 0]
    r_tip = skel.index("r_carpal_distal_interphalangeal_3")
    assert np.allclose(world[1, r_tip], world[0, r_tip])


def test_paper_as_written_leaves_out_the_fixes(body):
    """The paper's method exactly: the hand beyond the straight arm is pointed at, not
    reached with a clavicle; the kneeling pins hold while the user shuffles away."""
    skel, mounts = body
    n = 60
    seg_rot, seg_pos = _rest_segments(skel, mounts, n)
    sh = skel.rest_positions_m[skel.index("l_shoulder")]
    seg_pos[:, Role.LEFT_HAND] = sh + 1.1 * ArmGeometry(skel, "l").length * np.array([0.6, 0.0, 0.8])
    frames = frames_from_segments(mounts, seg_rot, seg_pos)
    written = make_solver("paper-as-written", skel, mounts)
    assert isinstance(written, PaperSolver) and written.kneel.follow_m == np.inf
    sc = skel.index("l_sternoclavicular")
    assert np.abs(written.solve_sequence(frames).local_rot[:, sc] - np.eye(3)).max() == 0.0
    assert np.abs(PaperSolver(skel, mounts).solve_sequence(frames).local_rot[:, sc] - np.eye(3)).max() > 0.1


def test_make_solver_rejects_unknown_names(body):
    skel, mounts = body
    with pytest.raises(ValueError, match="unknown solver 'nope'"):
        make_solver("nope", skel, mounts)
