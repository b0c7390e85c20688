"""CSV import of sensor samples: columns, units, quaternion order, and every error with its line."""

from __future__ import annotations

import io

import numpy as np
import pytest

from avatar_server.errors import CsvImportError, UsageError
from avatar_server.recording import decode_recording, encode_recording, read_sensor_csv, recording_from_csv
from avatar_server.sensors import Role
from avatar_server.skeleton import BodyDimensions

GOOD = """\
# exported from a test rig; times in seconds
t_s,role,px,py,pz,qw,qx,qy,qz,valid,grip
0.000,head,0.0,1.6,0.1,1,0,0,0,1,
0.000,PELVIS,0.0,1.0,-0.1,2,0,0,0,,

0.011,Left_Hand,0.2,0.8,0.0,1,0,0,0,1,0.5
0.011,right_hand,-0.2,0.8,0.0,0,0,0,1,0,1
0.022,head,0.0,1.6,0.1,1,0,0,0,1,
"""


def write(tmp_path, text: str, name: str = "s.csv"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_good_file(tmp_path):
    samples = read_sensor_csv(write(tmp_path, GOOD))
    assert [s.role for s in samples] == [Role.HEAD, Role.PELVIS, Role.LEFT_HAND, Role.RIGHT_HAND, Role.HEAD]
    assert [s.t_s for s in samples] == [0.0, 0.0, 0.011, 0.011, 0.022]
    assert np.array_equal(samples[1].orientation_wxyz, [1, 0, 0, 0])  # normalized from (2, 0, 0, 0)
    assert samples[2].grip == 0.5 and samples[0].grip is None and samples[3].grip == 1.0
    assert [s.valid for s in samples] == [True, True, True, False, True]
    assert [s.sensor_id for s in samples] == [0, 1, 2, 3, 0]
    assert np.array_equal(samples[3].orientation_wxyz, [0, 0, 0, 1])


def test_text_stream_and_path_give_the_same(tmp_path):
    a = read_sensor_csv(GOOD)
    b = read_sensor_csv(io.StringIO(GOOD))
    c = read_sensor_csv(str(write(tmp_path, GOOD)))
    assert [s.t_s for s in a] == [s.t_s for s in b] == [s.t_s for s in c]


def test_named_columns_in_any_order_and_extra_columns():
    text = "frame,qx,qy,qz,qw,role,t_s,pz,py,px\n7,0,0,1,1,head,0.5,3,2,1\n"
    (s,) = read_sensor_csv(text)
    assert np.allclose(s.orientation_wxyz, np.array([1, 0, 0, 1]) / np.sqrt(2))
    assert s.position_m.tolist() == [1.0, 2.0, 3.0] and s.t_s == 0.5


def test_xyzw_order_with_generic_columns():
    text = "t_s,role,px,py,pz,q0,q1,q2,q3\n0,head,0,0,0,0.5,0,0,0.5\n"
    (xyzw,) = read_sensor_csv(text, quat_order="xyzw")
    assert np.allclose(xyzw.orientation_wxyz, np.array([1, 1, 0, 0]) / np.sqrt(2))  # w=q3, x=q0
    (wxyz,) = read_sensor_csv(text)
    assert np.allclose(wxyz.orientation_wxyz, np.array([1, 0, 0, 1]) / np.sqrt(2))  # w=q0, z=q3


def test_xyzw_with_named_columns_is_refused_rather_than_guessed():
    with pytest.raises(CsvImportError, match="quat_order='xyzw' applies to columns q0..q3"):
        read_sensor_csv("t_s,role,px,py,pz,qw,qx,qy,qz\n0,head,0,0,0,1,0,0,0\n", quat_order="xyzw")


@pytest.mark.parametrize("unit, scale", [("m", 1.0), ("cm", 0.01), ("mm", 0.001)])
def test_position_units(unit, scale):
    text = "t_s,role,px,py,pz,qw,qx,qy,qz\n0,head,100,1600,-250,1,0,0,0\n"
    (s,) = read_sensor_csv(text, position_unit=unit)
    assert np.allclose(s.position_m, np.array([100, 1600, -250]) * scale)


def test_bad_arguments_are_usage_errors():
    with pytest.raises(UsageError, match="position_unit"):
        read_sensor_csv(GOOD, position_unit="inch")
    with pytest.raises(UsageError, match="quat_order"):
        read_sensor_csv(GOOD, quat_order="zyxw")


def test_sensor_id_column():
    text = "t_s,role,px,py,pz,qw,qx,qy,qz,sensor_id\n0,head,0,0,0,1,0,0,0,17\n0,pelvis,0,0,0,1,0,0,0,\n"
    a, b = read_sensor_csv(text)
    assert (a.sensor_id, b.sensor_id) == (17, 1)


HEADER = "t_s,role,px,py,pz,qw,qx,qy,qz,valid,grip,sensor_id"


@pytest.mark.parametrize("rows, line, column, message", [
    (["0,head,0,0,0,1,0,0,0,1,,", "x,head,0,0,0,1,0,0,0,1,,"], 3, "t_s", "'x' is not a number"),
    (["0,head,0,abc,0,1,0,0,0,1,,"], 2, "py", "'abc' is not a number"),
    (["0,head,0,0,,1,0,0,0,1,,"], 2, "pz", "'' is not a number"),
    (["0,head,nan,0,0,1,0,0,0,1,,"], 2, "px", "'nan' is not finite"),
    (["0,head,0,0,0,inf,0,0,0,1,,"], 2, "qw", "'inf' is not finite"),
    (["0,head,0,0,0,0,0,0,0,1,,"], 2, "qw", "the quaternion is zero"),
    (["0,tail,0,0,0,1,0,0,0,1,,"], 2, "role", "unknown sensor role 'tail'"),
    (["1,head,0,0,0,1,0,0,0,1,,", "# a comment", "2,pelvis,0,0,0,1,0,0,0,1,,", "0.5,head,0,0,0,1,0,0,0,1,,"],
     5, "t_s", "time goes backwards for sensor 0 \\(head\\): 0.5 s after 1.0 s"),
    (["0,head,0,0,0,1,0,0,0,yes,,"], 2, "valid", "'yes' is not 0 or 1"),
    (["0,left_hand,0,0,0,1,0,0,0,1,1.5,"], 2, "grip", "1.5 is outside 0..1"),
    (["0,head,0,0,0,1,0,0,0,1,,-3"], 2, "sensor_id", "'-3' is not an integer"),
    (["0,head,0,0,0,1,0,0,0,1,,5", "0,pelvis,0,0,0,1,0,0,0,1,,5"], 3, "sensor_id",
     "sensor 5 as pelvis, but on earlier rows sensor 5 is head"),
])
def test_errors_name_file_line_and_column(tmp_path, rows, line, column, message):
    path = write(tmp_path, "\n".join([HEADER, *rows]) + "\n", "bad.csv")
    with pytest.raises(CsvImportError, match=f"bad.csv, line {line}, column '{column}': {message}"):
        read_sensor_csv(path)


def test_missing_column_is_named_with_the_header_line(tmp_path):
    path = write(tmp_path, "# comment\n\nt_s,role,px,py,qw,qx,qy,qz\n0,head,0,0,1,0,0,0\n", "bad.csv")
    with pytest.raises(CsvImportError, match="bad.csv, line 3: missing column\\(s\\) pz"):
        read_sensor_csv(path)
    with pytest.raises(CsvImportError, match="line 1: missing column\\(s\\) qw, qx, qy, qz"):
        read_sensor_csv("t_s,role,px,py,pz\n0,head,0,0,0\n")


def test_structural_errors(tmp_path):
    with pytest.raises(CsvImportError, match="line 2: 3 fields, the header has 9"):
        read_sensor_csv("t_s,role,px,py,pz,qw,qx,qy,qz\n0,head,0\n")
    with pytest.raises(CsvImportError, match="no header row"):
        read_sensor_csv(write(tmp_path, "# only a comment\n"))
    with pytest.raises(CsvImportError, match="appear more than once"):
        read_sensor_csv("t_s,role,px,py,pz,qw,qx,qy,qz,px\n")
    with pytest.raises(CsvImportError, match="both qw..qz and q0..q3"):
        read_sensor_csv("t_s,role,px,py,pz,qw,qx,qy,qz,q0,q1,q2,q3\n")
    with pytest.raises(CsvImportError, match="cannot read"):
        read_sensor_csv(tmp_path / "missing.csv")


def test_quoted_fields_and_a_spreadsheet_bom(tmp_path):
    path = tmp_path / "excel.csv"
    path.write_text("\ufefft_s,role,px,py,pz,qw,qx,qy,qz\n\"0.5\",\"head\",0,1,0,1,0,0,0\n", encoding="utf-8")
    (s,) = read_sensor_csv(path)
    assert s.t_s == 0.5 and s.role == Role.HEAD


def test_recording_from_csv_round_trips_through_the_format(tmp_path):
    path = write(tmp_path, "t_s,role,px,py,pz,qw,qx,qy,qz\n"
                 "0.02,head,0,1.6,0,1,0,0,0\n0.01,pelvis,0,1,0,1,0,0,0\n0.03,head,0,1.6,0,1,0,0,0\n")
    header, samples = recording_from_csv(path, BodyDimensions(height=1.8), source={"credit": "me"})
    assert [s.t_s for s in samples] == [0.01, 0.02, 0.03]  # sorted by time
    assert [(s.id, s.role) for s in header.sensors] == [(0, Role.HEAD), (1, Role.PELVIS)]
    assert header.source == {"kind": "csv", "path": str(path), "position_unit": "m", "quat_order": "wxyz",
                             "credit": "me"}
    rec = decode_recording(encode_recording(header, samples))
    assert rec.header.body.height == 1.8 and [s.t_s for s in rec.samples] == [0.01, 0.02, 0.03]
    with pytest.raises(CsvImportError, match="no samples"):
        recording_from_csv(write(tmp_path, "t_s,role,px,py,pz,qw,qx,qy,qz\n", "empty.csv"))
