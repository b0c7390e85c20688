"""Evaluating solved motion against ground truth: metrics, reports and plots.

:mod:`.metrics` is pure numpy. :mod:`.plot` needs matplotlib (the ``plot``
extra) and imports it only when called.
"""

from .metrics import (
    EvaluationReport,
    bone_direction_error_deg,
    excluded_frames,
    foot_contact_mask,
    foot_skating_cm_s,
    group_errors_cm,
    jitter_m_s3,
    mpjpe_cm,
    point_errors_m,
    rotation_error_deg,
    summary_table,
)
from .plot import plot_point_errors

__all__ = [
    "EvaluationReport",
    "bone_direction_error_deg",
    "excluded_frames",
    "foot_contact_mask",
    "foot_skating_cm_s",
    "group_errors_cm",
    "jitter_m_s3",
    "mpjpe_cm",
    "plot_point_errors",
    "point_errors_m",
    "rotation_error_deg",
    "summary_table",
]
