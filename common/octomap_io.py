"""Read and write OctoMap's `.bt` (binary, occupancy only) and `.ot` (full values) files.

Byte-exact with OctoMap 1.10: `write_bt` emits what ``OcTree::writeBinaryConst`` emits and
`write_ot` what ``AbstractOcTree::write`` emits, given the same leaves. Both files are a text
header followed by the tree in depth-first pre-order (children in index order
``x | y << 1 | z << 2``), i.e. the Morton order `LeafSet` uses:

- ``.bt``: one record per *inner* node (the root is always one), 2 bytes holding 2 bits per
  child, children 0-3 in the first byte: 00 unknown, 01 occupied leaf, 10 free leaf, 11 inner.
- ``.ot``: one record per node: float32 log-odds (``ColorOcTree``: then 3 bytes r, g, b), then
  a byte with bit i set when child i exists. Nodes without children are the leaves.

Parsing and emitting run in numba kernels with explicit stacks (the tree is at most 16 deep).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numba as nb
import numpy as np
import numpy.typing as npt

from octodiff.common.leaves import LeafSet
from octodiff.common.octree_keys import (
    TREE_DEPTH,
    check_resolution,
    keys_to_morton,
    morton_to_keys,
)

__all__ = [
    "CLAMPING_MAX_LOG_ODDS",
    "CLAMPING_MIN_LOG_ODDS",
    "OctomapFile",
    "OctomapFormatError",
    "load_octomap",
    "read_octomap",
    "save_octomap",
    "write_bt",
    "write_ot",
]

BT_MAGIC = b"# Octomap OcTree binary file"
OT_MAGIC = b"# Octomap OcTree file"
_COMMENT = b"\n# (feel free to add / change comments, but leave the first line as it is!)\n#\n"


def _logodds(p: float) -> np.float32:
    # OctoMap's logodds(): computed in double, then narrowed to float.
    return np.float32(np.log(p / (1.0 - p)))


# What OcTree's constructor sets (setClampingThresMin(0.1192), setClampingThresMax(0.971)):
# readBinary gives every free leaf the minimum and every occupied leaf the maximum.
CLAMPING_MIN_LOG_ODDS: float = float(_logodds(0.1192))
CLAMPING_MAX_LOG_ODDS: float = float(_logodds(0.971))
OCCUPANCY_THRESHOLD_LOG_ODDS: float = float(_logodds(0.5))  # 0.0

# Bytes of node payload after the float32 value in .ot files, per tree id.
_OT_EXTRA = {"OcTree": 0, "ColorOcTree": 3}
_KNOWN_IDS = tuple(_OT_EXTRA)
_NEG_FLT_MAX = np.float32(-np.finfo(np.float32).max)  # getMaxChildLogOdds() starts here
_WHITE = 255  # ColorOcTreeNode's "no colour set"

U8Array = npt.NDArray[np.uint8]
U64Array = npt.NDArray[np.uint64]
F32Array = npt.NDArray[np.float32]
I64Array = npt.NDArray[np.int64]


class OctomapFormatError(ValueError):
    """The bytes are not a well-formed OctoMap `.bt`/`.ot` file."""


@dataclass(frozen=True)
class OctomapFile:
    tree_id: str
    resolution: float
    leaves: LeafSet
    num_nodes: int  # the header's size: inner nodes + leaves
    file_format: Literal["bt", "ot"] = "bt"
    colors: U8Array | None = None  # (N, 3) r, g, b per leaf, for ColorOcTree .ot files


# --------------------------------------------------------------------------------------------
# header


@dataclass(frozen=True)
class _Header:
    tree_id: str
    size: int
    resolution: float
    data_start: int


_TOKEN = re.compile(rb"\S+")
_UINT = re.compile(rb"[0-9]+")


def _skip_line(data: bytes, pos: int) -> int:
    nl = data.find(b"\n", pos)
    return len(data) if nl < 0 else nl + 1


def _parse_header(data: bytes, pos: int, kind: str) -> _Header:
    # Mirrors AbstractOcTree::readHeader: whitespace-separated tokens in any order until the
    # token "data"; '#' tokens and unknown keywords skip to the end of their line, and a
    # keyword's value may even sit on the next line (istream >> skips newlines too).
    tree_id: str | None = None
    size_tok: bytes | None = None
    res_tok: bytes | None = None
    data_start = -1
    while True:
        m = _TOKEN.search(data, pos)
        if m is None:
            break
        tok = m.group()
        pos = m.end()
        if tok == b"data":
            data_start = _skip_line(data, pos)
            break
        if tok.startswith(b"#"):
            pos = _skip_line(data, pos)
        elif tok in (b"id", b"size", b"res"):
            v = _TOKEN.search(data, pos)
            if v is None:
                break
            pos = v.end()
            if tok == b"id":
                tree_id = v.group().decode("latin-1")
            elif tok == b"size":
                size_tok = v.group()
            else:
                res_tok = v.group()
        else:
            pos = _skip_line(data, pos)  # OctoMap warns and skips unknown keywords
    if data_start < 0:
        raise OctomapFormatError(f".{kind} header has no 'data' line (truncated header?)")
    if tree_id is None:
        raise OctomapFormatError(f".{kind} header has no 'id' line")
    if tree_id == "1":
        tree_id = "OcTree"  # OctoMap's deprecated id, renamed the same way
    if tree_id not in _KNOWN_IDS:
        raise OctomapFormatError(
            f"unknown tree id {tree_id[:40]!r} in .{kind} header "
            f"(supported: {', '.join(_KNOWN_IDS)})"
        )
    if size_tok is None:
        raise OctomapFormatError(f".{kind} header has no 'size' line")
    if not _UINT.fullmatch(size_tok):
        raise OctomapFormatError(
            f".{kind} header size {size_tok[:40]!r} is not a non-negative integer"
        )
    if res_tok is None:
        raise OctomapFormatError(f".{kind} header has no 'res' line")
    try:
        res = float(res_tok)
    except ValueError:
        raise OctomapFormatError(f".{kind} header res {res_tok[:40]!r} is not a number") from None
    if not np.isfinite(res) or res <= 0.0:
        raise OctomapFormatError(f".{kind} header res {res_tok[:40]!r} must be positive and finite")
    if not (math.isfinite(res * (1 << TREE_DEPTH)) and math.isfinite(1.0 / res)):
        # the tree's extent (2^16 cells) and the coordinate-to-key scale must be finite
        raise OctomapFormatError(f".{kind} header res {res_tok[:40]!r} is out of range")
    return _Header(tree_id, int(size_tok), res, data_start)


def _header_bytes(magic: bytes, tree_id: str, size: int, resolution: float) -> bytes:
    # "%g" is what a default std::ostream (precision 6) prints for a double.
    return (
        magic
        + _COMMENT
        + f"id {tree_id}\nsize {size}\nres {resolution:g}\ndata\n".encode("ascii")
    )


# --------------------------------------------------------------------------------------------
# parse kernels. Status codes shared by both:
_OK, _TRUNCATED, _TOO_MANY, _TOO_DEEP, _EMPTY_INNER = 0, 1, 2, 3, 4


@nb.njit(cache=True)
def _parse_bt(data: Any, start: int, max_nodes: int) -> Any:
    n = data.shape[0]
    # Each 2-byte record names at most 8 children, so the data bounds the leaf count whatever
    # the header claims; +1 for a root without children (a depth-0 leaf).
    cap = min(max_nodes, 4 * (n - start) + 1)
    codes = np.empty(cap, np.uint64)
    depths = np.empty(cap, np.uint8)
    occ = np.empty(cap, np.bool_)
    st_code = np.zeros(TREE_DEPTH + 1, np.int64)
    st_next = np.zeros(TREE_DEPTH + 1, np.int64)
    st_prefix = np.zeros(TREE_DEPTH + 1, np.uint64)
    pos = start
    nodes = 0
    nl = 0
    if pos + 2 > n:
        return _TRUNCATED, nodes, pos, nl, codes, depths, occ
    root = np.int64(data[pos]) | (np.int64(data[pos + 1]) << 8)
    pos += 2
    nodes = 1
    if root == 0:
        # readBinaryNode gives every node it reads clamping max first; a root with no
        # children stays that way and is the tree's only (occupied) leaf.
        codes[0] = 0
        depths[0] = 0
        occ[0] = True
        return _OK, nodes, pos, 1, codes, depths, occ
    top = 0
    st_code[0] = root
    st_next[0] = 0
    st_prefix[0] = 0
    while top >= 0:
        c = st_next[top]
        if c == 8:
            top -= 1
            continue
        st_next[top] = c + 1
        t = (st_code[top] >> (2 * c)) & 3
        if t == 0:
            continue
        if nodes >= max_nodes:
            return _TOO_MANY, nodes, pos, nl, codes, depths, occ
        nodes += 1
        d = top + 1
        prefix = (st_prefix[top] << np.uint64(3)) | np.uint64(c)
        if t == 3:
            if d >= TREE_DEPTH:
                return _TOO_DEEP, nodes, pos, nl, codes, depths, occ
            if pos + 2 > n:
                return _TRUNCATED, nodes, pos, nl, codes, depths, occ
            code = np.int64(data[pos]) | (np.int64(data[pos + 1]) << 8)
            pos += 2
            if code == 0:
                return _EMPTY_INNER, nodes, pos, nl, codes, depths, occ
            top = d
            st_code[top] = code
            st_next[top] = 0
            st_prefix[top] = prefix
        else:
            if nl >= cap:
                return _TOO_MANY, nodes, pos, nl, codes, depths, occ
            codes[nl] = prefix << np.uint64(3 * (TREE_DEPTH - d))
            depths[nl] = d
            occ[nl] = t == 2  # bit 2i+1 alone: occupied; bit 2i alone: free
            nl += 1
    return _OK, nodes, pos, nl, codes, depths, occ


@nb.njit(cache=True)
def _parse_ot(data: Any, start: int, max_nodes: int, rec: int) -> Any:
    # rec = bytes of node payload before the child byte (4 for the float, +3 for colour).
    n = data.shape[0]
    cap = min(max_nodes, (n - start) // (rec + 1))
    codes = np.empty(cap, np.uint64)
    depths = np.empty(cap, np.uint8)
    offs = np.empty(cap, np.int64)  # where each leaf's record starts, to gather values later
    st_mask = np.zeros(TREE_DEPTH + 1, np.int64)
    st_next = np.zeros(TREE_DEPTH + 1, np.int64)
    st_prefix = np.zeros(TREE_DEPTH + 1, np.uint64)
    pos = start
    nodes = 0
    nl = 0
    if pos + rec + 1 > n:
        return _TRUNCATED, nodes, pos, nl, codes, depths, offs
    mask = np.int64(data[pos + rec])
    nodes = 1
    if mask == 0:
        codes[0] = 0
        depths[0] = 0
        offs[0] = pos
        return _OK, nodes, pos + rec + 1, 1, codes, depths, offs
    pos += rec + 1
    top = 0
    st_mask[0] = mask
    st_next[0] = 0
    st_prefix[0] = 0
    while top >= 0:
        m = st_mask[top]
        c = st_next[top]
        while c < 8 and ((m >> c) & 1) == 0:
            c += 1
        if c == 8:
            top -= 1
            continue
        st_next[top] = c + 1
        d = top + 1
        if pos + rec + 1 > n:
            return _TRUNCATED, nodes, pos, nl, codes, depths, offs
        if nodes >= max_nodes:
            return _TOO_MANY, nodes, pos, nl, codes, depths, offs
        mask = np.int64(data[pos + rec])
        nodes += 1
        prefix = (st_prefix[top] << np.uint64(3)) | np.uint64(c)
        if mask == 0:
            codes[nl] = prefix << np.uint64(3 * (TREE_DEPTH - d))
            depths[nl] = d
            offs[nl] = pos
            nl += 1
        else:
            if d >= TREE_DEPTH:
                return _TOO_DEEP, nodes, pos, nl, codes, depths, offs
            top = d
            st_mask[top] = mask
            st_next[top] = 0
            st_prefix[top] = prefix
        pos += rec + 1
    return _OK, nodes, pos, nl, codes, depths, offs


def _check_status(
    kind: str, status: int, nodes: int, pos: int, size: int, data_start: int, n_bytes: int
) -> None:
    where = f"at data byte {pos - data_start} of {n_bytes - data_start}"
    if status == _TRUNCATED:
        raise OctomapFormatError(
            f"truncated .{kind} data after {nodes} of {size} nodes ({where})"
        )
    if status == _TOO_MANY:
        raise OctomapFormatError(
            f".{kind} node stream holds more nodes than the header's size {size} ({where})"
        )
    if status == _TOO_DEEP:
        raise OctomapFormatError(
            f".{kind} data has children below depth {TREE_DEPTH}, the finest level "
            f"(node {nodes}, {where})"
        )
    if status == _EMPTY_INNER:
        raise OctomapFormatError(
            f".{kind} data marks node {nodes} as inner (11) but it has no children ({where})"
        )
    if pos != n_bytes:
        raise OctomapFormatError(
            f"{n_bytes - pos} trailing bytes after the .{kind} node stream ({nodes} nodes)"
        )
    if nodes != size:
        raise OctomapFormatError(
            f".{kind} header size {size} disagrees with the {nodes} nodes in the data"
        )


def _as_bytes(source: str | Path | bytes) -> bytes:
    if isinstance(source, (bytes, bytearray, memoryview)):
        return bytes(source)
    return Path(source).read_bytes()


def read_octomap(
    source: str | Path | bytes,
    *,
    clamping_min: float = CLAMPING_MIN_LOG_ODDS,
    clamping_max: float = CLAMPING_MAX_LOG_ODDS,
) -> OctomapFile:
    """Parse a `.bt` or `.ot` file (a path, or the file's bytes).

    `.bt` leaves get ``clamping_max`` (occupied) or ``clamping_min`` (free) log-odds, as
    OctoMap's readBinary does. Raises `OctomapFormatError` on malformed input.
    """
    data = _as_bytes(source)
    nl = data.find(b"\n")
    first = data if nl < 0 else data[:nl]
    # OctoMap compares only the first line's prefix; the two magics differ after "OcTree ".
    kind: Literal["bt", "ot"]
    if first.startswith(BT_MAGIC):
        kind = "bt"
    elif first.startswith(OT_MAGIC):
        kind = "ot"
    else:
        raise OctomapFormatError(
            f"not an OctoMap file: first line {first[:60]!r} starts with neither "
            f"{BT_MAGIC.decode()!r} nor {OT_MAGIC.decode()!r}"
        )
    if nl < 0:
        raise OctomapFormatError(f"truncated .{kind} file: nothing after the first line")
    hdr = _parse_header(data, nl + 1, kind)
    arr = np.frombuffer(data, dtype=np.uint8)
    n_bytes = arr.shape[0]
    colors: U8Array | None = None

    if hdr.size == 0:
        # OctoMap reads no data at all for an empty tree; anything after 'data' is garbage.
        if n_bytes != hdr.data_start:
            raise OctomapFormatError(
                f"{n_bytes - hdr.data_start} trailing bytes after a .{kind} header with size 0"
            )
        leaves = LeafSet.empty(hdr.resolution)
        if kind == "ot" and hdr.tree_id == "ColorOcTree":
            colors = np.zeros((0, 3), np.uint8)
        return OctomapFile(hdr.tree_id, hdr.resolution, leaves, 0, kind, colors)

    # The kernels size their buffers from the data, not from the header; this only keeps an
    # absurd size inside int64 (the node count can never exceed the byte count anyway).
    max_nodes = min(hdr.size, 8 * n_bytes + 1)
    if kind == "bt":
        status, nodes, pos, n_leaves, codes, depths, occ = _parse_bt(
            arr, hdr.data_start, max_nodes
        )
        _check_status("bt", status, nodes, pos, hdr.size, hdr.data_start, n_bytes)
        occ = occ[:n_leaves]
        log_odds = np.where(occ, np.float32(clamping_max), np.float32(clamping_min)).astype(
            np.float32
        )
    else:
        extra = _OT_EXTRA[hdr.tree_id]
        status, nodes, pos, n_leaves, codes, depths, offs = _parse_ot(
            arr, hdr.data_start, max_nodes, 4 + extra
        )
        _check_status("ot", status, nodes, pos, hdr.size, hdr.data_start, n_bytes)
        offs = offs[:n_leaves]
        # Gather each leaf's 4 value bytes (little-endian float32, as written on x86).
        raw = arr[offs[:, None] + np.arange(4)]
        log_odds = np.ascontiguousarray(raw).view("<f4").reshape(-1).astype(np.float32)
        bad = np.flatnonzero(~np.isfinite(log_odds))
        if bad.size:
            i = int(bad[0])
            raise OctomapFormatError(
                f".ot leaf {i} (at data byte {int(offs[i]) - hdr.data_start}) has log-odds "
                f"{log_odds[i]}; {bad.size} leaves are not finite"
            )
        if extra:
            colors = np.ascontiguousarray(arr[offs[:, None] + np.arange(4, 7)])
    leaves = LeafSet(
        hdr.resolution,
        morton_to_keys(codes[:n_leaves]),
        depths[:n_leaves].copy(),
        log_odds,
    )
    return OctomapFile(hdr.tree_id, hdr.resolution, leaves, int(nodes), kind, colors)


def load_octomap(path: str | Path, **kwargs: float) -> OctomapFile:
    """`read_octomap` of a file on disk."""
    return read_octomap(Path(path), **kwargs)


# --------------------------------------------------------------------------------------------
# emit


@nb.njit(cache=True, inline="always")
def _shared_levels(a: Any, b: Any) -> int:
    # Deepest level j at which codes a and b lie in the same node (0 = root, always shared).
    x = a ^ b
    j = 0
    while j < TREE_DEPTH and (x >> np.uint64(3 * (TREE_DEPTH - j - 1))) == 0:
        j += 1
    return j


@nb.njit(cache=True)
def _count_inner(codes: Any, depth: Any) -> int:
    inner = 0
    open_ = 0
    for i in range(codes.shape[0]):
        d = int(depth[i])
        k = 0
        if i > 0:
            k = int(min(_shared_levels(codes[i - 1], codes[i]) + 1, open_, d))
        inner += d - k
        open_ = d
    return inner


@nb.njit(cache=True)
def _build_tree(
    codes: Any, depth: Any, values: Any, occupied: Any, colors: Any, use_color: bool, n_inner: int
) -> Any:
    # Walk the Morton-sorted leaves keeping the chain of open inner nodes (one per level).
    # A node gets its pre-order slot when it opens; its child bits and value (max of
    # children, OcTreeNode::getMaxChildLogOdds) are filled in as children arrive / it closes.
    n_leaves = codes.shape[0]
    n_nodes = n_inner + n_leaves
    node_value = np.empty(n_nodes, np.float32)
    node_mask = np.zeros(n_nodes, np.uint8)
    node_color = np.full((n_nodes if use_color else 0, 3), _WHITE, np.uint8)
    bt_code = np.zeros(n_inner, np.int64)
    st_node = np.zeros(TREE_DEPTH + 1, np.int64)
    st_inner = np.zeros(TREE_DEPTH + 1, np.int64)
    st_max = np.zeros(TREE_DEPTH + 1, np.float32)
    st_csum = np.zeros((TREE_DEPTH + 1, 3), np.int64)
    st_ccnt = np.zeros(TREE_DEPTH + 1, np.int64)
    node_i = 0
    inner_i = 0
    open_ = 0
    for i in range(n_leaves + 1):
        last = i == n_leaves
        d = 0
        m = np.uint64(0)
        k = 0
        if not last:
            m = codes[i]
            d = int(depth[i])
            if i > 0:
                k = int(min(_shared_levels(codes[i - 1], m) + 1, open_, d))
        # close the open nodes that are not ancestors of this leaf, deepest first
        j = open_ - 1
        while j >= k:
            v = st_max[j]
            node_value[st_node[j]] = v
            set_color = False
            if use_color and st_ccnt[j] > 0:
                for ch in range(3):
                    node_color[st_node[j], ch] = st_csum[j, ch] // st_ccnt[j]
                set_color = True
            if j > 0:
                if v > st_max[j - 1]:  # C++ `l > max`: NaN never wins
                    st_max[j - 1] = v
                if set_color and not (
                    node_color[st_node[j], 0] == _WHITE
                    and node_color[st_node[j], 1] == _WHITE
                    and node_color[st_node[j], 2] == _WHITE
                ):
                    for ch in range(3):
                        st_csum[j - 1, ch] += np.int64(node_color[st_node[j], ch])
                    st_ccnt[j - 1] += 1
            j -= 1
        if last:
            break
        # open the inner nodes between the shared ancestor and the leaf
        for j in range(k, d):
            st_node[j] = node_i
            st_inner[j] = inner_i
            st_max[j] = _NEG_FLT_MAX
            st_ccnt[j] = 0
            st_csum[j, 0] = 0
            st_csum[j, 1] = 0
            st_csum[j, 2] = 0
            if j > 0:
                c = np.int64((m >> np.uint64(3 * (TREE_DEPTH - j))) & np.uint64(7))
                node_mask[st_node[j - 1]] |= np.uint8(1 << c)
                bt_code[st_inner[j - 1]] |= np.int64(3) << (2 * c)
            node_i += 1
            inner_i += 1
        open_ = d
        # the leaf itself
        v = values[i]
        node_value[node_i] = v
        if use_color:
            for ch in range(3):
                node_color[node_i, ch] = colors[i, ch]
        if d > 0:
            p = d - 1
            c = np.int64((m >> np.uint64(3 * (TREE_DEPTH - d))) & np.uint64(7))
            node_mask[st_node[p]] |= np.uint8(1 << c)
            bt_code[st_inner[p]] |= (np.int64(2) if occupied[i] else np.int64(1)) << (2 * c)
            if v > st_max[p]:
                st_max[p] = v
            if use_color and not (
                colors[i, 0] == _WHITE and colors[i, 1] == _WHITE and colors[i, 2] == _WHITE
            ):
                for ch in range(3):
                    st_csum[p, ch] += np.int64(colors[i, ch])
                st_ccnt[p] += 1
        node_i += 1
    return node_value, node_mask, node_color, bt_code


def _sorted_codes(leaves: LeafSet) -> tuple[U64Array, I64Array, npt.NDArray[np.intp] | None]:
    """Morton codes and depths in depth-first order, validated; plus the sort order if any."""
    n = len(leaves)
    depth = np.asarray(leaves.depth).astype(np.int64)
    if n and (depth.min() < 0 or depth.max() > TREE_DEPTH):
        raise ValueError(f"leaf depths must be in 0..{TREE_DEPTH}")
    keys = np.asarray(leaves.keys)
    low = (np.left_shift(1, TREE_DEPTH - depth) - 1)[:, None]
    if n and np.any(keys.astype(np.int64) & low):
        bad = int(np.flatnonzero(np.any(keys.astype(np.int64) & low, axis=1))[0])
        raise ValueError(
            f"leaf {bad}: key {keys[bad].tolist()} has bits set below its depth {depth[bad]}"
        )
    codes = keys_to_morton(keys)
    order: npt.NDArray[np.intp] | None = None
    if n > 1 and not np.all(codes[1:] > codes[:-1]):
        order = np.argsort(codes, kind="stable")
        codes = codes[order]
        depth = depth[order]
    if n > 1:
        # A leaf covers the Morton range [code, code + 8^(16 - depth)); sorted, those ranges
        # must not reach into the next leaf's.
        ends = codes + np.left_shift(np.uint64(1), (3 * (TREE_DEPTH - depth)).astype(np.uint64))
        clash = np.flatnonzero(ends[:-1] > codes[1:])
        if clash.size:
            raise ValueError(f"{clash.size} leaves overlap the next leaf in depth-first order")
    return codes, depth, order


def _tree_arrays(
    leaves: LeafSet, threshold: float, colors: U8Array | None
) -> tuple[int, int, F32Array, U8Array, U8Array, I64Array]:
    check_resolution(leaves.resolution)
    codes, depth, order = _sorted_codes(leaves)
    values = np.ascontiguousarray(leaves.log_odds, dtype=np.float32)
    if order is not None:
        values = values[order]
    use_color = colors is not None
    col = np.zeros((0, 3), np.uint8)
    if colors is not None:
        col = np.ascontiguousarray(colors, dtype=np.uint8)
        if col.shape != (len(leaves), 3):
            raise ValueError(f"colors must be ({len(leaves)}, 3) uint8, got {col.shape}")
        if order is not None:
            col = np.ascontiguousarray(col[order])
    # OccupancyOcTreeBase::isNodeOccupied: log-odds >= threshold, compared as floats.
    occupied = values >= np.float32(threshold)
    n_inner = int(_count_inner(codes, depth))
    node_value, node_mask, node_color, bt_code = _build_tree(
        codes, depth, values, occupied, col, use_color, n_inner
    )
    return n_inner, n_inner + len(leaves), node_value, node_mask, node_color, bt_code


def write_bt(
    leaves: LeafSet,
    *,
    occupancy_threshold: float = OCCUPANCY_THRESHOLD_LOG_ODDS,
    tree_id: str = "OcTree",
) -> bytes:
    """The `.bt` file OctoMap's writeBinaryConst writes for a tree with exactly these leaves.

    A leaf is occupied when its log-odds >= ``occupancy_threshold``. No pruning happens here.
    """
    if tree_id not in _KNOWN_IDS:
        raise ValueError(f"unknown tree id {tree_id!r}")
    n_inner, n_nodes, _, _, _, bt_code = _tree_arrays(leaves, occupancy_threshold, None)
    if n_nodes == 0:
        body = b""
    elif n_inner == 0:
        body = b"\x00\x00"  # a root without children is written as a record of 8 unknowns
    else:
        body = bt_code.astype("<u2").tobytes()  # low byte = children 0-3
    return _header_bytes(BT_MAGIC, tree_id, n_nodes, leaves.resolution) + body


def write_ot(
    leaves: LeafSet, tree_id: str = "OcTree", *, colors: npt.ArrayLike | None = None
) -> bytes:
    """The `.ot` file OctoMap's write() writes for a tree with exactly these leaves.

    Inner nodes get the max of their children's log-odds (OcTree::updateOccupancyChildren).
    For ``tree_id="ColorOcTree"`` leaves take ``colors`` ((N, 3) uint8, default white) and
    inner nodes the average colour of their coloured children, as after
    ColorOcTree::updateInnerOccupancy.
    """
    if tree_id not in _OT_EXTRA:
        raise ValueError(f"unknown tree id {tree_id!r} (supported: {', '.join(_KNOWN_IDS)})")
    col: U8Array | None = None
    if tree_id == "ColorOcTree":
        col = (
            np.full((len(leaves), 3), _WHITE, np.uint8)
            if colors is None
            else np.asarray(colors, dtype=np.uint8)
        )
    elif colors is not None:
        raise ValueError("colors only go into ColorOcTree files")
    _, n_nodes, node_value, node_mask, node_color, _ = _tree_arrays(leaves, 0.0, col)
    if col is None:
        rec = np.empty(n_nodes, dtype=[("v", "<f4"), ("m", "u1")])
    else:
        rec = np.empty(n_nodes, dtype=[("v", "<f4"), ("rgb", "u1", (3,)), ("m", "u1")])
        rec["rgb"] = node_color
    rec["v"] = node_value
    rec["m"] = node_mask
    return _header_bytes(OT_MAGIC, tree_id, n_nodes, leaves.resolution) + rec.tobytes()


def save_octomap(
    leaves: LeafSet,
    path: str | Path,
    *,
    tree_id: str = "OcTree",
    colors: npt.ArrayLike | None = None,
    occupancy_threshold: float = OCCUPANCY_THRESHOLD_LOG_ODDS,
) -> None:
    """Write ``leaves`` as `.bt` or `.ot`, chosen by the path's suffix."""
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix == ".bt":
        if colors is not None:
            raise ValueError(".bt files hold no colours")
        data = write_bt(leaves, occupancy_threshold=occupancy_threshold, tree_id=tree_id)
    elif suffix == ".ot":
        data = write_ot(leaves, tree_id, colors=colors)
    else:
        raise ValueError(f"cannot tell the OctoMap format from {p.name!r}: use .bt or .ot")
    p.write_bytes(data)
