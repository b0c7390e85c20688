"""The avatar's body as one closed mesh per body segment, sized from the skeleton. Pure.

Each part belongs to the joint whose frame carries it (the segment from that joint to
its child) and is given in that joint's frame: at rest every joint frame is parallel
to the avatar frame, so a part's local vertices are its rest vertices minus the
joint's rest position, and posing the joints (forward kinematics) poses the body.

Sizes: the torso is the natural arm solver's capsule (:mod:`.torso`); the limbs are
tapered capsules whose radii are fractions of the height (:data:`RADIUS`, an adult's
proportions); the head an ellipsoid over the skull; the pelvis an ellipsoid over the
hip joints; hands a palm box with capsule fingers; feet flattened capsules whose soles
lie on the floor (y = 0) at rest. Frames and units: avatar frame (Y up, +Z forward, +X
the figure's left), metres.
"""

from __future__ import annotations

import numpy as np

from ..skeleton import Skeleton
from .shapes import Part, box, concatenate, ellipsoid, tapered_capsule
from .torso import torso_sections

RADIUS = {
    "thigh": (0.040, 0.029), "shank": (0.029, 0.019), "upper_arm": (0.025, 0.020), "forearm": (0.020, 0.015),
    "neck": (0.029, 0.029), "clavicle": (0.018, 0.020), "finger": (0.0048, 0.0042), "thumb": (0.0065, 0.0055),
}
"""Segment radii at its proximal and distal ends, as fractions of the height."""

FINGER_TIP = 0.8
"""A distal phalanx is this fraction of the middle one (the skeleton ends at its joint)."""


def _chain(side: str, digit: int) -> list[str]:
    if digit == 1:
        return [f"{side}_carpometacarpal_1", f"{side}_metacarpophalangeal_1", f"{side}_carpal_interphalangeal_1"]
    return [f"{side}_metacarpophalangeal_{digit}", f"{side}_carpal_proximal_interphalangeal_{digit}",
            f"{side}_carpal_distal_interphalangeal_{digit}"]


def body_parts(skeleton: Skeleton) -> dict[str, Part]:
    """Joint name -> its segment's closed mesh in that joint's frame (metres); joints
    whose segment is covered by a neighbour (the root, the carpometacarpals of the
    fingers, the small foot joints) have none."""
    rest = skeleton.rest_positions_m
    h = skeleton.dims.height
    ix = skeleton.index

    def at(name: str) -> np.ndarray:
        return rest[ix(name)]

    world: dict[str, list[Part]] = {}

    def add(name: str, part: Part) -> None:
        world.setdefault(name, []).append(part)

    def limb(name: str, a: str | np.ndarray, b: str | np.ndarray, radii: tuple[float, float], **kw) -> None:
        pa = at(a) if isinstance(a, str) else a
        pb = at(b) if isinstance(b, str) else b
        add(name, tapered_capsule(pa, pb, radii[0] * h, radii[1] * h, **kw))

    for name, part in torso_sections(skeleton).items():
        add(name, part)
    # pelvis over the hip joints, carried by the sacroiliac joint
    hip_mid = 0.5 * (at("l_hip") + at("r_hip"))
    half_hips = 0.5 * skeleton.dims.hip_width
    add("sacroiliac", ellipsoid(hip_mid + np.array([0.0, 0.015, -0.01]) * h,
                                np.array([half_hips + 0.033 * h, 0.06 * h, 0.062 * h])))
    # neck, one piece per cervical joint, and the head over the skull
    neck = ["vc7", "vc6", "vc5", "vc4", "vc3", "vc2", "vc1", "skullbase"]
    for a, b in zip(neck[:-1], neck[1:], strict=True):
        limb(a, a, b, RADIUS["neck"], n_cap=3)
    head = skeleton.dims.head
    add("skullbase", ellipsoid(at("skullbase") + np.array([0.0, 0.45 * head, 0.012 * h]),
                               np.array([0.044 * h, 0.62 * head, 0.056 * h])))
    for s in "lr":
        limb(f"{s}_sternoclavicular", f"{s}_sternoclavicular", f"{s}_acromioclavicular", RADIUS["clavicle"], n_cap=3)
        limb(f"{s}_acromioclavicular", f"{s}_acromioclavicular", f"{s}_shoulder", RADIUS["clavicle"], n_cap=3)
        limb(f"{s}_shoulder", f"{s}_shoulder", f"{s}_elbow", RADIUS["upper_arm"])
        limb(f"{s}_elbow", f"{s}_elbow", f"{s}_radiocarpal", RADIUS["forearm"])
        limb(f"{s}_hip", f"{s}_hip", f"{s}_knee", RADIUS["thigh"])
        limb(f"{s}_knee", f"{s}_knee", f"{s}_talocrural", RADIUS["shank"])
        _hand(skeleton, s, add, limb)
        _foot(skeleton, s, add)
    return {n: concatenate(world[n]).moved(-rest[ix(n)]) for n in skeleton.names if n in world}


def _hand(skeleton: Skeleton, s: str, add, limb) -> None:
    """Palm box from the wrist to the knuckles, capsule phalanges (H-Anim rest: palm facing the thigh)."""
    rest, h, ix = skeleton.rest_positions_m, skeleton.dims.height, skeleton.index
    wrist = rest[ix(f"{s}_radiocarpal")]
    knuckles = rest[skeleton.indices(*(f"{s}_metacarpophalangeal_{d}" for d in range(2, 6)))]
    r_f = RADIUS["finger"][0] * h
    half_thick = 0.0075 * h
    x = knuckles[:, 0].mean()
    lo = np.array([x - half_thick, knuckles[:, 1].min() - 0.5 * r_f, knuckles[:, 2].min() - r_f])
    hi = np.array([x + half_thick, wrist[1] - 0.01 * h, knuckles[:, 2].max() + r_f])
    add(f"{s}_radiocarpal", box(lo, hi))
    for digit in range(1, 6):
        chain = _chain(s, digit)
        radii = RADIUS["thumb" if digit == 1 else "finger"]
        pts = [rest[ix(n)] for n in chain]
        pts.append(pts[-1] + FINGER_TIP * (pts[-1] - pts[-2]))
        for k, name in enumerate(chain):
            limb(name, pts[k], pts[k + 1], radii, n_around=8, n_cap=2)


def _foot(skeleton: Skeleton, s: str, add) -> None:
    """Heel to midfoot on the ankle, midfoot to the ball, toes: flattened capsules on y = 0 at rest."""
    rest, ix, dims = skeleton.rest_positions_m, skeleton.index, skeleton.dims
    ankle, mid, ball, toe = (rest[ix(f"{s}_{n}")] for n in (
        "talocrural", "tarsometatarsal", "metatarsophalangeal", "tarsal_interphalangeal"))
    foot, ah = dims.foot, dims.ankle_height
    x = ankle[0]
    sole = min(ball[1], mid[1])  # the soles are on y = 0 at rest
    heel_r, mid_r, ball_r, toe_r = 0.2 * foot, 0.24 * foot, 0.27 * foot, 0.22 * foot
    heel_v, ball_v, toe_v = 0.55 * ah / heel_r, 0.32 * ah / ball_r, 0.22 * ah / toe_r  # vertical / width
    mid_v = 0.5 * (heel_v * heel_r + ball_v * ball_r) / mid_r

    def pt(z: float, r_vertical: float) -> np.ndarray:
        return np.array([x, sole + r_vertical, z])

    up = (0.0, 1.0, 0.0)
    heel = pt(ankle[2] - 0.35 * foot + heel_r, heel_v * heel_r)
    midfoot = pt(mid[2], mid_v * mid_r)
    knuckle = pt(ball[2], ball_v * ball_r)
    tip = pt(toe[2] + 0.4 * foot - toe_r, toe_v * toe_r)
    add(f"{s}_talocrural", tapered_capsule(heel, midfoot, heel_r, mid_r, u_hint=up, scale_u=(heel_v, mid_v)))
    add(f"{s}_tarsometatarsal", tapered_capsule(midfoot, knuckle, mid_r, ball_r, u_hint=up,
                                                scale_u=(mid_v, ball_v)))
    add(f"{s}_metatarsophalangeal", tapered_capsule(knuckle, pt(toe[2], toe_v * toe_r), ball_r, toe_r, u_hint=up,
                                                    scale_u=(ball_v, toe_v), n_cap=3))
    add(f"{s}_tarsal_interphalangeal", tapered_capsule(pt(toe[2], toe_v * toe_r), tip, toe_r, toe_r, u_hint=up,
                                                       scale_u=(toe_v, toe_v), n_cap=3))
