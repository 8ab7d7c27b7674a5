from __future__ import annotations

import numpy as np
import pytest

from worker.perception.grasps import Grasp, pose_matrix, pose_to_position_quaternion, rank_grasps


def test_pose_quaternion_round_trip(rng):
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        if q[3] < 0:
            q = -q
        pos, back = pose_to_position_quaternion(pose_matrix([1, 2, 3], q))
        assert pos == [1, 2, 3]
        np.testing.assert_allclose(back, q, atol=1e-9)


def test_quarter_turn_about_z():
    m = pose_matrix([0, 0, 0], [0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)])
    np.testing.assert_allclose(m[:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-12)


def test_rank_best_success_rate_first():
    g = [Grasp(np.eye(4), 4, 1, "a"), Grasp(np.eye(4), 2, 2, "b"), Grasp(np.eye(4), 10, 10, "c"), Grasp(np.eye(4), 0, 0, "d")]
    assert [x.grasp_id for x in rank_grasps(g)] == ["c", "b", "a", "d"]


def test_transform_and_dict_round_trip():
    g = Grasp(pose_matrix([0.1, 0, 0], [0, 0, 0, 1]), 3, 2, "g1", "view7")
    t = pose_matrix([0, 0.5, 0], [0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)])
    moved = g.transformed(t)
    np.testing.assert_allclose(moved.pose[:3, 3], [0, 0.6, 0], atol=1e-12)
    back = Grasp.from_dict(moved.to_dict())
    np.testing.assert_allclose(back.pose, moved.pose, atol=1e-12)
    assert (back.attempts, back.successes, back.success_rate) == (3, 2, pytest.approx(2 / 3))


def test_bad_statistics_rejected():
    with pytest.raises(ValueError):
        Grasp(np.eye(4), 1, 2)
