"""The physics thread: steps pybullet in real time, executes commands, publishes snapshots.

Everything that touches the physics client runs on this one thread; other threads submit commands
(closures) and read the latest immutable ``Snapshot``.
"""

from __future__ import annotations

import json
import logging
import math
import queue
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pybullet as p

from robot_bridge.sim.kinematics import ARM_JOINT_NAMES
from robot_bridge.sim.objects import ObjectModel, prepare_object
from robot_bridge.sim.pr2_urdf import ARM_JOINTS, GRIPPER_MAX_GAP, pr2_urdf
from robot_bridge.sim.scene import TABLE_TOP_Z, Scene, SceneSpec, build_scene, set_highlight
from robot_bridge.sim.state import Snapshot

log = logging.getLogger(__name__)

SIDES = ("l", "r")
ARM_VELOCITY = {name: velocity for name, *_rest, velocity, _effort in ARM_JOINTS}
ARM_EFFORT = {name: effort for name, *_rest, effort in ARM_JOINTS}
# The PR2's arms hang on counterbalance springs; a stronger servo stands in for them here.
COUNTERBALANCE_FACTOR = 8.0
TUCKED = {  # arms out to the sides, clear of the head camera's view of the table
    "l": (1.6, 0.9, 1.5, -1.9, 0.0, -1.2, 0.0),
    "r": (-1.6, 0.9, -1.5, -1.9, 0.0, -1.2, 0.0),
}
DEFAULT_TORSO = 0.1
DEFAULT_HEAD = (0.0, 1.0)
HEAD_VELOCITY = 1.5
GRIPPER_DEFAULT_EFFORT = 50.0
GRIPPER_MAX_EFFORT = 100.0
SPAWN_AREA = ((0.45, 0.72), (-0.4, 0.4))  # x, y on the table where objects may be (re)placed
CONTROL_DIVIDER = 2  # control at physics_hz / 2
SAVE_EVERY_S = 30.0


@dataclass
class ArmMotion:
    """A joint-space move from ``start`` to ``goal``, velocity-limited with a smooth ramp."""

    goal: np.ndarray | None = None
    command: np.ndarray = field(default_factory=lambda: np.zeros(7))
    speed: float = 0.0  # fraction of the velocity limits, ramped for smooth starts and stops


class SimWorld:
    """The simulated PR2, table and objects, on a thread of its own."""

    def __init__(self, object_dirs: list[Path], physics_hz: float = 240.0, snapshot_hz: float = 100.0,
                 seed: int | None = None, state_path: Path | None = None, realtime: bool = True) -> None:
        self.physics_hz = physics_hz
        self.snapshot_hz = snapshot_hz
        self.realtime = realtime
        self.state_path = state_path
        self.rng = np.random.default_rng(seed)
        self.cache_dir = Path(tempfile.mkdtemp(prefix="crowdgrasp-sim-"))
        self.robot_urdf = self.cache_dir / "pr2_standin.urdf"
        self.robot_urdf.write_text(pr2_urdf())
        self.objects: list[ObjectModel] = [prepare_object(d, self.cache_dir / "objects") for d in object_dirs]
        self.spec = SceneSpec(self.robot_urdf, tuple(o.urdf_path for o in self.objects), tuple(o.name for o in self.objects))
        self.client = p.connect(p.DIRECT)
        p.setTimeStep(1.0 / physics_hz, physicsClientId=self.client)
        p.setPhysicsEngineParameter(numSolverIterations=30, physicsClientId=self.client)
        self.scene: Scene = build_scene(self.client, self.spec)
        self.joint_names = {index: name for name, index in self.scene.joints.items()}
        self.link_names = {index: name for name, index in self.scene.links.items()}
        self.movable = [j for j in self.joint_names if p.getJointInfo(self.scene.robot, j, physicsClientId=self.client)[2] != p.JOINT_FIXED]
        self.arm_joints = {s: [self.scene.joints[f"{s}_{n}_joint"] for n in ARM_JOINT_NAMES] for s in SIDES}
        self.finger_joints = {s: [self.scene.joints[f"{s}_gripper_{f}_finger_tip_joint"] for f in ("l", "r")] for s in SIDES}
        self.finger_links = {s: [self.scene.links[f"{s}_gripper_{f}_finger_tip_link"] for f in ("l", "r")] for s in SIDES}
        self.head_joints = [self.scene.joints["head_pan_joint"], self.scene.joints["head_tilt_joint"]]
        self.torso_joint = self.scene.joints["torso_lift_joint"]
        for body in self.scene.objects:  # resting objects sleep (40% less work per step); contact wakes them
            p.changeDynamics(body, -1, activationState=p.ACTIVATION_STATE_ENABLE_SLEEPING, physicsClientId=self.client)
        for side in SIDES:
            for link in self.finger_links[side]:
                p.changeDynamics(self.scene.robot, link, lateralFriction=1.5, spinningFriction=0.01, frictionAnchor=True,
                                 physicsClientId=self.client)
        self.arms = {s: ArmMotion(command=np.array(TUCKED[s], dtype=float)) for s in SIDES}
        self.gripper_target = {s: GRIPPER_MAX_GAP for s in SIDES}
        self.gripper_effort = {s: GRIPPER_DEFAULT_EFFORT for s in SIDES}
        self.head_target = np.array(DEFAULT_HEAD)
        self.head_command = np.array(DEFAULT_HEAD)
        self.highlighted: int | None = None
        self.sim_time = 0.0
        self._commands: queue.SimpleQueue[Callable[[], None]] = queue.SimpleQueue()
        self._listeners: list[Callable[[Snapshot], None]] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.steps = 0
        self._pose_robot()
        if not self._restore_objects():
            self.scatter_objects()
        self.latest: Snapshot = self._snapshot()

    # -- set-up -------------------------------------------------------------------------
    def _pose_robot(self) -> None:
        robot, c = self.scene.robot, self.client
        p.resetJointState(robot, self.torso_joint, DEFAULT_TORSO, physicsClientId=c)
        for joint, value in zip(self.head_joints, DEFAULT_HEAD):
            p.resetJointState(robot, joint, value, physicsClientId=c)
        for side in SIDES:
            for joint, value in zip(self.arm_joints[side], TUCKED[side]):
                p.resetJointState(robot, joint, value, physicsClientId=c)
            for joint in self.finger_joints[side]:
                p.resetJointState(robot, joint, GRIPPER_MAX_GAP / 2, physicsClientId=c)
        self._apply_motors()

    def scatter_objects(self) -> None:
        """Random rest poses on the table (on the physics thread, or before start)."""
        placed: list[tuple[float, float, float]] = []
        for model, body in zip(self.objects, self.scene.objects):
            self._drop_at_random(model, body, placed)
        self._settle(1.5)

    def _drop_at_random(self, model: ObjectModel, body: int, placed: list[tuple[float, float, float]]) -> None:
        radius = float(np.linalg.norm(np.sort(model.mass.principal_extent)[1:])) / 2  # lying any way, any yaw
        for _ in range(200):
            x, y = self.rng.uniform(*SPAWN_AREA[0]), self.rng.uniform(*SPAWN_AREA[1])
            if all(math.hypot(x - px, y - py) > radius + pr + 0.02 for px, py, pr in placed):
                break
        options = model.rest_orientations
        euler = options[int(self.rng.integers(len(options)))]
        orientation = p.getQuaternionFromEuler((euler[0], euler[1], float(self.rng.uniform(-math.pi, math.pi))))
        p.resetBasePositionAndOrientation(body, [x, y, TABLE_TOP_Z + 0.3], orientation, physicsClientId=self.client)
        low = p.getAABB(body, physicsClientId=self.client)[0][2]
        p.resetBasePositionAndOrientation(body, [x, y, TABLE_TOP_Z + 0.3 - (low - TABLE_TOP_Z) + 0.005], orientation,
                                          physicsClientId=self.client)
        p.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0], physicsClientId=self.client)
        p.changeDynamics(body, -1, activationState=p.ACTIVATION_STATE_WAKE_UP, physicsClientId=self.client)  # or it floats
        placed.append((x, y, radius))

    def _settle(self, seconds: float) -> None:
        for _ in range(int(seconds * self.physics_hz)):
            self._apply_motors()
            p.stepSimulation(physicsClientId=self.client)

    def _restore_objects(self) -> bool:
        """Objects stay where the last participant left them, across restarts too."""
        if self.state_path is None or not self.state_path.exists():
            return False
        try:
            saved = json.loads(self.state_path.read_text())
            poses = {entry["name"]: entry for entry in saved["objects"]}
            if set(poses) != set(self.spec.object_names):
                return False
            for name, body in zip(self.spec.object_names, self.scene.objects):
                p.resetBasePositionAndOrientation(body, poses[name]["position"], poses[name]["orientation"], physicsClientId=self.client)
                p.changeDynamics(body, -1, activationState=p.ACTIVATION_STATE_WAKE_UP, physicsClientId=self.client)
        except (ValueError, KeyError, TypeError):
            log.warning("ignoring unreadable table state %s", self.state_path)
            return False
        self._settle(0.5)
        log.info("restored object poses from %s", self.state_path)
        return True

    def save_objects(self) -> None:
        if self.state_path is None:
            return
        snapshot = self.latest
        entries = [{"name": n, "position": list(pose[0]), "orientation": list(pose[1])}
                   for n, pose in zip(self.spec.object_names, snapshot.object_poses)]
        self.state_path.parent.mkdir(parents=True, exist_ok=True)
        temporary = self.state_path.with_suffix(".tmp")
        temporary.write_text(json.dumps({"objects": entries}))
        temporary.replace(self.state_path)

    def _save_quietly(self) -> None:
        try:
            self.save_objects()
        except OSError as exc:
            log.warning("could not save the table state: %s", exc)

    # -- thread ---------------------------------------------------------------------------
    def add_listener(self, listener: Callable[[Snapshot], None]) -> None:
        """``listener(snapshot)`` is called on the physics thread after each snapshot."""
        self._listeners.append(listener)

    def submit(self, command: Callable[[], None]) -> None:
        self._commands.put(command)

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="crowdgrasp-physics", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5)
        try:
            self.save_objects()
        finally:
            p.disconnect(self.client)

    def _run(self) -> None:
        dt = 1.0 / self.physics_hz
        snapshot_every = max(int(round(self.physics_hz / self.snapshot_hz)), 1)
        started = time.perf_counter()
        last_check = last_save = 0.0
        try:
            while not self._stop.is_set():
                self._drain_commands()
                if self.steps % CONTROL_DIVIDER == 0:
                    self._control(dt * CONTROL_DIVIDER)
                p.stepSimulation(physicsClientId=self.client)
                self.steps += 1
                self.sim_time = self.steps * dt
                if self.steps % snapshot_every == 0:
                    self.latest = self._snapshot()
                    for listener in self._listeners:
                        listener(self.latest)
                if self.sim_time - last_check > 1.0:
                    last_check = self.sim_time
                    self._rescue_fallen_objects()
                    if self.sim_time - last_save > SAVE_EVERY_S:  # survive a crash, not only a clean stop
                        last_save = self.sim_time
                        self._save_quietly()
                if self.realtime:
                    lag = started + self.sim_time - time.perf_counter()
                    if lag > 0:
                        time.sleep(lag)
                    elif lag < -0.5:
                        started -= lag  # fell behind (e.g. a slow machine): do not try to catch up in a burst
        except Exception:  # noqa: BLE001 - log the crash; the bridge reports the robot as down
            log.exception("physics thread crashed")
            raise

    def _drain_commands(self) -> None:
        while True:
            try:
                command = self._commands.get_nowait()
            except queue.Empty:
                return
            try:
                command()
            except Exception:  # noqa: BLE001 - a bad command must not stop the physics
                log.exception("sim command failed")

    # -- control (physics thread) ---------------------------------------------------------
    def set_arm_goal(self, side: str, joint_positions: np.ndarray) -> None:
        def command() -> None:
            motion = self.arms[side]
            motion.goal = np.asarray(joint_positions, dtype=float).copy()
        self.submit(command)

    def stop_arm(self, side: str) -> None:
        def command() -> None:
            self.arms[side].goal = None
        self.submit(command)

    def set_gripper(self, side: str, gap: float, max_effort: float) -> None:
        gap = float(np.clip(gap, 0.0, GRIPPER_MAX_GAP))
        effort = GRIPPER_MAX_EFFORT if max_effort <= 0 else min(float(max_effort), GRIPPER_MAX_EFFORT)

        def command() -> None:
            self.gripper_target[side] = gap
            self.gripper_effort[side] = effort
        self.submit(command)

    def set_head(self, pan: float, tilt: float) -> None:
        pan = float(np.clip(pan, -3.007, 3.007))
        tilt = float(np.clip(tilt, -0.471238, 1.39626))

        def command() -> None:
            self.head_target = np.array([pan, tilt])
        self.submit(command)

    def set_highlighted_section(self, section: int | None) -> None:
        def command() -> None:
            self.highlighted = section
            set_highlight(self.scene, section)
        self.submit(command)

    def _control(self, dt: float) -> None:
        for side in SIDES:
            self._step_arm(side, dt)
        delta = self.head_target - self.head_command
        self.head_command += np.clip(delta, -HEAD_VELOCITY * dt, HEAD_VELOCITY * dt)
        self._apply_motors()

    def _step_arm(self, side: str, dt: float) -> None:
        motion = self.arms[side]
        if motion.goal is None:
            motion.speed = 0.0
            return
        delta = motion.goal - motion.command
        for i, name in enumerate(ARM_JOINT_NAMES):
            if name in ("forearm_roll", "wrist_roll"):  # continuous: the short way round
                delta[i] = (delta[i] + math.pi) % (2 * math.pi) - math.pi
        limits = np.array([ARM_VELOCITY[n] for n in ARM_JOINT_NAMES])
        remaining_time = float(np.max(np.abs(delta) / limits))  # at full speed
        if remaining_time < 1e-4:
            motion.command = motion.goal.copy()
            motion.goal = None
            motion.speed = 0.0
            return
        ramp = 0.3  # seconds to reach full speed, and to stop from it
        motion.speed = min(1.0, motion.speed + dt / ramp, math.sqrt(2 * remaining_time / ramp) + 0.05)
        fraction = min(1.0, motion.speed * dt / remaining_time)
        motion.command = motion.command + delta * fraction

    def _apply_motors(self) -> None:
        robot, c = self.scene.robot, self.client
        for side in SIDES:
            forces = [ARM_EFFORT[n] * COUNTERBALANCE_FACTOR for n in ARM_JOINT_NAMES]
            p.setJointMotorControlArray(robot, self.arm_joints[side], p.POSITION_CONTROL,
                                        targetPositions=self.arms[side].command.tolist(), forces=forces,
                                        positionGains=[0.4] * 7, velocityGains=[1.0] * 7, physicsClientId=c)
            half = self.gripper_target[side] / 2
            p.setJointMotorControlArray(robot, self.finger_joints[side], p.POSITION_CONTROL, targetPositions=[half, half],
                                        forces=[self.gripper_effort[side]] * 2, positionGains=[0.3] * 2,
                                        targetVelocities=[0.0, 0.0], physicsClientId=c)
        p.setJointMotorControlArray(robot, self.head_joints, p.POSITION_CONTROL, targetPositions=self.head_command.tolist(),
                                    forces=[50.0, 50.0], physicsClientId=c)
        p.setJointMotorControl2(robot, self.torso_joint, p.POSITION_CONTROL, targetPosition=DEFAULT_TORSO, force=10000,
                                physicsClientId=c)

    def _rescue_fallen_objects(self) -> None:
        """An object knocked off the table goes back on it, as a researcher would put it back."""
        placed: list[tuple[float, float, float]] = []
        for model, body in zip(self.objects, self.scene.objects):
            position, _ = p.getBasePositionAndOrientation(body, physicsClientId=self.client)
            if position[2] < TABLE_TOP_Z - 0.15:
                log.info("%s fell off the table; putting it back", model.name)
                self._drop_at_random(model, body, placed)

    def _snapshot(self) -> Snapshot:
        robot, c = self.scene.robot, self.client
        count = p.getNumJoints(robot, physicsClientId=c)
        states = p.getJointStates(robot, range(count), physicsClientId=c)
        links = p.getLinkStates(robot, range(count), computeForwardKinematics=True, physicsClientId=c)
        objects = tuple(p.getBasePositionAndOrientation(b, physicsClientId=c) for b in self.scene.objects)
        forces: dict[str, tuple[float, float]] = {}
        gaps: dict[str, float] = {}
        for side in SIDES:
            pads = []
            for link in self.finger_links[side]:
                contacts = p.getContactPoints(bodyA=robot, linkIndexA=link, physicsClientId=c)
                pads.append(float(sum(point[9] for point in contacts if point[2] != robot)))
            forces[side] = (pads[0], pads[1])
            gaps[side] = float(states[self.finger_joints[side][0]][0] + states[self.finger_joints[side][1]][0])
        return Snapshot(
            sim_time=self.sim_time,
            wall_time=time.time(),
            joint_positions=tuple(s[0] for s in states),
            joint_velocities=tuple(s[1] for s in states),
            joint_efforts=tuple(s[3] for s in states),
            link_poses=tuple((tuple(link[4]), tuple(link[5])) for link in links),
            object_poses=tuple((tuple(pos), tuple(orn)) for pos, orn in objects),
            highlighted_section=self.highlighted,
            finger_forces=forces,
            gripper_gaps=gaps,
            gripper_targets=dict(self.gripper_target),
        )
