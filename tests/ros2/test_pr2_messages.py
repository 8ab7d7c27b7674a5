"""The PR2 profile's message handling without DDS: PointCloud2 decoding and the pressure layout (rclpy message classes)."""

from __future__ import annotations

import numpy as np
import pytest
from sensor_msgs.msg import PointCloud2, PointField

from robot_bridge.pcd import pack_rgb
from robot_bridge.ros2.grasp_source import PointCloudError, decode_point_cloud2


def cloud(points: np.ndarray, colours: np.ndarray, fields: tuple[str, ...] = ("x", "y", "z", "rgb")) -> PointCloud2:
    data = np.zeros(len(points), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<f4")])
    data["x"], data["y"], data["z"] = points[:, 0], points[:, 1], points[:, 2]
    data["rgb"] = pack_rgb(colours)
    msg = PointCloud2()
    msg.height, msg.width, msg.point_step, msg.row_step = 1, len(points), 16, 16 * len(points)
    msg.fields = [PointField(name=name, offset=4 * i, datatype=PointField.FLOAT32, count=1) for i, name in enumerate(fields)]
    msg.data = data.tobytes()
    return msg


def test_a_kinect_cloud_decodes_with_colours_and_without_its_nans() -> None:
    points = np.array([[0.1, 0.2, 1.0], [np.nan, np.nan, np.nan], [-0.3, 0.0, 2.5]])
    colours = np.array([[255, 0, 10], [0, 0, 0], [1, 2, 3]], dtype=np.uint8)
    decoded, decoded_colours = decode_point_cloud2(cloud(points, colours))
    assert np.allclose(decoded, points[[0, 2]], atol=1e-6)
    assert decoded_colours.tolist() == [[255, 0, 10], [1, 2, 3]]


def test_a_cloud_without_rgb_is_grey() -> None:
    points = np.array([[0.1, 0.2, 1.0]])
    msg = cloud(points, np.zeros((1, 3), np.uint8), fields=("x", "y", "z", "intensity"))
    decoded, colours = decode_point_cloud2(msg)
    assert decoded.shape == (1, 3) and colours.tolist() == [[128, 128, 128]]


def test_clouds_that_do_not_fit_say_why() -> None:
    msg = cloud(np.zeros((2, 3)), np.zeros((2, 3), np.uint8), fields=("a", "b", "c", "rgb"))
    with pytest.raises(PointCloudError, match="float32 fields x, y and z"):
        decode_point_cloud2(msg)
    short = cloud(np.zeros((4, 3)), np.zeros((4, 3), np.uint8))
    short.width = 10
    with pytest.raises(PointCloudError, match="not 10 points"):
        decode_point_cloud2(short)


def test_the_capture_cloud_is_subscribed_reliable_only_when_every_publisher_offers_it() -> None:
    from types import SimpleNamespace

    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from robot_bridge.ros2.grasp_source import cloud_qos

    def publisher(reliability: ReliabilityPolicy) -> SimpleNamespace:  # as get_publishers_info_by_topic lists them
        return SimpleNamespace(qos_profile=QoSProfile(depth=1, reliability=reliability))

    reliable, best_effort = publisher(ReliabilityPolicy.RELIABLE), publisher(ReliabilityPolicy.BEST_EFFORT)
    assert cloud_qos([reliable]).reliability == ReliabilityPolicy.RELIABLE  # the sim: lost fragments are resent
    assert cloud_qos([reliable, best_effort]).reliability == ReliabilityPolicy.BEST_EFFORT  # a usual Kinect driver
    assert cloud_qos([]).reliability == ReliabilityPolicy.BEST_EFFORT  # nobody yet: whatever comes will match
    assert cloud_qos([reliable]).depth == 1
