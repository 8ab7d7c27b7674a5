// Commands to the robot in standard ROS messages: tool-frame pose goals (throttled), gripper and head.

import { Quaternion, Vector3 } from "three";
import type { RobotLink } from "./link";

export type Arm = "l" | "r";
export const ARM_NAMES: Record<Arm, string> = { l: "left", r: "right" };

/** At most one goal per arm every 50 ms (20 Hz, what the robot's IK and controllers follow smoothly); a faster
 * drag only replaces the goal waiting to go. */
export const GOAL_INTERVAL_MS = 50;
export const GRIPPER_OPEN = 0.09;
export const GRIPPER_CLOSED = 0.0;
export const BASE_FRAME = "base_footprint";

/** Tool frame pointing straight down (its x axis, the approach direction, along −z). */
export const POINTING_DOWN = new Quaternion().setFromAxisAngle(new Vector3(0, 1, 0), Math.PI / 2);

interface Pending {
  position: Vector3;
  orientation: Quaternion;
}

interface Queued extends Pending {
  causedAt: number;
}

export class RobotCommands {
  private lastSent: Record<Arm, number> = { l: -Infinity, r: -Infinity };
  private pending: Record<Arm, Queued | null> = { l: null, r: null };
  private timers: Record<Arm, number | undefined> = { l: undefined, r: undefined };
  /** The latest goal given per arm (the marker's and the keyboard's starting point). */
  readonly goals: Record<Arm, Pending | null> = { l: null, r: null };
  /** ms from the input event that caused a goal to its publish, latest first-of-burst and all recent (benchmark) */
  lastGoalLatencyMs: number | null = null;
  readonly recentLatenciesMs: number[] = [];

  /** False while the robot is not answering: commands are dropped, not queued (a stale goal must not fire later). */
  enabled = true;

  constructor(private readonly link: RobotLink) {}

  /** Queue a goal; the first of a burst goes out at once, the last is always sent. */
  goal(arm: Arm, position: Vector3, orientation: Quaternion, causedAt = performance.now()): void {
    if (!this.enabled) return;
    const goal = { position: position.clone(), orientation: orientation.clone().normalize() };
    this.goals[arm] = goal;
    const wait = this.lastSent[arm] + GOAL_INTERVAL_MS - performance.now();
    if (wait <= 0) {
      this.send(arm, goal, causedAt, true);
      return;
    }
    this.pending[arm] = { ...goal, causedAt };
    if (this.timers[arm] === undefined) {
      this.timers[arm] = window.setTimeout(() => {
        this.timers[arm] = undefined;
        const next = this.pending[arm];
        this.pending[arm] = null;
        if (next) this.send(arm, next, next.causedAt, false);
      }, wait);
    }
  }

  private send(arm: Arm, goal: Pending, causedAt: number, firstOfBurst: boolean): void {
    if (!this.enabled) return;
    this.lastSent[arm] = performance.now();
    const { position: p, orientation: q } = goal;
    const sent = this.link.publish(`/${arm}_arm_pose_goal`, "geometry_msgs/PoseStamped", {
      header: { frame_id: BASE_FRAME, stamp: { secs: 0, nsecs: 0 } },
      pose: { position: { x: p.x, y: p.y, z: p.z }, orientation: { x: q.x, y: q.y, z: q.z, w: q.w } },
    });
    if (!sent) return;
    const latency = performance.now() - causedAt;
    if (firstOfBurst) this.lastGoalLatencyMs = latency;
    this.recentLatenciesMs.push(latency);
    if (this.recentLatenciesMs.length > 200) this.recentLatenciesMs.shift();
  }

  gripper(arm: Arm, gap: number): void {
    if (!this.enabled) return;
    this.link.publish(`/${arm}_gripper_controller/command`, "pr2_controllers_msgs/Pr2GripperCommand",
      { position: gap, max_effort: 50 });
  }

  head(pan: number, tilt: number): void {
    if (!this.enabled) return;
    this.link.publish("/head_traj_controller/command", "trajectory_msgs/JointTrajectory", {
      header: { frame_id: "", stamp: { secs: 0, nsecs: 0 } },
      joint_names: ["head_pan_joint", "head_tilt_joint"],
      points: [{ positions: [pan, tilt], velocities: [], accelerations: [], effort: [], time_from_start: { secs: 1, nsecs: 0 } }],
    });
  }
}
