"""A bot participant's hands and eyes on the robot: the same rosbridge ops a person's teleop page sends.

``RobotParticipant`` connects to a robot's bridge with the MAC the backend issued (the ``auth`` op
first), listens to ``/tf``, the grasp events and the highlighted section, and drives the arms with
pose goals and gripper commands. It finds objects either as a person does on the page (a round fruit
in the head camera's picture, cast onto the table) or as a perception stack does (clusters above the
table plane in the head Kinect's ``sensor_msgs/PointCloud2``). Nothing here reaches into the
simulator: a real robot's bridge would answer the same way.
"""

from __future__ import annotations

import base64
import io
import json
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import roslibpy  # type: ignore[import-untyped]
from scipy.spatial.transform import Rotation

from robot_bridge.messages import read_point_cloud2
from robot_bridge.perception import euclidean_clusters, fit_table_plane, transform_points, voxel_downsample
from robot_bridge.tf import TfBuffer

log = logging.getLogger(__name__)

HEAD_CAMERA = "/head_mount_kinect/rgb/image_raw/compressed"
HEAD_POINTS = "/head_mount_kinect/depth_registered/points"
HEAD_OPTICAL = "head_mount_kinect_rgb_optical_frame"
GRASP_EVENTS = "/crowdgrasp/grasp_events"
HIGHLIGHTED_SECTION = "/crowdgrasp/highlighted_section"
LABEL_SERVICE = "/crowdgrasp/label_grasp"
KINECT_FOCAL_PER_WIDTH = 525 / 640
TABLE_TOP = 0.55  # base_footprint, as the teleop page's table.ts has it
OPEN_GAP = 0.09  # the gripper's widest opening, m
SHOULDER_Y = {"l": 0.188, "r": -0.188}
ARM_REACH = 0.78  # m in the table's plane from the shoulder, tool pointing down (farther goals come back unreachable)
# the six sections as robot_bridge/sim/scene.py lays them out: (x range, y range) in base_footprint
SECTIONS = {row * 3 + col + 1: ((0.37 + row * 0.25, 0.62 + row * 0.25), (0.6 - (col + 1) * 0.4, 0.6 - col * 0.4))
            for row in range(2) for col in range(3)}


def wait_until(check: Callable[[], object], timeout: float, what: str, every: float = 0.2) -> Any:
    """The first truthy value of ``check()`` within ``timeout`` seconds; AssertionError naming ``what`` if none."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        value = check()
        if value is not None and value is not False:
            return value
        time.sleep(every)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def pointing_down(yaw: float = 0.0) -> tuple[float, float, float, float]:
    """The tool frame pointing at the table (about y by 90 degrees), turned by ``yaw`` about the vertical;
    x, y, z, w. The fingers close along the turned y axis."""
    x, y, z, w = (Rotation.from_euler("z", yaw) * Rotation.from_euler("y", math.pi / 2)).as_quat()
    return float(x), float(y), float(z), float(w)


# --- what a person sees: round fruits in the head camera's picture ------------------------------

def round_fruits(image: np.ndarray) -> list[tuple[float, float, float]]:
    """Where a person would click, best first: the centres of compact, strongly coloured (red/orange/yellow)
    round blobs on the table, as (u, v, area) in image pixels."""
    from scipy import ndimage

    rgb = image.astype(float) / 255
    top, low = rgb.max(axis=2), rgb.min(axis=2)
    saturation = (top - low) / np.maximum(top, 1e-6)
    red, green, blue = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    warm = (saturation > 0.5) & (red > 0.45) & (blue < 0.45) & (red >= green)
    labels, count = ndimage.label(warm)
    height, width = warm.shape
    # a fruit anywhere on the table covers well over 0.1% of the picture; a bottle's coloured cap does not
    min_area = 0.001 * width * height
    ranked: list[tuple[float, float, float, float]] = []
    for index in range(1, count + 1):
        vs, us = np.nonzero(labels == index)
        area = len(us)
        if area < min_area:
            continue
        extent_u, extent_v = us.max() - us.min() + 1, vs.max() - vs.min() + 1
        if max(extent_u, extent_v) > 2.2 * min(extent_u, extent_v):
            continue  # elongated: a banana or a marker is harder to grip
        if area < 0.55 * extent_u * extent_v:
            continue  # not a filled disc (a disc fills pi/4 of its box): a curved banana seen end-on, a label
        u, v = float(us.mean()), float(vs.mean())
        # prefer the one nearest the robot (lower in the picture) and near the middle
        ranked.append((-v + 0.6 * abs(u - width / 2), u, v, float(area)))
    return [(u, v, area) for _, u, v, area in sorted(ranked)]


# --- what a perception stack sees: clusters above the table in the Kinect cloud ------------------

@dataclass(frozen=True)
class TableObject:
    """One cluster of points standing on the table (base_footprint)."""

    centroid: np.ndarray  # x, y, z
    top: float  # highest point's z
    length: float  # along the major horizontal axis, m
    width: float  # across it, m
    yaw: float  # the major axis's direction about the vertical, radians in (-pi/2, pi/2]
    colour: np.ndarray  # mean RGB, 0-255
    points: int

    @property
    def height(self) -> float:
        return self.top - TABLE_TOP

    def graspable(self) -> bool:
        """Whether the open gripper fits across it from above and it stands high enough to be pinched."""
        return self.width < OPEN_GAP - 0.008 and 0.015 < self.height < 0.2 and self.length < 0.25

    def within_reach(self) -> bool:
        """Whether the arm on its side reaches above it pointing down (about 0.78 m from the shoulder)."""
        shoulder_y = SHOULDER_Y["l" if self.centroid[1] > 0 else "r"]
        return float(np.hypot(self.centroid[0], self.centroid[1] - shoulder_y)) < ARM_REACH

    def grip_height(self) -> float:
        """Where to close the fingers (tool frame z): half way up, and never so low the fingers hit the table."""
        return TABLE_TOP + max(0.018, min(0.5 * self.height, 0.06))


# What a person knows the simulated PR2's objects look like (robot_bridge/config.py DEFAULT_OBJECTS): the
# mean colour of each one's points in the head Kinect's view under the simulation's light, and its size
# (the scanned mesh's extents, smallest first). A cluster is taken for the nearest of them.
APPEARANCE: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "plastic_apple": ((138, 19, 29), (0.072, 0.075, 0.075)),
    "plastic_orange": ((161, 68, 22), (0.071, 0.072, 0.074)),
    "plastic_lemon": ((168, 143, 22), (0.053, 0.059, 0.061)),
    "plastic_banana": ((170, 142, 14), (0.037, 0.075, 0.197)),
    "soap": ((21, 110, 155), (0.035, 0.049, 0.087)),
    "glue_1": ((147, 140, 108), (0.029, 0.061, 0.121)),
    "suger_1": ((144, 164, 78), (0.065, 0.065, 0.079)),
    "large_marker": ((67, 70, 68), (0.019, 0.019, 0.121)),
    "remote_controller_1": ((87, 87, 77), (0.022, 0.049, 0.157)),
    "correction_fluid": ((58, 54, 82), (0.019, 0.027, 0.11)),
}


def identify(found: TableObject) -> str:
    """The object a person would say this is: nearest in colour (per 40 RGB levels) and size (per 2 cm)."""
    seen = np.sort([found.height, found.length, found.width])

    def distance(name: str) -> float:
        colour, size = APPEARANCE[name]
        return float(np.linalg.norm(found.colour - colour) / 40 + np.linalg.norm(seen - np.asarray(size)) / 0.02)

    return min(APPEARANCE, key=distance)


def table_objects(points: np.ndarray, colours: np.ndarray, rng: np.random.Generator) -> list[TableObject]:
    """Clusters standing on the table (points in base_footprint): crop to the workspace, fit the table
    plane (RANSAC), keep what is 1-25 cm above it, cluster (12 mm), and measure each cluster."""
    finite = np.all(np.isfinite(points), axis=1)
    workspace = finite & (points[:, 0] > 0.3) & (points[:, 0] < 1.0) & (np.abs(points[:, 1]) < 0.75) \
        & (points[:, 2] > TABLE_TOP - 0.2) & (points[:, 2] < TABLE_TOP + 0.35)
    points, colours = points[workspace], colours[workspace]
    plane = fit_table_plane(points, rng)
    if plane is None:
        return []
    height = plane.height(points)
    table = points[np.abs(height) < 0.01]
    if len(table) < 100:
        return []
    lo, hi = table[:, :2].min(axis=0) + 0.01, table[:, :2].max(axis=0) - 0.01
    above = (height > 0.01) & (height < 0.25) & np.all((points[:, :2] >= lo) & (points[:, :2] <= hi), axis=1)
    sparse, sparse_colours = voxel_downsample(points[above], colours[above], 0.004)
    found = []
    for cluster in euclidean_clusters(sparse, min_points=40):
        found.append(_measure(sparse[cluster], sparse_colours[cluster]))
    return found


def _measure(points: np.ndarray, colours: np.ndarray) -> TableObject:
    xy = points[:, :2] - points[:, :2].mean(axis=0)
    _, vectors = np.linalg.eigh(np.cov(xy.T) if len(xy) > 2 else np.eye(2))
    major = vectors[:, 1]
    yaw = math.atan2(major[1], major[0])
    yaw = yaw - math.pi if yaw > math.pi / 2 else yaw + math.pi if yaw <= -math.pi / 2 else yaw
    along, across = xy @ major, xy @ vectors[:, 0]
    # the middle of its extent, not the mean: the camera sees the near side, which pulls the mean towards it
    centre = points.mean(axis=0)
    centre[:2] += major * (along.max() + along.min()) / 2 + vectors[:, 0] * (across.max() + across.min()) / 2
    return TableObject(centroid=centre, top=float(np.percentile(points[:, 2], 98)),
                       length=float(np.ptp(along)), width=float(np.ptp(across)), yaw=yaw,
                       colour=colours.astype(float).mean(axis=0), points=len(points))


# --- the participant's connection to the robot ---------------------------------------------------

class RobotParticipant:
    """Drives the robot over rosbridge the way a person does through the teleop page: find an object,
    bring the gripper above it, grip, lift, label it, put it down (in the highlighted section)."""

    def __init__(self, port: int, auth: dict[str, Any], host: str = "127.0.0.1") -> None:
        self.ros = roslibpy.Ros(host=host, port=port)
        # the bridge's status ops (a refused goal, the session's end), which roslibpy has no handler for, on
        # every connection (roslibpy reconnects by itself) and before the auth op, whose refusal is one
        self.ros.factory.on("ready", self._handle_status_ops)
        self.ros.run(timeout=10)
        self.ros.factory.on_ready(self._handle_status_ops)
        self.ros.send_on_ready(roslibpy.Message({"op": "auth", **auth}))  # before any other op
        self.tf = TfBuffer()
        self.lock = threading.Lock()
        self.frame: bytes | None = None
        self.camera: roslibpy.Topic | None = None
        self.events: list[dict[str, Any]] = []
        self.highlighted = 0
        self.statuses: list[dict[str, Any]] = []
        self.revoked = ""  # why the bridge ended control, once it has
        roslibpy.Topic(self.ros, "/tf_static", "tf2_msgs/TFMessage").subscribe(self._tf)
        roslibpy.Topic(self.ros, "/tf", "tf2_msgs/TFMessage", throttle_rate=50).subscribe(self._tf)
        roslibpy.Topic(self.ros, GRASP_EVENTS, "std_msgs/String").subscribe(
            lambda m: self.events.append(json.loads(m["data"])))
        roslibpy.Topic(self.ros, HIGHLIGHTED_SECTION, "std_msgs/Int32").subscribe(
            lambda m: setattr(self, "highlighted", int(m["data"])))
        roslibpy.Topic(self.ros, "/crowdgrasp/goal_status", "std_msgs/String").subscribe(
            lambda m: self.statuses.append(json.loads(m["data"])))
        self.goals = {s: roslibpy.Topic(self.ros, f"/{s}_arm_pose_goal", "geometry_msgs/PoseStamped") for s in "lr"}
        self.grippers = {s: roslibpy.Topic(self.ros, f"/{s}_gripper_controller/command", "pr2_controllers_msgs/Pr2GripperCommand")
                         for s in "lr"}

    def _handle_status_ops(self, proto: Any) -> Any:
        # roslibpy 2.1 reserves the op with a None handler ("TODO"), so register_message_handlers refuses it
        proto._message_handlers["status"] = self._status
        return proto

    def _status(self, message: dict[str, Any]) -> None:
        text = str(message.get("msg", ""))
        log.debug("robot status %s: %s", message.get("level"), text)
        if message.get("level") == "error" and any(word in text for word in ("revoked", "auth", "busy")):
            # the bridge closes the socket after these: no reconnecting without a new MAC
            self.revoked = text
            self.ros.factory.stopTrying()

    def _tf(self, message: dict[str, Any]) -> None:
        with self.lock:
            self.tf.add_message(message)

    def pose(self, frame: str) -> tuple[np.ndarray, np.ndarray] | None:
        with self.lock:
            return self.tf.lookup("base_footprint", frame)

    @property
    def connected(self) -> bool:
        return bool(self.ros.is_connected) and not self.revoked

    def close(self) -> None:
        self.ros.close()

    # -- eyes ---------------------------------------------------------------------------------
    def head_image(self) -> np.ndarray:
        """The head camera's latest picture (RGB); subscribes on first use (the robot renders it only then)."""
        from PIL import Image

        if self.camera is None:
            self.camera = roslibpy.Topic(self.ros, HEAD_CAMERA, "sensor_msgs/CompressedImage", queue_length=1)
            self.camera.subscribe(lambda m: setattr(self, "frame", base64.b64decode(m["data"])))
        wait_until(lambda: self.frame is not None, 20, "a head camera picture")
        return np.asarray(Image.open(io.BytesIO(self.frame or b"")).convert("RGB"))

    def fruit_on_table(self, avoid: list[np.ndarray]) -> np.ndarray:
        """Where a round fruit lies (base_footprint): its pixel in the head camera picture, cast onto the table.
        Fruits within 5 cm of a point in ``avoid`` (where earlier tries failed) are passed over, as a person
        tries another fruit after one keeps slipping."""
        image = self.head_image()
        wait_until(lambda: self.pose(HEAD_OPTICAL) is not None, 20, "the head camera's pose")
        height, width = image.shape[:2]
        position, quaternion = self.pose(HEAD_OPTICAL)  # type: ignore[misc]
        f = KINECT_FOCAL_PER_WIDTH * width
        candidates = []
        for u, v, _ in round_fruits(image):
            ray = Rotation.from_quat(quaternion).apply([(u - width / 2 + 0.5) / f, (v - height / 2 + 0.5) / f, 1.0])
            candidates.append(position + ((TABLE_TOP + 0.03 - position[2]) / ray[2]) * ray)
        fresh = [c for c in candidates if all(np.linalg.norm((c - a)[:2]) > 0.05 for a in avoid)]
        assert candidates, "no round fruit on the table in the head camera picture"
        return (fresh or candidates)[0]

    def head_cloud(self, timeout: float = 20) -> tuple[np.ndarray, np.ndarray]:
        """One head Kinect cloud in base_footprint (points, colours): subscribed for this one message only,
        as the robot computes it only while someone listens."""
        received: list[dict[str, Any]] = []
        topic = roslibpy.Topic(self.ros, HEAD_POINTS, "sensor_msgs/PointCloud2", queue_length=1)
        topic.subscribe(lambda m: received.append(m) if not received else None)
        try:
            message = wait_until(lambda: received[0] if received else None, timeout, "a head Kinect cloud")
        finally:
            topic.unsubscribe()
        frame = message.get("header", {}).get("frame_id") or HEAD_OPTICAL
        pose = wait_until(lambda: self.pose(frame), 10, f"the pose of {frame}")
        points, colours = read_point_cloud2(message)
        return transform_points(points, pose[0], pose[1]), colours

    def objects_on_table(self, rng: np.random.Generator) -> list[TableObject]:
        points, colours = self.head_cloud()
        return table_objects(points, colours, rng)

    # -- hands --------------------------------------------------------------------------------
    def move(self, side: str, target: np.ndarray, timeout: float = 15, yaw: float = 0.0) -> None:
        """Send a pose goal and wait until the tool frame is within 1.5 cm of it; AssertionError when the
        robot answers that no arm pose reaches it, or when it is not there in time."""
        x, y, z = (float(c) for c in target)
        heard = len(self.statuses)
        self.goals[side].publish(roslibpy.Message({"header": {"frame_id": "base_footprint"}, "pose": {
            "position": {"x": x, "y": y, "z": z}, "orientation": dict(zip("xyzw", pointing_down(yaw)))}}))

        def there() -> bool:
            if self.revoked:
                raise AssertionError(f"control ended: {self.revoked}")
            if any(s.get("arm") == side and s.get("state") == "unreachable" for s in self.statuses[heard:]):
                raise AssertionError(f"the {side} arm cannot reach {target.round(3)}")
            now = self.pose(f"{side}_gripper_tool_frame")
            return now is not None and float(np.linalg.norm(now[0] - target)) < 0.015

        wait_until(there, timeout, f"the {side} gripper at {target.round(3)}", every=0.2)

    def grip(self, side: str, gap: float) -> None:
        self.grippers[side].publish(roslibpy.Message({"position": gap, "max_effort": 50.0}))

    def pick_up(self, failed: list[np.ndarray]) -> dict[str, Any] | None:
        """One try at a round fruit seen in the head camera: the 'captured' event, or None when it failed as
        it sometimes does for a person too (the fruit slipped or rolled away, the fingers closed on nothing,
        the arm stopped short against the table or the fruit), with the gripper open again and the fruit's
        place added to ``failed``."""
        fruit = self.fruit_on_table(failed)
        side = "l" if fruit[1] > 0 else "r"
        try:
            captured = self.try_pick(side, fruit, TABLE_TOP + 0.035)
        except AssertionError:  # a wait that timed out: the next try starts from the arm's own side again
            self.grip(side, OPEN_GAP)
            captured = None
        if captured is None:
            failed.append(fruit)
        return captured

    def try_pick(self, side: str, at: np.ndarray, grip_z: float, yaw: float = 0.0) -> dict[str, Any] | None:
        """Open, over the table on the arm's side, above ``at``, down to ``grip_z``, close, lift: the
        'captured' event, or None when the robot reports a drop or a failed capture. AssertionError when
        a move or the robot's report does not come in time."""
        seen = len(self.events)
        self.grip(side, OPEN_GAP)
        # over the table on the arm's own side first: a joint-space move from the tucked pose straight to a
        # point near the middle can sweep the hand under the table's edge
        self.move(side, np.array([0.45, 0.25 if side == "l" else -0.25, TABLE_TOP + 0.2]))
        above = np.array([at[0], at[1], grip_z + 0.12])
        self.move(side, above, yaw=yaw)
        self.move(side, np.array([at[0], at[1], grip_z]), yaw=yaw)
        self.grip(side, 0.0)
        # the fingers close in about a second; no report soon after means they closed on nothing
        wait_until(lambda: any(e["type"] in ("grasped", "dropped") for e in self.events[seen:]), 6,
                   "the robot to report a grasp")
        self.move(side, np.array([at[0], at[1], grip_z + 0.06]), yaw=yaw)  # lift gently first
        self.move(side, np.array([at[0], at[1], grip_z + 0.15]), yaw=yaw)
        outcome: dict[str, Any] = wait_until(
            lambda: next((e for e in self.events[seen:] if e["type"] in ("captured", "dropped", "capture_failed")), None),
            25, "the robot's capture")
        if outcome["type"] != "captured" or not outcome.get("success", True):
            self.grip(side, OPEN_GAP)
            return None
        return outcome

    def label(self, label: str, grasp_id: str | None) -> dict[str, Any]:
        """Answer the label prompt, as the page's label box does (the record becomes ready to post)."""
        answer: dict[str, Any] = roslibpy.Service(self.ros, LABEL_SERVICE, "crowdgrasp/LabelGrasp").call(
            roslibpy.ServiceRequest({"label": label, "grasp_id": grasp_id}), timeout=10)
        return answer

    def put_down_here(self, side: str) -> None:
        """Lower the held object where it is and let go (no aim at a section)."""
        held = self.pose(f"{side}_gripper_tool_frame")
        assert held is not None
        self.move(side, np.array([held[0][0], held[0][1], TABLE_TOP + 0.05]))
        self.grip(side, OPEN_GAP)
        self.move(side, np.array([held[0][0], held[0][1], TABLE_TOP + 0.15]))

    def place_in_section(self, side: str, section: int, grip_z: float, yaw: float = 0.0) -> dict[str, Any] | None:
        """Carry the held object over the highlighted section (as near its middle as the arm reaches),
        lower it until its bottom is just above the table, open, lift: the robot's 'placed' event, or None
        when it does not come."""
        seen = len(self.events)
        (x0, x1), (y0, y1) = SECTIONS[section]
        # a round fruit may roll a little when let go: well inside the section, on the arm's side of it;
        # when the arm does not reach that far, as near its shoulder as the section's edge allows
        for margin_x, margin_y in ((0.11, 0.13), (0.06, 0.06), (0.025, 0.025)):
            px = float(np.clip(0.45, x0 + margin_x, x1 - margin_x))
            py = float(np.clip(SHOULDER_Y[side], y0 + margin_y, y1 - margin_y))
            try:
                self.move(side, np.array([px, py, grip_z + 0.1]), timeout=20, yaw=yaw)
                break
            except AssertionError:
                if margin_y == 0.025:
                    raise
        self.move(side, np.array([px, py, grip_z + 0.012]), yaw=yaw)
        self.grip(side, OPEN_GAP)
        time.sleep(0.8)
        self.move(side, np.array([px, py, grip_z + 0.1]), yaw=yaw)
        try:
            placed: dict[str, Any] = wait_until(
                lambda: next((e for e in self.events[seen:] if e["type"] == "placed"), None), 15, "the robot's placement")
        except AssertionError:
            return None
        return placed

    def pick_and_label(self, label: str, tries: int = 4) -> dict[str, Any]:
        """A pickup of a round fruit, labelled (the bridge then posts the grasp record), put down again;
        returns the 'captured' event."""
        failed: list[np.ndarray] = []
        for _ in range(tries):
            captured = self.pick_up(failed)
            if captured is not None:
                break
        else:
            raise AssertionError(f"no pickup in {tries} tries: {self.events[-8:]}")
        answer = self.label(label, captured.get("grasp_id"))
        assert answer["success"], answer
        self.put_down_here("l" if captured.get("arm") == "left" else "r")
        return captured
