// A PR2-style parallel gripper drawn at a pose. The pose is the gripper's tool frame, as the grasp records
// store it (`{s}_gripper_tool_frame`: x along the approach, the fingers opening along y, the frame between
// the fingertip pads); the palm sits 0.18 m behind it (docs in ../shared/reference/pr2.md, section 1-2).

import { BoxGeometry, CylinderGeometry, Group, Mesh, MeshLambertMaterial, Quaternion, Vector3 } from "three";

export interface GripperPose {
  /** metres, in the cloud's frame */
  position: number[];
  /** x, y, z, w */
  quaternion: number[];
}

export type GripperLook = "plain" | "highlight" | "faded";

const TOOL_TO_PALM = 0.18;
const FINGER_LENGTH = 0.09;
const DEFAULT_GAP = 0.08;
const PALM_HALF_WIDTH = 0.035;
const COLOURS: Record<GripperLook, number> = { plain: 0x8a94a6, highlight: 0x24b35a, faded: 0xb8bfcc };

/** A gripper model, open `gap` metres between the pads, posed at `pose`. */
export function gripperAt(pose: GripperPose, look: GripperLook = "plain", gap = DEFAULT_GAP): Group {
  // see-through, so the cloud behind the gripper stays visible
  const material = new MeshLambertMaterial({
    color: COLOURS[look], transparent: true, opacity: look === "faded" ? 0.35 : 0.8, depthWrite: look === "highlight",
  });
  const group = new Group();
  // palm: a block behind the fingers, from the wrist to the finger pivots
  const palm = new Mesh(new BoxGeometry(0.1, PALM_HALF_WIDTH * 2, 0.045), material);
  palm.position.set(-TOOL_TO_PALM + 0.05, 0, 0);
  // wrist stub: the forearm's roll link, along -x
  const wrist = new Mesh(new CylinderGeometry(0.022, 0.022, 0.06, 14), material);
  wrist.rotation.z = Math.PI / 2;
  wrist.position.set(-TOOL_TO_PALM - 0.03, 0, 0);
  group.add(palm, wrist);
  for (const side of [1, -1]) {
    // each finger: a bar from the palm out to a pad whose inner face is at ±gap/2
    const finger = new Mesh(new BoxGeometry(FINGER_LENGTH, 0.012, 0.02), material);
    finger.position.set(-FINGER_LENGTH / 2 + 0.01, side * (gap / 2 + 0.006), 0);
    // knuckle: joins the finger's root to the palm's side, however wide the gripper is open
    const fingerY = gap / 2 + 0.006;
    const knuckle = new Mesh(new BoxGeometry(0.014, Math.abs(fingerY - PALM_HALF_WIDTH) + 0.012, 0.02), material);
    knuckle.position.set(-FINGER_LENGTH + 0.017, side * (fingerY + PALM_HALF_WIDTH) / 2, 0);
    group.add(finger, knuckle);
  }
  group.position.copy(new Vector3(...(pose.position.slice(0, 3) as [number, number, number])));
  const [x, y, z, w] = pose.quaternion;
  group.quaternion.copy(new Quaternion(x, y, z, w).normalize());
  group.userData.look = look;
  return group;
}
