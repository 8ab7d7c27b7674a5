// Score (A) and encouraging feedback (B), as in the paper's Fig. 2: the score comes from the backend's
// session record, the feedback from what the robot reports.

import { h } from "../dom";

export type Step = "approach" | "grip" | "lift" | "label" | "place";

const STEPS: [Step, string][] = [
  ["approach", "Bring a gripper above an object"],
  ["grip", "Lower it and close the gripper (C)"],
  ["lift", "Lift the object a little (R)"],
  ["label", "Say what it is"],
  ["place", "Put it down in the green section (O)"],
];

export class ScoreBoard {
  readonly score: HTMLElement;
  readonly feedback: HTMLElement;
  readonly steps: HTMLElement;
  private value: HTMLElement;
  private delta: HTMLElement;
  private current = 0;
  private known = false;

  constructor() {
    this.value = h("strong", { "data-testid": "score-value" }, "0");
    this.delta = h("span", { class: "score-delta", "data-testid": "score-delta" });
    this.score = h("div", { class: "score", "data-testid": "score" }, h("span", { class: "muted small" }, "Score"), this.value, this.delta);
    this.feedback = h("div", { class: "feedback", "data-testid": "feedback", role: "status", "aria-live": "polite" },
      "Welcome! Click an object in the camera picture to bring the gripper above it.");
    this.steps = h("ol", { class: "steps", "data-testid": "steps" }, ...STEPS.map(([id, text]) => h("li", { "data-step": id }, text)));
    this.setStep("approach");
  }

  setScore(score: number): void {
    if (this.known && score > this.current) {
      this.delta.textContent = `+${score - this.current}`;
      this.delta.classList.remove("pop");
      void this.delta.offsetWidth;  // restart the animation
      this.delta.classList.add("pop");
    }
    this.known = true;
    this.current = score;
    this.value.textContent = String(score);
  }

  say(text: string, tone: "info" | "good" | "bad" = "info"): void {
    this.feedback.textContent = text;
    this.feedback.className = `feedback ${tone}`;
  }

  setStep(step: Step): void {
    for (const li of Array.from(this.steps.children) as HTMLElement[]) {
      const index = STEPS.findIndex(([id]) => id === li.dataset.step);
      const active = STEPS.findIndex(([id]) => id === step);
      li.className = index < active ? "done" : index === active ? "active" : "";
    }
    this.steps.dataset.step = step;
  }
}
