"""The natural leg solver: planted feet that step when the pelvis moves or turns
away from them, crouching, and the medical and firing kneels chosen by context,
with blended state changes.

(Scaffold: delegates to the paper's legs until the natural rules land.)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .legs import LegGeometry, LegSolution, PaperLegs
from .pose import KneelStyle


@dataclass(frozen=True)
class NaturalLegParams:
    """Named parameters of the natural leg rules (documented in docs/solvers.md)."""


@dataclass
class NaturalLegs:
    """Per-avatar leg state and solver (B avatars)."""

    geom: LegGeometry
    params: NaturalLegParams = field(default_factory=NaturalLegParams)

    def __post_init__(self) -> None:
        self._paper = PaperLegs(self.geom)

    def reset(self, n: int) -> None:
        self._paper.reset(n)

    def solve(self, root_rot: np.ndarray, root_pos: np.ndarray, floor_y: float, t_s: np.ndarray,
              kneel_style: np.ndarray) -> tuple[LegSolution, np.ndarray, np.ndarray]:
        """One tick for B avatars. root_rot (B, 3, 3), root_pos (B, 3): the pelvis segment
        from its sensor; t_s (B,) sample times (s); kneel_style (B,) the KneelStyle the
        context asks for (-1: none given). Returns (solution, posture (B,), kneel style (B,))."""
        sol = self._paper.solve(root_rot, root_pos, floor_y)
        return sol, self._paper.state.posture.copy(), np.full(len(root_pos), KneelStyle.MEDICAL)

    def solve_sequence(self, root_rot: np.ndarray, root_pos: np.ndarray, floor_y: float, t_s: np.ndarray,
                       kneel_style: np.ndarray) -> tuple[LegSolution, np.ndarray, np.ndarray]:
        """F consecutive frames of one avatar from a fresh state: the same result as F calls
        of :meth:`solve` (vectorize where it pays)."""
        self.reset(1)
        sols, postures, styles = [], [], []
        for i in range(len(root_pos)):
            s, p, k = self.solve(root_rot[i:i + 1], root_pos[i:i + 1], floor_y, t_s[i:i + 1], kneel_style[i:i + 1])
            sols.append(s)
            postures.append(p)
            styles.append(k)
        sol = LegSolution(*(np.concatenate([getattr(s, f) for s in sols]) for f in LegSolution.__dataclass_fields__))
        return sol, np.concatenate(postures), np.concatenate(styles)
