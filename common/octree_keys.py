"""OctoMap's key space: 16 levels, key = floor(coord / resolution) + 32768 per axis.

A leaf at depth ``d`` (0 = root, 16 = finest) is named by the key of its minimum corner cell
with the low ``16 - d`` bits cleared. Morton codes interleave the three 16-bit keys with x in
the lowest bit, which is OctoMap's child order (child index = x | y << 1 | z << 2), so sorting
leaves by Morton code gives the order OctoMap writes them in.
"""

from __future__ import annotations

import numba as nb
import numpy as np
import numpy.typing as npt

TREE_DEPTH = 16
KEY_OFFSET = 1 << (TREE_DEPTH - 1)  # 32768
MAX_KEY = (1 << TREE_DEPTH) - 1

FloatArray = npt.NDArray[np.float64]
KeyArray = npt.NDArray[np.uint16]
CodeArray = npt.NDArray[np.uint64]


def check_resolution(resolution: float) -> float:
    res = float(resolution)
    if not np.isfinite(res) or res <= 0.0:
        raise ValueError(f"resolution must be a positive finite number, got {resolution!r}")
    return res


def coord_to_key(points: npt.ArrayLike, resolution: float) -> KeyArray:
    """Keys of the finest cells holding ``points`` (N x 3). Raises if any is outside the tree."""
    pts = np.asarray(points, dtype=np.float64)
    keys = np.floor(pts * (1.0 / resolution)).astype(np.int64) + KEY_OFFSET
    if keys.size and (keys.min() < 0 or keys.max() > MAX_KEY):
        raise ValueError(
            f"points outside the map's key space (|coord| < {KEY_OFFSET * resolution:g} m)"
        )
    return keys.astype(np.uint16)


def key_to_coord(
    keys: npt.ArrayLike, resolution: float, depth: npt.ArrayLike = TREE_DEPTH
) -> FloatArray:
    """Centres of the cells named by ``keys`` (min-corner keys) at ``depth``."""
    k = np.asarray(keys, dtype=np.float64)
    d = np.asarray(depth, dtype=np.int64)
    size_cells = np.left_shift(1, TREE_DEPTH - d).astype(np.float64)
    if size_cells.ndim:
        size_cells = size_cells[:, None]
    return (k - KEY_OFFSET + 0.5 * size_cells) * resolution


@nb.njit(cache=True, inline="always")
def _spread3(v: np.uint64) -> np.uint64:
    # Spread the low 16 bits of v so that bit i lands at bit 3i.
    v = v & np.uint64(0xFFFF)
    v = (v | (v << np.uint64(16))) & np.uint64(0x00FF0000FF0000FF)
    v = (v | (v << np.uint64(8))) & np.uint64(0xF00F00F00F00F00F)
    v = (v | (v << np.uint64(4))) & np.uint64(0x30C30C30C30C30C3)
    v = (v | (v << np.uint64(2))) & np.uint64(0x9249249249249249)
    return v


@nb.njit(cache=True, inline="always")
def _compact3(v: np.uint64) -> np.uint64:
    v = v & np.uint64(0x9249249249249249)
    v = (v | (v >> np.uint64(2))) & np.uint64(0x30C30C30C30C30C3)
    v = (v | (v >> np.uint64(4))) & np.uint64(0xF00F00F00F00F00F)
    v = (v | (v >> np.uint64(8))) & np.uint64(0x00FF0000FF0000FF)
    v = (v | (v >> np.uint64(16))) & np.uint64(0xFFFF)
    return v


@nb.njit(cache=True, inline="always")
def morton3(kx: np.uint64, ky: np.uint64, kz: np.uint64) -> np.uint64:
    return _spread3(kx) | (_spread3(ky) << np.uint64(1)) | (_spread3(kz) << np.uint64(2))


@nb.njit(cache=True)
def _encode(keys: np.ndarray, out: np.ndarray) -> None:
    for i in range(keys.shape[0]):
        out[i] = morton3(np.uint64(keys[i, 0]), np.uint64(keys[i, 1]), np.uint64(keys[i, 2]))


@nb.njit(cache=True)
def _decode(codes: np.ndarray, out: np.ndarray) -> None:
    for i in range(codes.shape[0]):
        c = np.uint64(codes[i])
        out[i, 0] = _compact3(c)
        out[i, 1] = _compact3(c >> np.uint64(1))
        out[i, 2] = _compact3(c >> np.uint64(2))


def keys_to_morton(keys: npt.ArrayLike) -> CodeArray:
    k = np.ascontiguousarray(keys, dtype=np.uint16).reshape(-1, 3)
    out = np.empty(k.shape[0], dtype=np.uint64)
    _encode(k, out)
    return out


def morton_to_keys(codes: npt.ArrayLike) -> KeyArray:
    c = np.ascontiguousarray(codes, dtype=np.uint64).reshape(-1)
    out = np.empty((c.shape[0], 3), dtype=np.uint16)
    _decode(c, out)
    return out
