"""Joint-name mapping: scheme detection on synthetic skeletons and on the real clips.

Synthetic skeletons are T-posed figures in cm (Y up, facing +Z, left = +X) named
after each scheme. The real clips come through the ``mocap_dev`` fixture.
"""

from __future__ import annotations

from functools import cache
from pathlib import Path

import numpy as np
import pytest

from avatar_server.errors import RetargetError
from avatar_server.mocap.bvh import BvhClip, bvh_forward_kinematics, load_bvh, parse_bvh
from avatar_server.mocap.names import POINTS, SCHEME_NAMES, JointMap, map_joints, tip_positions

DEV = Path(__file__).resolve().parent.parent.parent / "shared" / "mocap" / "dev"
DEV_CLIPS = sorted(p.name for p in DEV.glob("*.bvh")) or ["<no clips>"]

# --- writing synthetic skeletons -------------------------------------------------


def bvh_from_joints(joints, end_sites=None, n_frames=2) -> str:
    """BVH text for (name, parent or None, offset cm) rows, parents first; every
    joint gets 3 rotation channels and the root 3 position channels too. All
    rotations are zero, so the file's rest pose is the pose."""
    end_sites = end_sites or {}
    children: dict[str | None, list] = {}
    for name, parent, off in joints:
        children.setdefault(parent, []).append((name, off))
    lines: list[str] = ["HIERARCHY"]

    def emit(name, off, depth, root):
        pad = "  " * depth
        lines.append(f"{pad}{'ROOT' if root else 'JOINT'} {name}")
        lines.append(pad + "{")
        lines.append(f"{pad}  OFFSET {off[0]:g} {off[1]:g} {off[2]:g}")
        pos = "Xposition Yposition Zposition " if root else ""
        lines.append(f"{pad}  CHANNELS {6 if root else 3} {pos}Zrotation Xrotation Yrotation")
        for child, coff in children.get(name, []):
            emit(child, coff, depth + 1, False)
        if name in end_sites or name not in children:
            e = end_sites.get(name, (0, 0, 0))
            lines.extend(
                [f"{pad}  End Site", pad + "  {", f"{pad}    OFFSET {e[0]:g} {e[1]:g} {e[2]:g}", pad + "  }"]
            )
        lines.append(pad + "}")

    ((root, root_off),) = children[None]
    emit(root, root_off, 0, True)
    n_channels = 3 + 3 * len(joints)
    row = " ".join([f"{root_off[0]:g}", f"{root_off[1]:g}", f"{root_off[2]:g}"] + ["0"] * (n_channels - 3))
    lines += ["MOTION", f"Frames: {n_frames}", "Frame Time: 0.0333333"] + [row] * n_frames
    return "\n".join(lines) + "\n"


def human(names: dict[str, str], *, spine, neck_chain=(), connectors=False, extras=(), clav_at_neck=False):
    """Joints of a T-posed figure. ``names`` maps POINTS (with "L"/"R" sides as
    l_/r_) to joint names; ``spine`` and ``neck_chain`` are names low -> high."""
    j = [(names["pelvis"], None, (0, 95, 0))]
    below = names["pelvis"]
    for s in spine:
        j.append((s, below, (0, 45 / len(spine), 0)))
        below = s
    top = below
    j.append((names["neck"], top, (0, 5, 0)))
    below = names["neck"]
    for s in neck_chain:
        j.append((s, below, (0, 5, 0)))
        below = s
    j.append((names["head"], below, (0, 8, 0)))
    for side, sx in (("l", 1), ("r", -1)):
        j.append((names[f"{side}_clavicle"], top, (0, 5, 0) if clav_at_neck else (3 * sx, 3, 0)))
        j.append((names[f"{side}_shoulder"], names[f"{side}_clavicle"], (15 * sx, 2, 0)))
        j.append((names[f"{side}_elbow"], names[f"{side}_shoulder"], (28 * sx, 0, 0)))
        j.append((names[f"{side}_wrist"], names[f"{side}_elbow"], (25 * sx, 0, 0)))
        hip_parent = names["pelvis"]
        if connectors:
            conn = f"{'L' if side == 'l' else 'R'}HipJoint"
            j.append((conn, names["pelvis"], (0, 0, 0)))
            hip_parent = conn
        j.append((names[f"{side}_hip"], hip_parent, (9 * sx, -5, 0)))
        j.append((names[f"{side}_knee"], names[f"{side}_hip"], (0, -42, 0)))
        j.append((names[f"{side}_ankle"], names[f"{side}_knee"], (0, -42, 0)))
        j.append((names[f"{side}_toe"], names[f"{side}_ankle"], (0, -6, 12)))
    for row in extras:
        j.append(row)
    return j


def sided(pelvis, neck, head, left: dict[str, str], right: dict[str, str]) -> dict[str, str]:
    out = {"pelvis": pelvis, "neck": neck, "head": head}
    out.update({f"l_{k}": v for k, v in left.items()})
    out.update({f"r_{k}": v for k, v in right.items()})
    return out


PARTS = ("clavicle", "shoulder", "elbow", "wrist", "hip", "knee", "ankle", "toe")


def limb_names(patterns: str, left: str, right: str):
    """({part: left name}, {part: right name}) from space-separated patterns in PARTS order."""
    pats = patterns.split()
    return tuple({k: v.format(side) for k, v in zip(PARTS, pats, strict=True)} for side in (left, right))


MB = limb_names("{}Shoulder {}Arm {}ForeArm {}Hand {}UpLeg {}Leg {}Foot {}ToeBase", "Left", "Right")
COLLAR = limb_names("{}Collar {}Shoulder {}Elbow {}Wrist {}Hip {}Knee {}Ankle {}Toe", "Left", "Right")
BANDAI = limb_names(
    "Shoulder_{} UpperArm_{} LowerArm_{} Hand_{} UpperLeg_{} LowerLeg_{} Foot_{} Toes_{}", "L", "R"
)


def scheme_case(scheme: str, prefix: str = ""):
    """(bvh text, expected point names, expected spine names, expected neck chain, expected tips)."""
    if scheme == "bandai":
        names = sided("Hips", "Neck", "Head", *BANDAI)
        spine, neck_chain = ("Spine", "Chest"), ()
        joints = [("joint_Root", None, (0, 0, 0))] + [
            (n, "joint_Root" if p is None else p, o) for n, p, o in human(names, spine=spine)
        ]
        ends = {"Head": (0, 0, 0), "Hand_L": (0, 0, 0), "Hand_R": (0, 0, 0)}
        tips = (None, None, None)
    elif scheme == "cmu_motionbuilder":
        names = sided("Hips", "Neck", "Head", *MB)
        spine, neck_chain = ("LowerBack", "Spine", "Spine1"), ("Neck1",)
        extras = []
        for s, sx in (("Left", 1), ("Right", -1)):
            extras += [
                (f"{s}FingerBase", f"{s}Hand", (0, 0, 0)),  # zero offset, as in the real files
                (f"{s[0]}Fingers", f"{s}FingerBase", (4 * sx, 0, 0)),
                (f"{s[0]}Thumb", f"{s}Hand", (0, 0, 0)),
            ]
        joints = human(
            names, spine=spine, neck_chain=neck_chain, connectors=True, extras=extras, clav_at_neck=True
        )
        ends = {
            "Head": (0, 10, 0),
            "LFingers": (3, 0, 0),
            "RFingers": (-3, 0, 0),
            "LThumb": (3, 0, 3),
            "RThumb": (-3, 0, 3),
        }
        tips = ("Head", "LFingers", "RFingers")
    elif scheme == "cmu_3dsmax":
        names = sided("Hips", "lowerneck", "Head", *COLLAR)
        spine, neck_chain = ("lowerback", "Chest", "Chest2"), ("Neck",)
        extras = []
        for s, sx in (("Left", 1), ("Right", -1)):
            extras += [
                (f"{s[0].lower()}hand", f"{s}Wrist", (0, 0, 0)),
                (f"{s[0]}Fingers", f"{s[0].lower()}hand", (4 * sx, 0, 0)),
                (f"{s[0]}Thumb", f"{s}Wrist", (0, 0, 0)),
            ]
        joints = human(
            names, spine=spine, neck_chain=neck_chain, connectors=True, extras=extras, clav_at_neck=True
        )
        ends = {"Head": (0, 10, 0)}
        tips = ("Head", "LFingers", "RFingers")
    elif scheme == "accad":
        names = sided("Hips", "Neck", "Head", *MB)
        spine = ("ToSpine", "Spine", "Spine1")
        neck_chain = ()
        joints = human(names, spine=spine)
        ends = {"Head": (0, 17, 0), "LeftHand": (18, 0, 0), "RightHand": (-18, 0, 0)}
        tips = ("Head", "LeftHand", "RightHand")
    elif scheme == "mmvr":
        names = sided("Hips", "Neck", "Head", *COLLAR)
        spine, neck_chain = ("Chest", "Chest2", "Chest3", "Chest4"), ()
        joints = human(names, spine=spine)
        ends = {"Head": (0, 18, 0), "LeftWrist": (19, 0, 0), "RightWrist": (-19, 0, 0)}
        tips = ("Head", "LeftWrist", "RightWrist")
    elif scheme == "mixamo":
        names = sided("Hips", "Neck", "Head", *MB)
        spine, neck_chain = ("Spine", "Spine1", "Spine2"), ()
        extras = [("HeadTop_End", "Head", (0, 18, 0))]
        for s, sx in (("Left", 1), ("Right", -1)):
            extras += [
                (f"{s}HandMiddle1", f"{s}Hand", (9 * sx, 0, 0)),
                (f"{s}HandMiddle2", f"{s}HandMiddle1", (4 * sx, 0, 0)),
            ]
        joints = human(names, spine=spine, extras=extras)
        ends = {}
        tips = ("HeadTop_End", "LeftHandMiddle1", "RightHandMiddle1")
    else:
        raise ValueError(scheme)
    if prefix:
        joints = [(prefix + n, None if p is None else prefix + p, o) for n, p, o in joints]
        ends = {prefix + k: v for k, v in ends.items()}
        names = {k: prefix + v for k, v in names.items()}
        spine = tuple(prefix + s for s in spine)
        neck_chain = tuple(prefix + s for s in neck_chain)
        tips = tuple(None if t is None else prefix + t for t in tips)
    return bvh_from_joints(joints, ends), names, spine, neck_chain, tips


SYNTHETIC = ["bandai", "cmu_motionbuilder", "cmu_3dsmax", "accad", "mmvr", "mixamo"]


def names_of(clip: BvhClip, idx) -> tuple[str, ...]:
    return tuple(clip.names[i] for i in idx)


@pytest.mark.parametrize("scheme", SYNTHETIC)
def test_each_scheme_is_detected_and_mapped(scheme):
    text, names, spine, neck_chain, tips = scheme_case(scheme)
    clip = parse_bvh(text)
    assert clip.scale_to_m == 0.01
    jm = map_joints(clip)
    assert isinstance(jm, JointMap)
    assert jm.scheme == scheme
    assert set(jm.points) == set(POINTS)
    assert {p: clip.names[i] for p, i in jm.points.items()} == names
    assert names_of(clip, jm.spine) == spine
    assert names_of(clip, jm.neck_chain) == neck_chain
    head_top, l_tip, r_tip = tips
    assert (None if jm.head_top is None else clip.names[jm.head_top]) == head_top
    assert {s: None if j is None else clip.names[j] for s, j in jm.hand_tip.items()} == {
        "l": l_tip,
        "r": r_tip,
    }
    np.testing.assert_array_equal(jm.index_array(), [jm.points[p] for p in POINTS])


@pytest.mark.parametrize("scheme", SYNTHETIC)
def test_mapped_points_are_where_the_figure_has_them(scheme):
    """In the T-pose figure every left point is at +X, and tips are beyond the wrist/head."""
    clip = parse_bvh(scheme_case(scheme)[0])
    jm = map_joints(clip)
    world_rot, pos = bvh_forward_kinematics(clip)
    p = {k: pos[0, i] for k, i in jm.points.items()}
    for part in ("shoulder", "elbow", "wrist", "hip", "knee", "ankle", "toe"):
        assert p[f"l_{part}"][0] > 0.05 and p[f"r_{part}"][0] < -0.05, part
    assert p["l_wrist"][0] - p["l_shoulder"][0] == pytest.approx(0.53)
    assert p["head"][1] > p["neck"][1] > p["pelvis"][1] > p["l_knee"][1]
    tips = tip_positions(clip, jm, world_rot, pos)
    if jm.head_top is not None:
        assert tips["head_top"][0, 1] > p["head"][1] + 0.09
    for s in "lr":
        if jm.hand_tip[s] is not None:
            reach = (tips[f"{s}_hand_tip"][0] - p[f"{s}_wrist"]) * (1 if s == "l" else -1)
            assert reach[0] > 0.03 and abs(reach[1]) < 1e-9
    assert set(tips) == {
        k
        for k, v in (
            ("head_top", jm.head_top),
            ("l_hand_tip", jm.hand_tip["l"]),
            ("r_hand_tip", jm.hand_tip["r"]),
        )
        if v is not None
    }


def test_shoulder_means_the_clavicle_or_the_arm_depending_on_the_scheme():
    cmu3 = parse_bvh(scheme_case("cmu_3dsmax")[0])
    accad = parse_bvh(scheme_case("accad")[0])
    assert cmu3.names[map_joints(cmu3).points["l_shoulder"]] == "LeftShoulder"
    assert accad.names[map_joints(accad).points["l_clavicle"]] == "LeftShoulder"
    assert accad.names[map_joints(accad).points["l_shoulder"]] == "LeftArm"


def test_mixamo_prefix_is_optional():
    plain = parse_bvh(scheme_case("mixamo")[0])
    text, names, *_ = scheme_case("mixamo", prefix="mixamorig:")
    prefixed = parse_bvh(text)
    a, b = map_joints(plain), map_joints(prefixed)
    assert b.scheme == "mixamo"
    assert a.points == b.points and a.spine == b.spine and a.hand_tip == b.hand_tip
    assert prefixed.names[b.points["pelvis"]] == "mixamorig:Hips"


def test_names_match_case_insensitively():
    text = scheme_case("accad")[0]
    for n in ("Hips", "ToSpine", "LeftUpLeg"):
        text = text.replace(f"JOINT {n}\n", f"JOINT {n.upper()}\n").replace(
            f"ROOT {n}\n", f"ROOT {n.upper()}\n"
        )
    clip = parse_bvh(text)
    jm = map_joints(clip)
    assert jm.scheme == "accad" and clip.names[jm.points["l_hip"]] == "LEFTUPLEG"


def test_unknown_scheme_lists_names_schemes_and_what_is_missing():
    text = scheme_case("accad")[0].replace("ToSpine", "LowSpine").replace("LeftFoot", "LeftAnkleJ")
    clip = parse_bvh(text, source="odd.bvh")
    with pytest.raises(RetargetError) as info:
        map_joints(clip)
    msg = str(info.value)
    assert msg.startswith("odd.bvh: unknown joint naming scheme")
    assert "LowSpine" in msg and "LeftAnkleJ" in msg  # the names found
    for scheme in SCHEME_NAMES:
        assert scheme in msg
    assert "Closest is 'accad'" in msg and "ToSpine" in msg and "LeftFoot" in msg


def test_right_names_in_the_wrong_hierarchy_are_rejected():
    joints_text = scheme_case("accad")[0]
    # hang the left knee under the right thigh
    lines = joints_text.splitlines()
    clip = parse_bvh(joints_text)
    assert map_joints(clip).scheme == "accad"
    swapped = (
        "\n".join(lines).replace("JOINT LeftLeg", "JOINT TMP").replace("JOINT RightLeg", "JOINT LeftLeg")
    )
    swapped = swapped.replace("JOINT TMP", "JOINT RightLeg")
    with pytest.raises(RetargetError, match="LeftUpLeg is not above LeftLeg"):
        map_joints(parse_bvh(swapped))


def test_zero_end_sites_are_not_tips():
    text, *_ = scheme_case("mmvr")
    text = (
        text.replace("OFFSET 0 18 0\n", "OFFSET 0 0 0\n")
        .replace("OFFSET 19 0 0\n", "OFFSET 0 0 0\n")
        .replace("OFFSET -19 0 0\n", "OFFSET 0 0 0\n")
    )
    jm = map_joints(parse_bvh(text))
    assert jm.head_top is None and jm.hand_tip == {"l": None, "r": None}


# --- the real clips -------------------------------------------------------------------

NEVER_STANDS = {
    # starts crouched and ends lying face down; never upright
    "accad_female1_a08_crouchtolie.bvh",
    # lies face down, then holds a deep crouch; never upright
    "accad_male1_a10_lietocrouch.bvh",
}

# ../shared/mocap/README.md, "min pelvis / min knee (cm)" (CMU MotionBuilder clips without
# their frame-0 T-pose, which cmu_139_16 places with the knees 39 cm below the floor)
README_MIN_PELVIS_KNEE_CM = {
    "cmu_01_01.bvh": (82, 38),
    "cmu_131_01.bvh": (50, 5),
    "cmu_131_03.bvh": (80, 36),
    "cmu_139_16.bvh": (9, -2),
    "cmu_75_17.bvh": (37, 42),
    "bandai1_walk_normal_001.bvh": (88, 47),
    "bandai1_walk-back_proud_001.bvh": (89, 48),
    "bandai1_walk-left_normal_001.bvh": (88, 48),
    "bandai1_run_happy_001.bvh": (85, 46),
    "bandai1_dash_happy_001.bvh": (85, 44),
    "bandai1_bow_normal_001.bvh": (93, 53),
    "bandai1_bow_old_001.bvh": (91, 51),
    "bandai1_guide_normal_001.bvh": (91, 50),
    "bandai1_byebye_happy_001.bvh": (72, 42),
    "bandai1_call_normal_001.bvh": (94, 53),
    "bandai1_punch_normal_001.bvh": (82, 44),
    "bandai1_kick_normal_001.bvh": (81, 43),
    "bandai1_slash_normal_001.bvh": (78, 42),
    "bandai1_dance-short_normal_001_f0000-0959.bvh": (62, 36),
    "bandai2_walk-turn-left_normal_001.bvh": (88, 46),
    "bandai2_raise-up-both-hands_elderly_001.bvh": (91, 51),
    "bandai2_raise-up-left-hand_active_001.bvh": (83, 46),
    "bandai2_wave-right-hand_elderly_001.bvh": (91, 51),
    "bandai2_walk_exhausted_001.bvh": (86, 45),
    "bandai2_run_youthful_001.bvh": (80, 38),
    "accad_male1_a7_crouch.bvh": (41, 39),
    "accad_male1_b24_walktocrouch.bvh": (36, 29),
    "accad_male1_a10_lietocrouch.bvh": (11, 1),
    "accad_male1_b19_walktopickupbox_working.bvh": (84, 46),
    "accad_female1_a05_pickupbox.bvh": (42, 23),
    "accad_female1_a07_crouch.bvh": (39, 23),
    "accad_female1_a08_crouchtolie.bvh": (12, 9),
    "avatargovr_locomotion_squat_vr_mid.bvh": (87, 47),
}
CMU_MB_TPOSE = {"cmu_01_01.bvh", "cmu_139_16.bvh", "cmu_75_17.bvh"}


def expected_scheme(name: str) -> str:
    if name.startswith("bandai"):
        return "bandai"
    if name.startswith("cmu_131_"):
        return "cmu_3dsmax"
    if name.startswith("cmu_"):
        return "cmu_motionbuilder"
    if name.startswith("accad_"):
        return "accad"
    if name.startswith("avatargovr_"):
        return "mmvr"
    raise AssertionError(name)


@cache
def dev(name: str):
    clip = load_bvh(DEV / name)
    world_rot, pos = bvh_forward_kinematics(clip)
    return clip, map_joints(clip), world_rot, pos


def pts(name: str) -> dict[str, np.ndarray]:
    _, jm, _, pos = dev(name)
    return {p: pos[:, i] for p, i in jm.points.items()}


@pytest.mark.parametrize("name", DEV_CLIPS)
def test_dev_clip_maps_with_the_expected_scheme(mocap_dev, name):
    clip, jm, _, _ = dev(name)
    assert jm.scheme == expected_scheme(name)
    assert len(set(jm.points.values())) == len(POINTS)


@pytest.mark.parametrize("name", DEV_CLIPS)
def test_dev_clip_bone_lengths_are_constant(mocap_dev, name):
    clip, jm, _, pos = dev(name)
    for j, parent in enumerate(clip.parents):
        start = clip.channel_start(j)
        cols = [start + k for k, c in enumerate(clip.channels[j]) if c.endswith("position")]
        if parent < 0 or (cols and np.ptp(clip.motion[:, cols], axis=0).max() > 1e-3):
            continue  # the root, or a joint moved by position channels (Bandai's Hips)
        length = np.linalg.norm(pos[:, j] - pos[:, parent], axis=-1)
        assert length.std() < 1e-6, (clip.names[j], length.std())
    p = pts(name)
    thigh = np.linalg.norm(p["l_knee"] - p["l_hip"], axis=-1)
    assert thigh.std() < 1e-6
    assert 0.3 < thigh.mean() < 0.55  # metres: the unit is right even for clips that never stand


@pytest.mark.parametrize("name", DEV_CLIPS)
def test_dev_clip_stands_human_sized_at_its_most_upright_frame(mocap_dev, name):
    if name in NEVER_STANDS:
        pytest.skip(f"{name} never stands upright (see ../shared/mocap/README.md)")
    p = pts(name)
    floor = np.minimum(p["l_toe"][:, 1], p["r_toe"][:, 1])
    head = p["head"][:, 1] - floor
    f = int(np.argmax(head))
    assert 0.8 < p["pelvis"][f, 1] - floor[f] < 1.1
    assert 1.2 < head[f] < 1.8


@pytest.mark.parametrize("name", DEV_CLIPS)
def test_dev_clip_lowest_pelvis_and_knee_match_the_readme(mocap_dev, name):
    p = pts(name)
    first = 1 if name in CMU_MB_TPOSE else 0
    pelvis = p["pelvis"][first:, 1].min() * 100
    knee = np.minimum(p["l_knee"][first:, 1], p["r_knee"][first:, 1]).min() * 100
    exp_pelvis, exp_knee = README_MIN_PELVIS_KNEE_CM[name]
    assert pelvis == pytest.approx(exp_pelvis, abs=1.0)
    assert knee == pytest.approx(exp_knee, abs=1.0)


@pytest.mark.parametrize("name", DEV_CLIPS)
def test_dev_clip_left_and_right_are_consistent(mocap_dev, name):
    """Facing from the hips ((l_hip - r_hip) x up) agrees with where the toes point,
    and the shoulders' left-right axis agrees with the hips', in upright frames."""
    p = pts(name)
    up = np.array([0.0, 1.0, 0.0])
    across = p["l_hip"] - p["r_hip"]
    facing = np.cross(across, up)
    toes = (p["l_toe"] - p["l_ankle"]) + (p["r_toe"] - p["r_ankle"])
    trunk = p["neck"] - p["pelvis"]
    upright = trunk[:, 1] > 0.8 * np.linalg.norm(trunk, axis=-1)
    if upright.sum() < 5:
        pytest.skip(f"{name} has fewer than 5 upright frames")
    agree = np.sum(facing * toes * [1, 0, 1], axis=-1) > 0
    assert agree[upright].mean() > 0.9
    shoulders = p["l_shoulder"] - p["r_shoulder"]
    assert (np.sum(shoulders * across, axis=-1)[upright] > 0).mean() > 0.99


def test_bandai_walk_faces_and_walks_towards_plus_z_with_left_at_plus_x(mocap_dev):
    p = pts("bandai1_walk_normal_001.bvh")
    across = p["l_hip"] - p["r_hip"]
    facing = np.cross(across, [0.0, 1.0, 0.0])
    facing /= np.linalg.norm(facing, axis=-1, keepdims=True)
    assert facing.mean(axis=0) @ [0, 0, 1] > 0.9
    assert across.mean(axis=0)[0] > 0.1  # left hip at +X
    travel = p["pelvis"][-1] - p["pelvis"][0]
    assert travel[2] > 7.0 and abs(travel[0]) < 0.5  # about 8 m along +Z
    assert facing.mean(axis=0) @ (travel / np.linalg.norm(travel)) > 0.9


def test_tips_per_scheme_on_the_real_clips(mocap_dev):
    for name, has_head_top, hand_range in [
        ("accad_male1_a7_crouch.bvh", True, (0.15, 0.22)),  # hand tip End Site
        ("cmu_01_01.bvh", True, (0.03, 0.06)),  # LFingers, the CMU knuckles
        ("cmu_131_01.bvh", True, (0.03, 0.06)),
        ("bandai1_bow_normal_001.bvh", False, None),  # round-number placeholder End Sites
        ("bandai1_walk_normal_001.bvh", False, None),
        ("avatargovr_locomotion_squat_vr_mid.bvh", False, None),  # all End Sites are zero
    ]:
        clip, jm, world_rot, pos = dev(name)
        tips = tip_positions(clip, jm, world_rot, pos)
        assert (jm.head_top is not None) == has_head_top, name
        if has_head_top:
            above = np.linalg.norm(tips["head_top"] - pos[:, jm.points["head"]], axis=-1)
            assert 0.08 < above.min() and above.max() < 0.2, name
        if hand_range is None:
            assert jm.hand_tip == {"l": None, "r": None}, name
            continue
        for s in "lr":
            reach = np.linalg.norm(tips[f"{s}_hand_tip"] - pos[:, jm.points[f"{s}_wrist"]], axis=-1)
            assert hand_range[0] < reach.min() and reach.max() < hand_range[1], (name, s)
