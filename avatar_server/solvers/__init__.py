"""Analytic full-body solvers. ``make_solver(name, ...)`` builds one by name."""

from __future__ import annotations

from ..calibration import Mount
from ..errors import UsageError
from ..sensors import Role
from ..skeleton import Skeleton
from .natural import NaturalSolver
from .paper import PaperSolver, paper_as_written
from .pose import KneelStyle, Pose, Posture

SOLVERS = {"natural": NaturalSolver, "paper": PaperSolver, "paper-as-written": paper_as_written}
DEFAULT_SOLVER = "natural"


def make_solver(name: str, skeleton: Skeleton, mounts: dict[Role, Mount], floor_y_m: float = 0.0):
    """A solver by name ("natural", "paper", "paper-as-written") for one skeleton, its sensor
    mounts and floor height (m)."""
    try:
        cls = SOLVERS[name]
    except KeyError:
        raise UsageError(f"unknown solver {name!r}; choose one of {', '.join(sorted(SOLVERS))}") from None
    return cls(skeleton, mounts, floor_y_m)


__all__ = ["DEFAULT_SOLVER", "SOLVERS", "KneelStyle", "Pose", "Posture", "make_solver"]
