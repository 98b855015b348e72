"""`.bt`/`.ot` reading and writing, checked against the real OctoMap (octomap-python)."""

from __future__ import annotations

import re
import time
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest

from octodiff.common.leaves import LeafSet
from octodiff.common.octomap_io import (
    CLAMPING_MAX_LOG_ODDS,
    CLAMPING_MIN_LOG_ODDS,
    OctomapFormatError,
    load_octomap,
    read_octomap,
    save_octomap,
    write_bt,
    write_ot,
)
from octodiff.common.octree_keys import keys_to_morton, morton_to_keys

octomap = pytest.importorskip("octomap")

DATA = Path(__file__).parent / "data" / "octomap"
GEB079 = DATA / "geb079.bt"


@pytest.fixture(scope="module")
def geb079() -> bytes:
    return GEB079.read_bytes()


def _leaves_of(tree: Any) -> tuple[LeafSet, npt.NDArray[np.bool_], npt.NDArray[np.uint8] | None]:
    """Every leaf OctoMap's leaf iterator yields, as a Morton-sorted LeafSet (+ occupancy)."""
    rows: list[tuple[int, int, int, int]] = []
    vals: list[float] = []
    occ: list[bool] = []
    cols: list[tuple[int, int, int]] = []
    color = isinstance(tree, octomap.ColorOcTree)
    for leaf in tree.begin_leafs():
        k = leaf.getIndexKey()  # min-corner key; getKey() is the centre key for coarse leaves
        rows.append((k[0], k[1], k[2], leaf.getDepth()))
        vals.append(leaf.getValue())
        occ.append(bool(tree.isNodeOccupied(leaf)))
        if color:
            cols.append(leaf.getColor())
    a = np.array(rows, dtype=np.int64).reshape(-1, 4)
    keys = a[:, :3].astype(np.uint16)
    order = np.argsort(keys_to_morton(keys), kind="stable")
    leaves = LeafSet(
        tree.getResolution(),
        keys[order],
        a[order, 3].astype(np.uint8),
        np.array(vals, dtype=np.float32)[order],  # stored as float in C++, exact in float32
    )
    colors = np.array(cols, dtype=np.uint8).reshape(-1, 3)[order] if color else None
    return leaves, np.array(occ, dtype=bool)[order], colors


def _assert_same_leaves(a: LeafSet, b: LeafSet, values: bool = True) -> None:
    assert len(a) == len(b)
    np.testing.assert_array_equal(a.keys, b.keys)
    np.testing.assert_array_equal(a.depth, b.depth)
    if values:
        np.testing.assert_array_equal(a.log_odds.view(np.uint32), b.log_odds.view(np.uint32))


def _synthetic_tree(tree_cls: Any = None, resolution: float = 0.1) -> Any:
    tree = (tree_cls or octomap.OcTree)(resolution)
    rng = np.random.default_rng(7)
    n = 2000
    pts = np.concatenate(
        [
            np.c_[rng.uniform(-2, 2, n), np.full(n, 3.0), rng.uniform(0, 2, n)],  # wall
            np.c_[rng.uniform(-2, 2, n), rng.uniform(0.5, 3, n), np.full(n, -0.05)],  # floor
            rng.uniform(-3, 3, (300, 3)),  # clutter
        ]
    ).astype(np.float64)
    tree.insertPointCloud(pts, np.array([0.0, 0.0, 1.0]), 6.0)
    # An 8x8x8 block of cells (one depth-13 node), each hit twice: OctoMap's updateNode prunes
    # the equal siblings into coarse leaves on the way back up.
    cells = np.arange(8) * resolution
    base = np.array([0.8, -1.6, 0.8]) + resolution / 2
    for _ in range(2):
        for x in cells:
            for y in cells:
                for z in cells:
                    tree.updateNode(base + np.array([x, y, z]), True)
    return tree


@pytest.fixture(scope="module")
def octree() -> Any:
    tree = _synthetic_tree()
    leaves, _, _ = _leaves_of(tree)
    assert (leaves.depth < 16).sum() > 0, "the synthetic tree should contain pruned leaves"
    return tree


# --------------------------------------------------------------------------------------------
# Morton order = OctoMap's child order


def test_morton_matches_bit_interleave() -> None:
    rng = np.random.default_rng(1)
    keys = rng.integers(0, 1 << 16, (5000, 3)).astype(np.uint16)
    keys[0] = 0xFFFF
    keys[1] = 0
    ref = np.zeros(len(keys), np.uint64)
    for bit in range(16):
        for axis in range(3):
            b = (keys[:, axis].astype(np.uint64) >> np.uint64(bit)) & np.uint64(1)
            ref |= b << np.uint64(3 * bit + axis)
    codes = keys_to_morton(keys)
    np.testing.assert_array_equal(codes, ref)
    assert int(codes.max()) < 1 << 48
    np.testing.assert_array_equal(morton_to_keys(codes), keys)


# --------------------------------------------------------------------------------------------
# 1. the real corridor map


def test_geb079_read_and_write_back_byte_identical(geb079: bytes) -> None:
    f = read_octomap(geb079)
    assert f.tree_id == "OcTree"
    assert f.file_format == "bt"
    assert f.num_nodes == 532566
    assert f.resolution == 0.08
    occupied = int((f.leaves.log_odds == np.float32(CLAMPING_MAX_LOG_ODDS)).sum())
    free = int((f.leaves.log_odds == np.float32(CLAMPING_MIN_LOG_ODDS)).sum())
    assert (occupied, free) == (143_729, 284_415)
    assert len(f.leaves) == occupied + free
    codes = keys_to_morton(f.leaves.keys)
    assert np.all(codes[1:] > codes[:-1]), "leaves come out in depth-first order"
    assert write_bt(f.leaves) == geb079
    assert load_octomap(GEB079).num_nodes == 532566


def test_geb079_speed_after_warmup(geb079: bytes) -> None:
    f = read_octomap(geb079)
    write_bt(f.leaves)  # warm-up (JIT)
    t0 = time.perf_counter()
    f = read_octomap(geb079)
    t_read = time.perf_counter() - t0
    t0 = time.perf_counter()
    write_bt(f.leaves)
    t_write = time.perf_counter() - t0
    # A per-node Python loop over 532k nodes would take seconds; compiled is ~20 ms.
    assert t_read < 0.5 and t_write < 0.5, (t_read, t_write)


def test_geb079_as_ot_round_trips_and_octomap_reads_it(geb079: bytes, tmp_path: Path) -> None:
    f = read_octomap(geb079)
    path = tmp_path / "geb079.ot"
    save_octomap(f.leaves, path)
    ot = path.read_bytes()
    g = load_octomap(path)
    assert (g.file_format, g.num_nodes) == ("ot", 532566)
    _assert_same_leaves(g.leaves, f.leaves)
    tree = octomap.OcTree.read(str(path).encode())
    assert tree.size() == 532566
    assert tree.getNumLeafNodes() == len(f.leaves)
    # OctoMap's own .ot writer gives back the same bytes (inner values = max of children).
    assert tree.write() == ot


# --------------------------------------------------------------------------------------------
# 2. agreement with octomap-python


def test_ot_matches_octomap(octree: Any, tmp_path: Path) -> None:
    path = tmp_path / "tree.ot"
    assert octree.write(str(path).encode())
    theirs = path.read_bytes()
    ref, _, _ = _leaves_of(octree)

    f = read_octomap(path)
    assert f.tree_id == "OcTree" and f.num_nodes == octree.size()
    assert f.resolution == octree.getResolution()
    _assert_same_leaves(f.leaves, ref)  # key, depth and the exact float32 log-odds

    assert write_ot(f.leaves) == theirs  # from our reader's leaves
    assert write_ot(ref) == theirs  # from OctoMap's leaf iterator, independent of our reader

    # OctoMap loads our file into the same tree.
    ours = tmp_path / "ours.ot"
    save_octomap(ref, ours)
    back = octomap.OcTree.read(str(ours).encode())
    assert back.size() == octree.size()
    _assert_same_leaves(_leaves_of(back)[0], ref)


def test_bt_matches_octomap(tmp_path: Path) -> None:
    tree = _synthetic_tree()
    path = tmp_path / "tree.bt"
    # writeBinary converts the tree to max-likelihood and prunes it first (that is why .bt
    # needs only 2 bits per node); compare against the tree in that state.
    assert tree.writeBinary(str(path).encode())
    theirs = path.read_bytes()
    ref, ref_occ, _ = _leaves_of(tree)

    f = read_octomap(theirs)
    assert f.num_nodes == tree.size()
    _assert_same_leaves(f.leaves, ref, values=False)
    ours_occ = f.leaves.log_odds == np.float32(CLAMPING_MAX_LOG_ODDS)
    np.testing.assert_array_equal(ours_occ, ref_occ)
    assert ref_occ.any() and not ref_occ.all()

    # readBinary's values are exactly ours (clamping max / min).
    loaded = octomap.OcTree(0.1)
    assert loaded.readBinary(str(path).encode())
    _assert_same_leaves(f.leaves, _leaves_of(loaded)[0])

    assert write_bt(f.leaves) == theirs
    assert write_bt(ref) == theirs

    ours = tmp_path / "ours.bt"
    save_octomap(ref, ours)
    back = octomap.OcTree(0.1)
    assert back.readBinary(str(ours).encode())
    assert back.size() == tree.size()
    _assert_same_leaves(_leaves_of(back)[0], f.leaves)


def test_bt_occupancy_threshold_and_clamping_kwargs() -> None:
    keys = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.uint16)
    values = np.array([0.1, -0.1, 0.5, 0.0], np.float32)
    leaves = LeafSet(0.1, keys, np.full(4, 16, np.uint8), values)
    default = read_octomap(write_bt(leaves))
    hi, lo = CLAMPING_MAX_LOG_ODDS, CLAMPING_MIN_LOG_ODDS
    # log-odds == threshold counts as occupied (isNodeOccupied uses >=).
    np.testing.assert_array_equal(default.leaves.log_odds, np.array([hi, lo, hi, hi], np.float32))
    raised = read_octomap(
        write_bt(leaves, occupancy_threshold=0.2), clamping_min=-1.0, clamping_max=2.0
    )
    np.testing.assert_array_equal(raised.leaves.log_odds, np.array([-1, -1, 2, -1], np.float32))
    fresh = octomap.OcTree(0.1)
    assert np.float32(CLAMPING_MAX_LOG_ODDS) == np.float32(fresh.getClampingThresMaxLog())
    assert np.float32(CLAMPING_MIN_LOG_ODDS) == np.float32(fresh.getClampingThresMinLog())


def test_color_ot_matches_octomap() -> None:
    tree = octomap.ColorOcTree(0.05)
    rng = np.random.default_rng(3)
    pts = rng.uniform(-1, 1, (300, 3))
    tree.insertPointCloud(pts, np.zeros(3), 3.0)
    for p in pts[:200]:
        r, g, b = (int(v) for v in rng.integers(0, 255, 3))
        tree.setNodeColor(p, r, g, b)
    tree.updateInnerOccupancy()  # inner colours = average of coloured children
    theirs = tree.write()
    ref, _, ref_colors = _leaves_of(tree)
    assert ref_colors is not None

    f = read_octomap(theirs)
    assert f.tree_id == "ColorOcTree" and f.num_nodes == tree.size()
    _assert_same_leaves(f.leaves, ref)
    assert f.colors is not None
    np.testing.assert_array_equal(f.colors, ref_colors)
    assert write_ot(ref, "ColorOcTree", colors=ref_colors) == theirs


def test_empty_and_root_only_trees_match_octomap() -> None:
    empty = octomap.OcTree(0.1)
    assert write_bt(LeafSet.empty(0.1)) == empty.writeBinary()
    assert write_ot(LeafSet.empty(0.1)) == empty.write()
    assert len(read_octomap(empty.write()).leaves) == 0

    # A single depth-0 leaf: the .bt root record is 00 00, which readBinary turns back into an
    # *occupied* root leaf whatever it was (OctoMap gives every node it reads clamping max).
    root = LeafSet(
        0.1, np.zeros((1, 3), np.uint16), np.zeros(1, np.uint8), np.array([-1.5], np.float32)
    )
    bt = write_bt(root)
    assert bt.endswith(b"size 1\nres 0.1\ndata\n\x00\x00")
    tree = octomap.OcTree(0.1)
    assert tree.readBinary(bt) and tree.size() == 1
    theirs = _leaves_of(tree)[0]
    _assert_same_leaves(read_octomap(bt).leaves, theirs)
    assert theirs.log_odds[0] == np.float32(CLAMPING_MAX_LOG_ODDS)
    ot = write_ot(root)
    _assert_same_leaves(read_octomap(ot).leaves, root)
    _assert_same_leaves(_leaves_of(octomap.OcTree.read(ot))[0], root)


@pytest.mark.parametrize("res", [0.08, 0.02, 0.1, 0.05, 1e-5, 2.0, 0.123456789, 1234567.0])
def test_res_formatting_matches_ostream(res: float) -> None:
    tree = octomap.OcTree(res)
    tree.updateNode(np.array([0.0, 0.0, 0.0]), True)
    leaves = read_octomap(tree.write()).leaves
    assert write_ot(leaves) == tree.write()
    assert write_bt(leaves) == tree.writeBinary()


def test_writer_sorts_and_validates_leaves(octree: Any) -> None:
    ref, _, _ = _leaves_of(octree)
    perm = np.random.default_rng(0).permutation(len(ref))
    shuffled = LeafSet(ref.resolution, ref.keys[perm], ref.depth[perm], ref.log_odds[perm])
    assert write_ot(shuffled) == write_ot(ref)
    assert write_bt(shuffled) == write_bt(ref)

    coarse = int(np.flatnonzero(ref.depth < 16)[0])
    dup = LeafSet(
        ref.resolution,
        np.concatenate([ref.keys, ref.keys[coarse : coarse + 1] + 1]),  # a cell inside it
        np.concatenate([ref.depth, [16]]).astype(np.uint8),
        np.concatenate([ref.log_odds, [0.0]]).astype(np.float32),
    )
    with pytest.raises(ValueError, match="overlap"):
        write_bt(dup)
    misaligned = LeafSet(0.1, np.array([[1, 0, 0]], np.uint16), np.array([15], np.uint8),
                         np.zeros(1, np.float32))
    with pytest.raises(ValueError, match="bits set below its depth"):
        write_ot(misaligned)
    with pytest.raises(ValueError, match="use .bt or .ot"):
        save_octomap(ref, Path("/nonexistent/map.octomap"))


def test_header_in_any_order_with_comments(octree: Any) -> None:
    theirs = octree.write()
    body = theirs[theirs.index(b"\ndata\n") + len(b"\ndata\n") :]
    shuffled = (
        b"# Octomap OcTree file, with more on the first line\n"
        b"# my own comment\n"
        b"res 0.1\n"
        b"  size\t" + str(octree.size()).encode() + b"\r\n"
        b"frobnicate 12 (unknown keywords are skipped, as OctoMap does)\n"
        b"id 1\n"  # OctoMap's deprecated id for OcTree
        b"data\n" + body
    )
    f = read_octomap(shuffled)
    assert f.tree_id == "OcTree" and f.num_nodes == octree.size()
    _assert_same_leaves(f.leaves, read_octomap(theirs).leaves)


# --------------------------------------------------------------------------------------------
# 3. hostile input


def _expect_error(data: bytes, pattern: str) -> str:
    with pytest.raises(OctomapFormatError, match=pattern) as info:
        read_octomap(data)
    return str(info.value)


def test_truncated_files(geb079: bytes, octree: Any) -> None:
    start = geb079.index(b"\ndata\n") + len(b"\ndata\n")
    for cut in (0, 10, 60, 120, start - 3):
        with pytest.raises(OctomapFormatError):
            read_octomap(geb079[:cut])
    for cut in (start, start + 1, start + 1000, (start + len(geb079)) // 2, len(geb079) - 1):
        msg = _expect_error(geb079[:cut], r"truncated \.bt data after \d+ of 532566 nodes")
        nodes = int(re.search(r"after (\d+) of", msg).group(1))  # type: ignore[union-attr]
        assert 0 <= nodes < 532566
    ot = octree.write()
    start = ot.index(b"\ndata\n") + len(b"\ndata\n")
    for cut in (start, start + 4, start + 5, len(ot) - 5, len(ot) - 1):
        _expect_error(ot[:cut], rf"truncated \.ot data after \d+ of {octree.size()} nodes")


def test_random_bytes_after_valid_header() -> None:
    rng = np.random.default_rng(5)
    for magic in (b"# Octomap OcTree binary file", b"# Octomap OcTree file"):
        for size in (1, 10, 1000):
            for _trial in range(20):
                n = int(rng.integers(0, 3000))
                data = (
                    magic + b"\nid OcTree\nsize " + str(size).encode() + b"\nres 0.1\ndata\n"
                    + rng.integers(0, 256, n, dtype=np.uint8).tobytes()
                )
                try:
                    f = read_octomap(data)
                except OctomapFormatError:
                    continue
                # Random bytes may happen to form a valid tree; then it must be consistent.
                assert f.num_nodes == size
                assert np.all(f.leaves.depth <= 16)


def test_bad_headers(geb079: bytes) -> None:
    head, sep, body = geb079.partition(b"\ndata\n")
    lines = head.split(b"\n")

    def variant(**changes: bytes | None) -> bytes:
        out = [lines[0]]
        for line in lines[1:]:
            key = line.split(b" ", 1)[0].decode()
            if key in changes:
                if changes[key] is not None:
                    out.append(changes[key])  # type: ignore[arg-type]
            else:
                out.append(line)
        return b"\n".join(out) + sep + body

    _expect_error(b"# Octomap OcTree something else\n" + geb079, "not an OctoMap file")
    _expect_error(b"\x00\x01binary junk", "not an OctoMap file")
    _expect_error(geb079.replace(b"binary file", b"binary flie", 1), "not an OctoMap file")
    for res in (b"res 0", b"res -0.08", b"res nan", b"res inf", b"res abc"):
        _expect_error(variant(res=res), "res")
    _expect_error(variant(res=None), "no 'res' line")
    _expect_error(variant(id=None), "no 'id' line")
    _expect_error(variant(id=b"id CountingOcTree"), "unknown tree id 'CountingOcTree'")
    _expect_error(variant(size=None), "no 'size' line")
    _expect_error(variant(size=b"size -5"), "not a non-negative integer")
    _expect_error(variant(size=b"size 532567"), "size 532567 disagrees with the 532566 nodes")
    _expect_error(variant(size=b"size 532565"), "more nodes than the header's size 532565")
    _expect_error(variant(size=b"size 0"), "trailing bytes after a .bt header with size 0")
    t0 = time.perf_counter()
    _expect_error(variant(size=b"size " + b"9" * 30), "disagrees with the 532566 nodes")
    assert time.perf_counter() - t0 < 1.0  # no buffer sized from the header
    _expect_error(geb079 + b"\x00", "1 trailing bytes after the .bt node stream")


def test_bad_node_streams() -> None:
    head = b"# Octomap OcTree binary file\nid OcTree\nsize 100\nres 0.1\ndata\n"
    # Child 0 marked inner (11) on every level: the 17th record would be below depth 16.
    _expect_error(head + b"\x03\x00" * 17, "below depth 16")
    # Child 0 marked inner but its record names no children.
    _expect_error(head + b"\x03\x00\x00\x00", "inner .* no children")
    ot_head = b"# Octomap OcTree file\nid OcTree\nsize 100\nres 0.1\ndata\n"
    _expect_error(ot_head + b"\x00\x00\x00\x00\x01" * 18, "below depth 16")
    # The colour tree's records are 3 bytes longer; an OcTree stream read as one is garbage.
    color_head = ot_head.replace(b"id OcTree", b"id ColorOcTree").replace(b"100", b"2")
    with pytest.raises(OctomapFormatError):
        read_octomap(color_head + b"\x00\x00\x00\x00\x01" + b"\x00\x00\x00\x00\x00")
