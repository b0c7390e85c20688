"""Many sections' msgpack bytes at once (SPEC 6.1), without a msgpack call per section.

A section is a msgpack array of 9 whose layout is fixed but for the widths of its ints
and of its blob's length: ``0x99``, avatar, frame, back, ``0xcb`` + t_sensor_s (float64),
solve_us, flags, ``0xc4 0x04`` + ages, ``0x93`` + three root ints, then the blob as bin.
:func:`section_headers` writes every header (all but the blob's bytes) as rows of one
uint8 matrix, each field right-aligned in its widest form with a mask of the bytes kept;
:func:`place_headers` copies the kept bytes of each row in front of its blob in a
tick's buffer, so that each section is one contiguous slice of it. The bytes are what
``msgpack.Packer(use_bin_type=True).pack`` gives (msgpack's shortest int forms).
"""

from __future__ import annotations

import numpy as np

from .messages import N_SENSORS

# msgpack's int forms by value: the bucket of np.searchsorted(_INT_EDGES, x, "right") gives the
# encoded length, its type byte and where that byte goes in a 9-byte right-aligned field
_INT_EDGES = np.array([-2**31, -2**15, -2**7, -32, 128, 256, 2**16, 2**32], dtype=np.int64)
_INT_LEN = np.array([9, 5, 3, 2, 1, 2, 3, 5, 9], dtype=np.int64)  # int64, int32, int16, int8, fixint, uint8..64
_INT_TAG = np.array([0xd3, 0xd2, 0xd1, 0xd0, 0, 0xcc, 0xcd, 0xce, 0xcf], dtype=np.uint8)
_INT_TAG_COL = np.array([0, 4, 6, 7, 0, 7, 6, 4, 0], dtype=np.int64)  # a fixint's goes to column 0, not kept
_COLS9 = np.arange(9)

# the header's columns: each field in its widest form
_AID, _FRAME, _BACK, _TS, _SOLVE, _FLAGS, _AGES, _ROOT, _BIN = 1, 10, 19, 21, 29, 38, 41, 46, 73
HEADER_WIDTH = 78
"""Columns of a header row; a section's header is at most this many bytes."""

_TEMPLATE = np.zeros(HEADER_WIDTH, dtype=np.uint8)
_TEMPLATE[[0, _TS - 1, _AGES - 2, _AGES - 1, _ROOT - 1]] = [0x99, 0xcb, 0xc4, N_SENSORS, 0x93]
_TEMPLATE_KEEP = np.zeros(HEADER_WIDTH, dtype=bool)
_TEMPLATE_KEEP[[0, _BACK, _TS - 1, _FLAGS, _AGES - 2, _AGES - 1, _ROOT - 1]] = True
_TEMPLATE_KEEP[_TS:_TS + 8] = _TEMPLATE_KEEP[_AGES:_AGES + N_SENSORS] = True


def msgpack_ints(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(n, F) int64 -> ((n, F, 9) uint8, (n, F, 9) bool): each int's msgpack bytes right-aligned
    in 9 bytes, and which of the 9 are its bytes."""
    n, f = x.shape
    out = np.empty((n, f, 9), dtype=np.uint8)
    out[:, :, 1:] = x.astype(">i8").view(np.uint8).reshape(n, f, 8)
    b = np.searchsorted(_INT_EDGES, x, side="right")
    out.reshape(-1)[_INT_TAG_COL[b].ravel() + np.arange(0, 9 * n * f, 9)] = _INT_TAG[b].ravel()
    return out, _COLS9 >= (9 - _INT_LEN[b])[:, :, None]


def section_headers(ints: np.ndarray, back: np.ndarray, t_sensor_s: np.ndarray, flags: np.ndarray,
                    ages: np.ndarray, blob_len: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Section headers of n sections (SPEC 6.1): (n, HEADER_WIDTH) uint8 and its mask of kept bytes.

    ints: (n, 6) int64 avatar, frame, solve_us, root 0..2; back (n,) 0..127; t_sensor_s (n,)
    float64; flags (n,) 0..127; ages (n, 4) uint8; blob_len (n,) bytes of each joint blob
    (less than 2^32).
    """
    n = len(back)
    h = np.empty((n, HEADER_WIDTH), dtype=np.uint8)
    keep = np.empty((n, HEADER_WIDTH), dtype=bool)
    h[:] = _TEMPLATE
    keep[:] = _TEMPLATE_KEEP
    e, ek = msgpack_ints(ints)
    h[:, _AID:_BACK] = e[:, :2].reshape(n, 18)
    keep[:, _AID:_BACK] = ek[:, :2].reshape(n, 18)
    h[:, _SOLVE:_FLAGS] = e[:, 2]
    keep[:, _SOLVE:_FLAGS] = ek[:, 2]
    h[:, _ROOT:_BIN] = e[:, 3:].reshape(n, 27)
    keep[:, _ROOT:_BIN] = ek[:, 3:].reshape(n, 27)
    h[:, _BACK] = back
    h[:, _TS:_TS + 8] = np.asarray(t_sensor_s, dtype=">f8").reshape(n, 1).view(np.uint8)
    h[:, _FLAGS] = flags
    h[:, _AGES:_AGES + N_SENSORS] = ages
    # bin 8, 16 or 32: the type byte, then the length big-endian in 1, 2 or 4 bytes
    blob_len = np.asarray(blob_len, dtype=np.int64)
    h[:, _BIN + 1:] = blob_len.astype(">u4").reshape(n, 1).view(np.uint8)
    first = np.where(blob_len < 256, 3, np.where(blob_len < 65536, 2, 0))
    h[np.arange(n), _BIN + first] = np.where(blob_len < 256, 0xc4, np.where(blob_len < 65536, 0xc5, 0xc6))
    keep[:, _BIN:] = np.arange(5) >= first[:, None]
    return h, keep


def place_headers(buf: np.ndarray, blob_start: np.ndarray, h: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """Copy each row's kept header bytes into the uint8 buffer ``buf`` to end right before its
    blob at ``blob_start`` (n,) (the room must be free); each section's first byte, (n,)."""
    got = h[keep]
    length = np.count_nonzero(keep, axis=1)
    start = blob_start - length
    buf[np.arange(len(got)) + np.repeat(start - (np.cumsum(length) - length), length)] = got
    return start
