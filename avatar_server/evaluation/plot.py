"""PNG plots of evaluation results. Needs matplotlib (``pip install avatar-server[plot]``).

matplotlib is imported inside the function and drawn with the Agg canvas on a
bare ``Figure``: no display, no pyplot global state, no backend switch.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from ..errors import UsageError

__all__ = ["plot_point_errors", "GROUPS_PER_PLOT"]

GROUPS_PER_PLOT = 8
"""At most this many groups share one PNG; more groups spill into further files."""


def _safe_name(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._") or "clip"


def plot_point_errors(
    path_dir: str | Path, clip_name: str, t_s, errors_cm: Mapping[str, np.ndarray]
) -> list[Path]:
    """Write PNG(s) of position error over time, one line per joint group.

    path_dir: output folder (created if missing). clip_name: plot title and file
    stem (``<clip>_errors.png``, then ``<clip>_errors_2.png`` ... when there are
    more than :data:`GROUPS_PER_PLOT` groups). t_s: (F,) frame times, seconds.
    errors_cm: group name -> (F,) error in cm, or (F, P) per-point errors, which
    are averaged over the points (NaN, missing, is skipped and leaves gaps).
    Returns the paths written. Raises UsageError if matplotlib is missing or a
    series does not have F frames.
    """
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as e:
        raise UsageError(f"plotting needs matplotlib: pip install avatar-server[plot] ({e})") from e

    t_s = np.asarray(t_s, dtype=float).reshape(-1)
    series: dict[str, np.ndarray] = {}
    for name, err in errors_cm.items():
        err = np.asarray(err, dtype=float)
        if err.shape[:1] != t_s.shape or err.ndim > 2:
            raise UsageError(
                f"errors_cm[{name!r}] has shape {err.shape}; expected ({t_s.size},) or ({t_s.size}, P)"
            )
        if err.ndim == 2:
            ok = np.isfinite(err)
            n = ok.sum(axis=1)
            err = np.where(n > 0, np.where(ok, err, 0.0).sum(axis=1) / np.maximum(n, 1), np.nan)
        series[str(name)] = err

    out_dir = Path(path_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    names = list(series)
    chunks = [names[i : i + GROUPS_PER_PLOT] for i in range(0, len(names), GROUPS_PER_PLOT)] or [[]]
    stem = _safe_name(clip_name)
    paths = []
    for k, chunk in enumerate(chunks, start=1):
        fig = Figure(figsize=(10, 4.5), dpi=100)
        FigureCanvasAgg(fig)
        ax = fig.add_subplot(1, 1, 1)
        for name in chunk:
            ax.plot(t_s, series[name], label=name, linewidth=1.0)
        ax.set_xlabel("time (s)")
        ax.set_ylabel("position error (cm)")
        part = f" ({k}/{len(chunks)})" if len(chunks) > 1 else ""
        ax.set_title(f"{clip_name}: error per joint group{part}")
        ax.set_ylim(bottom=0.0)
        ax.grid(True, alpha=0.3)
        if chunk:
            ax.legend(loc="upper right", fontsize="small", ncols=2)
        fig.tight_layout()
        path = out_dir / (f"{stem}_errors.png" if k == 1 else f"{stem}_errors_{k}.png")
        fig.savefig(path, format="png")
        paths.append(path)
    return paths
