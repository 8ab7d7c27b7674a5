// Keyboard shortcuts for everything on the teleoperation page. Steps are in the robot base's axes.

import { Vector3 } from "three";

export interface KeyActions {
  move(delta: Vector3): void;
  rotate(axis: Vector3, angle: number): void;
  gripper(open: boolean | "toggle"): void;
  selectArm(arm: "l" | "r"): void;
  head(pan: number, tilt: number): void;
  cycleCamera(): void;
}

const STEP_M = 0.01;
const STEP_DEG = 10;

export const SHORTCUTS: [string, string][] = [
  ["W / S", "gripper forward / back"],
  ["A / D", "gripper left / right"],
  ["R / F", "gripper up / down"],
  ["Q / E", "turn about the vertical"],
  ["T / G", "tilt (pitch)"],
  ["Z / X", "roll"],
  ["C / O / Space", "close / open / toggle the gripper"],
  ["1 / 2", "left / right arm"],
  ["Arrows", "turn the head"],
  ["V", "next camera"],
  ["Shift", "5× bigger steps"],
];

export function bindKeys(actions: KeyActions): () => void {
  const onKey = (event: KeyboardEvent) => {
    const target = event.target as HTMLElement | null;
    if (target && (target.tagName === "INPUT" || target.tagName === "TEXTAREA" || target.isContentEditable)) return;
    if (event.ctrlKey || event.metaKey || event.altKey) return;
    const scale = event.shiftKey ? 5 : 1;
    const m = STEP_M * scale;
    const a = (STEP_DEG * scale * Math.PI) / 180;
    const key = event.key.length === 1 ? event.key.toLowerCase() : event.key;
    const handlers: Record<string, () => void> = {
      w: () => actions.move(new Vector3(m, 0, 0)),
      s: () => actions.move(new Vector3(-m, 0, 0)),
      a: () => actions.move(new Vector3(0, m, 0)),
      d: () => actions.move(new Vector3(0, -m, 0)),
      r: () => actions.move(new Vector3(0, 0, m)),
      f: () => actions.move(new Vector3(0, 0, -m)),
      q: () => actions.rotate(new Vector3(0, 0, 1), a),
      e: () => actions.rotate(new Vector3(0, 0, 1), -a),
      t: () => actions.rotate(new Vector3(0, 1, 0), -a),
      g: () => actions.rotate(new Vector3(0, 1, 0), a),
      z: () => actions.rotate(new Vector3(1, 0, 0), a),
      x: () => actions.rotate(new Vector3(1, 0, 0), -a),
      c: () => actions.gripper(false),
      o: () => actions.gripper(true),
      " ": () => actions.gripper("toggle"),
      "1": () => actions.selectArm("l"),
      "2": () => actions.selectArm("r"),
      "!": () => actions.selectArm("l"),
      "@": () => actions.selectArm("r"),
      ArrowLeft: () => actions.head(0.1 * scale, 0),
      ArrowRight: () => actions.head(-0.1 * scale, 0),
      ArrowUp: () => actions.head(0, -0.1 * scale),
      ArrowDown: () => actions.head(0, 0.1 * scale),
      v: () => actions.cycleCamera(),
    };
    const handler = handlers[key];
    if (!handler) return;
    event.preventDefault();
    handler();
  };
  window.addEventListener("keydown", onKey);
  return () => window.removeEventListener("keydown", onKey);
}
