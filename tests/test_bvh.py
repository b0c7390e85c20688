"""BVH reader: parsing, errors, unit detection and forward kinematics.

Synthetic files are written here; the real clips in ../shared/mocap/dev are
used through the ``mocap_dev`` fixture, which skips when they are absent.
"""

from __future__ import annotations

import re
import time
from functools import cache
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from avatar_server.errors import BvhError, InputError
from avatar_server.mocap.bvh import (
    UNIT_CANDIDATES,
    BvhClip,
    bvh_forward_kinematics,
    detect_scale_to_m,
    end_site_positions,
    load_bvh,
    parse_bvh,
)
from avatar_server.transforms import euler_from_matrix, matrix_from_rotvec

DEV = Path(__file__).resolve().parent.parent.parent / "shared" / "mocap" / "dev"
DEV_CLIPS = sorted(p.name for p in DEV.glob("*.bvh")) or ["<no clips>"]
CMU_UNIT = (1 / 0.45) * 2.54 / 100


# --- hand-written rotations, independent of avatar_server.transforms ----------


def rot(axis: str, deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return {
        "X": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
        "Y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
        "Z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]),
    }[axis]


def euler(order: str, degs) -> np.ndarray:
    """R = R_first @ R_second @ R_third, as BVH composes its rotation channels."""
    m = np.eye(3)
    for a, d in zip(order, degs, strict=True):
        m = m @ rot(a, d)
    return m


# --- a small synthetic figure -------------------------------------------------

# A 4-joint chain roughly the size of a person's leg plus torso, in cm:
# Hips (root) -> Spine -> Neck -> Head with a head-top End Site, and Hips -> Leg -> Foot.
FIGURE = """\
HIERARCHY
ROOT Hips
{{
  OFFSET 1 2 3
  CHANNELS 6 Xposition Yposition Zposition {root}
  JOINT Spine
  {{
    OFFSET 0 {s1} 0
    CHANNELS 3 {order}
    JOINT Neck
    {{
      OFFSET 0 {s2} {n2}
      CHANNELS 3 {order}
      JOINT Head
      {{
        OFFSET 0 {s3} 0
        CHANNELS 3 {order}
        End Site
        {{
          OFFSET 0 {s4} {n4}
        }}
      }}
    }}
  }}
  JOINT Leg
  {{
    OFFSET {l0} {l1} 0
    CHANNELS 3 {order}
    JOINT Foot
    {{
      OFFSET 0 {l2} 0
      CHANNELS 3 {order}
      End Site
      {{
        OFFSET 0 {l4} {l3}
      }}
    }}
  }}
}}
MOTION
Frames: {frames}
Frame Time: 0.0333333
{rows}
"""
N_CHANNELS = 6 + 5 * 3


def figure(rows, order="ZXY", root="Zrotation Xrotation Yrotation", unit_per_cm=1.0, frames=None) -> str:
    """BVH text of FIGURE; ``rows`` is (F, 21) motion values (positions in the file unit)."""
    rows = np.atleast_2d(rows)
    u = unit_per_cm
    lengths = {
        "s1": 40,
        "s2": 35,
        "n2": 2,
        "s3": 15,
        "s4": 20,
        "n4": 1,
        "l0": 10,
        "l1": -90,
        "l2": -85,
        "l3": 15,
        "l4": -5,
    }
    body = "\n".join(" ".join(f"{v:.12g}" for v in r) for r in rows)
    return FIGURE.format(
        order=" ".join(f"{a}rotation" for a in order),
        root=root,
        frames=len(rows) if frames is None else frames,
        rows=body,
        **{k: f"{v * u:.12g}" for k, v in lengths.items()},
    )


def zero_rows(n=1, root_pos=(0.0, 95.0, 0.0)) -> np.ndarray:
    rows = np.zeros((n, N_CHANNELS))
    rows[:, :3] = root_pos
    return rows


# --- parsing --------------------------------------------------------------------


def test_parses_structure_and_header():
    clip = parse_bvh(figure(zero_rows(3)))
    assert isinstance(clip, BvhClip)
    assert clip.names == ("Hips", "Spine", "Neck", "Head", "Leg", "Foot")
    assert clip.parents.tolist() == [-1, 0, 1, 2, 0, 4]
    assert clip.parents.dtype == np.int64
    np.testing.assert_array_equal(clip.offsets[2], [0, 35, 2])
    assert clip.channels[0] == ("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation")
    assert clip.channels[1] == ("Zrotation", "Xrotation", "Yrotation")
    assert sorted(clip.end_sites) == [3, 5]
    np.testing.assert_array_equal(clip.end_sites[3], [0, 20, 1])
    assert clip.motion.shape == (3, N_CHANNELS)
    assert (clip.n_frames, clip.n_joints) == (3, 6)
    assert clip.frame_time_s == pytest.approx(0.0333333)
    assert clip.fps == pytest.approx(30.0, rel=1e-5)
    assert clip.scale_to_m == 0.01
    assert clip.source == "<string>"
    assert clip.index("Neck") == 2


def test_index_of_unknown_joint_is_a_clear_keyerror():
    clip = parse_bvh(figure(zero_rows()), source="walk.bvh")
    with pytest.raises(KeyError, match=r"walk\.bvh.*'Elbow'.*Hips, Spine"):
        clip.index("Elbow")


def test_arrays_are_read_only():
    clip = parse_bvh(figure(zero_rows()))
    for a in (clip.motion, clip.offsets, clip.parents, clip.end_sites[3]):
        with pytest.raises(ValueError):
            a[0] = 1


def test_crlf_and_tabs_parse_the_same():
    text = figure(zero_rows(2) + np.arange(N_CHANNELS) * 0.5)
    odd = text.replace("  ", "\t").replace("Frame Time: ", "Frame Time:\t").replace("\n", "\r\n")
    a, b = parse_bvh(text), parse_bvh(odd)
    assert a.names == b.names and a.channels == b.channels
    np.testing.assert_array_equal(a.motion, b.motion)
    np.testing.assert_array_equal(a.offsets, b.offsets)
    assert b.frame_time_s == pytest.approx(0.0333333)


def test_joint_names_with_spaces_and_colons():
    text = (
        figure(zero_rows())
        .replace("ROOT Hips", "ROOT mixamorig:Hips")
        .replace("JOINT Neck", "JOINT Neck Joint 1")
    )
    clip = parse_bvh(text)
    assert clip.names[0] == "mixamorig:Hips"
    assert clip.names[2] == "Neck Joint 1"


def test_extra_rows_and_trailing_blank_lines_are_fine():
    rows = zero_rows(5) + np.arange(5)[:, None]
    text = figure(rows, frames=3) + "\n\n   \n"
    clip = parse_bvh(text)
    assert clip.n_frames == 3
    np.testing.assert_array_equal(clip.motion[:, 3], [0, 1, 2])


def test_load_bvh_reads_a_file(tmp_path):
    path = tmp_path / "fig.bvh"
    path.write_bytes(figure(zero_rows(2)).replace("\n", "\r\n").encode())
    clip = load_bvh(path)
    assert clip.source == str(path) and clip.n_frames == 2


def _break(text: str, old: str, new: str, count: int = 1) -> str:
    assert old in text, old
    return text.replace(old, new, count)


GOOD = figure(zero_rows(2))
GOOD_LINES = GOOD.splitlines()


def _last_row(old: str, new: str) -> str:
    """GOOD with ``old`` replaced by ``new`` in the last motion row only."""
    head, last = GOOD.rstrip("\n").rsplit("\n", 1)
    return head + "\n" + last.replace(old, new, 1) + "\n"


# case -> (broken text, text of the line the error must point at (None: last line), words expected)
MALFORMED = {
    "missing opening brace": (_break(GOOD, "JOINT Neck\n    {", "JOINT Neck"), "OFFSET 0 35 2", "'{'"),
    "missing closing brace": (
        _break(GOOD, "    }\n  }\n  JOINT Leg", "    }\n  JOINT Leg"),
        "MOTION",
        "'}' closing joint 'Hips'",
    ),
    "bad offset number": (_break(GOOD, "OFFSET 0 35 2", "OFFSET 0 3x5 2"), "OFFSET 0 3x5 2", "number"),
    # the missing z is noticed at the next token, on the line after the OFFSET
    "short offset": (_break(GOOD, "OFFSET 0 35 2\n", "OFFSET 0 35\n  NEXT\n"), "NEXT", "z OFFSET"),
    "unknown channel": (
        _break(GOOD, "Zposition Zrotation", "Wposition Zrotation"),
        "Wposition",
        "channel names",
    ),
    "channel count mismatch": (
        _break(GOOD, "CHANNELS 6", "CHANNELS 5"),
        "CHANNELS 5",
        "OFFSET, CHANNELS, JOINT",
    ),
    "bad motion number": (_last_row(" 95 ", " 9..5 "), "9..5", "number in frame 1"),
    "wrong channel count in a row": (
        _last_row(" 95 ", " 95 0 "),
        None,
        f"{N_CHANNELS} channel values in frame 1, got {N_CHANNELS + 1}",
    ),
    "fewer rows than Frames": (_break(GOOD, "Frames: 2", "Frames: 3"), None, "3 frame rows"),
    "nan value": (_last_row(" 95 ", " nan "), "nan", "finite number in frame 1"),
    "no MOTION section": (GOOD.split("MOTION")[0], None, "MOTION"),
    "zero frames": (_break(GOOD, "Frames: 2", "Frames: 0"), "Frames:", "at least one frame"),
    "frames not an integer": (_break(GOOD, "Frames: 2", "Frames: two"), "Frames:", "integer"),
    "missing frame time": (_break(GOOD, "Frame Time: 0.0333333\n", ""), "0 95 0 0", "Frame Time"),
    "negative frame time": (
        _break(GOOD, "Frame Time: 0.0333333", "Frame Time: -1"),
        "Frame Time",
        "positive",
    ),
    "no HIERARCHY": (_break(GOOD, "HIERARCHY", "HIERARCH"), "HIERARCH", "'HIERARCHY'"),
    "duplicate joint": (
        _break(GOOD, "JOINT Leg", "JOINT Spine"),
        "JOINT Spine\n  {\n    OFFSET 10",
        "already used",
    ),
    "End without Site": (_break(GOOD, "End Site", "End Sight"), "End Sight", "End Site"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_files_raise_bvherror_with_source_and_line(case):
    text, snippet, expected = MALFORMED[case]
    if snippet is None:
        line = len(text.rstrip("\n").splitlines())
    else:
        pos = text.index(snippet)
        line = text.count("\n", 0, pos) + 1
    with pytest.raises(BvhError) as info:
        parse_bvh(text, source="bad.bvh", scale_to_m=0.01)
    msg = str(info.value)
    assert msg.startswith(f"bad.bvh:{line}: "), msg
    assert "expected" in msg and expected in msg, msg
    assert isinstance(info.value, InputError) and isinstance(info.value, ValueError)


@settings(max_examples=150, deadline=None)
@given(st.data())
def test_any_corruption_parses_or_raises_bvherror(data):
    """Deleting, duplicating or garbling a line never escapes as anything but BvhError."""
    lines = GOOD.splitlines()
    i = data.draw(st.integers(0, len(lines) - 1))
    action = data.draw(st.sampled_from(["delete", "duplicate", "garble", "truncate"]))
    if action == "delete":
        del lines[i]
    elif action == "duplicate":
        lines.insert(i, lines[i])
    elif action == "garble":
        lines[i] = data.draw(st.text(alphabet=" {}\t0123456789.-eEnaXYZ:", max_size=20))
    else:
        cut = data.draw(st.integers(0, len(lines[i])))
        lines = lines[:i] + [lines[i][:cut]]
    try:
        clip = parse_bvh("\n".join(lines), scale_to_m=0.01)
    except BvhError as e:
        assert re.match(r"<string>:\d+: .*expected", str(e)), str(e)
    else:
        assert clip.motion.shape == (clip.n_frames, sum(map(len, clip.channels)))


# --- units ----------------------------------------------------------------------


@pytest.mark.parametrize("unit", sorted(UNIT_CANDIDATES))
def test_unit_detection_picks_the_unit_that_makes_a_person(unit):
    per_m = 1.0 / UNIT_CANDIDATES[unit]
    rows = zero_rows(2, root_pos=(0.0, 0.95 * per_m, 0.0))
    clip = parse_bvh(figure(rows, unit_per_cm=per_m / 100.0))
    assert clip.scale_to_m == UNIT_CANDIDATES[unit]
    assert detect_scale_to_m(clip) == UNIT_CANDIDATES[unit]
    _, pos = bvh_forward_kinematics(clip)
    # Same figure in every unit: the head is 0.95 + 0.4 + 0.35 + 0.15 m up.
    assert pos[0, 3, 1] == pytest.approx(1.85)


def test_cm_and_m_give_the_same_metres():
    cm = parse_bvh(figure(zero_rows(1, (10, 95, -20))))
    m = parse_bvh(figure(zero_rows(1, (0.1, 0.95, -0.2)), unit_per_cm=0.01))
    assert (cm.scale_to_m, m.scale_to_m) == (0.01, 1.0)
    np.testing.assert_allclose(bvh_forward_kinematics(cm)[1], bvh_forward_kinematics(m)[1], atol=1e-12)


def test_explicit_scale_wins_and_implausible_sizes_ask_for_it():
    text = figure(zero_rows(), unit_per_cm=1000.0)  # a 20 m "person" in cm, or 0.2 km...
    with pytest.raises(BvhError, match="pass scale_to_m"):
        parse_bvh(text, source="giant.bvh")
    assert parse_bvh(text, scale_to_m=0.001).scale_to_m == 0.001
    with pytest.raises(BvhError, match="scale_to_m"):
        parse_bvh(text, scale_to_m=-1.0)


def test_moving_joint_under_a_static_root_is_not_counted_as_a_bone():
    """Bandai style: a static joint_Root whose child Hips holds the world translation,
    with an OFFSET that is a world position metres away from the origin."""
    body = figure(zero_rows(2)).split("MOTION")[0]
    body = body.replace(
        "ROOT Hips\n{\n  OFFSET 1 2 3",
        "ROOT joint_Root\n{\n  OFFSET 0 0 0\n"
        "  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n"
        "  JOINT Hips\n  {\n  OFFSET 400 95 -900",
    )
    body = body.rstrip().rstrip("}") + "}\n}\n"
    rows = np.zeros((2, 6 + N_CHANNELS))
    rows[:, 6:9] = [[400, 95, -900], [420, 95, -800]]
    text = (
        body + "MOTION\nFrames: 2\nFrame Time: 0.0333333\n" + "\n".join(" ".join(map(str, r)) for r in rows)
    )
    clip = parse_bvh(text)
    assert clip.names[:2] == ("joint_Root", "Hips")
    assert clip.scale_to_m == 0.01


# --- forward kinematics ---------------------------------------------------------


def expected_chain(rows: np.ndarray, order: str, root_order: str, scale: float):
    """Hand-computed world positions of Hips, Spine, Neck, Head, head top (metres)."""
    out = []
    for r in rows:
        angles = r[3:].reshape(-1, 3)
        rr = euler(root_order, angles[0])
        p = r[:3] * scale
        pts = [p]
        rw = rr
        for k, off in enumerate(([0, 40, 0], [0, 35, 2], [0, 15, 0])):
            p = p + rw @ (np.array(off) * scale)
            rw = rw @ euler(order, angles[1 + k])
            pts.append(p)
        pts.append(p + rw @ (np.array([0, 20, 1]) * scale))
        out.append(pts)
    return np.array(out)


@settings(max_examples=40, deadline=None)
@given(
    st.lists(st.floats(-180, 180, allow_nan=False), min_size=N_CHANNELS - 3, max_size=N_CHANNELS - 3),
    st.sampled_from(["ZXY", "XYZ", "ZYX", "YXZ", "YZX", "XZY"]),
)
def test_fk_matches_a_hand_computed_chain(angles, order):
    row = np.concatenate([[12.0, 95.0, -7.0], angles])
    clip = parse_bvh(figure(row, order=order))
    world_rot, world_pos = bvh_forward_kinematics(clip)
    exp = expected_chain(row[None], order, "ZXY", 0.01)
    np.testing.assert_allclose(world_pos[0, :4], exp[0, :4], atol=1e-12)
    tops = end_site_positions(clip, world_rot, world_pos)
    np.testing.assert_allclose(tops[3][0], exp[0, 4], atol=1e-12)
    r = world_rot[0, 3]
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)


@pytest.mark.parametrize("order_b", ["XYZ", "YZX", "ZYX", "XZY", "YXZ"])
def test_two_channel_orders_give_the_same_pose(order_b):
    """The same rotations written as ZXY and as another order give the same positions."""
    rng = np.random.default_rng(7)
    mats = matrix_from_rotvec(rng.normal(size=(4, 6, 3)))  # 4 frames, 6 joints
    rows_a = zero_rows(4, (5.0, 90.0, 3.0))
    rows_b = rows_a.copy()
    for j in range(6):
        cols = slice(3 + 3 * j, 6 + 3 * j)
        rows_a[:, cols] = np.degrees(euler_from_matrix(mats[:, j], "ZXY"))
        rows_b[:, cols] = np.degrees(euler_from_matrix(mats[:, j], order_b))
    a = parse_bvh(figure(rows_a, order="ZXY"))
    b = parse_bvh(figure(rows_b, order=order_b, root=" ".join(f"{c}rotation" for c in order_b)))
    ra, pa = bvh_forward_kinematics(a)
    rb, pb = bvh_forward_kinematics(b)
    np.testing.assert_allclose(pa, pb, atol=1e-10)
    np.testing.assert_allclose(ra, rb, atol=1e-10)
    assert not np.allclose(pa[0], pa[1])  # the frames really differ


def test_position_channels_replace_the_offset():
    """ACCAD style: a root OFFSET that the absolute root positions already contain;
    Bandai style: a child joint whose position channels equal (here: differ from) its OFFSET."""
    text = figure(zero_rows(1, (30.0, 100.0, -40.0)))
    clip = parse_bvh(text)
    _, pos = bvh_forward_kinematics(clip)
    np.testing.assert_allclose(pos[0, 0], [0.30, 1.00, -0.40])  # not + OFFSET (1, 2, 3) cm
    np.testing.assert_allclose(pos[0, 1], [0.30, 1.40, -0.40])

    six = text.replace(
        "CHANNELS 3 Zrotation Xrotation Yrotation\n    JOINT Neck",
        "CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n    JOINT Neck",
    )
    rows = np.zeros((1, N_CHANNELS + 3))
    rows[0, :3] = (30.0, 100.0, -40.0)
    rows[0, 6:9] = (0.0, 50.0, 5.0)  # Spine at 50 cm up and 5 cm forward instead of its 40 cm OFFSET
    six = six.split("MOTION")[0] + "MOTION\nFrames: 1\nFrame Time: 0.0333333\n" + " ".join(map(str, rows[0]))
    _, pos6 = bvh_forward_kinematics(parse_bvh(six))
    np.testing.assert_allclose(pos6[0, 1], [0.30, 1.50, -0.35])


def test_partial_position_channels_keep_the_other_offset_components():
    text = figure(zero_rows(1, (30.0, 100.0, -40.0)))
    text = text.replace("CHANNELS 6 Xposition Yposition Zposition", "CHANNELS 4 Yposition")
    text = (
        text.split("MOTION")[0]
        + "MOTION\nFrames: 1\nFrame Time: 0.0333333\n"
        + " ".join(["100"] + ["0"] * (N_CHANNELS - 3))
    )
    _, pos = bvh_forward_kinematics(parse_bvh(text))
    np.testing.assert_allclose(pos[0, 0], [0.01, 1.00, 0.03])  # x and z from OFFSET (1, 2, 3) cm


def test_root_rotation_turns_the_whole_figure():
    row = zero_rows(1)[0]
    row[4] = 90.0  # Xrotation of the root: +Y (up) goes to +Z
    _, pos = bvh_forward_kinematics(parse_bvh(figure(row)))
    np.testing.assert_allclose(pos[0, 1] - pos[0, 0], [0.0, 0.0, 0.40], atol=1e-12)


def test_frame_selection():
    rows = zero_rows(6) + np.arange(6)[:, None]
    clip = parse_bvh(figure(rows))
    _, all_pos = bvh_forward_kinematics(clip)
    assert all_pos.shape == (6, 6, 3)
    _, some = bvh_forward_kinematics(clip, slice(1, 5, 2))
    np.testing.assert_allclose(some, all_pos[1:5:2])
    _, picked = bvh_forward_kinematics(clip, np.array([5, 0]))
    np.testing.assert_allclose(picked, all_pos[[5, 0]])
    rot1, one = bvh_forward_kinematics(clip, 3)
    assert one.shape == (1, 6, 3) and rot1.shape == (1, 6, 3, 3)
    np.testing.assert_allclose(one[0], all_pos[3])


# --- the real clips ---------------------------------------------------------------


@cache
def dev_clip(name: str) -> BvhClip:
    return load_bvh(DEV / name)


def expected_unit(name: str) -> float:
    return CMU_UNIT if name.startswith("cmu_") else 0.01


def expected_fps(name: str) -> float:
    if name.startswith("avatargovr_"):
        return 72.0
    if name in ("cmu_01_01.bvh", "cmu_131_01.bvh", "cmu_131_03.bvh"):
        return 120.0
    return 30.0


def test_all_dev_clips_are_present(mocap_dev):
    names = {p.name for p in mocap_dev.glob("*.bvh")}
    assert len(names) == 33
    assert {n.split("_")[0] for n in names} == {"accad", "avatargovr", "bandai1", "bandai2", "cmu"}


@pytest.mark.parametrize("name", DEV_CLIPS)
def test_dev_clip_loads_with_its_frame_count_rate_and_unit(mocap_dev, name):
    path = mocap_dev / name
    clip = dev_clip(name)
    header = re.search(r"Frames:\s*(\d+)", path.read_text())
    assert clip.n_frames == int(header.group(1))
    assert clip.motion.shape == (clip.n_frames, sum(len(c) for c in clip.channels))
    assert clip.fps == pytest.approx(expected_fps(name), rel=1e-3)
    assert clip.scale_to_m == pytest.approx(expected_unit(name), rel=1e-6)
    assert np.isfinite(clip.motion).all()


def test_biggest_clip_loads_and_runs_fk_fast(mocap_dev):
    t0 = time.perf_counter()
    clip = load_bvh(mocap_dev / "avatargovr_locomotion_squat_vr_mid.bvh")
    world_rot, world_pos = bvh_forward_kinematics(clip)
    elapsed = time.perf_counter() - t0
    assert world_pos.shape == (5914, 23, 3) and world_rot.shape == (5914, 23, 3, 3)
    assert elapsed < 2.0, f"load + FK took {elapsed:.2f} s"


def test_cmu_units_are_cmus_own_factor(mocap_dev):
    assert dev_clip("cmu_131_01.bvh").scale_to_m == pytest.approx(0.056444, rel=1e-5)


def test_accad_root_offset_is_not_added_to_its_absolute_position(mocap_dev):
    clip = dev_clip("accad_male1_a7_crouch.bvh")
    assert clip.offsets[0] == pytest.approx([-6.50035, 106.728, -6.46591])
    _, pos = bvh_forward_kinematics(clip, slice(0, 1))
    np.testing.assert_allclose(pos[0, 0], clip.motion[0, :3] * 0.01)
    assert 0.95 < pos[0, 0, 1] < 1.15  # not ~2.1 m


def test_male1_accad_files_are_crlf_and_parse(mocap_dev):
    raw = (mocap_dev / "accad_male1_a7_crouch.bvh").read_bytes()
    assert b"\r\n" in raw and b"Frame Time:\t" in raw
    assert dev_clip("accad_male1_a7_crouch.bvh").n_frames == 180


def test_cmu_motionbuilder_frame0_is_a_tpose(mocap_dev):
    clip = dev_clip("cmu_01_01.bvh")
    _, pos = bvh_forward_kinematics(clip, slice(0, 1))
    arm = pos[0, clip.index("LeftHand")] - pos[0, clip.index("LeftArm")]
    assert np.linalg.norm(arm) > 0.4
    assert abs(arm[1]) / np.linalg.norm(arm) < np.sin(np.radians(10))  # within 10 degrees of level
