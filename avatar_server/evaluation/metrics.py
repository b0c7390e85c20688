"""Evaluation metrics: solved motion against ground truth, pure numpy.

Inputs are arrays over frames: points (F, P, 3) in metres in one world frame
(Y up, so the floor plane is x-z), rotations (F, K, 3, 3), time steps in
seconds. Outputs are in centimetres (cm/s for speeds, degrees for angles)
where the name says so.

Missing data: a point with any non-finite coordinate (NaN) in the solved or
the true array is missing. The per-frame functions return NaN there; the
averaging functions exclude every frame in which a selected point is missing
(:func:`excluded_frames` counts them) and never warn. A mean over nothing is
NaN.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

__all__ = [
    "EvaluationReport",
    "bone_direction_error_deg",
    "excluded_frames",
    "foot_contact_mask",
    "foot_skating_cm_s",
    "group_errors_cm",
    "jitter_m_s3",
    "mpjpe_cm",
    "point_errors_m",
    "rotation_error_deg",
    "summary_table",
]


def _points(a, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    if a.ndim != 3 or a.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (F, P, 3), not {a.shape}")
    return a


def _pair(pred, true, points) -> tuple[np.ndarray, np.ndarray]:
    pred, true = _points(pred, "pred"), _points(true, "true")
    if pred.shape != true.shape:
        raise ValueError(f"pred {pred.shape} and true {true.shape} must have the same shape")
    if points is not None:
        idx = np.asarray(points, dtype=np.int64)
        pred, true = pred[:, idx], true[:, idx]
    return pred, true


def _mean(values: np.ndarray) -> float:
    """Mean of the finite entries, NaN when there are none (no warning)."""
    values = np.asarray(values, dtype=float)
    ok = np.isfinite(values)
    return float(values[ok].mean()) if ok.any() else math.nan


def _valid_frames(err: np.ndarray) -> np.ndarray:
    """(F,) True for frames whose errors (F, P) are all finite (and P > 0)."""
    return np.all(np.isfinite(err), axis=1) & (err.shape[1] > 0)


def point_errors_m(pred, true) -> np.ndarray:
    """Euclidean distance (F, P), metres, between solved and true points (F, P, 3).

    NaN where either point is missing; no alignment.
    """
    pred, true = _pair(pred, true, None)
    with np.errstate(invalid="ignore"):
        return np.linalg.norm(pred - true, axis=-1)


def excluded_frames(pred, true, points: Sequence[int] | None = None) -> int:
    """How many frames the averaging metrics drop: a selected point is missing in pred or true."""
    pred, true = _pair(pred, true, points)
    ok = np.all(np.isfinite(pred), axis=(1, 2)) & np.all(np.isfinite(true), axis=(1, 2))
    return int(np.count_nonzero(~ok))


def mpjpe_cm(pred, true, points: Sequence[int] | None = None) -> float:
    """Mean per-joint position error, cm: the mean over frames of the mean over points.

    pred, true: (F, P, 3) metres; points: indices into P (default all). No
    alignment (root, scale or rotation). Frames with a missing selected point are
    excluded; NaN if no frame is left.
    """
    pred, true = _pair(pred, true, points)
    err = point_errors_m(pred, true)
    ok = _valid_frames(err)
    if not ok.any():
        return math.nan
    return float(err[ok].mean(axis=1).mean() * 100.0)


def group_errors_cm(pred, true, groups: Mapping[str, Sequence[int]]) -> dict[str, float]:
    """:func:`mpjpe_cm` of each named group of point indices, cm; keeps the groups' order."""
    return {name: mpjpe_cm(pred, true, idx) for name, idx in groups.items()}


def jerk_m_s3(pos, dt_s: float) -> np.ndarray:
    """Jerk magnitudes (F - 3, P), m/s^3: |third finite difference| / dt^3 of frames t..t+3
    (exact for a cubic trajectory), NaN where a window touches a missing point.

    pos: (F, P, 3) or (F, 3) metres sampled every ``dt_s`` seconds; empty with fewer than
    4 frames.
    """
    pos = np.asarray(pos, dtype=float)
    if pos.ndim == 2:
        pos = pos[:, None, :]
    pos = _points(pos, "pos")
    dt_s = _positive(dt_s, "dt_s")
    if pos.shape[0] < 4:
        return np.zeros((0, pos.shape[1]))
    d3 = pos[3:] - 3.0 * pos[2:-1] + 3.0 * pos[1:-2] - pos[:-3]
    with np.errstate(invalid="ignore"):
        return np.linalg.norm(d3, axis=-1) / dt_s**3


def jitter_m_s3(pos, dt_s: float) -> float:
    """Mean jerk magnitude, m/s^3 (:func:`jerk_m_s3` over frames and points); windows that
    touch a missing point are excluded; NaN with fewer than 4 frames."""
    j = jerk_m_s3(pos, dt_s)
    if not len(j):
        return math.nan
    with np.errstate(invalid="ignore"):
        return _mean(j)


def _positive(x: float, name: str) -> float:
    x = float(x)
    if not (math.isfinite(x) and x > 0):
        raise ValueError(f"{name} must be a positive number of seconds, not {x!r}")
    return x


def _speed(pos: np.ndarray, dt_s: float) -> np.ndarray:
    """Speed (F, K) of points (F, K, d) by central differences (one-sided at the ends), per s."""
    if pos.shape[0] < 2:
        return np.zeros(pos.shape[:2])
    with np.errstate(invalid="ignore"):
        return np.linalg.norm(np.gradient(pos, dt_s, axis=0), axis=-1)


def foot_contact_mask(
    foot_pos,
    dt_s: float,
    floor_y_m: float,
    height_tol_m: float = 0.05,
    speed_tol_m_s: float = 0.2,
) -> np.ndarray:
    """(F, K) bool: the true foot point is planted, i.e. near the floor and slow.

    foot_pos: (F, K, 3) metres, usually K = 2 (left, right ankle or toe) from the
    ground truth. Planted means ``y - floor_y_m <= height_tol_m`` and the 3-D
    speed (central differences, m/s) is at most ``speed_tol_m_s``. Missing
    points are never planted.
    """
    foot_pos = _points(foot_pos, "foot_pos")
    dt_s = _positive(dt_s, "dt_s")
    speed = _speed(foot_pos, dt_s)
    with np.errstate(invalid="ignore"):
        low = foot_pos[..., 1] - float(floor_y_m) <= height_tol_m
        return low & (speed <= speed_tol_m_s)


def foot_skating_cm_s(pred_foot, contact_mask, dt_s: float) -> float:
    """Mean horizontal (x, z) speed of the solved foot while the true foot is planted, cm/s.

    pred_foot: (F, K, 3) metres; contact_mask: (F, K) bool from
    :func:`foot_contact_mask` on the ground truth. Speed by central differences
    (one-sided at the ends). NaN when no frame is in contact.
    """
    pred_foot = _points(pred_foot, "pred_foot")
    dt_s = _positive(dt_s, "dt_s")
    mask = np.asarray(contact_mask, dtype=bool)
    if mask.shape != pred_foot.shape[:2]:
        raise ValueError(f"contact_mask must have shape {pred_foot.shape[:2]}, not {mask.shape}")
    speed = _speed(pred_foot[..., [0, 2]], dt_s)
    return _mean(speed[mask]) * 100.0


def bone_direction_error_deg(pred, true, bones: Iterable[tuple[int, int]]) -> float:
    """Mean angle, degrees, between solved and true bone vectors (parent point -> child point).

    pred, true: (F, P, 3); bones: (parent index, child index) pairs into P. The
    mean is over frames and bones; missing or zero-length bones are skipped.
    """
    pred, true = _pair(pred, true, None)
    pairs = np.asarray(list(bones), dtype=np.int64).reshape(-1, 2)
    a = pred[:, pairs[:, 1]] - pred[:, pairs[:, 0]]
    b = true[:, pairs[:, 1]] - true[:, pairs[:, 0]]
    with np.errstate(invalid="ignore"):
        cross = np.linalg.norm(np.cross(a, b), axis=-1)
        dot = np.sum(a * b, axis=-1)
        ang = np.degrees(np.arctan2(cross, dot))
        degenerate = (np.linalg.norm(a, axis=-1) < 1e-12) | (np.linalg.norm(b, axis=-1) < 1e-12)
    return _mean(np.where(degenerate, np.nan, ang))


def rotation_error_deg(pred_rot, true_rot) -> float:
    """Mean geodesic angle, degrees, between solved and true rotations.

    pred_rot, true_rot: (..., 3, 3) rotation matrices, e.g. (F, K, 3, 3) world
    joint frames. The angle of ``pred^T @ true`` in [0, 180]; the mean is over
    all leading axes; missing (NaN) rotations are skipped.
    """
    p = np.asarray(pred_rot, dtype=float)
    t = np.asarray(true_rot, dtype=float)
    if p.shape != t.shape or p.shape[-2:] != (3, 3):
        raise ValueError(f"pred_rot {p.shape} and true_rot {t.shape} must both be (..., 3, 3)")
    with np.errstate(invalid="ignore"):
        r = np.swapaxes(p, -1, -2) @ t
        cos2 = np.trace(r, axis1=-2, axis2=-1) - 1.0  # 2 cos(angle)
        axis = np.stack(
            [r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1
        )
        ang = np.degrees(np.arctan2(np.linalg.norm(axis, axis=-1), cos2))  # atan2(2 sin, 2 cos)
    return _mean(ang)


# --- reports ----------------------------------------------------------------------


def _plain(x):
    """JSON-ready value: numpy scalars to Python, non-finite floats to None."""
    if isinstance(x, Mapping):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        x = float(x)
        return x if math.isfinite(x) else None
    return x


def _num(x: float | None, digits: int = 2) -> str:
    if x is None or not math.isfinite(float(x)):
        return "-"
    return f"{float(x):.{digits}f}"


@dataclass
class EvaluationReport:
    """The evaluation of one solver on one clip. NaN (None in JSON) means "not measured".

    clip: clip name. solver: solver name. frames: frames evaluated (after
    trimming). fps: frame rate of the evaluated motion, Hz.
    mpjpe_cm: mean per-joint position error over the evaluated points, cm.
    groups_cm: MPJPE per named joint group ("arms", "legs", ...), cm.
    rotation_error_deg: mean geodesic error of world joint rotations, degrees.
    bone_direction_error_deg: mean angle between solved and true bone vectors, degrees.
    jitter_solved_m_s3, jitter_true_m_s3: mean jerk of the solved and true points, m/s^3.
    foot_skating_cm_s: mean horizontal speed of solved feet on true contact frames, cm/s.
    foot_skating_true_cm_s: the same for the true feet (the floor the metric itself sets), cm/s.
    solve_ms_per_frame: mean wall-clock solve time per frame, ms.
    frames_excluded: frames dropped for missing data.
    extra: any further named numbers. notes: free text (settings, warnings).
    """

    clip: str
    solver: str = ""
    frames: int = 0
    fps: float = math.nan
    mpjpe_cm: float = math.nan
    groups_cm: dict[str, float] = field(default_factory=dict)
    rotation_error_deg: float = math.nan
    bone_direction_error_deg: float = math.nan
    jitter_solved_m_s3: float = math.nan
    jitter_true_m_s3: float = math.nan
    foot_skating_cm_s: float = math.nan
    foot_skating_true_cm_s: float = math.nan
    solve_ms_per_frame: float = math.nan
    frames_excluded: int = 0
    extra: dict[str, float] = field(default_factory=dict)
    notes: str = ""

    @property
    def label(self) -> str:
        """Row label "clip / solver" (just the clip when there is no solver name)."""
        return f"{self.clip} / {self.solver}" if self.solver else self.clip

    def to_json_dict(self) -> dict:
        """Every field by name as plain Python values (floats, ints, str, dicts); NaN becomes None."""
        return _plain(asdict(self))

    @classmethod
    def from_json_dict(cls, data: Mapping) -> EvaluationReport:
        """Inverse of :meth:`to_json_dict` (None back to NaN); unknown keys raise ValueError."""
        known = set(cls.__dataclass_fields__)
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown EvaluationReport field(s) {sorted(unknown)}")

        def nan(v):
            return math.nan if v is None else v

        kw = {k: nan(v) for k, v in data.items()}
        for k in ("groups_cm", "extra"):
            if k in kw:
                kw[k] = {n: float(nan(v)) for n, v in dict(kw[k]).items()}
        return cls(**kw)

    def format_table(self) -> str:
        """A readable multi-line summary: headline numbers, then one line per joint group."""
        head = f"{self.label}: {self.frames} frames at {_num(self.fps, 1)} fps"
        if self.frames_excluded:
            head += f" ({self.frames_excluded} excluded for missing data)"
        rows = [
            ("MPJPE", _num(self.mpjpe_cm), "cm"),
            *((f"  {g}", _num(v), "cm") for g, v in self.groups_cm.items()),
            ("rotation error", _num(self.rotation_error_deg), "deg"),
            ("bone direction error", _num(self.bone_direction_error_deg), "deg"),
            ("jitter solved", _num(self.jitter_solved_m_s3, 1), "m/s^3"),
            ("jitter true", _num(self.jitter_true_m_s3, 1), "m/s^3"),
            ("foot skating", _num(self.foot_skating_cm_s), "cm/s"),
            ("foot skating (true)", _num(self.foot_skating_true_cm_s), "cm/s"),
            ("solve time", _num(self.solve_ms_per_frame, 3), "ms/frame"),
            *((f"{k}", _num(v, 3), "") for k, v in self.extra.items()),
        ]
        w_name = max(len(r[0]) for r in rows)
        w_val = max(len(r[1]) for r in rows)
        lines = [head] + [f"  {n:<{w_name}}  {v:>{w_val}} {u}".rstrip() for n, v, u in rows]
        if self.notes:
            lines.append(f"  note: {self.notes}")
        return "\n".join(lines)


def summary_table(
    reports: Sequence[EvaluationReport], groups: Sequence[str], *, label: str = "clip / solver"
) -> str:
    """One aligned text table: a row per report, columns MPJPE (cm) and each group (cm).

    Rows are labelled ``report.label`` ("clip / solver"); ``label`` heads that
    column. After them come mean rows over the reports (missing values
    skipped): one "mean" row, or one "mean / <solver>" row per solver when the
    reports come from more than one solver. A group a report lacks shows "-".
    """
    cols = ["MPJPE", *groups]

    def values(r: EvaluationReport) -> list[float]:
        return [r.mpjpe_cm, *(r.groups_cm.get(g, math.nan) for g in groups)]

    body = [(r.label, values(r)) for r in reports]
    solvers = list(dict.fromkeys(r.solver for r in reports))
    subsets = (
        [("mean", list(reports))]
        if len(solvers) <= 1
        else [(f"mean / {s}", [r for r in reports if r.solver == s]) for s in solvers]
    )
    means = [
        (name, [_mean(np.array([values(r)[c] for r in rs])) for c in range(len(cols))])
        for name, rs in subsets
        if rs
    ]
    text_rows = [(name, [_num(v) for v in vals]) for name, vals in body + means]
    w_label = max([len(label)] + [len(n) for n, _ in text_rows])
    widths = [max([len(c)] + [len(v[i]) for _, v in text_rows]) for i, c in enumerate(cols)]

    def line(name: str, cells: Sequence[str]) -> str:
        return "  ".join([f"{name:<{w_label}}", *(f"{c:>{w}}" for c, w in zip(cells, widths, strict=True))])

    out = [line(label, cols), line("-" * w_label, ["-" * w for w in widths])]
    out += [line(n, v) for n, v in text_rows[: len(body)]]
    out.append(line("-" * w_label, ["-" * w for w in widths]))
    out += [line(n, v) for n, v in text_rows[len(body) :]]
    out.append("values in cm")
    return "\n".join(out)
