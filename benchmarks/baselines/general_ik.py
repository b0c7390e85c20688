"""A general-purpose full-body IK over the avatar's skeleton: the baseline the analytic
solvers are measured against (benchmarks/versus_general_ik.py). Benchmark code, not
product code; needs scipy (a benchmark dependency only).

What a user would otherwise reach for: joint-angle optimisation with joint limits,
``scipy.optimize.least_squares`` (method "trf", bounds = joint limits), warm-started from
the previous frame's solution, with the four sensors as end-effector targets.

Parameters (36): a rotation vector (3 DOF, local frame, zero = H-Anim rest) for
- the spine in three groups, the rotation shared evenly by the joints of each group:
  lumbar vl5..vl1 (5 joints), thoracic vt12..vt1 (12), cervical vc7..vc1 (7);
- skullbase;
- per side: sternoclavicular, shoulder, elbow, radiocarpal (acromioclavicular and
  every finger held at rest).
Box bounds on the rotation-vector components are the joint limits (generous, anatomical
signs; see LIMITS).

Root: position and rotation taken directly from the pelvis sensor's segment frame (the
same calibrated mount the analytic driver uses), so the baseline gets the same root
information.

Legs: held at rest relative to the pelvis (identity local rotations). Below the pelvis
there is no sensor, so the baseline has no leg targets; the analytic driver has no leg
sensor either and infers legs from the pelvis and the floor with body rules, which is
exactly what a general IK does not have. Holding the legs at rest is what such a rig
does with no leg targets (the optimiser never moves unconstrained DOFs except through
the regulariser, which pulls them to rest anyway); it is stated, not hidden, in the
benchmark's leg-group numbers.

Residuals (45): for the skull base and both wrists, the world position error (m,
weight ``w_pos``) and the orientation error as the difference of rotation matrices (9
entries, weight ``w_rot``; |R - R*|_F = 2 sqrt(2) sin(angle / 2)), plus a small
regulariser toward rest (``w_reg`` times every parameter, rad), as a user would add
to keep the redundant spine and arm DOFs well-posed.

Solver settings: trf, ftol = xtol = gtol = 1e-6 (scipy's 1e-8 defaults cost about 1.5x
the time), at most 50 function evaluations per frame.

Jacobian: forward differences, evaluated for all 36 perturbations in one vectorised
forward-kinematics call (much faster than scipy's default column-by-column "2-point";
``jac="2-point"`` gives that one). The forward kinematics runs only over the 35 joints
that move the targets.

Output: a :class:`avatar_server.solvers.pose.Pose`, so ``solved_points`` and the
evaluation metrics apply unchanged.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from avatar_server.calibration import Mount, segment_frames
from avatar_server.sensors import Role, SensorFrames
from avatar_server.skeleton import Skeleton
from avatar_server.solvers.inputs import hold_invalid
from avatar_server.solvers.pose import KneelStyle, Pose, Posture
from avatar_server.transforms import matrix_from_rotvec

LUMBAR = ("vl5", "vl4", "vl3", "vl2", "vl1")
THORACIC = tuple(f"vt{i}" for i in range(12, 0, -1))
CERVICAL = ("vc7", "vc6", "vc5", "vc4", "vc3", "vc2", "vc1")

# Parameter blocks: name -> joints sharing the block's rotation (evenly split).
BLOCKS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("lumbar", LUMBAR),
    ("thoracic", THORACIC),
    ("cervical", CERVICAL),
    ("skullbase", ("skullbase",)),
    *((f"{s}_{j}", (f"{s}_{j}",)) for s in "lr" for j in ("sternoclavicular", "shoulder", "elbow", "radiocarpal")),
)

# Joint limits, (lo, hi) per rotation-vector component x, y, z of the whole block (rad), for
# the left side; the right side mirrors y and z. Frames: +X the figure's left, +Y up, +Z forward;
# with the arm hanging, flexion (forward) is -x, abduction of the left arm +z, twist y.
LIMITS: dict[str, tuple[tuple[float, float], ...]] = {
    "lumbar": ((-0.5, 1.2), (-0.6, 0.6), (-0.5, 0.5)),
    "thoracic": ((-0.4, 0.9), (-0.6, 0.6), (-0.5, 0.5)),
    "cervical": ((-0.9, 1.1), (-1.2, 1.2), (-0.7, 0.7)),
    "skullbase": ((-0.5, 0.5), (-0.5, 0.5), (-0.4, 0.4)),
    "sternoclavicular": ((-0.4, 0.4), (-0.5, 0.5), (-0.3, 0.6)),
    "shoulder": ((-3.1, 1.2), (-1.6, 1.6), (-0.8, 3.1)),
    "elbow": ((-2.7, 0.05), (-1.8, 1.8), (-0.15, 0.15)),
    "radiocarpal": ((-1.3, 1.3), (-0.6, 0.6), (-0.7, 0.7)),
}

TARGET_JOINTS = (("skullbase", Role.HEAD), ("l_radiocarpal", Role.LEFT_HAND), ("r_radiocarpal", Role.RIGHT_HAND))


def _bounds(name: str) -> tuple[np.ndarray, np.ndarray]:
    side, _, joint = name.partition("_")
    if side in "lr" and joint:
        lim = np.array(LIMITS[joint])
        if side == "r":  # mirror y and z: (lo, hi) -> (-hi, -lo)
            lim[1:] = -lim[1:, ::-1]
    else:
        lim = np.array(LIMITS[name])
    return lim[:, 0], lim[:, 1]


@dataclass
class GeneralIK:
    """Joint-angle least-squares IK for one skeleton and its sensor mounts (Pose output)."""

    skeleton: Skeleton
    mounts: dict[Role, Mount]
    floor_y_m: float = 0.0
    w_pos: float = 1.0
    w_rot: float = 0.05
    w_reg: float = 0.01
    jac: str = "vectorised"  # or "2-point": scipy's own finite differences
    max_nfev: int = 50
    tol: float = 1e-6  # ftol = xtol = gtol (scipy's 1e-8 default costs ~1.5x the time for < 1 mm)
    name: str = "general_ik"
    frame_s: list[float] = field(default_factory=list)
    nfev: list[int] = field(default_factory=list)

    def __post_init__(self) -> None:
        skel = self.skeleton
        lo, hi = zip(*(_bounds(n) for n, _ in BLOCKS), strict=True)
        self.lower, self.upper = np.concatenate(lo), np.concatenate(hi)
        self.n_params = 3 * len(BLOCKS)
        # chain: every joint on a path from the root to a target, parents first
        need: set[int] = set()
        for joint, _ in TARGET_JOINTS:
            j = skel.index(joint)
            while j > 0:
                need.add(j)
                j = int(skel.parents[j])
        self.chain = sorted(need)
        pos_in_chain = {j: k for k, j in enumerate(self.chain)}
        self.chain_parent = [pos_in_chain.get(int(skel.parents[j]), -1) for j in self.chain]  # -1: the root
        self.chain_offset = skel.offsets_m[self.chain]
        block_of = {}
        for b, (_, joints) in enumerate(BLOCKS):
            for n in joints:
                block_of[skel.index(n)] = (b, len(joints))
        self.chain_block = [block_of.get(j, (-1, 1)) for j in self.chain]  # -1: held at rest
        self.target_k = [pos_in_chain[skel.index(j)] for j, _ in TARGET_JOINTS]
        self.target_role = [r for _, r in TARGET_JOINTS]
        self._x = np.zeros(self.n_params)

    def reset(self, n_avatars: int = 1) -> None:
        self._x = np.zeros(self.n_params)
        self.frame_s.clear()
        self.nfev.clear()

    # --- model ---------------------------------------------------------------

    def _block_rots(self, p: np.ndarray) -> list[dict[int, np.ndarray]]:
        """For params (K, n): per block, per joint count, the (K, 3, 3) local rotation."""
        v = p.reshape(len(p), len(BLOCKS), 3)
        out = []
        for b, (_, joints) in enumerate(BLOCKS):
            out.append(matrix_from_rotvec(v[:, b] / len(joints)))
        return out

    def _fk(self, p: np.ndarray, root_rot: np.ndarray, root_pos: np.ndarray):
        """Targets' world rotations (K, 3, 3, 3) and positions (K, 3, 3) for params (K, n)."""
        k = len(p)
        rots = self._block_rots(p)
        wr = [None] * len(self.chain)
        wp = [None] * len(self.chain)
        root_r = np.broadcast_to(root_rot, (k, 3, 3))
        root_p = np.broadcast_to(root_pos, (k, 3))
        for c, (par, off, (b, _)) in enumerate(zip(self.chain_parent, self.chain_offset, self.chain_block,
                                                   strict=True)):
            pr, pp = (root_r, root_p) if par < 0 else (wr[par], wp[par])
            wp[c] = pp + pr @ off
            wr[c] = pr if b < 0 else pr @ rots[b]
        return (np.stack([wr[t] for t in self.target_k], axis=1),
                np.stack([wp[t] for t in self.target_k], axis=1))

    def _residuals(self, p: np.ndarray, root_rot, root_pos, t_rot, t_pos) -> np.ndarray:
        """Residuals (K, m) for params (K, n)."""
        r, x = self._fk(p, root_rot, root_pos)
        pos = self.w_pos * (x - t_pos).reshape(len(p), -1)
        rot = self.w_rot * (r - t_rot).reshape(len(p), -1)
        return np.concatenate([pos, rot, self.w_reg * p], axis=1)

    # --- solving ---------------------------------------------------------------

    def solve_frame(self, root_rot, root_pos, t_rot, t_pos) -> np.ndarray:
        """One frame: the optimum parameters, warm-started from the previous frame's."""
        args = (root_rot, root_pos, t_rot, t_pos)

        def fun(x: np.ndarray) -> np.ndarray:
            return self._residuals(x[None], *args)[0]

        if self.jac == "vectorised":
            n = self.n_params

            def jac(x: np.ndarray) -> np.ndarray:
                h = 1e-7 * np.maximum(1.0, np.abs(x))
                # step into the box, as scipy does at an active bound
                h = np.where(x + h > self.upper, -h, h)
                xs = np.concatenate([x[None], x[None] + np.diag(h)])
                r = self._residuals(xs, *args)
                return ((r[1:] - r[0]) / h[:, None]).T if n else r[:0].T
        else:
            jac = self.jac
        x0 = np.clip(self._x, self.lower + 1e-9, self.upper - 1e-9)
        res = least_squares(fun, x0, jac=jac, bounds=(self.lower, self.upper), method="trf",
                            max_nfev=self.max_nfev, ftol=self.tol, xtol=self.tol, gtol=self.tol)
        self._x = res.x
        self.nfev.append(int(res.nfev))
        return res.x

    def _pose_rows(self, params: np.ndarray, root_rot: np.ndarray, root_pos: np.ndarray) -> Pose:
        f = len(params)
        local = np.broadcast_to(np.eye(3), (f, self.skeleton.n_joints, 3, 3)).copy()
        local[:, 0] = root_rot
        rots = self._block_rots(params)
        for (_, joints), rot in zip(BLOCKS, rots, strict=True):
            for n in joints:
                local[:, self.skeleton.index(n)] = rot
        return Pose(root_pos.copy(), local, np.full(f, Posture.STANDING, dtype=np.int64),
                    np.full(f, KneelStyle.MEDICAL, dtype=np.int64), np.zeros((f, 2), dtype=bool))

    def solve_sequence(self, frames: SensorFrames) -> Pose:
        """F consecutive frames of one avatar, frame by frame (each warm-started from the
        last), from a fresh state; per-frame times in ``self.frame_s``."""
        self.reset()
        frames = hold_invalid(frames)
        seg_rot, seg_pos = segment_frames(frames, self.mounts)
        n = len(frames)
        params = np.empty((n, self.n_params))
        tr = [int(r) for r in self.target_role]
        for i in range(n):
            t0 = time.perf_counter()
            params[i] = self.solve_frame(seg_rot[i, Role.PELVIS], seg_pos[i, Role.PELVIS],
                                         seg_rot[i, tr], seg_pos[i, tr])
            self.frame_s.append(time.perf_counter() - t0)
        pose = self._pose_rows(params, seg_rot[:, Role.PELVIS], seg_pos[:, Role.PELVIS])
        _, world_pos = pose.world(self.skeleton)
        for k, (joint, role) in enumerate(TARGET_JOINTS[1:]):
            err = np.linalg.norm(world_pos[:, self.skeleton.index(joint)] - seg_pos[:, role], axis=-1)
            pose.reached[:, k] = err < 0.01
        return pose
