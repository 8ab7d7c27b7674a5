// The robot's cameras and the pinhole maths that maps between their images and the robot's base frame.

import { Matrix4, Vector3 } from "three";

export type CameraId = "head" | "l_forearm" | "r_forearm";

export interface CameraSpec {
  id: CameraId;
  label: string;
  topic: string;
  opticalFrame: string;
  /** focal length as a fraction of the image width (Kinect: 525 px at 640; WGE100: 90 degrees HFOV) */
  focalPerWidth: number;
}

export const CAMERAS: Record<CameraId, CameraSpec> = {
  head: { id: "head", label: "Head camera", topic: "/head_mount_kinect/rgb/image_raw/compressed",
    opticalFrame: "head_mount_kinect_rgb_optical_frame", focalPerWidth: 525 / 640 },
  l_forearm: { id: "l_forearm", label: "Left arm camera", topic: "/l_forearm_cam/image_raw/compressed",
    opticalFrame: "l_forearm_cam_optical_frame", focalPerWidth: 0.5 / Math.tan(Math.PI / 4) },
  r_forearm: { id: "r_forearm", label: "Right arm camera", topic: "/r_forearm_cam/image_raw/compressed",
    opticalFrame: "r_forearm_cam_optical_frame", focalPerWidth: 0.5 / Math.tan(Math.PI / 4) },
};

/** Pixel (u, v) in an image `width` × `height` of a point given in the base frame; null behind the camera. */
export function project(spec: CameraSpec, cameraPose: Matrix4, point: Vector3, width: number, height: number): [number, number] | null {
  const local = point.clone().applyMatrix4(cameraPose.clone().invert());
  if (local.z <= 0.01) return null;
  const f = spec.focalPerWidth * width;
  return [f * local.x / local.z + width / 2 - 0.5, f * local.y / local.z + height / 2 - 0.5];
}

/** The direction (base frame, unit length) of the ray through pixel (u, v). */
export function pixelDirection(spec: CameraSpec, cameraPose: Matrix4, u: number, v: number, width: number, height: number): Vector3 {
  const f = spec.focalPerWidth * width;
  return new Vector3((u - width / 2 + 0.5) / f, (v - height / 2 + 0.5) / f, 1).transformDirection(cameraPose);
}

/** Where the ray through pixel (u, v) meets the horizontal plane z = planeZ (base frame), or null. */
export function pixelToPlane(spec: CameraSpec, cameraPose: Matrix4, u: number, v: number, width: number, height: number,
  planeZ: number): Vector3 | null {
  const origin = new Vector3().setFromMatrixPosition(cameraPose);
  const direction = pixelDirection(spec, cameraPose, u, v, width, height);
  if (Math.abs(direction.z) < 1e-6) return null;
  const t = (planeZ - origin.z) / direction.z;
  return t > 0 ? origin.add(direction.multiplyScalar(t)) : null;
}
