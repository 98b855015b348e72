"""OccupancyMap semantics, checked against OctoMap itself (octomap-python) where it can be."""

from __future__ import annotations

import numpy as np
import pytest

from octodiff.common import octomap_reference as ref
from octodiff.common.agreement import state_agreement
from octodiff.common.camera import Intrinsics, depth_to_points
from octodiff.common.leaves import LeafSet
from octodiff.common.occupancy_map import CellState, OccupancyMap
from octodiff.common.sensor_model import SensorModel

HIT = np.float32(np.log(0.7 / 0.3))
MISS = np.float32(np.log(0.4 / 0.6))


def leaf_dict(leaves: LeafSet) -> dict[tuple[int, int, int, int], float]:
    return {
        (int(k[0]), int(k[1]), int(k[2]), int(d)): float(v)
        for k, d, v in zip(leaves.keys, leaves.depth, leaves.log_odds, strict=True)
    }


def noisy_wall_scan(rng: np.random.Generator, n: int = 2000) -> tuple[np.ndarray, np.ndarray]:
    pts = np.c_[
        rng.uniform(-1, 1, n),
        rng.uniform(-1, 1, n),
        1.5 + 0.03 * rng.standard_normal(n) + 0.4 * (rng.random(n) < 0.15),
    ]
    return pts, rng.uniform(-0.1, 0.1, 3)


def test_sensor_model_matches_octomap_defaults() -> None:
    sm = SensorModel()
    tree = ref.new_tree(0.1, sm)
    assert sm.hit == np.float32(tree.getProbHitLog())
    assert sm.miss == np.float32(tree.getProbMissLog())
    assert sm.lo_min == np.float32(tree.getClampingThresMinLog())
    assert sm.lo_max == np.float32(tree.getClampingThresMaxLog())
    assert sm.lo_threshold == np.float32(0.0)
    with pytest.raises(ValueError):
        SensorModel(clamp_min=0.6)


def test_single_ray_free_cells_and_occupied_end() -> None:
    m = OccupancyMap(0.1)
    m.insert_point_cloud([[1.05, 0.05, 0.05]], origin=[0.05, 0.05, 0.05])
    xs = np.arange(0.05, 1.0, 0.1)
    q = m.query(np.c_[xs, np.full_like(xs, 0.05), np.full_like(xs, 0.05)])
    assert (q.state == CellState.FREE).all()
    np.testing.assert_array_equal(q.log_odds, np.full(len(xs), MISS))
    end = m.query([[1.05, 0.05, 0.05]])
    assert end.state[0] == CellState.OCCUPIED and end.log_odds[0] == HIT
    assert m.query([[1.15, 0.05, 0.05], [0.05, 0.15, 0.05]]).state.tolist() == [0, 0]


def test_max_range_clears_only_up_to_range_and_marks_no_end() -> None:
    m = OccupancyMap(0.1)
    m.insert_point_cloud([[3.05, 0.05, 0.05]], origin=[0.05, 0.05, 0.05], max_range=1.0)
    xs = np.arange(0.05, 3.1, 0.1)
    q = m.query(np.c_[xs, np.full_like(xs, 0.05), np.full_like(xs, 0.05)])
    assert (q.state[xs < 1.0] == CellState.FREE).all()
    assert (q.state[xs > 1.1] == CellState.UNKNOWN).all()
    assert not (q.state == CellState.OCCUPIED).any()


def test_cell_hit_and_passed_in_one_scan_is_updated_once_as_occupied() -> None:
    m = OccupancyMap(0.1)
    # ray 1 ends in cell (0.55, 0.05, 0.05); ray 2 passes through it to x = 1.05
    m.insert_point_cloud([[0.55, 0.05, 0.05], [1.05, 0.05, 0.05]], origin=[0.05, 0.05, 0.05])
    q = m.query([[0.55, 0.05, 0.05], [0.35, 0.05, 0.05]])
    assert q.log_odds.tolist() == [HIT, MISS]  # not HIT + MISS, not MISS twice


def test_many_rays_through_a_cell_update_it_once() -> None:
    m = OccupancyMap(0.1)
    ends = np.c_[np.full(50, 2.0), np.linspace(-0.3, 0.3, 50), np.zeros(50)]
    m.insert_point_cloud(ends, origin=[0.05, 0.05, 0.05])
    assert m.query([[0.05, 0.05, 0.05]]).log_odds[0] == MISS


def test_clamping_saturates_exactly() -> None:
    sm = SensorModel()
    m = OccupancyMap(0.1, sm)
    for _ in range(30):
        m.insert_point_cloud([[1.05, 0.05, 0.05]], origin=[0.05, 0.05, 0.05])
    q = m.query([[1.05, 0.05, 0.05], [0.55, 0.05, 0.05]])
    assert q.log_odds.tolist() == [sm.lo_max, sm.lo_min]


@pytest.mark.parametrize("resolution,max_range", [(0.1, -1.0), (0.05, 1.6), (0.07, 1.45)])
@pytest.mark.parametrize("discretize", [False, True])
def test_exact_agreement_with_octomap(
    rng: np.random.Generator, resolution: float, max_range: float, discretize: bool
) -> None:
    """Same scans, same parameters: the same leaves (pruned the same way) and the same
    float32 log-odds as octomap-python, in both OctoMap's normal and discretize modes."""
    tree = ref.new_tree(resolution)
    ours = OccupancyMap(resolution)
    for _ in range(4):
        pts, origin = noisy_wall_scan(rng)
        ref.insert(tree, pts, origin, max_range, discretize=discretize)
        ours.insert_point_cloud(pts, origin, max_range, discretize=discretize)
    theirs = leaf_dict(ref.tree_leaves(tree))
    mine = leaf_dict(ours.leaves())
    assert len(mine) == tree.getNumLeafNodes()
    assert mine == theirs


def test_pruning_collapses_and_expands_like_octomap() -> None:
    """A region scanned until saturated prunes into large leaves; a new hit inside a pruned
    leaf expands it, leaving its siblings at the old value, as OctoMap does."""
    res = 0.05
    origin = [0.025, 0.025, 0.025]
    tree = ref.new_tree(res)
    ours = OccupancyMap(res)
    ys, zs = np.meshgrid(np.arange(-0.8, 0.8, 0.01), np.arange(-0.8, 0.8, 0.01))
    wall = np.c_[np.full(ys.size, 2.0), ys.ravel(), zs.ravel()]
    for _ in range(6):
        ref.insert(tree, wall, origin)
        ours.insert_point_cloud(wall, origin)
    assert ours.num_coarse_leaves() > 0, "saturated free space should be pruned"
    assert (ours.leaves().depth <= 13).any()
    probe = [[1.225, 0.025, 0.025], [1.325, 0.125, 0.125]]  # two cells of one pruned leaf
    before = ours.query(probe)
    assert before.depth[0] <= 13 and before.depth[0] == before.depth[1]
    ref.insert(tree, probe[:1], origin)  # a hit in the middle of the pruned free space
    ours.insert_point_cloud(probe[:1], origin)
    assert leaf_dict(ours.leaves()) == leaf_dict(ref.tree_leaves(tree))
    after = ours.query(probe)
    assert after.state[0] == CellState.FREE  # one hit on a clamped free cell stays free
    assert after.log_odds[0] == np.float32(SensorModel().lo_min + HIT)
    assert after.depth[0] == 16
    assert after.log_odds[1] == before.log_odds[1]


def test_real_kinect_frames_agree_with_octomap(data_dir) -> None:  # type: ignore[no-untyped-def]
    """The three real Kinect frames, camera at the origin, at 0.02 m: >= 99 % of the known
    volume has the same state as in octomap-python's map (it is in fact identical)."""
    from octodiff.common.cloud_io import read_cloud

    frames = sorted((data_dir / "pcl_kinect_sequence").glob("*.pcd"))
    assert len(frames) == 3
    tree = ref.new_tree(0.02)
    ours = OccupancyMap(0.02)
    dropped = 0
    for f in frames:
        scan = read_cloud(f)
        ref.insert(tree, scan.points, [0, 0, 0], 4.0)
        stats = ours.insert_point_cloud(scan.points, [0, 0, 0], 4.0)
        dropped += stats.dropped_nonfinite
    assert dropped > 0  # organised Kinect clouds carry NaN for pixels without depth
    ag = state_agreement(ours.leaves(), ref.tree_leaves(tree))
    assert ag.fraction >= 0.99
    assert ag.union_cells > 50_000


def test_depth_image_equals_back_projected_cloud(rng: np.random.Generator) -> None:
    intr = Intrinsics.kinect_qvga()
    depth = (1500 + 300 * rng.random((intr.height, intr.width))).astype(np.uint16)
    depth[:20] = 0  # no return
    pose = np.eye(4)
    pose[:3, 3] = [0.3, -0.2, 0.5]
    c, s = np.cos(0.3), np.sin(0.3)
    pose[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    a = OccupancyMap(0.05)
    stats = a.insert_depth_image(depth, intr, pose, depth_scale=1000.0, max_range=3.0)
    assert stats.points == int((depth > 0).sum())
    cam = depth_to_points(depth, intr, 1000.0)
    world = cam @ pose[:3, :3].T + pose[:3, 3]
    b = OccupancyMap(0.05)
    b.insert_point_cloud(world, pose[:3, 3], 3.0)
    assert leaf_dict(a.leaves()) == leaf_dict(b.leaves())


def test_queries_boxes_and_bounds() -> None:
    m = OccupancyMap(0.1)
    m.insert_point_cloud([[1.05, 0.05, 0.05], [1.05, 0.25, 0.05]], origin=[0.05, 0.05, 0.05])
    box = m.leaves_in_box([0.95, 0.0, 0.0], [1.1, 0.3, 0.1])
    occ = box.log_odds >= 0
    assert occ.sum() == 2
    np.testing.assert_allclose(box.sizes(), 0.1)
    lo, hi = m.bounds()  # type: ignore[misc]
    np.testing.assert_allclose(lo, [0.0, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(hi, [1.1, 0.3, 0.1], atol=1e-9)
    assert m.memory_bytes() > 0
    with pytest.raises(ValueError, match="empty box"):
        m.leaves_in_box([1, 1, 1], [0, 0, 0])


def test_pruned_leaf_counts_with_its_whole_volume() -> None:
    leaves = LeafSet(
        0.1,
        np.array([[32768, 32768, 32768]], dtype=np.uint16),
        np.array([13], dtype=np.uint8),
        np.array([-2.0], dtype=np.float32),
    )
    m = OccupancyMap.from_leaves(leaves)
    box = m.leaves_in_box([0.01, 0.01, 0.01], [0.02, 0.02, 0.02])
    assert len(box) == 1 and box.depth[0] == 13
    np.testing.assert_allclose(box.sizes() ** 3, 0.8**3)
    q = m.query([[0.75, 0.05, 0.3], [0.85, 0.05, 0.3]])
    assert q.state.tolist() == [CellState.FREE, CellState.UNKNOWN]
    assert q.depth.tolist() == [13, -1]


def test_bad_input_is_refused_or_counted() -> None:
    with pytest.raises(ValueError, match="resolution"):
        OccupancyMap(0.0)
    with pytest.raises(ValueError, match="resolution"):
        OccupancyMap(float("nan"))
    m = OccupancyMap(0.1)
    with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
        m.insert_point_cloud(np.zeros((5, 2)), [0, 0, 0])
    with pytest.raises(ValueError, match="origin"):
        m.insert_point_cloud(np.zeros((5, 3)), [0, np.nan, 0])
    pts = np.array([[1.0, 0, 0], [np.nan, 0, 0], [np.inf, 1, 1], [1e9, 0, 0]])
    stats = m.insert_point_cloud(pts, [0, 0, 0])
    assert (stats.dropped_nonfinite, stats.dropped_out_of_bounds, stats.rays) == (2, 1, 1)
    before = leaf_dict(m.leaves())
    with pytest.raises(ValueError):
        m.insert_point_cloud(np.zeros((3, 4)), [0, 0, 0])
    assert leaf_dict(m.leaves()) == before  # a refused scan leaves the map as it was


def _rack_frames(n: int):  # type: ignore[no-untyped-def]
    from octodiff.sim_feeds.camera import render_sequence
    from octodiff.sim_feeds.scene import lab_rack
    from octodiff.sim_feeds.trajectory import ArmSweep

    frames = []
    for f in render_sequence(lab_rack(0), ArmSweep(), fps=n / 90.0):
        frames.append((f.depth, f.intrinsics, f.believed_pose))
        if len(frames) == n:
            break
    return frames


def test_fast_depth_mode_agrees_with_exact_mode() -> None:
    """The fast mode skips only rays whose cells coarser pixels already cross: on noisy
    rack frames its map has the same state in >= 99.9 % of the known volume, and the same
    occupied cells."""
    frames = _rack_frames(3)
    exact, fast = OccupancyMap(0.05), OccupancyMap(0.05)
    for depth, intr, pose in frames:
        exact.insert_depth_image(depth, intr, pose, 1000.0, 4.0)
        stats = fast.insert_depth_image(depth, intr, pose, 1000.0, 4.0, fast=True)
        assert stats.points == intr.width * intr.height
    ag = state_agreement(fast.leaves(), exact.leaves())
    assert ag.fraction >= 0.999
    assert ag.union_cells > 20_000
    e, f = exact.leaves(), fast.leaves()
    occ_e = {tuple(k) for k in e.keys[e.log_odds >= 0].tolist()}
    occ_f = {tuple(k) for k in f.keys[f.log_odds >= 0].tolist()}
    assert occ_e == occ_f


def test_fast_mode_traces_less_but_covers_depth_edges() -> None:
    """A near box in front of a far wall: the fast mode must still clear the space behind
    the box's silhouette edge that only the full-resolution rays reach."""
    intr = Intrinsics.kinect_vga()
    depth = np.full((intr.height, intr.width), 3000, dtype=np.uint16)
    depth[200:280, 300:340] = 800  # a small near object: coarse rays stop early there
    depth[0:5, :] = 0
    exact, fast = OccupancyMap(0.02), OccupancyMap(0.02)
    exact.insert_depth_image(depth, intr, np.eye(4), 1000.0, 4.0)
    fast.insert_depth_image(depth, intr, np.eye(4), 1000.0, 4.0, fast=True)
    ag = state_agreement(fast.leaves(), exact.leaves())
    assert ag.fraction >= 0.999
    behind = [[0.0, 0.0, 1.5], [0.05, 0.05, 2.5]]  # behind the near object, in the wall's view
    assert exact.query(behind).state.tolist() == fast.query(behind).state.tolist()


def test_organized_cloud_input_is_checked() -> None:
    m = OccupancyMap(0.05)
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        m.insert_organized_cloud(np.zeros((10, 3)), [0, 0, 0])
    with pytest.raises(ValueError, match="alpha"):
        m.insert_organized_cloud(np.ones((4, 4, 3)), [0, 0, 0], focal=500.0, alpha=3.0)


def test_saved_bt_is_byte_identical_to_octomaps(tmp_path, rng: np.random.Generator) -> None:  # type: ignore[no-untyped-def]
    """The same scans in both: our .bt equals OctoMap's writeBinary output byte for byte
    (which converts to maximum likelihood and prunes before writing), and our .ot equals
    its write()."""
    tree = ref.new_tree(0.05)
    ours = OccupancyMap(0.05)
    for _ in range(3):
        pts, origin = noisy_wall_scan(rng)
        ref.insert(tree, pts, origin, 2.0)
        ours.insert_point_cloud(pts, origin, 2.0)
    ours.save(tmp_path / "ours.ot")
    tree.write(str(tmp_path / "theirs.ot").encode())
    assert (tmp_path / "ours.ot").read_bytes() == (tmp_path / "theirs.ot").read_bytes()
    ours.save(tmp_path / "ours.bt")
    tree.writeBinary(str(tmp_path / "theirs.bt").encode())
    assert (tmp_path / "ours.bt").read_bytes() == (tmp_path / "theirs.bt").read_bytes()


def test_prune_leaves_merges_equal_siblings_only() -> None:
    from octodiff.common.leaves import prune_leaves

    base = np.array([32768, 32768, 32768], dtype=np.uint16)
    kids = np.array([base + [x, y, z] for z in (0, 1) for y in (0, 1) for x in (0, 1)])
    same = LeafSet(0.1, kids.astype(np.uint16), np.full(8, 16, np.uint8),
                   np.full(8, -2.0, np.float32))
    p = prune_leaves(same)
    assert len(p) == 1 and p.depth[0] == 15 and p.keys[0].tolist() == base.tolist()
    vals = np.full(8, -2.0, np.float32)
    vals[3] = 1.0
    mixed = LeafSet(0.1, kids.astype(np.uint16), np.full(8, 16, np.uint8), vals)
    assert len(prune_leaves(mixed)) == 8
    seven = LeafSet(0.1, kids[:7].astype(np.uint16), np.full(7, 16, np.uint8), vals[:7] * 0 - 2)
    assert len(prune_leaves(seven)) == 7


@pytest.mark.parametrize("kind", ["grid_aligned", "axis_and_diagonal", "far_and_clipped",
                                  "half_cell"])
def test_exact_agreement_on_ray_casting_edge_cases(kind: str) -> None:
    """Where a DDA is easiest to get subtly wrong: end points and origins on cell borders
    (tMax ties), rays along axes and diagonals (zero direction components), rays clipped by
    max range. Same leaves and values as OctoMap."""
    rng = np.random.default_rng(sum(map(ord, kind)))
    res, n = 0.05, 400
    if kind == "grid_aligned":
        pts = np.round(rng.uniform(-2, 2, (n, 3)) / res) * res
        origin = np.round(rng.uniform(-0.5, 0.5, 3) / res) * res
    elif kind == "axis_and_diagonal":
        d = rng.integers(-3, 4, (n, 3)).astype(float)
        d[np.all(d == 0, axis=1)] = [1, 0, 0]
        pts, origin = d * rng.uniform(0.1, 1.0, (n, 1)), np.zeros(3)
    elif kind == "far_and_clipped":
        pts, origin = rng.normal(0, 5, (n, 3)), rng.normal(0, 0.3, 3)
    else:
        pts = (np.round(rng.uniform(-2, 2, (n, 3)) / res) + 0.5) * res
        origin = (np.round(rng.uniform(-0.5, 0.5, 3) / res) + 0.5) * res
    for max_range in (-1.0, 1.0):
        tree, ours = ref.new_tree(res), OccupancyMap(res)
        for _ in range(2):
            ref.insert(tree, pts, origin, max_range)
            ours.insert_point_cloud(pts, origin, max_range)
        assert leaf_dict(ours.leaves()) == leaf_dict(ref.tree_leaves(tree))


def test_scan_traced_in_slabs_matches_octomap(monkeypatch: pytest.MonkeyPatch) -> None:
    """A scan whose box exceeds the scratch limit is traced in z slabs: rays that start or end
    in another slab must still mark their cells in this one. Exact mode against OctoMap, fast
    mode against itself unsliced."""
    import octodiff.common.occupancy_map as om

    rng = np.random.default_rng(7)
    pts, origin = rng.uniform(-2, 2, (3000, 3)), np.array([0.01, 0.02, -1.5])
    tree = ref.new_tree(0.05)
    ref.insert(tree, pts, origin, 3.0)
    intr = Intrinsics.kinect_qvga()
    depth = (1500 + 600 * rng.random((intr.height, intr.width))).astype(np.uint16)
    pose = np.eye(4)
    pose[:3, 3] = [0.1, 0.2, 0.3]
    whole = OccupancyMap(0.05)
    whole.insert_depth_image(depth, intr, pose, 1000.0, 3.0, fast=True)

    calls: list[int] = []
    for name in ("mark_scan", "mark_depth_fast"):
        kernel = getattr(om, name)
        monkeypatch.setattr(om, name, lambda *a, _k=kernel: calls.append(1) or _k(*a))
    monkeypatch.setattr(om, "SCRATCH_LIMIT_BYTES", 40 * 40 * 16)
    ours = OccupancyMap(0.05)
    ours.insert_point_cloud(pts, origin, 3.0)
    assert len(calls) > 4, "the scan should have been traced in several slabs"
    assert leaf_dict(ours.leaves()) == leaf_dict(ref.tree_leaves(tree))
    calls.clear()
    sliced = OccupancyMap(0.05)
    sliced.insert_depth_image(depth, intr, pose, 1000.0, 3.0, fast=True)
    assert len(calls) > 4
    assert leaf_dict(sliced.leaves()) == leaf_dict(whole.leaves())


def test_check_free_steps_stay_within_the_ray_length() -> None:
    """`_walk` skips the end and length tests for the steps `_crossings_within` counts, so
    that count must never exceed the crossings OctoMap's repeated sums put within the ray's
    length, also for lengths that fall exactly on a crossing. And it must be tight, or the
    tests run anyway."""
    from octodiff.common.raycast import _crossings_within

    rng = np.random.default_rng(11)
    n = 3000
    for res in (0.003, 0.02, 0.05, 0.1):
        d = rng.uniform(-1, 1, n)
        d[np.abs(d) < 1e-3] = 0.3
        delta = res / np.abs(d)
        t0 = rng.uniform(-1e-12, 1.0, n) * delta
        steps = rng.integers(0, 1500, n)
        # lengths exactly on a repeated-sum crossing, and just either side of one
        t = t0.copy()
        on = np.empty(n)
        for k in range(int(steps.max()) + 1):
            on[steps == k] = t[steps == k]
            t = t + delta
        lengths = np.concatenate([on, np.nextafter(on, -np.inf), np.nextafter(on, np.inf),
                                  rng.uniform(0, 40, n)])
        t0s, ds, deltas = np.tile(t0, 4), np.tile(d, 4), np.tile(delta, 4)
        exact = np.zeros(lengths.size, dtype=np.int64)
        t = t0s.copy()
        live = t <= lengths
        while live.any():
            exact += live
            t = t + deltas
            live = t <= lengths
        bound = np.array([_crossings_within(a, b, c, 1.0 / res) for a, b, c in
                          zip(t0s, ds, lengths, strict=True)])
        assert (bound <= exact).all()
        assert (bound >= exact - 1).all()


def test_exact_scan_kernel_matches_the_per_ray_dda() -> None:
    """`mark_scan` (rays set up in vectorised chunks, spread over tasks, check-free steps)
    marks the same scratch cells as tracing each ray on its own and then marking the hits,
    on rays of every kind: all directions, axis-aligned, clipped, zero length, end cell =
    origin cell, a last chunk that is not full."""
    from octodiff.common import raycast as rc

    rng = np.random.default_rng(5)
    res, n = 0.05, rc.CHUNK * 80 + 1500
    pts = rng.normal(0, 1.5, (n, 3))
    axis = rng.integers(0, 3, n // 8)
    pts[: n // 8] = 0.0
    pts[np.arange(n // 8), axis] = rng.uniform(-2, 2, n // 8)
    origin = np.array([0.012, -0.031, 0.027])
    pts[n // 8 : n // 8 + 40] = origin  # zero length
    pts[n // 8 + 40 : n // 8 + 80] = origin + 0.004  # ends in the origin's cell
    pts = pts.astype(np.float32)
    o = origin.astype(np.float32)
    for max_range in (-1.0, 2.0):
        kept, _, _, kmin, kmax = rc.prepare_scan(pts, o, max_range, res)
        k0 = (kmin >> 3) << 3
        dims = ((kmax >> 3) << 3) + 8 - k0
        ours = np.zeros(int(dims.prod()), dtype=np.uint8)
        rc.mark_scan(kept, o, max_range, res, ours, k0, dims)
        want = np.zeros_like(ours)
        hit = np.zeros(kept.shape[0], dtype=np.bool_)
        for i, p in enumerate(kept):
            ex, ey, ez, hit[i] = rc._clip_to_range(o[0], o[1], o[2], p[0], p[1], p[2], max_range)
            rc._trace_free_from(o[0], o[1], o[2], ex, ey, ez, 0.0, res, 1.0 / res, want, k0, dims)
        rc._mark_hits(kept, hit, 1.0 / res, want, k0, dims)
        assert (want == 1).sum() > 1000 and (want == 2).sum() > 100
        np.testing.assert_array_equal(ours, want)
