"""All of the bridge's configuration, in one dataclass."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from crowdgrasp.shared_data import shared_dir

# Ten objects the PR2 gripper (0.09 m opening) can hold, from ../shared/objects.
DEFAULT_OBJECTS: tuple[str, ...] = (
    "plastic_apple",
    "plastic_orange",
    "plastic_lemon",
    "plastic_banana",
    "soap",
    "glue_1",
    "suger_1",
    "large_marker",
    "remote_controller_1",
    "correction_fluid",
)


def default_objects_dir() -> Path:
    """``$CROWDGRASP_OBJECTS_DIR``, else ``objects/`` in the shared data folder (``crowdgrasp.shared_data``)."""
    env = os.environ.get("CROWDGRASP_OBJECTS_DIR")
    if env:
        return Path(env)
    return shared_dir() / "objects"


@dataclass(frozen=True)
class TopicNames:
    """Topic names the grasp recorder and the sim use; PR2 defaults, configurable per robot."""

    joint_states: str = "/joint_states"
    tf: str = "/tf"
    head_rgb: str = "/head_mount_kinect/rgb/image_raw/compressed"
    head_points: str = "/head_mount_kinect/depth_registered/points"
    forearm_rgb: str = "/{side}_forearm_cam/image_raw/compressed"
    pose_goal: str = "/{side}_arm_pose_goal"
    gripper_command: str = "/{side}_gripper_controller/command"
    pressure: str = "/pressure/{side}_gripper_motor"
    gripper_state: str = "/{side}_gripper_controller/state"
    head_command: str = "/head_traj_controller/command"
    goal_status: str = "/crowdgrasp/goal_status"
    grasp_events: str = "/crowdgrasp/grasp_events"
    highlighted_section: str = "/crowdgrasp/highlighted_section"
    label_service: str = "/crowdgrasp/label_grasp"
    state_service: str = "/crowdgrasp/get_state"
    reset_service: str = "/crowdgrasp/reset_table"
    robot_description_service: str = "/crowdgrasp/robot_description"
    robot_description: str = "/robot_description"  # ROS 2: the URDF as robot_state_publisher offers it
    gripper_joint: str = "{side}_gripper_joint"  # in /joint_states: position = finger gap (m), effort (N)

    def side(self, template: str, side: str) -> str:
        return template.format(side=side[0])

    def commands(self) -> tuple[str, ...]:
        """The topics the teleop page and the bots publish: arm pose goals, gripper and head commands."""
        per_side = (self.pose_goal, self.gripper_command)
        return tuple(self.side(t, s) for t in per_side for s in ("l", "r")) + (self.head_command,)


# Client-to-client relay topics (rosbridge's drop-in behaviour) live here: no robot driver listens
# under it, so relaying cannot move hardware.
RELAY_NAMESPACE = "/relay/*"


@dataclass(frozen=True)
class Ros2TopicTypes:
    """kind "ros2": the DDS types of the robot's own topics (standard ones: no PR2 message wheels exist)."""

    joint_states: str = "sensor_msgs/msg/JointState"
    robot_description: str = "std_msgs/msg/String"  # reliable, transient-local
    head_points: str = "sensor_msgs/msg/PointCloud2"  # fields x, y, z, rgb (float32)
    pressure: str = "std_msgs/msg/Int16MultiArray"  # 22 cells of the left finger tip, then 22 of the right
    gripper_command: str = "sensor_msgs/msg/JointState"  # name [{side}_gripper_joint], position [gap], effort [max N]
    pose_goal: str = "geometry_msgs/msg/PoseStamped"
    head_command: str = "trajectory_msgs/msg/JointTrajectory"
    goal_status: str = "std_msgs/msg/String"


@dataclass
class BridgeConfig:
    """One bridge in front of one robot (``kind`` "sim", "ros" (upstream rosbridge) or "ros2" (an rclpy node))."""

    robot_id: str
    secret: str
    port: int = 9090  # 0 picks a free port; BridgeServer.port tells which
    host: str = "127.0.0.1"
    kind: str = "sim"
    upstream_url: str | None = None  # kind "ros": the robot's own rosbridge_server
    upstream_secret: str | None = None  # if that rosbridge runs rosauth: the proxy authenticates with it
    upstream_robot_id: str | None = None  # dest robot id for that MAC (default: robot_id)
    domain_id: int | None = None  # kind "ros2": the robot's ROS 2 domain (None: $ROS_DOMAIN_ID, else 0)
    backend_url: str | None = None  # None: records are spooled but not posted
    robot_token: str | None = None
    spool_dir: Path = field(default_factory=lambda: Path("var/grasp-spool"))  # also holds the table state
    clock_skew_s: float = 30.0
    topics: TopicNames = field(default_factory=TopicNames)
    ros2_types: Ros2TopicTypes = field(default_factory=Ros2TopicTypes)
    # simulation
    objects_dir: Path = field(default_factory=default_objects_dir)
    object_names: tuple[str, ...] = DEFAULT_OBJECTS
    seed: int | None = None
    physics_hz: float = 240.0
    realtime: bool = True  # False: step as fast as possible (tests)
    joint_state_hz: float = 100.0
    tf_hz: float = 20.0
    camera_width: int = 320
    camera_height: int = 240
    camera_fps: float = 15.0
    kinect_width: int = 640  # the grasp capture is always full Kinect resolution
    kinect_height: int = 480
    # protocol server
    default_queue_length: int = 4  # per subscription, when the client asks for 0
    auth_timeout_s: float = 10.0  # a socket that has not sent its auth op by then is closed
    # What a controller may advertise and publish (fnmatch patterns; "*" matches "/" too). None: the
    # interface's command topics (TopicNames.commands) and the relay namespace. ("*",) allows any topic,
    # as plain rosbridge_server does: only for a simulated robot among trusted clients.
    controller_topics: tuple[str, ...] | None = None
    max_message_bytes: int = 8 * 1024 * 1024
    send_timeout_s: float = 10.0
    # grasp upload
    upload_retry_initial_s: float = 1.0
    upload_retry_max_s: float = 60.0
    upload_timeout_s: float = 15.0
    # the backend's word on each MAC (robot_bridge.session_watch)
    grant_check_timeout_s: float = 3.0  # the on-connect question; past it the MAC's end bounds it
    grant_watch_wait_s: float = 10.0  # how long the backend holds a watch request with nothing ended
    grant_watch_retry_initial_s: float = 0.5  # backoff after a failed watch request, doubling...
    grant_watch_retry_max_s: float = 10.0  # ...up to this
    heartbeat_s: float = 5.0  # how often the bridge reports its health to the backend (POST /robot/heartbeat)

    def publish_allow_list(self) -> tuple[str, ...]:
        """``controller_topics``, or by default what the interface publishes plus the relay namespace."""
        if self.controller_topics is not None:
            return self.controller_topics
        return self.topics.commands() + (RELAY_NAMESPACE,)
