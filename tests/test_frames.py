"""Frame tree (tf-like) behaviour: chaining, inversion, interpolation, errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from octodiff.common.frames import (
    DisconnectedFramesError,
    ExtrapolationError,
    FrameTree,
    FrameTreeError,
    Transform,
    UnknownFrameError,
    invert_transform,
    matrix_to_quat,
    matrix_to_rpy,
    quat_multiply,
    quat_slerp,
    quat_to_matrix,
    rpy_to_matrix,
    rpy_to_quat,
    transform_from_xyz_rpy,
)


def _random_transform(rng: np.random.Generator) -> np.ndarray:
    return transform_from_xyz_rpy(rng.normal(0, 1, 3), rng.uniform(-math.pi, math.pi, 3))


def _tf(parent: str, child: str, stamp: float, m: np.ndarray) -> Transform:
    return Transform.from_matrix(parent, child, stamp, m)


def test_quaternion_matrix_rpy_round_trips() -> None:
    rng = np.random.default_rng(1)
    q = rng.normal(size=(500, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    r = quat_to_matrix(q)
    np.testing.assert_allclose(
        r @ np.swapaxes(r, 1, 2), np.broadcast_to(np.eye(3), r.shape), atol=1e-12
    )
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-12)
    q2 = matrix_to_quat(r)
    # equal up to sign
    np.testing.assert_allclose(np.abs(np.sum(q * q2, axis=1)), 1.0, atol=1e-9)
    rpy = np.column_stack(
        [rng.uniform(-3, 3, 500), rng.uniform(-1.5, 1.5, 500), rng.uniform(-3, 3, 500)]
    )
    m = rpy_to_matrix(rpy[:, 0], rpy[:, 1], rpy[:, 2])
    np.testing.assert_allclose(matrix_to_rpy(m), rpy, atol=1e-9)
    # rpy convention: R = Rz(yaw) Ry(pitch) Rx(roll)
    rz = quat_to_matrix(rpy_to_quat(0, 0, 0.3))
    ry = quat_to_matrix(rpy_to_quat(0, 0.2, 0))
    rx = quat_to_matrix(rpy_to_quat(0.1, 0, 0))
    np.testing.assert_allclose(rpy_to_matrix(0.1, 0.2, 0.3), rz @ ry @ rx, atol=1e-12)
    # quaternion product composes like matrices
    a, b = q[0], q[1]
    np.testing.assert_allclose(quat_to_matrix(quat_multiply(a, b)), r[0] @ r[1], atol=1e-12)


def test_matrix_to_quat_near_180_degrees() -> None:
    for axis in np.eye(3):
        for ang in (math.pi, math.pi - 1e-7, -math.pi + 1e-3):
            q = np.concatenate([axis * math.sin(ang / 2), [math.cos(ang / 2)]])
            q2 = matrix_to_quat(quat_to_matrix(q))
            assert abs(abs(float(np.dot(q, q2))) - 1.0) < 1e-9


def test_transform_matrix_round_trip_and_inverse() -> None:
    rng = np.random.default_rng(2)
    m = _random_transform(rng)
    tf = _tf("a", "b", 1.5, m)
    np.testing.assert_allclose(tf.matrix(), m, atol=1e-12)
    inv = tf.inverse()
    assert (inv.parent, inv.child, inv.stamp) == ("b", "a", 1.5)
    np.testing.assert_allclose(inv.matrix() @ m, np.eye(4), atol=1e-12)
    # rotation is normalised on construction
    t2 = Transform(parent="a", child="b", rotation=(0, 0, 0, 2.0))
    assert t2.rotation == (0.0, 0.0, 0.0, 1.0)
    with pytest.raises(ValueError):
        Transform(parent="a", child="b", rotation=(0, 0, 0, 0))


def test_chain_of_three_edges_is_the_matrix_product() -> None:
    rng = np.random.default_rng(3)
    a, b, c = (_random_transform(rng) for _ in range(3))
    tree = FrameTree()
    tree.set_transform(_tf("world", "base", 2.0, a))
    tree.set_transform(_tf("base", "ee", 2.0, b))
    tree.set_static_transform(_tf("ee", "camera", 0.0, c))
    np.testing.assert_allclose(tree.lookup("world", "camera", 2.0), a @ b @ c, atol=1e-12)
    np.testing.assert_allclose(tree.lookup("base", "camera", 2.0), b @ c, atol=1e-12)
    # inverse direction
    np.testing.assert_allclose(
        tree.lookup("camera", "world", 2.0), invert_transform(a @ b @ c), atol=1e-12
    )
    # across branches: two children of base
    d = _random_transform(rng)
    tree.set_static_transform(_tf("base", "lidar", 0.0, d))
    np.testing.assert_allclose(
        tree.lookup("lidar", "camera", 2.0), invert_transform(d) @ b @ c, atol=1e-12
    )
    assert np.allclose(tree.lookup("camera", "camera", 2.0), np.eye(4))
    # transform a point both ways
    p = np.array([0.3, -0.2, 1.5, 1.0])
    pw = tree.lookup("world", "camera", 2.0) @ p
    np.testing.assert_allclose(tree.lookup("camera", "world", 2.0) @ pw, p, atol=1e-12)
    lt = tree.lookup_transform("world", "camera", 2.0)
    assert (lt.parent, lt.child) == ("world", "camera")
    np.testing.assert_allclose(lt.matrix(), a @ b @ c, atol=1e-9)


def test_interpolation_halfway_is_midpoint_and_slerp_midpoint() -> None:
    tree = FrameTree()
    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    th0, th1 = 0.2, 1.4

    def rot(th: float) -> np.ndarray:
        return quat_to_matrix(np.concatenate([axis * math.sin(th / 2), [math.cos(th / 2)]]))

    m0 = np.eye(4)
    m0[:3, :3], m0[:3, 3] = rot(th0), (1.0, 2.0, 3.0)
    m1 = np.eye(4)
    m1[:3, :3], m1[:3, 3] = rot(th1), (3.0, -2.0, 4.0)
    tree.set_transform(_tf("world", "base", 10.0, m0))
    tree.set_transform(_tf("world", "base", 12.0, m1))
    mid = tree.lookup("world", "base", 11.0)
    np.testing.assert_allclose(mid[:3, 3], (2.0, 0.0, 3.5), atol=1e-12)
    np.testing.assert_allclose(mid[:3, :3], rot(0.5 * (th0 + th1)), atol=1e-12)
    quarter = tree.lookup("world", "base", 10.5)
    np.testing.assert_allclose(quarter[:3, 3], (1.5, 1.0, 3.25), atol=1e-12)
    np.testing.assert_allclose(quarter[:3, :3], rot(th0 + 0.25 * (th1 - th0)), atol=1e-12)
    # exactly on samples
    np.testing.assert_allclose(tree.lookup("world", "base", 12.0), m1, atol=1e-12)
    # vectorised lookup equals single lookups
    ts = np.array([10.0, 10.3, 11.7, 12.0])
    many = tree.lookup_many("world", "base", ts)
    for t, m in zip(ts, many, strict=True):
        np.testing.assert_allclose(m, tree.lookup("world", "base", float(t)), atol=1e-12)
    # None = latest common time
    np.testing.assert_allclose(tree.lookup("world", "base"), m1, atol=1e-12)


def test_slerp_takes_the_short_way() -> None:
    q0 = rpy_to_quat(0.0, 0.0, math.radians(170))
    q1 = -rpy_to_quat(0.0, 0.0, math.radians(-170))  # same rotation as +q, other hemisphere
    mid = quat_slerp(q0, q1, 0.5)
    yaw = matrix_to_rpy(quat_to_matrix(mid))[2]
    assert abs(abs(yaw) - math.pi) < 1e-9


def test_errors_unknown_disconnected_extrapolation() -> None:
    tree = FrameTree(tolerance=0.05)
    tree.set_transform(Transform(parent="world", child="base", stamp=1.0))
    tree.set_transform(Transform(parent="world", child="base", stamp=2.0))
    tree.set_transform(Transform(parent="map", child="other", stamp=1.0))
    with pytest.raises(UnknownFrameError, match="nowhere"):
        tree.lookup("world", "nowhere", 1.5)
    with pytest.raises(DisconnectedFramesError):
        tree.lookup("world", "other", 1.0)
    with pytest.raises(ExtrapolationError, match="after the newest"):
        tree.lookup("world", "base", 2.2)
    with pytest.raises(ExtrapolationError, match="before the oldest"):
        tree.lookup("world", "base", 0.5)
    # within tolerance: held at the end sample
    tree.lookup("world", "base", 2.04)
    tree.lookup("world", "base", 0.96)
    assert not tree.can_transform("world", "base", 3.0)
    assert tree.can_transform("world", "base", 1.5)
    # all errors are LookupErrors
    assert issubclass(ExtrapolationError, LookupError)


def test_static_transforms_valid_at_all_times_and_tree_rules() -> None:
    tree = FrameTree()
    tree.set_static_transform(Transform(parent="a", child="b", translation=(1, 0, 0)))
    for t in (-1e6, 0.0, 123.4):
        np.testing.assert_allclose(tree.lookup("a", "b", t)[:3, 3], (1, 0, 0))
    with pytest.raises(FrameTreeError, match="already has parent"):
        tree.set_transform(Transform(parent="c", child="b"))
    with pytest.raises(FrameTreeError, match="cycle"):
        tree.set_transform(Transform(parent="b", child="a"))
    with pytest.raises(FrameTreeError, match="static"):
        tree.set_transform(Transform(parent="a", child="b", stamp=1.0))
    assert tree.time_range("a", "b") is None
    assert tree.parent_of("b") == "a" and tree.parent_of("a") is None


def test_bounded_history() -> None:
    tree = FrameTree(cache_time=1.0)
    for i in range(50):
        tree.set_transform(Transform(parent="w", child="b", stamp=i * 0.1, translation=(i, 0, 0)))
    lo, hi = tree.time_range("w", "b") or (0.0, 0.0)
    assert hi == pytest.approx(4.9) and lo == pytest.approx(3.9)
    with pytest.raises(ExtrapolationError):
        tree.lookup("w", "b", 1.0)
    tree2 = FrameTree(max_samples=5)
    for i in range(20):
        tree2.set_transform(Transform(parent="w", child="b", stamp=float(i)))
    assert tree2.time_range("w", "b") == (15.0, 19.0)
    # out-of-order insertion keeps the buffer sorted; same stamp replaces
    tree3 = FrameTree()
    for s in (3.0, 1.0, 2.0, 2.0):
        tree3.set_transform(Transform(parent="w", child="b", stamp=s, translation=(s, 0, 0)))
    np.testing.assert_allclose(tree3.lookup("w", "b", 1.5)[0, 3], 1.5)
