// A three.js point-cloud viewer for the dashboard: PLY or PCD clouds (three's own loaders) with their vertex
// colours, optionally tinted in ranges (a merge's two sides), grippers drawn at poses (one highlighted),
// orbit controls, and a camera fitted to what is shown. Frames are the robot's: z up. It draws only when
// something changed, so an idle page costs nothing.

import {
  AmbientLight, Box3, BufferAttribute, BufferGeometry, Color, DirectionalLight, Group, PerspectiveCamera, Points,
  PointsMaterial, Scene, Sphere, Vector3, WebGLRenderer,
} from "three";
import { OrbitControls } from "three/examples/jsm/controls/OrbitControls.js";
import { PCDLoader } from "three/examples/jsm/loaders/PCDLoader.js";
import { PLYLoader } from "three/examples/jsm/loaders/PLYLoader.js";
import { gripperAt, type GripperLook, type GripperPose } from "./gripper";

export type CloudFormat = "ply" | "pcd";

/** Points `from` (inclusive) to `to` (exclusive) are drawn blended `amount` of the way towards `colour`. */
export interface Tint {
  from: number;
  to: number;
  colour: number;
  amount?: number;
}

export interface CloudOptions {
  tints?: Tint[];
  /** colour for clouds without vertex colours */
  fallbackColour?: number;
}

export interface GraspMark extends GripperPose {
  look?: GripperLook;
}

/** Which frame the clouds are in: the robot's base (z up), a camera's optical frame (z ahead, y down), or
 * "auto": optical when the cloud lies straight ahead along +z, far from the origin (within about 20°),
 * as a camera's does and an object on a table in front of a robot does not. */
export type FrameHint = "auto" | "z-up" | "optical";

/** The tints a merge's overlay uses: the base node blue, the registered target orange. */
export const BASE_TINT = 0x2f6fdd;
export const TARGET_TINT = 0xf08a24;

/** Parse cloud bytes into a geometry with `position` and `color` attributes. */
export function parseCloud(data: ArrayBuffer, format: CloudFormat, fallbackColour = 0x7a8699): BufferGeometry {
  const geometry = format === "ply" ? new PLYLoader().parse(data) : new PCDLoader().parse(data).geometry;
  const count = geometry.getAttribute("position")?.count ?? 0;
  if (count === 0) throw new Error("the cloud has no points");
  if (!geometry.getAttribute("color")) {
    const fill = new Color(fallbackColour);
    const colours = new Float32Array(count * 3);
    for (let i = 0; i < count; i++) colours.set([fill.r, fill.g, fill.b], i * 3);
    geometry.setAttribute("color", new BufferAttribute(colours, 3));
  }
  return geometry;
}

/** Fetch a cloud from the API (same-origin cookie); throws with the API's own message on a 4xx. */
export async function fetchCloud(url: string): Promise<{ data: ArrayBuffer; headers: Headers }> {
  const response = await fetch(url, { credentials: "same-origin" });
  if (!response.ok) {
    let detail = response.statusText;
    try {
      const body = await response.json();
      if (typeof body?.detail === "string") detail = body.detail;
    } catch {
      /* not JSON: keep the status text */
    }
    throw new Error(`${url}: ${response.status} ${detail}`);
  }
  return { data: await response.arrayBuffer(), headers: response.headers };
}

function webglAvailable(): boolean {
  const canvas = document.createElement("canvas");
  return !!(canvas.getContext("webgl2") ?? canvas.getContext("webgl"));
}

export class CloudViewer {
  readonly element: HTMLElement;
  /** false when the browser has no WebGL: the page says so instead of a blank box */
  readonly available: boolean;
  private renderer: WebGLRenderer | null = null;
  private scene = new Scene();
  private camera = new PerspectiveCamera(45, 1, 0.005, 50);
  private controls: OrbitControls | null = null;
  private clouds = new Group();
  private grippers = new Group();
  private pointSize = 0.004;
  private frameHint: FrameHint = "auto";
  private dirty = true;
  private frame = 0;
  private resizeObserver: ResizeObserver | null = null;

  constructor(host: HTMLElement, testid = "cloud-viewer") {
    this.element = document.createElement("div");
    this.element.className = "cloud-viewer";
    this.element.dataset.testid = testid;
    this.element.style.cssText = "position:relative;width:100%;height:420px;background:#1d2330;border-radius:6px;overflow:hidden";
    host.append(this.element);
    this.available = webglAvailable();
    this.camera.up.set(0, 0, 1);
    this.scene.background = new Color(0x1d2330);
    this.scene.add(new AmbientLight(0xffffff, 1.4));
    const sun = new DirectionalLight(0xffffff, 1.6);
    sun.position.set(1, -1, 2);
    this.scene.add(sun, this.clouds, this.grippers);
    if (!this.available) {
      const note = document.createElement("p");
      note.className = "muted";
      note.dataset.testid = `${testid}-no-webgl`;
      note.style.cssText = "color:#cfd6e4;padding:1rem";
      note.textContent = "This browser has no WebGL, so the 3D view is off; the figures below still apply.";
      this.element.append(note);
      return;
    }
    this.renderer = new WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(Math.min(window.devicePixelRatio, 2));
    this.element.append(this.renderer.domElement);
    this.makeControls();
    this.resizeObserver = new ResizeObserver(() => this.resize());
    this.resizeObserver.observe(this.element);
    this.resize();
    const loop = (): void => {
      this.frame = requestAnimationFrame(loop);
      if (this.dirty && this.renderer) {
        this.dirty = false;
        this.renderer.render(this.scene, this.camera);
      }
    };
    loop();
  }

  /** How many points are shown, over every cloud. */
  get pointCount(): number {
    let n = 0;
    for (const child of this.clouds.children) n += (child as Points).geometry.getAttribute("position").count;
    return n;
  }

  /** Add a cloud; several may be shown at once. Returns its point count. */
  addCloud(data: ArrayBuffer, format: CloudFormat, options: CloudOptions = {}): number {
    const geometry = parseCloud(data, format, options.fallbackColour);
    const colours = geometry.getAttribute("color") as BufferAttribute;
    for (const tint of options.tints ?? []) {
      const target = new Color(tint.colour);
      const amount = tint.amount ?? 0.6;
      for (let i = Math.max(0, tint.from); i < Math.min(tint.to, colours.count); i++) {
        colours.setXYZ(i, colours.getX(i) + (target.r - colours.getX(i)) * amount,
          colours.getY(i) + (target.g - colours.getY(i)) * amount, colours.getZ(i) + (target.b - colours.getZ(i)) * amount);
      }
    }
    colours.needsUpdate = true;
    const points = new Points(geometry, new PointsMaterial({ size: this.pointSize, vertexColors: true, sizeAttenuation: true }));
    this.clouds.add(points);
    this.element.dataset.points = String(this.pointCount);
    this.fit();
    return geometry.getAttribute("position").count;
  }

  /** Say which frame the next clouds are in (pages know it for robot records: always the base frame). */
  setFrame(hint: FrameHint): void {
    this.frameHint = hint;
    this.fit();
  }

  clearClouds(): void {
    for (const child of [...this.clouds.children]) {
      const points = child as Points;
      points.geometry.dispose();
      (points.material as PointsMaterial).dispose();
      this.clouds.remove(points);
    }
    this.element.dataset.points = "0";
    this.dirty = true;
  }

  /** Replace the grippers drawn with these. */
  setGrasps(marks: GraspMark[]): void {
    for (const child of [...this.grippers.children]) this.grippers.remove(child);
    for (const mark of marks) this.grippers.add(gripperAt(mark, mark.look ?? "plain"));
    this.element.dataset.grippers = String(marks.length);
    this.element.dataset.highlighted = String(marks.filter((m) => m.look === "highlight").length);
    this.dirty = true;
  }

  /** Point the camera at the clouds (grippers included only when there is no cloud), from where the sensor
   * saw them. Clouds come in the robot's base frame (z up, the object in front of the robot: seen from the
   * robot's side, above) or in a camera's optical frame (the object straight ahead along +z, y down: seen
   * from the camera). */
  fit(): void {
    const cloudBox = new Box3().setFromObject(this.clouds);
    const box = cloudBox.clone().union(new Box3().setFromObject(this.grippers));
    if (box.isEmpty()) return;
    const sphere = box.getBoundingSphere(new Sphere());
    const radius = Math.max(sphere.radius, 0.02);
    // points about as wide as their spacing on a surface of the cloud's size, so sparse clouds stay solid
    if (!cloudBox.isEmpty()) {
      const cloudRadius = cloudBox.getBoundingSphere(new Sphere()).radius;
      this.pointSize = Math.min(0.012, Math.max(0.0015, 1.6 * Math.sqrt((Math.PI * cloudRadius ** 2) / Math.max(1, this.pointCount))));
    }
    for (const child of this.clouds.children) ((child as Points).material as PointsMaterial).size = this.pointSize;
    const centre = sphere.center;
    // which frame: judged from where the cloud itself lies (grippers may reach far above it)
    const cloudCentre = cloudBox.isEmpty() ? centre : cloudBox.getCenter(new Vector3());
    const range = cloudCentre.length();
    const optical = this.frameHint === "optical" || (this.frameHint === "auto" && range > 0.25 && cloudCentre.z > 0.94 * range);
    const up = new Vector3(0, optical ? -1 : 0, optical ? 0 : 1);
    if (!up.equals(this.camera.up)) {
      // OrbitControls keeps the up direction it was made with: new controls for a new up
      this.camera.up.copy(up);
      this.makeControls();
    }
    let direction: Vector3;
    if (optical) direction = cloudCentre.clone().normalize().negate().add(new Vector3(0, -0.25, 0)).normalize();
    else if (range > 0.25) direction = new Vector3(-cloudCentre.x, -cloudCentre.y, 0).normalize().add(new Vector3(0, 0, 0.9)).normalize();
    else direction = new Vector3(-1, -0.8, 0.75).normalize();
    const distance = radius / Math.sin((this.camera.fov * Math.PI) / 360);
    this.camera.position.copy(centre).addScaledVector(direction, distance);
    this.camera.near = Math.max(0.001, distance / 100);
    this.camera.far = distance * 20;
    this.camera.updateProjectionMatrix();
    this.controls?.target.copy(centre);
    this.controls?.update();
    this.element.dataset.frame = optical ? "optical" : "z-up";
    this.dirty = true;
  }

  private makeControls(): void {
    if (!this.renderer) return;
    this.controls?.dispose();
    this.controls = new OrbitControls(this.camera, this.renderer.domElement);
    this.controls.addEventListener("change", () => { this.dirty = true; });
  }

  private resize(): void {
    if (!this.renderer) return;
    const width = this.element.clientWidth || 600;
    const height = this.element.clientHeight || 420;
    this.renderer.setSize(width, height, false);
    this.renderer.domElement.style.width = "100%";
    this.renderer.domElement.style.height = "100%";
    this.camera.aspect = width / height;
    this.camera.updateProjectionMatrix();
    this.dirty = true;
  }

  dispose(): void {
    cancelAnimationFrame(this.frame);
    this.resizeObserver?.disconnect();
    this.clearClouds();
    this.controls?.dispose();
    this.renderer?.dispose();
    this.renderer?.forceContextLoss();
    this.element.remove();
  }
}
