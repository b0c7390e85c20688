"""The offline chain a user runs: convert a clip, solve the recording, write BVH,
and read that BVH back with our reader and with an independent BVH library."""

from __future__ import annotations

import json

import numpy as np
import pytest

from avatar_server.cli import main
from avatar_server.mocap.bvh import bvh_forward_kinematics, load_bvh
from avatar_server.offline import bundled_recordings_dir, solve_recording

BUNDLED = sorted(bundled_recordings_dir().glob("*.avrec"))


def test_the_bundled_recordings_exist():
    assert {p.name for p in BUNDLED} >= {"cmu_131_01_walk_kneel.avrec", "cmu_139_16_get_up.avrec",
                                         "cmu_75_17_sit.avrec"}


@pytest.mark.parametrize("solver", ["paper", "natural"])
def test_solve_out_writes_the_solved_motion_as_bvh(tmp_path, solver):
    rec = bundled_recordings_dir() / "cmu_75_17_sit.avrec"
    out = tmp_path / "solved.bvh"
    assert main(["solve", str(rec), "--solver", solver, "--out", str(out)]) == 0
    result = solve_recording(rec, solver)
    _, want = result.pose.world(result.skeleton)
    clip = load_bvh(out, scale_to_m=1.0)
    assert clip.n_frames == len(result.pose)
    assert clip.frame_time_s == pytest.approx(result.frame_time_s)
    _, got = bvh_forward_kinematics(clip)
    order = [clip.index(n) for n in result.skeleton.names]
    assert np.abs(got[:, order] - want).max() < 1e-4
    # an independent reader (bvhio, as 3D tools read BVH) agrees
    bvhio = pytest.importorskip("bvhio")
    root = bvhio.readAsHierarchy(str(out))
    for frame in (0, clip.n_frames // 2, clip.n_frames - 1):
        root.loadPose(frame)
        for joint, _, _ in root.layout():
            j = result.skeleton.index(joint.Name)
            assert np.linalg.norm(np.array(joint.PositionWorld) - want[frame, j]) < 1e-4


def test_demo_prints_a_summary_per_joint(capsys):
    assert main(["demo"]) == 0
    out = capsys.readouterr().out
    assert "humanoid_root" in out and "skullbase" in out and "r_carpal_distal_interphalangeal_5" in out
    assert "ms per frame" in out


def test_convert_then_solve_a_clip(tmp_path, mocap_dev):
    rec = tmp_path / "walk.avrec"
    assert main(["convert", str(mocap_dev / "bandai1_walk_normal_001.bvh"), str(rec)]) == 0
    assert main(["solve", str(rec), "--out", str(tmp_path / "walk.bvh")]) == 0
    assert load_bvh(tmp_path / "walk.bvh", scale_to_m=1.0).n_frames == 195


def test_evaluate_json_has_the_documented_fields(mocap_dev, capsys):
    assert main(["evaluate", str(mocap_dev / "bandai2_raise-up-left-hand_active_001.bvh"), "--solver", "paper",
                 "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    for key in ("mpjpe_cm", "groups_cm", "rotation_error_deg", "jitter_solved_m_s3", "jitter_true_m_s3",
                "foot_skating_cm_s", "solve_ms_per_frame"):
        assert key in report
    assert set(report["groups_cm"]) >= {"head_neck", "spine", "shoulders", "elbows", "wrists", "hips", "knees",
                                        "ankles", "toes"}
    assert report["groups_cm"]["wrists"] < 0.5


@pytest.mark.parametrize("content, what", [
    ("HIERARCHY\nROOT Hips\n{\n OFFSET 0 0 0\n", "malformed BVH"),
    ("t_s,role,px,py,pz,qw,qx,qy,qz\n0,head,nan,0,0,1,0,0,0\n", "NaN in a CSV"),
])
def test_bad_input_is_a_message_and_an_exit_code_not_a_traceback(tmp_path, capsys, content, what):
    path = tmp_path / ("bad.bvh" if "HIERARCHY" in content else "bad.csv")
    path.write_text(content)
    code = main(["convert", str(path), str(tmp_path / "out.avrec")])
    err = capsys.readouterr().err
    assert code != 0, what
    assert err.startswith("avatar-server: error:") and "Traceback" not in err


def test_a_missing_sensor_is_a_clear_error(tmp_path, capsys):
    path = tmp_path / "three.csv"
    rows = ["t_s,role,px,py,pz,qw,qx,qy,qz"]
    for i in range(5):
        for role in ("head", "pelvis", "left_hand"):
            rows.append(f"{i / 60},{role},0,1,0,1,0,0,0")
    path.write_text("\n".join(rows) + "\n")
    assert main(["convert", str(path), str(tmp_path / "three.avrec")]) == 0
    code = main(["solve", str(tmp_path / "three.avrec")])
    err = capsys.readouterr().err
    assert code != 0 and "right_hand" in err


def test_evaluate_plot_writes_png(tmp_path, mocap_dev, capsys):
    pytest.importorskip("matplotlib")
    clip = mocap_dev / "bandai2_raise-up-left-hand_active_001.bvh"
    assert main(["evaluate", str(clip), "--plot", str(tmp_path)]) == 0
    pngs = list(tmp_path.glob("*.png"))
    assert pngs and pngs[0].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
