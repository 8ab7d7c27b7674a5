// The Control part: a three.js scene in the robot's base frame (z up) with the robot model from its URDF
// posed live from /joint_states, the table and its six sections (the highlighted one green), and an
// interactive marker per gripper that turns drags into pose goals.

import {
  AmbientLight, BoxGeometry, CanvasTexture, Color, DirectionalLight, Group, Matrix4, Mesh, MeshBasicMaterial,
  MeshLambertMaterial, Object3D, PerspectiveCamera, PlaneGeometry, Quaternion, Raycaster, Scene, Vector2, Vector3,
  WebGLRenderer,
} from "three";
import { OrbitControls } from "three/examples/jsm/controls/OrbitControls.js";
import URDFLoader, { type URDFRobot } from "urdf-loader";
import type { Arm } from "./commands";
import { GripperMarker, alongAxis, angleAbout, rotated, type Handle } from "./marker";
import { TABLE, tableSections } from "./table";

export interface DragGoal {
  arm: Arm;
  position: Vector3;
  orientation: Quaternion;
  /** the pointer event's timestamp: goal latency is measured from it */
  causedAt: number;
}

interface Drag {
  handle: Handle;
  startPosition: Vector3;
  startOrientation: Quaternion;
  startAlong: number;
  startAngle: number;
  reference: Vector3;
}

const SECTION_COLOUR = new Color(0xd9cfb8);
const HIGHLIGHT_COLOUR = new Color(0x36c46b);

function numberTexture(n: number): CanvasTexture {
  const canvas = document.createElement("canvas");
  canvas.width = canvas.height = 64;
  const ctx = canvas.getContext("2d")!;
  ctx.fillStyle = "rgba(60,45,30,0.55)";
  ctx.font = "bold 40px sans-serif";
  ctx.textAlign = "center";
  ctx.textBaseline = "middle";
  ctx.fillText(String(n), 32, 34);
  return new CanvasTexture(canvas);
}

/** True when WebGL runs on the CPU (SwiftShader, llvmpipe): then no multisampling, or every frame would
 * hold up the pointer events that drive the markers. */
function softwareRenderer(): boolean {
  const gl = document.createElement("canvas").getContext("webgl2") ?? document.createElement("canvas").getContext("webgl");
  if (!gl) return true;
  const info = gl.getExtension("WEBGL_debug_renderer_info");
  const name = String(info ? gl.getParameter(info.UNMASKED_RENDERER_WEBGL) : gl.getParameter(gl.RENDERER));
  gl.getExtension("WEBGL_lose_context")?.loseContext();
  return /swiftshader|llvmpipe|software/i.test(name);
}

export class ControlScene {
  readonly canvas: HTMLCanvasElement;
  private renderer: WebGLRenderer | null = null;
  private scene = new Scene();
  private camera = new PerspectiveCamera(45, 1, 0.05, 20);
  private controls: OrbitControls | null = null;
  private robot: URDFRobot | null = null;
  private sectionMeshes: Mesh[] = [];
  readonly markers: Record<Arm, GripperMarker> = { l: new GripperMarker("l"), r: new GripperMarker("r") };
  private raycaster = new Raycaster();
  private drag: Drag | null = null;
  private dirty = true;
  private frame = 0;
  private resizeObserver: ResizeObserver;
  private maxPixelRatio = 2;
  /** On a CPU renderer every frame costs tens of ms of the main thread: draw at most ~15 per second there. */
  private minFrameMs = 0;
  private lastFrameAt = 0;
  /** false when the browser has no WebGL: the page then works from the camera view and keys alone */
  readonly available: boolean;

  constructor(
    private readonly onDrag: (goal: DragGoal) => void,
    private readonly onDragEnd: (arm: Arm) => void,
    private readonly markerPose: (arm: Arm) => { position: Vector3; orientation: Quaternion } | null,
  ) {
    this.canvas = document.createElement("canvas");
    this.canvas.setAttribute("data-testid", "scene");
    this.canvas.className = "scene";
    try {
      const software = softwareRenderer();
      this.renderer = new WebGLRenderer({ canvas: this.canvas, antialias: !software, preserveDrawingBuffer: true });
      this.maxPixelRatio = software ? 1 : 2;
      this.minFrameMs = software ? 66 : 0;
    } catch {
      this.renderer = null;
    }
    this.available = this.renderer !== null;
    this.scene.background = new Color(0xeef2f7);
    this.camera.up.set(0, 0, 1);
    // over the robot's shoulders: forward on the table is up the screen, its left is left
    this.camera.position.set(-0.55, 0, 2.2);
    this.scene.add(new AmbientLight(0xffffff, 1.6));
    const sun = new DirectionalLight(0xffffff, 1.8);
    sun.position.set(1, 0.5, 3);
    this.scene.add(sun);
    this.buildTable();
    for (const marker of Object.values(this.markers)) {
      marker.group.visible = false;
      this.scene.add(marker.group);
    }
    if (this.renderer) {
      this.controls = new OrbitControls(this.camera, this.canvas);
      this.controls.target.set(0.62, 0, 0.55);
      this.controls.update();
      this.controls.addEventListener("change", () => this.invalidate());
      this.canvas.addEventListener("pointerdown", (e) => this.pointerDown(e), { capture: true });
      this.canvas.addEventListener("pointermove", (e) => this.pointerMove(e));
      this.canvas.addEventListener("pointerup", (e) => this.pointerUp(e));
      this.canvas.addEventListener("pointercancel", (e) => this.pointerUp(e));
    }
    this.resizeObserver = new ResizeObserver(() => this.resize());
    this.resizeObserver.observe(this.canvas);
    this.loop();
  }

  private buildTable(): void {
    const table = new Group();
    const top = new Mesh(new BoxGeometry(TABLE.depth, TABLE.width, 0.03), new MeshLambertMaterial({ color: 0x6b4f35 }));
    top.position.set(TABLE.xNear + TABLE.depth / 2, TABLE.centreY, TABLE.topZ - 0.016);
    table.add(top);
    for (const s of tableSections()) {
      const plane = new Mesh(new PlaneGeometry(s.x[1] - s.x[0] - 0.012, s.y[1] - s.y[0] - 0.012),
        new MeshLambertMaterial({ color: SECTION_COLOUR.clone() }));
      plane.position.set((s.x[0] + s.x[1]) / 2, (s.y[0] + s.y[1]) / 2, TABLE.topZ + 0.001);
      plane.userData.section = s.number;
      const label = new Mesh(new PlaneGeometry(0.09, 0.09), new MeshBasicMaterial({ map: numberTexture(s.number), transparent: true }));
      label.position.set(0, 0, 0.001);
      label.rotation.z = -Math.PI / 2;  // readable from behind the robot
      plane.add(label);
      this.sectionMeshes.push(plane);
      table.add(plane);
    }
    this.scene.add(table);
  }

  loadRobot(urdf: string): void {
    if (this.robot) this.scene.remove(this.robot);
    const loader = new URDFLoader();
    loader.parseCollision = false;
    this.robot = loader.parse(urdf);
    // the head and torso stand between this viewpoint and the table: draw them see-through
    this.robot.traverse((o: Object3D) => {
      const mesh = o as Mesh;
      if (!mesh.isMesh) return;
      let owner: Object3D | null = o.parent;
      while (owner && !(owner as { isURDFLink?: boolean }).isURDFLink) owner = owner.parent;
      if (!owner || !/^(head|torso|base)/.test(owner.name)) return;
      const material = (mesh.material as MeshLambertMaterial).clone();
      material.transparent = true;
      material.opacity = 0.25;
      material.depthWrite = false;
      mesh.material = material;
    });
    this.scene.add(this.robot);
    this.invalidate();
  }

  get hasRobot(): boolean {
    return this.robot !== null;
  }

  setJoints(names: string[], positions: number[]): void {
    if (!this.robot) return;
    for (let i = 0; i < names.length; i += 1) {
      if (this.robot.joints[names[i]]) this.robot.setJointValue(names[i], positions[i]);
    }
    this.invalidate();
  }

  highlight(section: number): void {
    for (const mesh of this.sectionMeshes) {
      (mesh.material as MeshLambertMaterial).color.copy(mesh.userData.section === section ? HIGHLIGHT_COLOUR : SECTION_COLOUR);
    }
    this.invalidate();
  }

  /** Put each visible marker at its gripper's goal (or actual) pose; the active arm's marker is brighter. */
  placeMarkers(active: Arm): void {
    for (const arm of ["l", "r"] as Arm[]) {
      const marker = this.markers[arm];
      const pose = this.drag?.handle.arm === arm ? null : this.markerPose(arm);
      if (pose) {
        marker.group.position.copy(pose.position);
        marker.group.visible = true;
      }
      marker.group.scale.setScalar(arm === active ? 1 : 0.75);
      marker.group.traverse((o: Object3D) => {
        const m = (o as Mesh).material as MeshBasicMaterial | undefined;
        if (m && m.visible !== false && m.transparent) m.opacity = arm === active ? 0.85 : 0.35;
      });
    }
    this.invalidate();
  }

  /** Screen position (CSS px, relative to the canvas) of a base-frame point. */
  toScreen(point: Vector3): [number, number] {
    const ndc = point.clone().project(this.camera);
    const rect = this.canvas.getBoundingClientRect();
    return [(ndc.x + 1) / 2 * rect.width, (1 - ndc.y) / 2 * rect.height];
  }

  private pointerRay(event: PointerEvent): Raycaster {
    const rect = this.canvas.getBoundingClientRect();
    const ndc = new Vector2(((event.clientX - rect.left) / rect.width) * 2 - 1, -((event.clientY - rect.top) / rect.height) * 2 + 1);
    this.raycaster.setFromCamera(ndc, this.camera);
    return this.raycaster;
  }

  private pointerDown(event: PointerEvent): void {
    const handles = [...this.markers.l.handles, ...this.markers.r.handles].filter((m) => m.parent?.visible !== false && this.isShown(m));
    const hit = this.pointerRay(event).intersectObjects(handles, false)[0];
    if (!hit) return;
    const handle = hit.object.userData.handle as Handle;
    const pose = this.markerPose(handle.arm);
    if (!pose) return;
    event.stopPropagation();  // the orbit controls must not turn the view while a handle is dragged
    event.preventDefault();
    this.canvas.setPointerCapture(event.pointerId);
    const ray = this.raycaster.ray;
    const reference = handle.axis.x === 0 && handle.axis.y === 0 ? new Vector3(1, 0, 0) : new Vector3(0, 0, 1);
    const hitOnPlane = angleAbout(ray, pose.position, handle.axis, reference);
    this.drag = {
      handle, startPosition: pose.position.clone(), startOrientation: pose.orientation.clone(),
      startAlong: alongAxis(ray, pose.position, handle.axis), startAngle: hitOnPlane ?? 0, reference,
    };
    if (this.controls) this.controls.enabled = false;
  }

  private isShown(mesh: Object3D): boolean {
    for (let o: Object3D | null = mesh; o; o = o.parent) if (!o.visible) return false;
    return true;
  }

  private pointerMove(event: PointerEvent): void {
    const drag = this.drag;
    if (!drag) {
      const handles = [...this.markers.l.handles, ...this.markers.r.handles];
      this.canvas.style.cursor = this.pointerRay(event).intersectObjects(handles, false).length ? "grab" : "";
      return;
    }
    const ray = this.pointerRay(event).ray;
    const marker = this.markers[drag.handle.arm];
    let position = drag.startPosition.clone();
    let orientation = drag.startOrientation.clone();
    if (drag.handle.kind === "move") {
      const delta = alongAxis(ray, drag.startPosition, drag.handle.axis) - drag.startAlong;
      position = drag.startPosition.clone().add(drag.handle.axis.clone().multiplyScalar(Math.max(-0.6, Math.min(0.6, delta))));
    } else {
      const angle = angleAbout(ray, drag.startPosition, drag.handle.axis, drag.reference);
      if (angle === null) return;
      orientation = rotated(drag.startOrientation, drag.handle.axis, angle - drag.startAngle);
    }
    marker.group.position.copy(position);
    this.invalidate();
    this.onDrag({ arm: drag.handle.arm, position, orientation, causedAt: event.timeStamp });
  }

  private pointerUp(event: PointerEvent): void {
    if (!this.drag) return;
    const arm = this.drag.handle.arm;
    this.drag = null;
    if (this.canvas.hasPointerCapture(event.pointerId)) this.canvas.releasePointerCapture(event.pointerId);
    if (this.controls) this.controls.enabled = true;
    this.onDragEnd(arm);
  }

  get dragging(): boolean {
    return this.drag !== null;
  }

  invalidate(): void {
    this.dirty = true;
  }

  private resize(): void {
    if (!this.renderer) return;
    const { clientWidth: w, clientHeight: h } = this.canvas;
    if (!w || !h) return;
    this.renderer.setPixelRatio(Math.min(window.devicePixelRatio, this.maxPixelRatio));
    this.renderer.setSize(w, h, false);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
    this.invalidate();
  }

  /** Draw only when something changed: the machine may be a participant's modest laptop. */
  private loop = (): void => {
    this.frame = requestAnimationFrame(this.loop);
    if (!this.dirty || !this.renderer) return;
    const now = performance.now();
    if (now - this.lastFrameAt < this.minFrameMs) return;
    this.lastFrameAt = now;
    this.dirty = false;
    this.renderer.render(this.scene, this.camera);
  };

  /** The robot's own idea of a link's pose (from the URDF and joint states), used when TF is silent. */
  linkPose(name: string): Matrix4 | null {
    const frame = this.robot?.frames[name];
    if (!frame) return null;
    frame.updateWorldMatrix(true, false);
    return frame.matrixWorld.clone();
  }

  dispose(): void {
    cancelAnimationFrame(this.frame);
    this.resizeObserver.disconnect();
    this.controls?.dispose();
    this.renderer?.dispose();
  }
}
