// An interactive marker for one gripper, as ROS interactive markers draw them: an arrow pair per axis to
// drag along it and a ring per axis to rotate about it. Axes are the robot base's (x forward red, y left
// green, z up blue), so "forward" and "up" mean the same whatever the gripper's roll.

import {
  ConeGeometry, CylinderGeometry, Group, Mesh, MeshBasicMaterial, Plane, Quaternion, Ray, TorusGeometry, Vector3,
} from "three";
import type { Arm } from "./commands";

export type HandleKind = "move" | "rotate";
export interface Handle {
  arm: Arm;
  kind: HandleKind;
  axis: Vector3;
  /** e.g. "x+", "z-", "ring-z" */
  name: string;
}

const AXES: [string, Vector3, number][] = [["x", new Vector3(1, 0, 0), 0xd9342b], ["y", new Vector3(0, 1, 0), 0x2e9d4b], ["z", new Vector3(0, 0, 1), 0x2e6fd8]];
const ARROW_GAP = 0.07;
const ARROW_LENGTH = 0.07;
const RING_RADIUS = 0.1;

export class GripperMarker {
  readonly group = new Group();
  readonly handles: Mesh[] = [];

  constructor(readonly arm: Arm) {
    for (const [name, axis, colour] of AXES) {
      for (const sign of [1, -1]) {
        const material = new MeshBasicMaterial({ color: colour, transparent: true, opacity: 0.85, depthTest: false });
        const arrow = new Group();
        const shaft = new Mesh(new CylinderGeometry(0.006, 0.006, ARROW_LENGTH * 0.6, 10), material);
        shaft.position.y = ARROW_GAP + ARROW_LENGTH * 0.3;
        const head = new Mesh(new ConeGeometry(0.016, ARROW_LENGTH * 0.4, 14), material);
        head.position.y = ARROW_GAP + ARROW_LENGTH * 0.8;
        // a fat invisible pick volume: easy to grab with a mouse or a finger
        const pick = new Mesh(new CylinderGeometry(0.022, 0.022, ARROW_LENGTH, 8), new MeshBasicMaterial({ visible: false }));
        pick.position.y = ARROW_GAP + ARROW_LENGTH / 2;
        arrow.add(shaft, head, pick);
        arrow.quaternion.setFromUnitVectors(new Vector3(0, 1, 0), axis.clone().multiplyScalar(sign));
        const handle: Handle = { arm, kind: "move", axis: axis.clone(), name: `${name}${sign > 0 ? "+" : "-"}` };
        for (const mesh of [shaft, head, pick]) {
          mesh.userData.handle = handle;
          mesh.renderOrder = 10;
          this.handles.push(mesh);
        }
        this.group.add(arrow);
      }
      const ringMaterial = new MeshBasicMaterial({ color: colour, transparent: true, opacity: 0.6, depthTest: false });
      const ring = new Mesh(new TorusGeometry(RING_RADIUS, 0.005, 8, 48), ringMaterial);
      const pickRing = new Mesh(new TorusGeometry(RING_RADIUS, 0.016, 6, 32), new MeshBasicMaterial({ visible: false }));
      for (const mesh of [ring, pickRing]) {
        mesh.quaternion.setFromUnitVectors(new Vector3(0, 0, 1), axis);
        mesh.userData.handle = { arm, kind: "rotate", axis: axis.clone(), name: `ring-${name}` } satisfies Handle;
        mesh.renderOrder = 10;
        this.handles.push(mesh);
        this.group.add(mesh);
      }
    }
  }

  /** Any point of a handle (its arrow head or the top of its ring) in the base frame, for automation. */
  handlePoint(name: string): Vector3 | null {
    const axis = AXES.find(([n]) => name.startsWith(n) || name === `ring-${n}`);
    if (!axis) return null;
    if (name.startsWith("ring-")) {
      // halfway between the two other axes, clear of their arrows
      const diagonal = new Vector3(1, 1, 1).sub(axis[1]).normalize();
      return this.group.position.clone().add(diagonal.multiplyScalar(RING_RADIUS));
    }
    const sign = name.endsWith("-") ? -1 : 1;
    return this.group.position.clone().add(axis[1].clone().multiplyScalar(sign * (ARROW_GAP + ARROW_LENGTH * 0.75)));
  }
}

/** Distance along `axis` (through `origin`) of the point nearest the pointer ray. */
export function alongAxis(ray: Ray, origin: Vector3, axis: Vector3): number {
  // closest points between two lines: the axis line and the ray
  const w0 = origin.clone().sub(ray.origin);
  const a = axis.dot(axis), b = axis.dot(ray.direction), c = ray.direction.dot(ray.direction);
  const d = axis.dot(w0), e = ray.direction.dot(w0);
  const denominator = a * c - b * b;
  if (Math.abs(denominator) < 1e-9) return 0;
  return (b * e - c * d) / denominator;
}

/** Angle (rad) of the pointer's hit on the plane through `origin` normal to `axis`, about that axis. */
export function angleAbout(ray: Ray, origin: Vector3, axis: Vector3, reference: Vector3): number | null {
  const hit = ray.intersectPlane(new Plane().setFromNormalAndCoplanarPoint(axis, origin), new Vector3());
  if (!hit) return null;
  const v = hit.sub(origin);
  const x = reference.clone().normalize();
  const y = axis.clone().cross(x);
  return Math.atan2(v.dot(y), v.dot(x));
}

export function rotated(start: Quaternion, axis: Vector3, angle: number): Quaternion {
  return new Quaternion().setFromAxisAngle(axis, angle).multiply(start);
}
