"""The joint table shared by every language: ``protocol/joints.csv``.

87 joints: the H-Anim LOA-2 limbs, hands and feet with the full LOA-3 spine
(vl5..vl1, vt12..vt1, vc7..vc1) and skullbase, in an order where every parent
comes before its children. Names are ISO/IEC 19774-1:2019 (H-Anim 2.0).
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class JointTable:
    """Joint names, parent indices (-1 for the root), aliases and default centres (m)."""

    names: tuple[str, ...]
    parents: np.ndarray
    hanim1_alias: tuple[str, ...]
    vrm: tuple[str, ...]
    unity: tuple[str, ...]
    default_centres_m: np.ndarray

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"no joint named {name!r} in the joint table") from None


def _joint_table_text() -> str:
    packaged = resources.files("avatar_server").joinpath("_protocol/joints.csv")
    if packaged.is_file():
        return packaged.read_text(encoding="utf-8")
    repo = Path(__file__).resolve().parent.parent / "protocol" / "joints.csv"
    return repo.read_text(encoding="utf-8")


def parse_joint_table(text: str) -> JointTable:
    """Parse the CSV text of ``protocol/joints.csv`` (lines starting with # are comments)."""
    lines = [ln for ln in text.splitlines() if ln and not ln.startswith("#")]
    rows = list(csv.DictReader(io.StringIO("\n".join(lines))))
    names = tuple(r["name"] for r in rows)
    index = {n: i for i, n in enumerate(names)}
    parents = []
    for i, r in enumerate(rows):
        if int(r["index"]) != i:
            raise ValueError(f"joint table row {i} has index {r['index']}")
        p = r["parent"]
        if p and index.get(p, i) >= i:
            raise ValueError(f"joint {r['name']!r}: parent {p!r} must come before it")
        parents.append(index[p] if p else -1)
    return JointTable(
        names=names,
        parents=np.array(parents, dtype=np.int64),
        hanim1_alias=tuple(r["hanim1_alias"] for r in rows),
        vrm=tuple(r["vrm"] for r in rows),
        unity=tuple(r["unity"] for r in rows),
        default_centres_m=np.array([[float(r[a]) for a in "xyz"] for r in rows]),
    )


@lru_cache(maxsize=1)
def joint_table() -> JointTable:
    """The project's joint table (cached)."""
    return parse_joint_table(_joint_table_text())
