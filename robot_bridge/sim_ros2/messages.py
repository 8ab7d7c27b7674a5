"""rclpy messages of the simulated PR2, built from physics snapshots and renders.

Arrays go in as ``array.array``/``bytes`` so the generated setters take them without a per-element check.
"""

from __future__ import annotations

import array

import numpy as np
from builtin_interfaces.msg import Time
from sensor_msgs.msg import CompressedImage, JointState, PointCloud2, PointField
from std_msgs.msg import Header, Int16MultiArray, MultiArrayDimension, MultiArrayLayout

from robot_bridge.pcd import pack_rgb

CELLS_PER_FINGER = 22


def stamp(seconds: float) -> Time:
    """A wall-clock time (epoch seconds) as builtin_interfaces/Time."""
    whole = int(seconds)
    return Time(sec=whole, nanosec=int((seconds - whole) * 1e9))


def header(frame_id: str, seconds: float) -> Header:
    return Header(stamp=stamp(seconds), frame_id=frame_id)


def joint_state(names: list[str], positions: list[float], velocities: list[float], efforts: list[float],
                seconds: float) -> JointState:
    return JointState(header=header("", seconds), name=names, position=array.array("d", positions),
                      velocity=array.array("d", velocities), effort=array.array("d", efforts))


def pressure(left: list[int], right: list[int]) -> Int16MultiArray:
    """pr2_msgs/PressureState's l_finger_tip then r_finger_tip, in a std_msgs/Int16MultiArray."""
    if len(left) != CELLS_PER_FINGER or len(right) != CELLS_PER_FINGER:
        raise ValueError(f"each finger tip has {CELLS_PER_FINGER} cells")
    layout = MultiArrayLayout(dim=[MultiArrayDimension(label="finger", size=2, stride=2 * CELLS_PER_FINGER),
                                   MultiArrayDimension(label="cell", size=CELLS_PER_FINGER, stride=CELLS_PER_FINGER)],
                              data_offset=0)
    return Int16MultiArray(layout=layout, data=array.array("h", [*left, *right]))


def compressed_image(frame_id: str, jpeg: bytes, seconds: float) -> CompressedImage:
    return CompressedImage(header=header(frame_id, seconds), format="jpeg", data=jpeg)


def point_cloud2(frame_id: str, points: np.ndarray, colours: np.ndarray, seconds: float) -> PointCloud2:
    """Unorganised x y z rgb float32 (rgb packed as the Kinect driver and PCL write it)."""
    count = len(points)
    data = np.zeros(count, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<f4")])
    data["x"], data["y"], data["z"] = points[:, 0], points[:, 1], points[:, 2]
    data["rgb"] = pack_rgb(colours)
    fields = [PointField(name=name, offset=4 * i, datatype=PointField.FLOAT32, count=1)
              for i, name in enumerate(("x", "y", "z", "rgb"))]
    return PointCloud2(header=header(frame_id, seconds), height=1, width=count, fields=fields, is_bigendian=False,
                       point_step=16, row_step=16 * count, data=data.tobytes(), is_dense=True)

