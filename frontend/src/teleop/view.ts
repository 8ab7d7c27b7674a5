// The View part: the live camera image (head Kinect or a forearm camera), clicking in it to look there
// or to bring the gripper above an object (the assist), arrow buttons for the head, the highlighted
// section drawn over the image, and the objects the database wants most.

import { Matrix4, Vector3 } from "three";
import type { WantedObject } from "../api";
import { button, h } from "../dom";
import { CAMERAS, project, type CameraId, type CameraSpec } from "./cameras";
import { TABLE, tableSections } from "./table";

export type ClickMode = "assist" | "look";

interface CompressedImage {
  format: string;
  data: string;
}

export class CameraView {
  readonly root: HTMLElement;
  readonly image: HTMLImageElement;
  private overlay: HTMLCanvasElement;
  private waiting: HTMLElement;
  private wantedBox: HTMLElement;
  private modeButtons: Record<ClickMode, HTMLButtonElement>;
  private cameraButtons: Record<CameraId, HTMLButtonElement>;
  camera: CameraId = "head";
  mode: ClickMode = "assist";
  frames = 0;
  /** performance.now() when the first frame was on screen (benchmark) */
  firstFrameAt: number | null = null;
  private highlighted = 0;
  private clickMark: [number, number, number] | null = null;

  constructor(
    private readonly cameraPose: (spec: CameraSpec) => Matrix4 | null,
    private readonly onCameraChange: (camera: CameraId) => void,
    private readonly onClickImage: (mode: ClickMode, spec: CameraSpec, u: number, v: number, width: number, height: number) => void,
    private readonly onHeadStep: (pan: number, tilt: number) => void,
  ) {
    this.image = h("img", { class: "camera-image", alt: "Live picture from the robot's camera", "data-testid": "camera-image" }) as HTMLImageElement;
    this.image.draggable = false;
    this.overlay = h("canvas", { class: "camera-overlay", "data-testid": "camera-overlay" }) as HTMLCanvasElement;
    this.waiting = h("div", { class: "camera-waiting", "data-testid": "camera-waiting" }, "Waiting for the camera…");
    this.wantedBox = h("div", { class: "wanted", "data-testid": "wanted", hidden: "" });
    const stage = h("div", { class: "camera-stage", "data-testid": "camera" }, this.image, this.overlay, this.waiting, this.wantedBox);
    stage.addEventListener("click", (event) => this.click(event));
    this.cameraButtons = {} as Record<CameraId, HTMLButtonElement>;
    const cameraBar = h("div", { class: "segmented", role: "group", "aria-label": "Camera" });
    for (const spec of Object.values(CAMERAS)) {
      const b = button(spec.label, `camera-${spec.id}`, () => this.select(spec.id));
      this.cameraButtons[spec.id] = b;
      cameraBar.append(b);
    }
    this.modeButtons = {
      assist: button("Bring gripper here", "click-mode-assist", () => this.setMode("assist")),
      look: button("Look here", "click-mode-look", () => this.setMode("look")),
    };
    const modeBar = h("div", { class: "segmented", role: "group", "aria-label": "Clicking the picture" },
      h("span", { class: "muted small" }, "Click the picture to: "), this.modeButtons.assist, this.modeButtons.look);
    const step = 0.15;
    const headPad = h("div", { class: "head-pad", role: "group", "aria-label": "Turn the head" },
      h("span", { class: "muted small" }, "Head"),
      button("◀", "head-left", () => this.onHeadStep(step, 0)),
      button("▲", "head-up", () => this.onHeadStep(0, -step)),
      button("▼", "head-down", () => this.onHeadStep(0, step)),
      button("▶", "head-right", () => this.onHeadStep(-step, 0)));
    this.root = h("section", { class: "panel view-panel", "data-testid": "view-panel" },
      h("div", { class: "panel-head" }, h("h2", {}, "View"), cameraBar), stage,
      h("div", { class: "view-tools" }, modeBar, headPad));
    this.image.addEventListener("load", () => this.drawOverlay());
    this.refreshButtons();
  }

  select(camera: CameraId): void {
    if (camera === this.camera) return;
    this.camera = camera;
    this.waiting.hidden = false;
    this.waiting.textContent = "Switching camera…";
    this.refreshButtons();
    this.onCameraChange(camera);
  }

  cycleCamera(): void {
    const ids = Object.keys(CAMERAS) as CameraId[];
    this.select(ids[(ids.indexOf(this.camera) + 1) % ids.length]);
  }

  setMode(mode: ClickMode): void {
    this.mode = mode;
    this.refreshButtons();
  }

  private refreshButtons(): void {
    for (const [id, b] of Object.entries(this.cameraButtons)) b.classList.toggle("selected", id === this.camera);
    for (const [id, b] of Object.entries(this.modeButtons)) b.classList.toggle("selected", id === this.mode);
    this.root.dataset.camera = this.camera;
    this.root.dataset.mode = this.mode;
  }

  showFrame(message: CompressedImage): void {
    const type = message.format.includes("png") ? "png" : "jpeg";
    this.image.src = `data:image/${type};base64,${message.data}`;
    this.frames += 1;
    this.root.dataset.frames = String(this.frames);
    if (this.firstFrameAt === null) {
      this.image.decode().then(() => { this.firstFrameAt ??= performance.now(); }).catch(() => undefined);
    }
    this.waiting.hidden = true;
  }

  /** No picture: say why rather than leaving a stale frame. */
  showNoPicture(text: string): void {
    this.waiting.hidden = false;
    this.waiting.textContent = text;
  }

  setHighlighted(section: number): void {
    this.highlighted = section;
    this.drawOverlay();
  }

  setWanted(wanted: WantedObject[] | null): void {
    this.wantedBox.hidden = !wanted || wanted.length === 0;
    if (!wanted) return;
    this.wantedBox.replaceChildren(h("strong", {}, "★ Wanted: "),
      ...wanted.slice(0, 4).map((w) => h("span", { class: "chip", "data-testid": `wanted-${w.object_id}` }, `${w.name} +${w.bonus_points}`)));
  }

  /** Pixel (CSS px within the image) of a base-frame point in the current camera, or null. */
  projectToScreen(point: Vector3): [number, number] | null {
    const spec = CAMERAS[this.camera];
    const pose = this.cameraPose(spec);
    const { naturalWidth: w, naturalHeight: hgt } = this.image;
    if (!pose || !w) return null;
    const pixel = project(spec, pose, point, w, hgt);
    if (!pixel) return null;
    const rect = this.image.getBoundingClientRect();
    return [pixel[0] * rect.width / w, pixel[1] * rect.height / hgt];
  }

  private click(event: MouseEvent): void {
    const { naturalWidth: w, naturalHeight: hgt } = this.image;
    if (!w || !this.frames) return;
    const rect = this.image.getBoundingClientRect();
    const u = (event.clientX - rect.left) * w / rect.width;
    const v = (event.clientY - rect.top) * hgt / rect.height;
    if (u < 0 || v < 0 || u > w || v > hgt) return;
    this.clickMark = [u, v, performance.now()];
    this.drawOverlay();
    window.setTimeout(() => this.drawOverlay(), 1300);
    this.onClickImage(this.mode, CAMERAS[this.camera], u, v, w, hgt);
  }

  /** The highlighted section outlined in the picture, and a ring where the participant clicked. */
  drawOverlay(): void {
    const { naturalWidth: w, naturalHeight: hgt } = this.image;
    if (!w) return;
    if (this.overlay.width !== w || this.overlay.height !== hgt) {
      this.overlay.width = w;
      this.overlay.height = hgt;
    }
    const ctx = this.overlay.getContext("2d")!;
    ctx.clearRect(0, 0, w, hgt);
    const spec = CAMERAS[this.camera];
    const pose = this.cameraPose(spec);
    const section = tableSections().find((s) => s.number === this.highlighted);
    this.root.dataset.highlightDrawn = "false";
    if (section && pose) {
      const corners = [[section.x[0], section.y[0]], [section.x[1], section.y[0]], [section.x[1], section.y[1]], [section.x[0], section.y[1]]]
        .map(([x, y]) => project(spec, pose, new Vector3(x, y, TABLE.topZ), w, hgt));
      if (corners.every((c) => c !== null)) {
        ctx.beginPath();
        corners.forEach((c, i) => (i ? ctx.lineTo(c![0], c![1]) : ctx.moveTo(c![0], c![1])));
        ctx.closePath();
        ctx.fillStyle = "rgba(54,196,107,0.35)";
        ctx.strokeStyle = "#1f9d4f";
        ctx.lineWidth = 3;
        ctx.fill();
        ctx.stroke();
        const cx = corners.reduce((a, c) => a + c![0], 0) / 4, cy = corners.reduce((a, c) => a + c![1], 0) / 4;
        ctx.fillStyle = "#0e5d2c";
        ctx.font = "bold 13px sans-serif";
        ctx.textAlign = "center";
        ctx.fillText("Place here", cx, cy);
        this.root.dataset.highlightDrawn = "true";
      }
    }
    if (this.clickMark && performance.now() - this.clickMark[2] < 1200) {
      ctx.beginPath();
      ctx.arc(this.clickMark[0], this.clickMark[1], 9, 0, Math.PI * 2);
      ctx.strokeStyle = this.mode === "assist" ? "#2e6fd8" : "#f0b429";
      ctx.lineWidth = 3;
      ctx.stroke();
    }
  }
}
