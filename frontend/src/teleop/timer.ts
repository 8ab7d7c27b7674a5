// The visible session clock, with a warning two minutes before the end.

import { clock, h } from "../dom";

export const WARNING_SECONDS = 120;

export class SessionTimer {
  readonly root: HTMLElement;
  readonly warning: HTMLElement;
  private value: HTMLElement;
  private interval: number | undefined;
  private warned = false;

  constructor(private readonly endsAt: number | null, private readonly onTimeUp: () => void) {
    this.value = h("strong", { "data-testid": "timer-value" }, "–:––");
    this.root = h("div", { class: "timer", "data-testid": "timer" }, h("span", { class: "muted small" }, "Time left"), this.value);
    this.warning = h("div", { class: "banner warning", "data-testid": "time-warning", hidden: "", role: "status" },
      "Two minutes left: finish the object you are holding: label it and put it down.");
    this.tick();
    this.interval = window.setInterval(() => this.tick(), 500);
  }

  private tick(): void {
    if (this.endsAt === null) {
      this.value.textContent = "no limit";
      return;
    }
    const left = (this.endsAt - Date.now()) / 1000;
    this.value.textContent = clock(left);
    if (left <= WARNING_SECONDS && !this.warned) {
      this.warned = true;
      this.warning.hidden = false;
      this.root.classList.add("urgent");
      window.setTimeout(() => { this.warning.hidden = true; }, 15000);
    }
    if (left <= 0) {
      window.clearInterval(this.interval);
      this.onTimeUp();
    }
  }

  dispose(): void {
    window.clearInterval(this.interval);
  }
}
