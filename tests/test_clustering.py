"""Clustering of inconsistent boxes by adjacency (faces, edges, corners), against brute force."""

from __future__ import annotations

import numpy as np
import pytest

from octodiff.common import clustering
from octodiff.common.clustering import cluster_cells, cluster_labels

R = 0.05


def cell(*ijk: int, size: int = 1) -> tuple[np.ndarray, np.ndarray]:
    lo = np.asarray(ijk, dtype=np.float64) * R
    return lo, lo + size * R


def boxes(*bs: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    return np.array([b[0] for b in bs]), np.array([b[1] for b in bs])


@pytest.fixture(params=["dense", "hash"])
def storage(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    """Run each test with the dense neighbour grid and with the hash table."""
    if request.param == "hash":
        monkeypatch.setattr(clustering, "DENSE_LIMIT", 0)
    return str(request.param)


def n_clusters(lo: np.ndarray, hi: np.ndarray) -> int:
    return len(cluster_cells(lo, hi))


def test_face_edge_and_corner_neighbours_join(storage: str) -> None:
    assert n_clusters(*boxes(cell(0, 0, 0), cell(1, 0, 0))) == 1  # face
    assert n_clusters(*boxes(cell(0, 0, 0), cell(1, 1, 0))) == 1  # edge
    assert n_clusters(*boxes(cell(0, 0, 0), cell(1, 1, 1))) == 1  # corner
    assert n_clusters(*boxes(cell(0, 0, 0), cell(-1, -1, -1))) == 1  # corner, negative side
    assert n_clusters(*boxes(cell(3, 3, 3), cell(3, 3, 3))) == 1  # the same cell twice


def test_separated_cells_are_two_clusters(storage: str) -> None:
    assert n_clusters(*boxes(cell(0, 0, 0), cell(2, 0, 0))) == 2
    assert n_clusters(*boxes(cell(0, 0, 0), cell(2, 2, 2))) == 2
    assert n_clusters(*boxes(cell(0, 0, 0), cell(1, 0, 2))) == 2  # touching in x, not in z
    # a gap of a tenth of a cell separates; one below the tolerance (1e-3 cell) does not
    lo, _ = boxes(cell(0, 0, 0), cell(1, 0, 0))
    lo2 = lo.copy()
    lo2[1, 0] += 0.1 * R
    assert n_clusters(lo2, lo2 + R) == 2
    lo2[1, 0] = lo[1, 0] + 1e-4 * R
    assert n_clusters(lo2, lo2 + R) == 1


def test_a_chain_is_one_cluster_whatever_the_order(storage: str) -> None:
    rng = np.random.default_rng(7)
    ks = np.array([[i, i % 2, 0] for i in range(40)], dtype=np.float64)  # zig-zag via edges
    perm = rng.permutation(len(ks))
    lo = ks[perm] * R
    labels = cluster_labels(lo, lo + R)
    assert (labels == 0).all()


def test_cells_of_different_sizes_touching(storage: str) -> None:
    big = cell(0, 0, 0, size=4)  # a pruned leaf of 4^3 cells
    assert n_clusters(*boxes(big, cell(4, 1, 2))) == 1  # on a face
    assert n_clusters(*boxes(big, cell(4, 4, 4))) == 1  # at the far corner
    assert n_clusters(*boxes(big, cell(-1, 4, 1))) == 1  # on an edge
    assert n_clusters(*boxes(big, cell(1, 1, 1))) == 1  # inside it (overlap)
    assert n_clusters(*boxes(big, cell(5, 1, 2))) == 2
    assert n_clusters(*boxes(big, cell(4, 5, 2))) == 2
    # small - big - small: the big box bridges two cells far apart
    assert n_clusters(*boxes(cell(-1, 0, 0), big, cell(4, 3, 3))) == 1
    # three levels: 16^3, 2^3 and 1 cell in a row
    huge = cell(0, 0, 0, size=16)
    assert n_clusters(*boxes(huge, cell(16, 0, 0, size=2), cell(18, 1, 1))) == 1
    assert n_clusters(*boxes(huge, cell(16, 0, 0, size=2), cell(19, 1, 1))) == 2


def test_volume_centre_bbox_and_confidence_arithmetic(storage: str) -> None:
    big = cell(0, 0, 0, size=2)  # 8 cells
    small = cell(2, 0, 0)  # 1 cell
    far = cell(10, 10, 10)
    lo, hi = boxes(big, small, far)
    c = cluster_cells(lo, hi, confidence=[0.9, 0.0, 0.5], cells=[8, 1, 1])
    assert len(c) == 2
    assert c.labels.tolist() == [0, 0, 1]
    v = R**3
    assert c.volume[0] == pytest.approx(9 * v)
    np.testing.assert_allclose(c.center[0], (8 * np.array([1, 1, 1]) + [2.5, 0.5, 0.5]) / 9 * R)
    np.testing.assert_allclose(c.bbox_min[0], [0, 0, 0])
    np.testing.assert_allclose(c.bbox_max[0], [3 * R, 2 * R, 2 * R])
    assert c.count.tolist() == [2, 1] and c.cells.tolist() == [9, 1]
    assert c.confidence[0] == pytest.approx(0.9 * 8 / 9)  # volume-weighted
    np.testing.assert_allclose(c.center[1], (np.array([10, 10, 10]) + 0.5) * R)
    # a volume override (a yawed region reported through its bounds) weighs the centre
    c2 = cluster_cells(lo[:2], hi[:2], volume=[1.0, 3.0])
    assert c2.volume[0] == pytest.approx(4.0)
    assert c2.center[0][0] == pytest.approx((1.0 * 1.0 * R + 3.0 * 2.5 * R) / 4)


def test_min_volume_drops_small_clusters(storage: str) -> None:
    lo, hi = boxes(cell(0, 0, 0), cell(1, 0, 0), cell(1, 1, 0), cell(9, 9, 9), cell(20, 0, 0))
    c = cluster_cells(lo, hi, min_volume=2.5 * R**3)
    assert len(c) == 1 and c.volume[0] == pytest.approx(3 * R**3)
    assert c.labels.tolist() == [0, 0, 0, -1, -1]
    assert len(cluster_cells(lo, hi, min_volume=1.0)) == 0
    assert len(cluster_cells(lo, hi, min_volume=R**3)) == 3  # ">=": a single cell survives


def test_groups_never_join(storage: str) -> None:
    lo, hi = boxes(cell(0, 0, 0), cell(1, 0, 0), cell(2, 0, 0))
    c = cluster_cells(lo, hi, group=[0, 1, 0])
    assert len(c) == 3  # 0 and 2 only touched through the other group's box
    assert sorted(c.group.tolist()) == [0, 0, 1]


def test_empty_and_bad_input() -> None:
    c = cluster_cells(np.zeros((0, 3)), np.zeros((0, 3)))
    assert len(c) == 0 and c.labels.shape == (0,)
    with pytest.raises(ValueError, match="box_max must be >= box_min"):
        cluster_cells([[0, 0, 0]], [[-1, 1, 1]])
    with pytest.raises(ValueError, match="disagree"):
        cluster_cells([[0, 0, 0]], [[1, 1, 1], [2, 2, 2]])
    with pytest.raises(ValueError, match="confidence has 2 values for 1 boxes"):
        cluster_cells([[0, 0, 0]], [[1, 1, 1]], confidence=[1, 2])


def _brute_force(lo: np.ndarray, hi: np.ndarray, eps: float) -> np.ndarray:
    n = len(lo)
    c, h = (lo + hi) / 2, (hi - lo) / 2
    adj = (np.abs(c[:, None] - c[None]) <= h[:, None] + h[None] + eps).all(-1)
    parent = list(range(n))

    def find(i: int) -> int:
        while parent[i] != i:
            i = parent[i]
        return i

    for i, j in zip(*np.nonzero(adj), strict=True):
        parent[find(int(i))] = find(int(j))
    roots = [find(i) for i in range(n)]
    first: dict[int, int] = {}
    return np.array([first.setdefault(r, len(first)) for r in roots])


def test_matches_brute_force_on_random_mixed_sizes(storage: str) -> None:
    rng = np.random.default_rng(2024)
    for _ in range(20):
        n = int(rng.integers(1, 300))
        size = 2 ** rng.integers(0, 4, n)  # octree-like sizes: 1, 2, 4, 8 cells
        k = rng.integers(-20, 20, (n, 3)) // size[:, None] * size[:, None]  # aligned
        lo = k * R
        hi = lo + size[:, None] * R
        # and some arbitrary (clipped-looking) boxes
        m = n // 5
        lo[:m] += rng.uniform(0, 0.5 * R, (m, 3))
        got = cluster_labels(lo, hi)
        want = _brute_force(lo, hi, 1e-3 * (hi - lo).max(axis=1).min())
        assert got.tolist() == want.tolist()


def test_many_cells_is_fast_enough() -> None:
    rng = np.random.default_rng(1)
    k = np.unique(rng.integers(0, 60, (50_000, 3)), axis=0).astype(np.float64) * R
    cluster_labels(k[:10], k[:10] + R)  # compiled
    import time

    t0 = time.perf_counter()
    labels = cluster_labels(k, k + R)
    assert time.perf_counter() - t0 < 1.0
    assert labels.max() + 1 < len(k) / 10  # dense random cells: mostly one big component
