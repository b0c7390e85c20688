"""Razer Hydra: the worked example report, scaling, buttons, trigger as grip, sequence gaps,
wrong-length reports, the mode-switch feature report and its state machine, fuzz."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from avatar_server.devices import hydra
from avatar_server.devices.hydra import HydraParser, encode_report
from avatar_server.sensors import Role

EXAMPLE = bytes.fromhex(
    "00000000000000 2A"
    "88FFB0FF06FF 825A0000825A0000 85 00400080 FF 0000"
    "7300AEFF08FF FF7F000000000000 80 00000000 00 0000")


def test_worked_example():
    assert len(EXAMPLE) == 52
    rep = HydraParser(keep_raw=True).parse(EXAMPLE, 3.0)
    assert rep.sequence == 0x2A and rep.t_s == 3.0 and rep.raw == EXAMPLE
    left, right = rep.controllers
    assert left.native_position_mm == (-120, -80, -250)
    np.testing.assert_allclose(left.native_quat, (0.7071, 0, 0.7071, 0), atol=1e-4)
    assert left.buttons == 0x05 and left.pressed("bumper") and left.pressed("1") and not left.pressed("2")
    assert left.joystick == (0.5, -1.0) and left.trigger == 1.0
    assert right.native_position_mm == (115, -82, -248)
    assert right.native_quat[0] == 32767 / 32768 and right.buttons == 0 and right.trigger == 0.0
    np.testing.assert_allclose(left.position_m, (-0.12, -0.08, -0.25))
    # VRPN's reading: quaternion (w, x, -y, -z), normalised
    np.testing.assert_allclose(left.orientation_wxyz, (np.sqrt(0.5), 0, -np.sqrt(0.5), 0), atol=1e-9)
    np.testing.assert_allclose(right.orientation_wxyz, (1, 0, 0, 0))
    ls, rs = rep.samples()
    assert ls.role == Role.LEFT_HAND and rs.role == Role.RIGHT_HAND
    assert ls.grip == 1.0 and rs.grip == 0.0 and ls.t_s == 3.0 and ls.valid
    built = encode_report(0x2A, [
        dict(position_mm=(-120, -80, -250), quat=(23170 / 32768, 0, 23170 / 32768, 0), buttons=0x05,
             joystick=(0.5, -1.0), trigger=1.0),
        dict(position_mm=(115, -82, -248), quat=(32767 / 32768, 0, 0, 0)),
    ])
    assert built == EXAMPLE


def test_sequence_gaps_wrong_lengths_and_zero_quaternion():
    p = HydraParser()
    c = dict(position_mm=(0, 0, 0), quat=(1, 0, 0, 0))
    assert len(p.feed(encode_report(254, [c, c]), 0.0)) == 1
    assert len(p.feed(encode_report(1, [c, c]), 0.0)) == 1  # 255 and 0 lost
    assert p.lost_reports == 2
    assert p.feed(b"\x00" * 12, 0.0) == [] and p.bad_records == 1 and p.dropped_bytes == 12
    rep = p.parse(encode_report(2, [dict(position_mm=(1, 2, 3), quat=(0, 0, 0, 0)), c]), 0.0)
    assert not rep.controllers[0].valid and rep.controllers[1].valid
    assert not rep.samples()[0].valid


def test_feature_reports_and_mode_switch_state_machine():
    motion = hydra.feature_report(True)
    assert len(motion) == 91
    assert {i: b for i, b in enumerate(motion) if b} == {6: 1, 8: 4, 9: 3, 89: 6}
    assert {i: b for i, b in enumerate(hydra.feature_report(False)) if b} == {6: 1, 8: 4, 89: 5}
    assert hydra.parse_feature_report(motion) == "motion"
    assert hydra.parse_feature_report(motion[1:]) == "motion"
    assert hydra.parse_feature_report(hydra.feature_report(False)) == "gamepad"
    assert hydra.parse_feature_report(b"\x00" * 91) is None
    sm = hydra.HydraModeSwitch()
    assert sm.step(0.0, False) is None
    assert sm.step(0.5, False) is None
    assert sm.step(1.0, False) == motion
    assert sm.step(3.0, False) is None
    assert sm.step(6.0, False) == motion
    assert sm.step(6.1, True) is None and sm.state == "motion"
    assert sm.on_exit() == hydra.feature_report(False)
    already = hydra.HydraModeSwitch()
    assert already.step(0.0, True) is None and already.on_exit() is None


@settings(max_examples=300, deadline=None)
@given(st.binary(min_size=0, max_size=80))
def test_fuzz_never_raises(data):
    p = HydraParser()
    out = p.feed(data, 0.0)
    assert len(out) == (1 if len(data) == 52 else 0)
    for rep in out:
        for s in rep.samples():
            assert np.all(np.isfinite(s.position_m)) and abs(np.linalg.norm(s.orientation_wxyz) - 1) < 1e-9
            assert 0.0 <= s.grip <= 1.0
