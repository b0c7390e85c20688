"""Bytes per avatar frame on mocap replays: our wire encoding vs float32-per-joint vs VMC (OSC).

For each clip (the bundled recordings, and dev clips in ../shared/mocap/dev when
present) the natural solver's poses are streamed through a StreamEncoder as
one client at full rate sees them (a keyframe, then deltas), at the clip's
native rate and again at 120 Hz (the sensor streams resampled: positions
linearly, orientations by slerp, then solved again). Reported per avatar frame:

  ours      mean section bytes (keyframe first, then deltas); "+hdr" adds the
            15-byte message header as if every message carried one avatar
  key       keyframe section bytes
  f32       msgpack [id, frame, t_sensor, t_solve, flags, root f32x3 bin, quats f32 (J,4) bin]
  vmc       one OSC #bundle of 55 /VMC/Ext/Bone/Pos messages (Unity HumanBodyBones,
            mapped per protocol/joints.csv's unity column, rest for eyes and jaw) plus
            /VMC/Ext/Root/Pos, each "address, type tags, padded name, 7 float32"
  err       max decoded joint world-position error vs the solve, mm

    python benchmarks/packet_size.py [--quick]
"""

from __future__ import annotations

import argparse
import struct
import sys
import time
from pathlib import Path

import msgpack
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from avatar_server.joints import joint_table  # noqa: E402
from avatar_server.offline import bundled_recordings_dir, solver_inputs  # noqa: E402
from avatar_server.recording.format import read_recording  # noqa: E402
from avatar_server.sensors import SensorFrames  # noqa: E402
from avatar_server.skeleton import build_skeleton, forward_kinematics  # noqa: E402
from avatar_server.solvers import make_solver  # noqa: E402
from avatar_server.transforms import quat_conjugate, quat_from_matrix, quat_multiply, quat_slerp  # noqa: E402
from avatar_server.wire import (  # noqa: E402
    AvatarFrame,
    AvatarInfo,
    ClientDecoder,
    Hello,
    StreamEncoder,
    assemble_frame_message,
    encode_hello,
)

MOCAP_DEV = Path(__file__).resolve().parent.parent.parent / "shared" / "mocap" / "dev"
DEV_CLIPS = ("bandai1_dash_happy_001.bvh", "bandai1_kick_normal_001.bvh", "accad_male1_a7_crouch.bvh",
             "bandai2_wave-right-hand_elderly_001.bvh", "cmu_131_03.bvh")
RECORDINGS = ("cmu_131_01_walk_kneel.avrec", "cmu_139_16_get_up.avrec", "cmu_75_17_sit.avrec")

HUMAN_BODY_BONES = (
    "Hips LeftUpperLeg RightUpperLeg LeftLowerLeg RightLowerLeg LeftFoot RightFoot Spine Chest Neck Head "
    "LeftShoulder RightShoulder LeftUpperArm RightUpperArm LeftLowerArm RightLowerArm LeftHand RightHand "
    "LeftToes RightToes LeftEye RightEye Jaw "
    + " ".join(f"{s}{f}{p}" for s in ("Left", "Right") for f in ("Thumb", "Index", "Middle", "Ring", "Little")
               for p in ("Proximal", "Intermediate", "Distal"))
    + " UpperChest").split()
assert len(HUMAN_BODY_BONES) == 55


# --- VMC / OSC ---------------------------------------------------------------------------------------


def _osc_string(s: str) -> bytes:
    b = s.encode() + b"\0"
    return b + b"\0" * (-len(b) % 4)


def _osc_message(address: str, name: str, floats) -> bytes:
    return (_osc_string(address) + _osc_string(",s" + "f" * len(floats)) + _osc_string(name)
            + struct.pack(f">{len(floats)}f", *floats))


def vmc_bundle(world_rot_q: np.ndarray, world_pos: np.ndarray, bone_joint: dict, bone_parent: dict,
               offsets: dict) -> bytes:
    """One OSC bundle: Root/Pos then Bone/Pos for all 55 bones, Unity (left-handed: x mirrored) space."""
    def unity_q(q):  # mirror X: (w, x, y, z) -> Unity (x, y, z, w) = (x, -y, -z, w)
        return (q[1], -q[2], -q[3], q[0])
    elements = [_osc_message("/VMC/Ext/Root/Pos", "root",
                             (-world_pos[0, 0], world_pos[0, 1], world_pos[0, 2], *unity_q(world_rot_q[0])))]
    for bone in HUMAN_BODY_BONES:
        j = bone_joint.get(bone)
        if j is None:
            q, p = (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
        else:
            par = bone_parent[bone]
            q = world_rot_q[j] if par is None else quat_multiply(quat_conjugate(world_rot_q[par]), world_rot_q[j])
            p = offsets[bone]
        elements.append(_osc_message("/VMC/Ext/Bone/Pos", bone, (-p[0], p[1], p[2], *unity_q(q))))
    out = b"#bundle\0" + struct.pack(">Q", 1)
    for e in elements:
        out += struct.pack(">i", len(e)) + e
    return out


def _bone_maps(skel):
    table = joint_table()
    bone_joint = {u: i for i, u in enumerate(table.unity) if u}
    bone_parent, offsets = {}, {}
    rest = skel.rest_positions_m
    for bone, j in bone_joint.items():
        p = skel.parents[j]
        while p >= 0 and not table.unity[p]:
            p = skel.parents[p]
        bone_parent[bone] = None if p < 0 else int(p)
        offsets[bone] = rest[j] - (rest[p] if p >= 0 else 0)
    return bone_joint, bone_parent, offsets


# --- the clips ---------------------------------------------------------------------------------------


def resample(frames: SensorFrames, rate_hz: float) -> SensorFrames:
    t = np.arange(frames.t_s[0], frames.t_s[-1], 1.0 / rate_hz)
    i = np.clip(np.searchsorted(frames.t_s, t, side="right") - 1, 0, len(frames.t_s) - 2)
    a = ((t - frames.t_s[i]) / (frames.t_s[i + 1] - frames.t_s[i]))[:, None]
    pos = frames.position_m[i] * (1 - a[..., None]) + frames.position_m[i + 1] * a[..., None]
    ori = quat_slerp(frames.orientation_wxyz[i], frames.orientation_wxyz[i + 1], np.repeat(a, 4, axis=1))
    valid = frames.valid[i] & frames.valid[i + 1]
    grip = frames.grip[i] * (1 - a) + frames.grip[i + 1] * a
    return SensorFrames(t, pos, ori, valid, grip)


def load_clip(name: str):
    """(skeleton, solve function, sensor frames) of a recording or a dev clip, or None if absent."""
    if name.endswith(".avrec"):
        path = bundled_recordings_dir() / name
        if not path.is_file():
            return None
        rec = read_recording(path)
        skel, mounts = solver_inputs(rec.header)
        return skel, (lambda fr: make_solver("natural", skel, mounts, rec.header.floor_y_m).solve_sequence(fr)), \
            rec.frames()
    path = MOCAP_DEV / name
    if not path.is_file():
        return None
    from avatar_server.mocap.actor import actor_from_clip
    from avatar_server.mocap.bvh import load_bvh
    actor = actor_from_clip(load_bvh(path))
    skel = build_skeleton(actor.body)
    return skel, (lambda fr: make_solver("natural", skel, actor.mounts, actor.floor_y_m).solve_sequence(fr)), \
        actor.frames


def measure(skel, pose, t_s) -> dict:
    lq = pose.local_quat()
    enc = StreamEncoder(skel, 1)
    dec = ClientDecoder()
    dec.decode(encode_hello(Hello("bench", 0.0, (AvatarInfo.from_skeleton(1, "a", skel),))))
    sizes, keys, f32, quats, roots = [], [], [], [], []
    t_enc = t_dec = 0.0
    for i in range(len(pose)):
        frame = AvatarFrame.from_pose(pose, i, float(t_s[i]), float(t_s[i]) + 0.002, local_quat=lq)
        t0 = time.perf_counter()
        sec = enc.encode(frame)
        t_enc += time.perf_counter() - t0
        data = sec.key if sec.delta is None else sec.delta
        sizes.append(len(data))
        keys.append(len(sec.key))
        msg = assemble_frame_message(i, 0.0, [data])
        t0 = time.perf_counter()
        st = dec.decode(msg).avatars[0]
        t_dec += time.perf_counter() - t0
        quats.append(st.local_quat)
        roots.append(st.root_pos_m)
        f32.append(len(msgpack.packb([1, i, float(t_s[i]), float(t_s[i]) + 0.002, 0,
                                      pose.root_pos_m[i].astype("<f4").tobytes(), lq[i].astype("<f4").tobytes()],
                                     use_bin_type=True)))
    world_rot, world_pos = forward_kinematics(skel, lq, pose.root_pos_m)
    _, got = forward_kinematics(skel, np.array(quats), np.array(roots))
    err = float(np.linalg.norm(got - world_pos, axis=-1).max())
    maps = _bone_maps(skel)
    wq = quat_from_matrix(world_rot)
    vmc = [len(vmc_bundle(wq[i], world_pos[i], *maps)) for i in range(0, len(pose), max(1, len(pose) // 50))]
    header = len(assemble_frame_message(len(pose), 0.0, []))
    return {"n": len(pose), "ours": float(np.mean(sizes)), "hdr": header, "key": max(keys),
            "f32": float(np.mean(f32)), "vmc": float(np.mean(vmc)), "err_mm": err * 1e3,
            "enc_us": t_enc / len(pose) * 1e6, "dec_us": t_dec / len(pose) * 1e6}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="bytes per avatar frame: ours vs float32 vs VMC")
    ap.add_argument("--quick", action="store_true", help="only the bundled recordings, native rate")
    args = ap.parse_args(argv)
    names = RECORDINGS if args.quick else RECORDINGS + DEV_CLIPS
    rows = []
    for name in names:
        clip = load_clip(name)
        if clip is None:
            print(f"skip {name}: not found")
            continue
        skel, solve, frames = clip
        native = 1.0 / float(np.median(np.diff(frames.t_s)))
        rates = [("native", frames)]
        if not args.quick and abs(native - 120.0) > 1.0:
            rates.append(("120", resample(frames, 120.0)))
        for label, fr in rates:
            pose = solve(fr)
            r = measure(skel, pose, fr.t_s)
            r.update(name=name, rate=native if label == "native" else 120.0)
            rows.append(r)
            print(f"  {name} @ {r['rate']:.0f} Hz done", file=sys.stderr)
    head = (f"{'clip':42s} {'Hz':>4s} {'frames':>6s} {'ours':>6s} {'+hdr':>6s} {'key':>5s} {'f32':>6s} "
            f"{'vmc':>6s} {'f32/ours':>8s} {'vmc/ours':>8s} {'err mm':>6s} {'enc us':>6s} {'dec us':>6s}")
    print(head)
    print("-" * len(head))
    for r in rows:
        print(f"{r['name']:42s} {r['rate']:4.0f} {r['n']:6d} {r['ours']:6.1f} {r['ours'] + r['hdr']:6.1f} "
              f"{r['key']:5d} {r['f32']:6.0f} {r['vmc']:6.0f} {r['f32'] / r['ours']:8.1f} "
              f"{r['vmc'] / r['ours']:8.1f} {r['err_mm']:6.3f} {r['enc_us']:6.0f} {r['dec_us']:6.0f}")
    for label, sel in (("native rate", [r for r in rows if abs(r["rate"] - 120) > 1 or "cmu_131" in r["name"]]),
                       ("120 Hz", [r for r in rows if abs(r["rate"] - 120) <= 1])):
        if sel:
            w = np.array([r["n"] for r in sel], dtype=float)
            def mean(k, sel=sel, w=w):
                return float(np.average([r[k] for r in sel], weights=w))
            print(f"{'mean over frames, ' + label:42s} {'':4s} {int(w.sum()):6d} {mean('ours'):6.1f} "
                  f"{mean('ours') + sel[0]['hdr']:6.1f} {max(r['key'] for r in sel):5d} {mean('f32'):6.0f} "
                  f"{mean('vmc'):6.0f} {mean('f32') / mean('ours'):8.1f} {mean('vmc') / mean('ours'):8.1f} "
                  f"{max(r['err_mm'] for r in sel):6.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
