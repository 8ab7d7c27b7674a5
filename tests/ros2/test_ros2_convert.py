"""Message <-> JSON conversion, type look-up and QoS choice, on the real rclpy message classes (no DDS)."""

from __future__ import annotations

import base64
import math
from types import SimpleNamespace
from typing import Any

import pytest

from robot_bridge.ros2.convert import ConversionError, from_json, to_json
from robot_bridge.ros2.types import UnknownType, message_class, pip_package, ros2_name, service_class


def test_round_trip_of_nested_arrays_bytes_and_stamps() -> None:
    from sensor_msgs.msg import PointCloud2

    cloud = {
        "header": {"stamp": {"sec": 12, "nanosec": 34}, "frame_id": "head_mount_kinect_rgb_optical_frame"},
        "height": 1, "width": 2,
        "fields": [{"name": "x", "offset": 0, "datatype": 7, "count": 1}, {"name": "rgb", "offset": 4, "datatype": 7, "count": 1}],
        "is_bigendian": False, "point_step": 8, "row_step": 16,
        "data": base64.b64encode(bytes(range(16))).decode(), "is_dense": True,
    }
    message = from_json("sensor_msgs/msg/PointCloud2", cloud)
    assert isinstance(message, PointCloud2) and bytes(message.data) == bytes(range(16))
    assert message.fields[1].name == "rgb" and message.header.stamp.nanosec == 34
    assert to_json(message) == cloud


def test_fixed_arrays_bounded_and_defaults() -> None:
    info = from_json("sensor_msgs/CameraInfo", {"k": [1, 0, 2, 0, 1, 3, 0, 0, 1], "d": [0.1]})
    out = to_json(info)
    assert out["k"] == [1.0, 0.0, 2.0, 0.0, 1.0, 3.0, 0.0, 0.0, 1.0] and out["d"] == [0.1]
    assert out["roi"] == {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False}
    with pytest.raises(ConversionError, match="field 'k': double\\[9\\] needs exactly 9 elements, got 2"):
        from_json("sensor_msgs/CameraInfo", {"k": [1, 2]})


def test_nan_becomes_null_as_in_rosbridge() -> None:
    from sensor_msgs.msg import JointState

    out = to_json(JointState(name=["a"], position=[math.nan], velocity=[1.0]))
    assert out["position"] == [None] and out["velocity"] == [1.0]


@pytest.mark.parametrize(("data", "field"), [
    ({"header": {"frame_id": 5}}, "header.frame_id"),
    ({"position": [1, "x"]}, "position[1]"),
    ({"fields": [{"name": "x", "datatype": 300}]}, "fields[0].datatype"),
    ({"data": "not base64!"}, "data"),
    ({"is_dense": 1}, "is_dense"),
    ({"height": 2**32}, "height"),
    ({"bogus": 1}, "bogus"),
])
def test_misfit_values_name_their_field(data: dict[str, Any], field: str) -> None:
    type_name = "sensor_msgs/JointState" if "position" in data else "sensor_msgs/PointCloud2"
    with pytest.raises(ConversionError) as raised:
        from_json(type_name, data)
    assert raised.value.field == field and f"field '{field}'" in str(raised.value)


def test_type_names_and_missing_packages() -> None:
    assert message_class("std_msgs/String") is message_class("std_msgs/msg/String")
    assert service_class("std_srvs/srv/Trigger").__name__ == "Trigger"
    assert ros2_name("geometry_msgs/PoseStamped") == "geometry_msgs/msg/PoseStamped"
    assert pip_package("visualization_msgs") == "ros-visualization-msgs"
    with pytest.raises(UnknownType, match="pip install ros-nav-msgs"):
        message_class("nav_msgs/Odometry")
    with pytest.raises(UnknownType, match="no PyPI wheel for pr2_controllers_msgs"):
        message_class("pr2_controllers_msgs/Pr2GripperCommand")
    with pytest.raises(UnknownType, match="not a ROS type name"):
        message_class("String")
    with pytest.raises(UnknownType, match="names a srv type where a msg type is needed"):
        message_class("std_srvs/srv/Trigger")


def test_subscription_qos_follows_the_publishers() -> None:
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, ReliabilityPolicy, qos_profile_sensor_data

    from robot_bridge.ros2.qos import publisher_qos, subscription_qos

    def endpoint(reliability: Any, durability: Any, depth: int = 1) -> Any:
        return SimpleNamespace(qos_profile=SimpleNamespace(reliability=reliability, durability=durability, depth=depth,
                                                           history=HistoryPolicy.KEEP_LAST))

    reliable_static = endpoint(ReliabilityPolicy.RELIABLE, DurabilityPolicy.TRANSIENT_LOCAL, 3)
    volatile = endpoint(ReliabilityPolicy.RELIABLE, DurabilityPolicy.VOLATILE)
    sensor = endpoint(qos_profile_sensor_data.reliability, qos_profile_sensor_data.durability)
    latched = subscription_qos([reliable_static])
    assert latched.durability == DurabilityPolicy.TRANSIENT_LOCAL and latched.reliability == ReliabilityPolicy.RELIABLE
    assert subscription_qos([reliable_static, volatile]).durability == DurabilityPolicy.VOLATILE  # else it misses one
    assert subscription_qos([sensor, volatile]).reliability == ReliabilityPolicy.BEST_EFFORT
    assert subscription_qos([]).reliability == ReliabilityPolicy.RELIABLE
    assert publisher_qos(True).durability == DurabilityPolicy.TRANSIENT_LOCAL and publisher_qos(True).depth == 1
    assert publisher_qos(False).durability == DurabilityPolicy.VOLATILE
