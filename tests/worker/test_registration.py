"""Pairwise registration on real sensor pairs."""

from __future__ import annotations

import numpy as np
import pytest

from worker.perception.io import read_cloud
from worker.perception.preprocess import prepare
from worker.perception.registration import (
    UPRIGHT_DISTINCT_DEGREES,
    refine_best_start,
    register,
    register_upright,
    rotation_to_z,
    upright_ransac_starts,
)


def _rotation(rng: np.random.Generator, angle: float) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    t = np.eye(4)
    t[:3, :3] = np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k
    return t


def test_bunny_scans_register(realdata):
    # bun4 is the same bunny scanned from a view ~35 degrees around the vertical axis from bun0
    base = prepare(read_cloud(realdata / "bun0.pcd"), 0.004, outliers=False)
    target = prepare(read_cloud(realdata / "bun4.pcd"), 0.004, outliers=False)
    r = register(target, base)
    assert r.fitness > 0.8
    assert r.inlier_rmse < 0.0035  # metres, at a 6 mm correspondence bound
    angle = np.degrees(np.arccos((np.trace(r.transformation[:3, :3]) - 1) / 2))
    assert 25 < angle < 45


def test_indoor_fragments_register(realdata):
    base = prepare(read_cloud(realdata / "cloud_bin_0.pcd"), 0.05)
    target = prepare(read_cloud(realdata / "cloud_bin_1.pcd"), 0.05)
    r = register(target, base)
    assert r.fitness > 0.6
    assert r.inlier_rmse < 0.04


def test_known_transform_is_recovered(realdata, rng):
    """A real Kinect view moved by a known rigid transform is put back (coloured ICP)."""
    cloud = read_cloud(realdata / "mosd_dev" / "clouds" / "cookie_tin_00.pcd")
    truth = _rotation(rng, np.radians(70))
    truth[:3, 3] = [0.3, -0.2, 0.1]
    base = prepare(cloud, 0.004)
    target = prepare(cloud.transformed(np.linalg.inv(truth)), 0.004, viewpoint=np.linalg.inv(truth)[:3, 3])
    r = register(target, base)
    err = np.linalg.norm(target.cloud.transformed(r.transformation).points
                         - target.cloud.transformed(truth).points, axis=1).mean()
    assert err < 0.004
    assert r.method == "ransac+colored_icp"


@pytest.mark.parametrize("up", [[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [0.3, -0.9, 0.2], [1.0, 0.0, 0.0]])
def test_rotation_to_z_takes_up_onto_z(up):
    r = rotation_to_z(np.array(up))
    np.testing.assert_allclose(r @ (np.array(up) / np.linalg.norm(up)), [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)


def _about(axis: np.ndarray, degrees: float) -> np.ndarray:
    k = axis / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    a = np.radians(degrees)
    return np.eye(3) + np.sin(a) * kx + (1 - np.cos(a)) * kx @ kx


def test_upright_registration_recovers_a_turn_about_the_vertical(realdata):
    """A real Kinect view, turned 120° about its up direction, moved, and seen in another frame."""
    cloud = read_cloud(realdata / "mosd_dev" / "clouds" / "cookie_tin_00.pcd")
    up = np.array([0.0, -0.8, -0.6])  # the optical frame's up for a head camera tilted down
    truth = np.eye(4)
    truth[:3, :3], truth[:3, 3] = _about(up, 120), [0.25, -0.1, 0.05]
    tilt = np.eye(4)  # the target's own frame differs by an arbitrary rotation as well
    tilt[:3, :3] = _about(np.array([1.0, 0.2, 0.0]), 35)
    to_target = tilt @ np.linalg.inv(truth)  # base frame -> target frame
    base = prepare(cloud, 0.004)
    target = prepare(cloud.transformed(to_target), 0.004, viewpoint=to_target[:3, 3])
    r = register_upright(target, base, tilt[:3, :3] @ up, up)
    moved = target.cloud.transformed(r.transformation).points
    expected = target.cloud.transformed(np.linalg.inv(to_target)).points
    assert np.linalg.norm(moved - expected, axis=1).mean() < 0.004
    assert r.method == "upright" and r.fitness > 0.9
    # the registration keeps the vertical: the target's up lands on the base's up
    np.testing.assert_allclose(r.transformation[:3, :3] @ tilt[:3, :3] @ up / np.linalg.norm(up),
                               up / np.linalg.norm(up), atol=1e-9)


def _z_up_view(realdata):  # noqa: ANN001, ANN202
    """A real Kinect view with +z up (its optical frame's up turned onto z), prepared."""
    cloud = read_cloud(realdata / "mosd_dev" / "clouds" / "cookie_tin_00.pcd")
    to_z = np.eye(4)
    to_z[:3, :3] = rotation_to_z(np.array([0.0, -0.8, -0.6]))
    return prepare(cloud.transformed(to_z), 0.004)


def test_upright_starts_are_distinct_turns_best_first(realdata):
    view = _z_up_view(realdata)
    pts, fpfh = view.cloud.points, np.asarray(view.fpfh.data).T
    starts = upright_ransac_starts(pts, pts, fpfh, fpfh, 0.004, starts=3)
    assert 1 <= len(starts) <= 3
    [(best_yaw, best_t)] = upright_ransac_starts(pts, pts, fpfh, fpfh, 0.004, starts=1)
    assert starts[0][0] == best_yaw and np.array_equal(starts[0][1], best_t)
    assert abs(np.angle(np.exp(1j * best_yaw))) < np.radians(5)  # a view onto itself: no turn
    for i, (a, _) in enumerate(starts):
        for b, _ in starts[i + 1:]:
            assert abs(np.angle(np.exp(1j * (a - b)))) >= np.radians(UPRIGHT_DISTINCT_DEGREES)


def test_the_refined_start_that_explains_most_of_the_target_wins(realdata):
    """An end-for-end start listed first loses to the right one once both are refined."""
    view = _z_up_view(realdata)
    pts, normals = view.cloud.points, view.cloud.normals
    assert normals is not None
    centre = pts.mean(axis=0)
    turned = np.array([[-1.0, 0, 0], [0, -1.0, 0], [0, 0, 1.0]])
    flipped = (float(np.pi), centre - turned @ centre)  # half a revolution about the view's own centre
    yaw, t = refine_best_start(pts, pts, normals, 0.004, [flipped, (0.05, np.array([0.003, -0.002, 0.0]))])
    assert abs(np.angle(np.exp(1j * yaw))) < np.radians(1) and np.linalg.norm(t) < 0.002
    yaw, t = refine_best_start(pts, pts, normals, 0.004, [flipped])  # one start: refined, it stays turned
    assert abs(abs(np.angle(np.exp(1j * yaw))) - np.pi) < np.radians(20)
