"""BVH motion-capture files: parsing, unit detection and forward kinematics.

Frames and units: positions come out in the file's own world frame (every clip
we use is right-handed, Y up), converted to metres with ``BvhClip.scale_to_m``.
Rotation matrices act on column vectors, ``v_parent = R_local @ v_child``.

BVH semantics used here:

* Rotation channels are degrees, composed in channel order with the first
  channel outermost: channels ``Zrotation Xrotation Yrotation`` give
  ``Rz @ Rx @ Ry``.
* A joint's local transform is translate(t) then rotate, where ``t`` is its
  OFFSET, except that position channels *replace* the matching OFFSET
  components (ACCAD writes a non-zero root OFFSET and absolute root positions;
  Bandai gives every joint position channels equal to its OFFSET).
* ``global = parent_global @ local``.

Everything except :func:`load_bvh` is pure: text or arrays in, values out.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ..errors import BvhError
from ..transforms import axis_rotation

CHANNEL_NAMES = frozenset(f"{a}{k}" for a in "XYZ" for k in ("position", "rotation"))

# Candidate file units, metres per file unit.
UNIT_CANDIDATES: dict[str, float] = {
    "m": 1.0,
    "cm": 0.01,
    "cmu": (1.0 / 0.45) * 2.54 / 100.0,  # CMU ASF length units, 0.056444 m
    "inch": 0.0254,
}
# Plausible longest bone path of a human skeleton, metres (see detect_scale_to_m).
# hi / lo is below the smallest ratio of two candidates (0.056444 / 0.0254 = 2.22).
PLAUSIBLE_SIZE_M = (1.4, 3.1)


@dataclass(frozen=True, eq=False)
class BvhClip:
    """A parsed BVH file. Arrays are read-only; lengths are in file units.

    names: joints in file order, every parent before its children.
    parents: (J,) int64 parent indices, -1 for the root.
    offsets: (J, 3) OFFSET of each joint in its parent's frame, file units.
    channels: per joint, its channel names in file order.
    end_sites: joint index -> (3,) End Site offset in that joint's frame, file
        units, for the joints that have an End Site block (even a zero one).
    motion: (F, C) raw channel values (positions in file units, rotations in degrees).
    frame_time_s: seconds per frame. scale_to_m: metres per file unit.
    source: the path, or "<string>", for messages.
    """

    names: tuple[str, ...]
    parents: np.ndarray
    offsets: np.ndarray
    channels: tuple[tuple[str, ...], ...]
    end_sites: dict[int, np.ndarray]
    motion: np.ndarray
    frame_time_s: float
    scale_to_m: float
    source: str = "<string>"

    @property
    def n_frames(self) -> int:
        return int(self.motion.shape[0])

    @property
    def n_joints(self) -> int:
        return len(self.names)

    @property
    def n_channels(self) -> int:
        return int(self.motion.shape[1])

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time_s

    @property
    def duration_s(self) -> float:
        """n_frames * frame_time_s."""
        return self.n_frames * self.frame_time_s

    def index(self, name: str) -> int:
        """Index of the joint called ``name`` (exact match); KeyError if absent."""
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(
                f"{self.source}: no joint named {name!r}; joints are {', '.join(self.names)}"
            ) from None

    def channel_start(self, joint: int) -> int:
        """Column of ``motion`` holding the joint's first channel."""
        return sum(len(c) for c in self.channels[:joint])


# --- parsing ----------------------------------------------------------------


@dataclass
class _Tok:
    text: str
    line: int


def _fail(source: str, line: int | None, msg: str) -> BvhError:
    where = f"{source}:{line}" if line is not None else source
    return BvhError(f"{where}: {msg}")


def _tokenize_hierarchy(lines: list[str]) -> tuple[list[_Tok], int | None]:
    """Tokens of the HIERARCHY part and the index of the MOTION line (or None).

    ROOT/JOINT lines become two tokens, the keyword and the whole rest of the
    line as the name, so names may contain spaces or colons.
    """
    toks: list[_Tok] = []
    for i, raw in enumerate(lines):
        line_no = i + 1
        parts = raw.split()
        if not parts:
            continue
        head = parts[0]
        if head == "MOTION":
            return toks, i
        if head in ("ROOT", "JOINT"):
            name = raw.strip()[len(head) :].strip()
            brace = name.endswith("{")
            if brace:
                name = name[:-1].strip()
            toks.append(_Tok(head, line_no))
            toks.append(_Tok(name, line_no))
            if brace:
                toks.append(_Tok("{", line_no))
            continue
        for p in parts:
            # split braces glued to other tokens, e.g. "{OFFSET" or "0}"
            for piece in re.split(r"([{}])", p):
                if piece:
                    toks.append(_Tok(piece, line_no))
    return toks, None


class _HierarchyParser:
    def __init__(self, toks: list[_Tok], source: str, last_line: int):
        self.toks = toks
        self.pos = 0
        self.source = source
        self.last_line = last_line
        self.names: list[str] = []
        self.parents: list[int] = []
        self.offsets: list[tuple[float, float, float]] = []
        self.channels: list[tuple[str, ...]] = []
        self.end_sites: dict[int, np.ndarray] = {}
        self.name_lines: dict[str, int] = {}

    def _peek(self) -> _Tok | None:
        return self.toks[self.pos] if self.pos < len(self.toks) else None

    def _next(self, expected: str) -> _Tok:
        tok = self._peek()
        if tok is None:
            raise _fail(self.source, self.last_line, f"expected {expected}, got the end of the hierarchy")
        self.pos += 1
        return tok

    def _expect(self, text: str) -> _Tok:
        tok = self._next(repr(text))
        if tok.text != text:
            raise _fail(self.source, tok.line, f"expected {text!r}, got {tok.text!r}")
        return tok

    def _number(self, what: str) -> float:
        tok = self._next(what)
        try:
            v = float(tok.text)
        except ValueError:
            raise _fail(self.source, tok.line, f"expected a number for {what}, got {tok.text!r}") from None
        if not math.isfinite(v):
            raise _fail(self.source, tok.line, f"expected a finite number for {what}, got {tok.text!r}")
        return v

    def _offset(self, owner: str) -> tuple[float, float, float]:
        self._expect("OFFSET")
        return (
            self._number(f"the x OFFSET of {owner}"),
            self._number(f"the y OFFSET of {owner}"),
            self._number(f"the z OFFSET of {owner}"),
        )

    def parse(self) -> None:
        self._expect("HIERARCHY")
        self._expect("ROOT")
        self._joint(-1)
        tok = self._peek()
        if tok is not None:
            raise _fail(
                self.source,
                tok.line,
                f"expected MOTION after the root joint's closing brace, got {tok.text!r}"
                + (" (only one ROOT is supported)" if tok.text == "ROOT" else ""),
            )

    def _joint(self, parent: int) -> None:
        name_tok = self._next("a joint name")
        name = name_tok.text
        if not name or name in ("{", "}"):
            raise _fail(self.source, name_tok.line, f"expected a joint name, got {name!r}")
        if name in self.name_lines:
            raise _fail(
                self.source,
                name_tok.line,
                f"joint name {name!r} already used on line {self.name_lines[name]}; expected unique names",
            )
        self.name_lines[name] = name_tok.line
        index = len(self.names)
        self.names.append(name)
        self.parents.append(parent)
        self.offsets.append((0.0, 0.0, 0.0))
        self.channels.append(())
        self._expect("{")
        seen_offset = seen_channels = False
        while True:
            tok = self._peek()
            if tok is None:
                raise _fail(
                    self.source,
                    self.last_line,
                    f"expected '}}' closing joint {name!r} (opened on line {name_tok.line})",
                )
            if tok.text == "OFFSET":
                if seen_offset:
                    raise _fail(self.source, tok.line, f"expected one OFFSET in joint {name!r}, got a second")
                self.offsets[index] = self._offset(f"joint {name!r}")
                seen_offset = True
            elif tok.text == "CHANNELS":
                if seen_channels:
                    raise _fail(
                        self.source, tok.line, f"expected one CHANNELS in joint {name!r}, got a second"
                    )
                self.channels[index] = self._channels(name)
                seen_channels = True
            elif tok.text == "JOINT":
                self.pos += 1
                self._joint(index)
            elif tok.text == "End":
                self._end_site(index, name)
            elif tok.text == "}":
                self.pos += 1
                break
            else:
                raise _fail(
                    self.source,
                    tok.line,
                    f"expected OFFSET, CHANNELS, JOINT, End Site or '}}' in joint {name!r}, got {tok.text!r}",
                )
        if not seen_offset:
            raise _fail(self.source, name_tok.line, f"expected an OFFSET in joint {name!r}")

    def _channels(self, name: str) -> tuple[str, ...]:
        self._expect("CHANNELS")
        tok = self._next("a channel count")
        try:
            n = int(tok.text)
        except ValueError:
            raise _fail(self.source, tok.line, f"expected a channel count, got {tok.text!r}") from None
        if not 0 <= n <= 6:
            raise _fail(self.source, tok.line, f"expected 0 to 6 channels for joint {name!r}, got {n}")
        out = []
        for _ in range(n):
            c = self._next(f"{n} channel names for joint {name!r}")
            if c.text not in CHANNEL_NAMES:
                raise _fail(
                    self.source,
                    c.line,
                    f"expected {n} channel names (Xposition ... Zrotation) for joint {name!r}, "
                    f"got {c.text!r}",
                )
            if c.text in out:
                raise _fail(
                    self.source, c.line, f"expected distinct channels in joint {name!r}, got {c.text} twice"
                )
            out.append(c.text)
        return tuple(out)

    def _end_site(self, index: int, name: str) -> None:
        tok = self._expect("End")
        site = self._next("'Site'")
        if site.text != "Site":
            raise _fail(self.source, site.line, f"expected 'End Site', got 'End {site.text}'")
        if index in self.end_sites:
            raise _fail(self.source, tok.line, f"expected one End Site in joint {name!r}, got a second")
        self._expect("{")
        self.end_sites[index] = np.array(self._offset(f"the End Site of {name!r}"))
        closing = self._next("'}' closing the End Site")
        if closing.text != "}":
            raise _fail(
                self.source,
                closing.line,
                f"expected '}}' closing the End Site of {name!r}, got {closing.text!r}",
            )


_FRAMES_RE = re.compile(r"^\s*Frames\s*:\s*(\S*)\s*$")
_FRAME_TIME_RE = re.compile(r"^\s*Frame\s+Time\s*:\s*(\S*)\s*$")


def _parse_header_value(lines: list[str], i: int, regex: re.Pattern, what: str, source: str) -> str:
    if i >= len(lines):
        raise _fail(source, len(lines), f"expected a '{what}' line after MOTION, got end of file")
    m = regex.match(lines[i])
    if m is None or not m.group(1):
        raise _fail(source, i + 1, f"expected '{what} <value>', got {lines[i].strip()!r}")
    return m.group(1)


def _parse_motion(
    lines: list[str], first: int, n_frames: int, n_channels: int, source: str, frames_line: int
) -> np.ndarray:
    """(n_frames, n_channels) values from the rows starting at line index ``first``.

    Blank lines are skipped; rows after the first ``n_frames`` are ignored.
    """
    rows: list[list[str]] = []
    row_lines: list[int] = []
    for i in range(first, len(lines)):
        parts = lines[i].split()
        if not parts:
            continue
        if len(parts) != n_channels:
            raise _fail(
                source,
                i + 1,
                f"expected {n_channels} channel values in frame {len(rows)}, got {len(parts)}",
            )
        rows.append(parts)
        row_lines.append(i + 1)
        if len(rows) == n_frames:
            break
    if len(rows) < n_frames:
        raise _fail(
            source,
            len(lines),
            f"expected {n_frames} frame rows (Frames: on line {frames_line}), found only {len(rows)}",
        )
    try:
        data = np.array(rows, dtype=np.float64)
    except ValueError:
        data = None
    if data is None:
        for r, parts in enumerate(rows):
            for c, p in enumerate(parts):
                try:
                    float(p)
                except ValueError:
                    raise _fail(
                        source, row_lines[r], f"expected a number in frame {r}, channel {c}, got {p!r}"
                    ) from None
        raise _fail(source, row_lines[0], "could not read the motion values as numbers")  # pragma: no cover
    bad = ~np.isfinite(data)
    if bad.any():
        r, c = (int(v) for v in np.argwhere(bad)[0])
        raise _fail(
            source, row_lines[r], f"expected a finite number in frame {r}, channel {c}, got {rows[r][c]!r}"
        )
    return data


def parse_bvh(text: str, *, source: str = "<string>", scale_to_m: float | None = None) -> BvhClip:
    """Parse BVH text. ``scale_to_m`` (metres per file unit) overrides unit detection.

    Raises BvhError naming ``source``, the line and what was expected.
    """
    lines = text.removeprefix("\ufeff").splitlines()  # handles LF, CRLF and CR
    toks, motion_i = _tokenize_hierarchy(lines)
    # where "end of hierarchy" errors point: the MOTION line, or the last line
    last_hier_line = motion_i + 1 if motion_i is not None else len(lines)
    hp = _HierarchyParser(toks, source, max(last_hier_line, 1))
    hp.parse()
    if motion_i is None:
        raise _fail(
            source, max(len(lines), 1), "expected a MOTION section after the hierarchy, got end of file"
        )
    if lines[motion_i].strip() != "MOTION":
        raise _fail(
            source, motion_i + 1, f"expected 'MOTION' alone on its line, got {lines[motion_i].strip()!r}"
        )

    i = motion_i + 1
    while i < len(lines) and not lines[i].strip():
        i += 1
    frames_text = _parse_header_value(lines, i, _FRAMES_RE, "Frames:", source)
    frames_line = i + 1
    try:
        n_frames = int(frames_text)
    except ValueError:
        raise _fail(source, frames_line, f"expected an integer frame count, got {frames_text!r}") from None
    if n_frames <= 0:
        raise _fail(source, frames_line, f"expected at least one frame, got Frames: {n_frames}")
    i += 1
    while i < len(lines) and not lines[i].strip():
        i += 1
    ft_text = _parse_header_value(lines, i, _FRAME_TIME_RE, "Frame Time:", source)
    try:
        frame_time = float(ft_text)
    except ValueError:
        raise _fail(source, i + 1, f"expected a number of seconds for Frame Time, got {ft_text!r}") from None
    if not (math.isfinite(frame_time) and frame_time > 0):
        raise _fail(source, i + 1, f"expected a positive Frame Time in seconds, got {ft_text!r}")

    n_channels = sum(len(c) for c in hp.channels)
    if n_channels == 0:
        raise _fail(source, motion_i + 1, "expected at least one channel in the hierarchy, got none")
    motion = _parse_motion(lines, i + 1, n_frames, n_channels, source, frames_line)

    parents = np.array(hp.parents, dtype=np.int64)
    offsets = np.array(hp.offsets, dtype=np.float64).reshape(-1, 3)
    if scale_to_m is not None:
        scale_to_m = float(scale_to_m)
        if not (math.isfinite(scale_to_m) and scale_to_m > 0):
            raise BvhError(f"{source}: scale_to_m must be a positive number, got {scale_to_m!r}")
    for a in (parents, offsets, motion, *hp.end_sites.values()):
        a.flags.writeable = False
    clip = BvhClip(
        names=tuple(hp.names),
        parents=parents,
        offsets=offsets,
        channels=tuple(hp.channels),
        end_sites=hp.end_sites,
        motion=motion,
        frame_time_s=frame_time,
        scale_to_m=1.0 if scale_to_m is None else scale_to_m,
        source=source,
    )
    if scale_to_m is None:
        clip = replace(clip, scale_to_m=detect_scale_to_m(clip))
    return clip


def load_bvh(path: str | Path, *, scale_to_m: float | None = None) -> BvhClip:
    """Read and parse a BVH file (UTF-8, undecodable bytes replaced)."""
    path = Path(path)
    text = path.read_text(encoding="utf-8", errors="replace")
    return parse_bvh(text, source=str(path), scale_to_m=scale_to_m)


# --- units ------------------------------------------------------------------


def bone_vectors(clip: BvhClip) -> np.ndarray:
    """(J, 3) vector from each joint's parent to the joint, file units, in the
    parent's frame; zero for the root and for "free" joints.

    Position channels replace OFFSET components; when they are constant over the
    clip (Bandai) their values are the bone, and when they vary (a root-like
    joint under a static parent, e.g. Bandai's ``Hips`` under ``joint_Root``)
    the joint is free and its link to the parent is not a bone.
    """
    bones = np.array(clip.offsets, dtype=float)
    col = 0
    for j, chans in enumerate(clip.channels):
        for k, name in enumerate(chans):
            if name.endswith("position"):
                v = clip.motion[:, col + k]
                if np.ptp(v) > 1e-4 * (1.0 + np.max(np.abs(v))):
                    bones[j] = 0.0
                    break
                bones[j, "XYZ".index(name[0])] = v[0]
        col += len(chans)
    bones[clip.parents < 0] = 0.0
    return bones


def skeleton_size(parents: np.ndarray, bones: np.ndarray) -> float:
    """Length of the longest path between two joints along the bones, in the
    units of ``bones`` ((J, 3), see :func:`bone_vectors`).

    For a human this is fingertip to fingertip or head to toe, and it does not
    depend on the pose or on how the rest pose is oriented. On the dev clips it
    is 1.15-1.4 times the standing height (zig-zag offsets, clavicles).
    """
    parents = np.asarray(parents)
    n = len(parents)
    lengths = np.linalg.norm(np.asarray(bones, dtype=float).reshape(n, 3), axis=1)
    first = np.zeros(n)  # longest and second-longest branch down from each joint
    second = np.zeros(n)
    best = 0.0
    # every child comes after its parent, so a reverse sweep finishes children first
    for j in range(n - 1, -1, -1):
        best = max(best, first[j] + second[j])
        p = parents[j]
        if p >= 0:
            branch = first[j] + lengths[j]
            if branch > first[p]:
                second[p], first[p] = first[p], branch
            elif branch > second[p]:
                second[p] = branch
    return float(best)


def detect_scale_to_m(clip: BvhClip) -> float:
    """Metres per file unit, chosen from UNIT_CANDIDATES (m, cm, CMU ASF units, inches).

    The measure is :func:`skeleton_size` of the bones, which does not depend on
    any frame's pose. A candidate fits when it puts that size in
    PLAUSIBLE_SIZE_M (1.4-3.1 m, i.e. a standing height of roughly 1.0-2.6 m);
    the window is narrower than the ratio of any two candidates, so at most one
    fits. If none does, BvhError asks for an explicit ``scale_to_m``.
    """
    size = skeleton_size(clip.parents, bone_vectors(clip))
    lo, hi = PLAUSIBLE_SIZE_M
    fits = [s for s in UNIT_CANDIDATES.values() if lo <= size * s <= hi]
    if len(fits) != 1:
        tried = ", ".join(f"{k}: {size * s:.3g} m" for k, s in UNIT_CANDIDATES.items())
        raise BvhError(
            f"{clip.source}: cannot tell the length unit: the longest bone path is {size:.4g} file units "
            f"and no candidate unit puts it in {lo}-{hi} m ({tried}); pass scale_to_m explicitly"
        )
    return fits[0]


# --- forward kinematics -----------------------------------------------------


def _select_frames(motion: np.ndarray, frames) -> np.ndarray:
    if frames is None:
        return motion
    if isinstance(frames, (int, np.integer)):
        return motion[[int(frames)]]
    out = motion[frames]
    if out.ndim != 2:
        raise IndexError(f"frames must select a (F, C) block of motion, got shape {out.shape}")
    return out


def bvh_forward_kinematics(
    clip: BvhClip, frames: slice | np.ndarray | int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """World rotations (F, J, 3, 3) and world positions (F, J, 3) in metres.

    The world frame is the file's own (Y up for every dev clip). ``frames``
    selects motion rows (slice, index array, boolean mask, or one int giving F=1).
    """
    motion = _select_frames(clip.motion, frames)
    f = motion.shape[0]
    j_count = clip.n_joints
    world_rot = np.empty((f, j_count, 3, 3))
    world_pos = np.empty((f, j_count, 3))
    scale = clip.scale_to_m
    col = 0
    for j in range(j_count):
        chans = clip.channels[j]
        t = np.broadcast_to(clip.offsets[j] * scale, (f, 3))
        rot = None
        replaced = False
        for k, name in enumerate(chans):
            values = motion[:, col + k]
            axis = "XYZ".index(name[0])
            if name.endswith("position"):
                if not replaced:
                    t = t.copy()
                    replaced = True
                t[:, axis] = values * scale
            else:
                r = axis_rotation(name[0].lower(), np.radians(values))
                rot = r if rot is None else rot @ r
        col += len(chans)
        if rot is None:
            rot = np.broadcast_to(np.eye(3), (f, 3, 3))
        p = clip.parents[j]
        if p < 0:
            world_rot[:, j] = rot
            world_pos[:, j] = t
        else:
            pr = world_rot[:, p]
            world_rot[:, j] = pr @ rot
            world_pos[:, j] = world_pos[:, p] + np.einsum("fij,fj->fi", pr, t)
    return world_rot, world_pos


def end_site_positions(
    clip: BvhClip, world_rot: np.ndarray, world_pos_m: np.ndarray
) -> dict[int, np.ndarray]:
    """World positions (F, 3) in metres of every End Site, keyed by its joint index.

    ``world_rot`` (F, J, 3, 3) and ``world_pos_m`` (F, J, 3) are FK outputs.
    """
    out = {}
    for j, e in clip.end_sites.items():
        out[j] = world_pos_m[..., j, :] + np.einsum(
            "...ij,j->...i", world_rot[..., j, :, :], e * clip.scale_to_m
        )
    return out
