// After a pickup: ask what the object is, in the participant's own words.

import { h } from "../dom";

export class LabelPrompt {
  readonly root: HTMLElement;
  private input: HTMLInputElement;
  private error: HTMLElement;
  private graspId: string | null = null;

  constructor(private readonly submit: (label: string, graspId: string) => Promise<void>) {
    this.input = h("input", { "data-testid": "label-input", placeholder: "e.g. a green apple", autocomplete: "off", maxlength: "80" }) as HTMLInputElement;
    this.error = h("p", { class: "error", "data-testid": "label-error", hidden: "" });
    const form = h("form", { class: "label-card" },
      h("h2", {}, "Great pickup! What is it?"),
      h("p", { class: "muted" }, "Tell us in your own words. Keep holding it: next you will put it down in the green section."),
      this.input, this.error,
      h("div", { class: "row" }, h("button", { type: "submit", class: "primary", "data-testid": "label-submit" }, "Save label"))) as HTMLFormElement;
    form.addEventListener("submit", (event) => {
      event.preventDefault();
      void this.send();
    });
    this.root = h("div", { class: "label-prompt", "data-testid": "label-prompt", hidden: "", role: "dialog", "aria-label": "Label the object" }, form);
  }

  ask(graspId: string): void {
    this.graspId = graspId;
    this.error.hidden = true;
    this.input.value = "";
    this.root.hidden = false;
    this.input.focus();
  }

  get open(): boolean {
    return !this.root.hidden;
  }

  hide(): void {
    this.root.hidden = true;
  }

  private async send(): Promise<void> {
    const label = this.input.value.trim();
    if (!label || !this.graspId) {
      this.error.hidden = false;
      this.error.textContent = "Please type a word or two first.";
      return;
    }
    try {
      await this.submit(label, this.graspId);
      this.hide();
    } catch (error) {
      this.error.hidden = false;
      this.error.textContent = `The label was not saved: ${(error as Error).message}. Please try again.`;
    }
  }
}
