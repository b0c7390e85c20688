"""Evaluation metrics on hand-computable cases, reports, tables and the error plot."""

from __future__ import annotations

import json
import math
import sys
import warnings

import numpy as np
import pytest

from avatar_server.errors import UsageError
from avatar_server.evaluation import (
    EvaluationReport,
    bone_direction_error_deg,
    excluded_frames,
    foot_contact_mask,
    foot_skating_cm_s,
    group_errors_cm,
    jitter_m_s3,
    mpjpe_cm,
    plot_point_errors,
    point_errors_m,
    rotation_error_deg,
    summary_table,
)
from avatar_server.transforms import matrix_from_quat, matrix_from_rotvec

RNG = np.random.default_rng(11)


def cloud(n_frames=50, n_points=6):
    return RNG.normal(size=(n_frames, n_points, 3))


# --- position errors ---------------------------------------------------------------


def test_constant_offset_gives_exactly_that_mpjpe():
    true = cloud()
    pred = true + np.array([0.03, 0.0, -0.04])  # 5 cm
    np.testing.assert_allclose(point_errors_m(pred, true), 0.05, atol=1e-12)
    assert mpjpe_cm(pred, true) == pytest.approx(5.0, abs=1e-9)


def test_mpjpe_is_mean_over_frames_of_mean_over_points_and_selects_points():
    true = np.zeros((2, 3, 3))
    pred = true.copy()
    pred[0, 0, 0] = 0.06  # frame 0: errors 6, 0, 0 cm -> mean 2
    pred[1, :, 1] = 0.01  # frame 1: 1, 1, 1 cm -> mean 1
    assert mpjpe_cm(pred, true) == pytest.approx(1.5)
    assert mpjpe_cm(pred, true, points=[0]) == pytest.approx(3.5)
    assert mpjpe_cm(pred, true, points=[1, 2]) == pytest.approx(0.5)


def test_group_errors_keep_group_order():
    true = np.zeros((4, 4, 3))
    pred = true.copy()
    pred[..., 2] = [0.01, 0.02, 0.03, 0.04]
    groups = {"legs": [2, 3], "arms": [0], "all": [0, 1, 2, 3]}
    out = group_errors_cm(pred, true, groups)
    assert list(out) == ["legs", "arms", "all"]
    assert out == pytest.approx({"legs": 3.5, "arms": 1.0, "all": 2.5})


def test_nan_frames_are_excluded_and_counted_not_propagated():
    true = cloud(10, 4)
    pred = true + np.array([0.0, 0.02, 0.0])
    pred[3, 1] = np.nan  # one missing point in frame 3
    true[7] = np.nan  # a whole frame missing in the ground truth
    err = point_errors_m(pred, true)
    assert np.isnan(err[3, 1]) and np.isnan(err[7]).all() and np.isfinite(err[3, 0])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "mean of empty slice" or "invalid value" warnings
        value = mpjpe_cm(pred, true)
        assert excluded_frames(pred, true) == 2
    frame_means = np.delete(np.where(np.isfinite(err), err, 0).mean(axis=1), [3, 7])
    assert value == pytest.approx(100 * frame_means.mean())
    assert excluded_frames(pred, true) == 2
    assert excluded_frames(pred, true, points=[0]) == 1  # only frame 7 misses point 0
    assert mpjpe_cm(pred, true, points=[0]) == pytest.approx(2.0)
    assert math.isnan(mpjpe_cm(np.full((2, 1, 3), np.nan), np.zeros((2, 1, 3))))


def test_shape_mismatch_raises():
    with pytest.raises(ValueError):
        mpjpe_cm(np.zeros((3, 2, 3)), np.zeros((3, 3, 3)))
    with pytest.raises(ValueError):
        point_errors_m(np.zeros((3, 2)), np.zeros((3, 2)))


# --- jitter ---------------------------------------------------------------------------


def test_cubic_trajectory_gives_its_third_derivative():
    dt = 0.01
    t = np.arange(100) * dt
    # x = 2 t^3 - t^2 + 3 -> x''' = 12; y = -0.5 t^3 -> y''' = -3; z linear
    pos = np.stack([2 * t**3 - t**2 + 3, -0.5 * t**3, 0.7 * t], axis=-1)
    assert jitter_m_s3(pos, dt) == pytest.approx(math.hypot(12, 3), rel=1e-6)
    two = np.stack([pos, pos * 2], axis=1)  # second point: x''' = 24, y''' = -6
    assert jitter_m_s3(two, dt) == pytest.approx(1.5 * math.hypot(12, 3), rel=1e-6)


def test_jitter_of_a_straight_line_is_zero_and_nan_windows_are_skipped():
    dt = 1 / 60
    t = np.arange(30) * dt
    pos = np.stack([t, 0 * t, -t], axis=-1)[:, None, :]
    assert jitter_m_s3(pos, dt) == pytest.approx(0.0, abs=1e-6)
    pos[10] = np.nan
    assert jitter_m_s3(pos, dt) == pytest.approx(0.0, abs=1e-6)
    assert math.isnan(jitter_m_s3(pos[:3], dt))
    with pytest.raises(ValueError):
        jitter_m_s3(pos, 0.0)


# --- feet -------------------------------------------------------------------------------


def feet_scene(n_frames=60, dt=0.01):
    """True feet: left planted on y=0 throughout, right lifted 20 cm on frames 20..39."""
    true = np.zeros((n_frames, 2, 3))
    true[:, 0] = [0.1, 0.03, 0.2]
    true[:, 1] = [-0.1, 0.03, 0.2]
    true[20:40, 1, 1] = 0.23
    return true, dt


def test_foot_contact_needs_low_and_slow():
    true, dt = feet_scene()
    mask = foot_contact_mask(true, dt, floor_y_m=0.0)
    assert mask.shape == (60, 2)
    assert mask[:, 0].all()
    # right foot: lifted frames are out; the step up/down frames are fast (0.2 m / 0.02 s) and out
    assert not mask[19:41, 1].any()
    assert mask[:18, 1].all() and mask[42:, 1].all()
    # a floor higher up makes the lifted foot "low"; a sliding foot is not planted
    assert foot_contact_mask(true, dt, floor_y_m=0.2)[25:35, 1].all()
    sliding = true.copy()
    sliding[:, 0, 0] += 0.3 * np.arange(60) * dt
    assert not foot_contact_mask(sliding, dt, floor_y_m=0.0)[:, 0].any()
    assert foot_contact_mask(sliding, dt, floor_y_m=0.0, speed_tol_m_s=0.5)[:, 0].all()
    missing = true.copy()
    missing[5, 0] = np.nan
    assert not foot_contact_mask(missing, dt, 0.0)[5, 0]


def test_foot_sliding_at_0_3_m_s_on_contact_frames_gives_30_cm_s():
    true, dt = feet_scene()
    mask = foot_contact_mask(true, dt, floor_y_m=0.0)
    pred = true.copy()
    t = np.arange(60) * dt
    # solved left foot slides at 0.3 m/s diagonally in x-z (and bobs in y, which does not count)
    pred[:, 0, 0] += 0.3 * t * 0.6
    pred[:, 0, 2] += 0.3 * t * 0.8
    pred[:, 0, 1] += 0.05 * np.sin(t * 20)
    left_only = mask.copy()
    left_only[:, 1] = False
    assert foot_skating_cm_s(pred, left_only, dt) == pytest.approx(30.0, rel=1e-9)
    # with the (still) right foot's contact frames too, the mean is over both feet's contact frames
    n_l, n_r = mask[:, 0].sum(), mask[:, 1].sum()
    assert foot_skating_cm_s(pred, mask, dt) == pytest.approx(30.0 * n_l / (n_l + n_r))
    assert foot_skating_cm_s(true, mask, dt) == pytest.approx(0.0, abs=1e-9)
    assert math.isnan(foot_skating_cm_s(pred, np.zeros_like(mask), dt))
    with pytest.raises(ValueError):
        foot_skating_cm_s(pred, mask[:10], dt)


# --- angles -------------------------------------------------------------------------------


def test_bone_direction_error():
    true = np.array([[[0, 0, 0], [0, 1, 0], [0, 2, 0]]], dtype=float)
    pred = np.array([[[0, 0, 0], [0, 2, 0], [1, 2, 0]]], dtype=float)  # bone 0 same, bone 1 turned 90 deg
    assert bone_direction_error_deg(pred, true, [(0, 1)]) == pytest.approx(0.0)
    assert bone_direction_error_deg(pred, true, [(1, 2)]) == pytest.approx(90.0)
    assert bone_direction_error_deg(pred, true, [(0, 1), (1, 2)]) == pytest.approx(45.0)
    pred2 = pred.copy()
    pred2[0, 2] = [0, 1, 0]  # opposite direction
    assert bone_direction_error_deg(pred2, true, [(1, 2)]) == pytest.approx(180.0)
    assert math.isnan(bone_direction_error_deg(pred, true, [(0, 0)]))  # zero-length bone skipped


def test_rotation_error_is_the_geodesic_angle():
    true = matrix_from_quat(RNG.normal(size=(20, 5, 4)))
    angles = np.radians(np.linspace(0.0, 179.0, 100)).reshape(20, 5)
    axes = RNG.normal(size=(20, 5, 3))
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    delta = matrix_from_rotvec(axes * angles[..., None])
    pred = true @ delta
    assert rotation_error_deg(pred, true) == pytest.approx(np.degrees(angles).mean(), abs=1e-9)
    assert rotation_error_deg(true, true) == pytest.approx(0.0, abs=1e-9)
    tiny = matrix_from_rotvec(np.array([1e-7, 0, 0]))
    assert rotation_error_deg(tiny, np.eye(3)) == pytest.approx(np.degrees(1e-7), rel=1e-6)
    pred[0, 0] = np.nan
    assert np.isfinite(rotation_error_deg(pred, true))


# --- reports --------------------------------------------------------------------------------


def report(clip="walk", solver="analytic", mpjpe=3.0, **kw):
    return EvaluationReport(
        clip=clip,
        solver=solver,
        frames=600,
        fps=60.0,
        mpjpe_cm=mpjpe,
        groups_cm={"arms": mpjpe + 1.0, "legs": mpjpe - 1.0},
        rotation_error_deg=np.float64(12.5),
        jitter_solved_m_s3=40.0,
        jitter_true_m_s3=30.0,
        foot_skating_cm_s=2.25,
        solve_ms_per_frame=0.4,
        **kw,
    )


def test_report_to_json_dict_is_plain_and_round_trips():
    rep = report(frames_excluded=3, extra={"reach_fraction": np.float32(0.5)})
    data = rep.to_json_dict()
    text = json.dumps(data, allow_nan=False)  # NaN (not measured) became null
    assert data["bone_direction_error_deg"] is None
    assert type(data["rotation_error_deg"]) is float and data["groups_cm"] == {"arms": 4.0, "legs": 2.0}
    back = EvaluationReport.from_json_dict(json.loads(text))
    assert back.to_json_dict() == data
    assert math.isnan(back.bone_direction_error_deg)
    with pytest.raises(ValueError):
        EvaluationReport.from_json_dict({**data, "bogus": 1})


def test_format_table_lists_groups():
    text = report().format_table()
    assert text.splitlines()[0].startswith("walk / analytic: 600 frames at 60.0 fps")
    assert "MPJPE" in text and "3.00 cm" in text
    assert any(ln.split()[:2] == ["arms", "4.00"] for ln in text.splitlines())
    assert "bone direction error" in text and " - deg" in text  # not measured


def test_summary_table_aligns_rows_and_adds_a_mean_row():
    reps = [report("walk", mpjpe=3.0), report("jump", mpjpe=5.0), report("crouch", mpjpe=4.0)]
    reps[2].groups_cm.pop("legs")
    text = summary_table(reps, ["arms", "legs"])
    lines = text.splitlines()
    assert lines[0].split() == ["clip", "/", "solver", "MPJPE", "arms", "legs"]
    assert len({len(ln) for ln in lines[:-1]}) == 1  # aligned
    assert lines[2].split() == ["walk", "/", "analytic", "3.00", "4.00", "2.00"]
    assert lines[4].split() == ["crouch", "/", "analytic", "4.00", "5.00", "-"]
    mean = [ln for ln in lines if ln.startswith("mean")]
    assert mean == [ln for ln in lines if ln.split()[0] == "mean"]
    assert mean[0].split() == ["mean", "4.00", "5.00", "3.00"]


def test_summary_table_gives_a_mean_per_solver():
    reps = [report("walk", "a", 3.0), report("walk", "b", 6.0), report("jump", "a", 5.0)]
    lines = summary_table(reps, ["arms"]).splitlines()
    means = {ln.split()[2]: ln.split()[3:] for ln in lines if ln.startswith("mean")}
    assert means == {"a": ["4.00", "5.00"], "b": ["6.00", "7.00"]}


# --- plot -----------------------------------------------------------------------------------


def test_plot_writes_a_png(tmp_path):
    pytest.importorskip("matplotlib")
    t = np.arange(120) / 60
    errs = {"arms": 2 + np.sin(t), "legs": np.abs(RNG.normal(size=(120, 4)))}
    errs["legs"][10:20] = np.nan
    paths = plot_point_errors(tmp_path / "plots", "cmu 01/01", t, errs)
    assert len(paths) == 1 and paths[0].parent == tmp_path / "plots"
    data = paths[0].read_bytes()
    assert data.startswith(b"\x89PNG\r\n\x1a\n") and len(data) > 1000
    many = plot_point_errors(tmp_path, "c", t, {f"g{i}": t * i for i in range(10)})
    assert [p.name for p in many] == ["c_errors.png", "c_errors_2.png"]
    with pytest.raises(UsageError):
        plot_point_errors(tmp_path, "c", t, {"bad": t[:-1]})


def test_plot_without_matplotlib_says_how_to_install(tmp_path, monkeypatch):
    for name in [m for m in sys.modules if m == "matplotlib" or m.startswith("matplotlib.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # makes "import matplotlib..." fail
    with pytest.raises(UsageError, match=r"pip install avatar-server\[plot\]"):
        plot_point_errors(tmp_path, "c", np.arange(3.0), {"a": np.zeros(3)})
