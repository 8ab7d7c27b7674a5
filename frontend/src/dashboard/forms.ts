// Forms, progress and paging for the dashboard pages. Every field has `field-<name>` and an error slot
// `error-<name>` next to it; a refused submit puts the API's message beside the field it names and keeps
// everything that was typed.

import { h } from "../dom";
import { DashboardApiError, messageOf } from "./client";

export type FieldValue = string | boolean;

export interface FieldSpec {
  name: string;
  label: string;
  type?: "text" | "number" | "date" | "time" | "email" | "url" | "password" | "checkbox" | "textarea" | "select" | "checkboxes";
  /** for "checkboxes": the checked options' values */
  value?: FieldValue | number | null | string[];
  options?: [value: string, label: string][];
  hint?: string;
  required?: boolean;
  min?: string;
  max?: string;
  step?: string;
  placeholder?: string;
  /** other spellings the API may use for this field in a sentence (e.g. "start date") */
  aliases?: string[];
}

type Control = HTMLInputElement | HTMLTextAreaElement | HTMLSelectElement | CheckboxGroup;

/** Several checkboxes that act as one field (its value: the checked options' values, comma-separated). */
class CheckboxGroup {
  readonly root: HTMLElement;
  private boxes: HTMLInputElement[] = [];
  constructor(name: string, options: [string, string][], checked: string[]) {
    this.root = h("div", { class: "checkbox-group", "data-testid": `field-${name}`, role: "group" });
    for (const [value, label] of options) {
      const box = h("input", { type: "checkbox", value, "data-testid": `field-${name}-${value}` }) as HTMLInputElement;
      box.checked = checked.includes(value);
      this.boxes.push(box);
      this.root.append(h("label", {}, box, " ", label));
    }
  }
  get value(): string {
    return this.boxes.filter((b) => b.checked).map((b) => b.value).join(",");
  }
  set value(v: string) {
    const on = v.split(",");
    for (const b of this.boxes) b.checked = on.includes(b.value);
  }
  focus(): void {
    this.boxes[0]?.focus();
  }
  setAttribute(name: string, value: string): void {
    this.root.setAttribute(name, value);
  }
  removeAttribute(name: string): void {
    this.root.removeAttribute(name);
  }
  addEventListener(type: string, listener: () => void): void {
    this.root.addEventListener(type === "input" ? "change" : type, listener);
  }
}

export class Form {
  readonly root: HTMLFormElement;
  private controls = new Map<string, Control>();
  private errors = new Map<string, HTMLElement>();
  private specs: FieldSpec[];
  private status: HTMLElement;
  private submitButton: HTMLButtonElement;

  constructor(
    testid: string,
    fields: FieldSpec[],
    submitLabel: string,
    private readonly onSubmit: (values: Record<string, FieldValue>) => Promise<void>,
    private readonly busyLabel = "Saving…",
  ) {
    this.specs = fields;
    this.root = h("form", { class: "dash-form", "data-testid": testid, novalidate: "" }) as HTMLFormElement;
    for (const spec of fields) this.root.append(this.fieldRow(spec));
    this.status = h("div", { class: "form-status", "data-testid": `${testid}-status`, role: "status" });
    this.submitButton = h("button", { type: "submit", class: "primary", "data-testid": `${testid}-submit` }, submitLabel) as HTMLButtonElement;
    this.root.append(h("div", { class: "row" }, this.submitButton), this.status);
    this.root.addEventListener("submit", (event) => {
      event.preventDefault();
      void this.submit();
    });
  }

  private fieldRow(spec: FieldSpec): HTMLElement {
    const type = spec.type ?? "text";
    const attrs: Record<string, string> = { name: spec.name, "data-testid": `field-${spec.name}`, id: `f-${spec.name}-${Math.random().toString(36).slice(2, 8)}` };
    if (spec.required) attrs.required = "";
    if (spec.min !== undefined) attrs.min = spec.min;
    if (spec.max !== undefined) attrs.max = spec.max;
    if (spec.step !== undefined) attrs.step = spec.step;
    if (spec.placeholder) attrs.placeholder = spec.placeholder;
    let control: Control;
    if (type === "checkboxes") {
      control = new CheckboxGroup(spec.name, spec.options ?? [], Array.isArray(spec.value) ? spec.value : []);
    } else if (type === "textarea") {
      control = h("textarea", { rows: "3", ...attrs }) as HTMLTextAreaElement;
      control.value = spec.value == null ? "" : String(spec.value);
    } else if (type === "select") {
      control = h("select", attrs, ...(spec.options ?? []).map(([value, label]) => h("option", { value }, label))) as HTMLSelectElement;
      if (spec.value != null) control.value = String(spec.value);
    } else {
      control = h("input", { type, ...attrs }) as HTMLInputElement;
      if (type === "checkbox") (control as HTMLInputElement).checked = Boolean(spec.value);
      else control.value = spec.value == null ? "" : String(spec.value);
    }
    const error = h("span", { class: "field-error", "data-testid": `error-${spec.name}`, role: "alert", hidden: "" });
    this.controls.set(spec.name, control);
    this.errors.set(spec.name, error);
    control.addEventListener("input", () => { error.hidden = true; control.removeAttribute("aria-invalid"); });
    const hint = spec.hint ? h("span", { class: "muted small" }, spec.hint) : null;
    if (control instanceof CheckboxGroup) {
      return h("div", { class: "field wide" }, h("span", { class: "field-label" }, spec.label), control.root, hint, error);
    }
    if (type === "checkbox") {
      return h("div", { class: "field checkbox" }, h("label", { for: attrs.id }, control, " ", spec.label), hint, error);
    }
    return h("div", { class: type === "textarea" ? "field wide" : "field" }, h("label", { for: attrs.id }, spec.label), control, hint, error);
  }

  values(): Record<string, FieldValue> {
    const out: Record<string, FieldValue> = {};
    for (const [name, control] of this.controls) {
      out[name] = control instanceof HTMLInputElement && control.type === "checkbox" ? control.checked : control.value;
    }
    return out;
  }

  control(name: string): Control | undefined {
    return this.controls.get(name);
  }

  setValue(name: string, value: FieldValue): void {
    const control = this.controls.get(name);
    if (!control) return;
    if (control instanceof HTMLInputElement && control.type === "checkbox") control.checked = Boolean(value);
    else control.value = String(value);
  }

  clearErrors(): void {
    for (const [name, error] of this.errors) {
      error.hidden = true;
      error.textContent = "";
      this.controls.get(name)?.removeAttribute("aria-invalid");
    }
    this.status.replaceChildren();
  }

  /** Put each message next to its field; what names no field goes under the form. Typed values stay. */
  showError(error: unknown): void {
    this.clearErrors();
    const placed = new Set<string>();
    const put = (name: string, message: string) => {
      const slot = this.errors.get(name);
      if (!slot) return false;
      slot.textContent = message;
      slot.hidden = false;
      this.controls.get(name)?.setAttribute("aria-invalid", "true");
      placed.add(name);
      return true;
    };
    const message = messageOf(error);
    if (error instanceof DashboardApiError) {
      for (const [name, text] of Object.entries(error.fields)) put(name, text);
      // other 4xx name the field in words ("end date is before the start date")
      if (placed.size === 0) {
        const named = this.fieldNamedIn(message);
        if (named) put(named, message);
      }
    }
    const leftover = error instanceof DashboardApiError
      ? Object.entries(error.fields).filter(([name]) => !placed.has(name)).map(([name, text]) => `${name.replace(/_/g, " ")}: ${text}`)
      : [];
    if (placed.size === 0) {
      this.status.replaceChildren(h("p", { class: "error", "data-testid": "form-error" }, message));
    } else {
      const first = this.controls.get([...placed][0]);
      first?.focus();
      this.status.replaceChildren(h("p", { class: "error", "data-testid": "form-error" },
        leftover.length ? `Not saved: ${leftover.join("; ")}` : "Not saved: see the message next to the field."));
    }
  }

  /** The field a sentence names: its name, its name in words, its label or an alias; the first one the sentence
   * mentions wins ("end_date must be after start_date" is about end_date). */
  private fieldNamedIn(message: string): string | null {
    const text = message.toLowerCase();
    let best: { name: string; at: number; length: number } | null = null;
    for (const spec of this.specs) {
      const spellings = [spec.name, spec.name.replace(/_/g, " "), spec.label.toLowerCase(), ...(spec.aliases ?? [])];
      for (const s of spellings) {
        const word = s.toLowerCase();
        const at = word ? text.indexOf(word) : -1;
        if (at < 0) continue;
        if (!best || at < best.at || (at === best.at && word.length > best.length)) best = { name: spec.name, at, length: word.length };
      }
    }
    return best?.name ?? null;
  }

  say(text: string, kind: "good" | "muted" = "good"): void {
    this.status.replaceChildren(h("p", { class: kind, "data-testid": "form-ok" }, text));
  }

  async submit(): Promise<void> {
    this.clearErrors();
    const label = this.submitButton.textContent ?? "";
    this.submitButton.disabled = true;
    this.submitButton.textContent = this.busyLabel;
    this.root.setAttribute("aria-busy", "true");
    try {
      await this.onSubmit(this.values());
    } catch (error) {
      this.showError(error);
    } finally {
      this.submitButton.disabled = false;
      this.submitButton.textContent = label;
      this.root.removeAttribute("aria-busy");
    }
  }
}

/** Run an action from a button: disabled with a busy label meanwhile, the error shown in `status`. */
export async function withProgress<T>(buttonEl: HTMLButtonElement, busyLabel: string, status: HTMLElement | null,
  action: () => Promise<T>): Promise<T | undefined> {
  const label = buttonEl.textContent ?? "";
  buttonEl.disabled = true;
  buttonEl.textContent = busyLabel;
  buttonEl.setAttribute("aria-busy", "true");
  status?.replaceChildren();
  try {
    return await action();
  } catch (error) {
    status?.replaceChildren(h("p", { class: "error", "data-testid": "action-error", role: "alert" }, messageOf(error)));
    return undefined;
  } finally {
    buttonEl.disabled = false;
    buttonEl.textContent = label;
    buttonEl.removeAttribute("aria-busy");
  }
}

/** Previous / next over a list the server pages (`limit`, `offset`, `total`). */
export class Pager {
  readonly root: HTMLElement;
  offset = 0;
  private info = h("span", { class: "muted small", "data-testid": "pager-info" });
  private prev: HTMLButtonElement;
  private next: HTMLButtonElement;

  constructor(testid: string, readonly limit: number, private readonly onPage: (offset: number) => void) {
    this.prev = h("button", { type: "button", "data-testid": `${testid}-prev` }, "‹ Previous") as HTMLButtonElement;
    this.next = h("button", { type: "button", "data-testid": `${testid}-next` }, "Next ›") as HTMLButtonElement;
    this.prev.onclick = () => this.go(Math.max(0, this.offset - this.limit));
    this.next.onclick = () => this.go(this.offset + this.limit);
    this.root = h("div", { class: "row pager", "data-testid": testid }, this.prev, this.info, this.next);
  }

  private go(offset: number): void {
    this.offset = offset;
    this.onPage(offset);
  }

  update(total: number, shown: number): void {
    this.info.textContent = total === 0 ? "Nothing yet" : `${this.offset + 1}–${this.offset + shown} of ${total}`;
    this.prev.disabled = this.offset === 0;
    this.next.disabled = this.offset + shown >= total;
  }
}

/** A table with a header row; rows are appended by the caller. */
export function table(testid: string, headers: string[]): { root: HTMLElement; body: HTMLElement } {
  const body = h("tbody");
  const root = h("table", { class: "dash-table", "data-testid": testid },
    h("thead", {}, h("tr", {}, ...headers.map((title) => h("th", {}, title)))), body);
  return { root, body };
}

/** Save a Blob under a file name (the browser's download). */
export function saveBlob(blob: Blob, filename: string): void {
  const url = URL.createObjectURL(blob);
  const a = h("a", { href: url, download: filename }) as HTMLAnchorElement;
  document.body.append(a);
  a.click();
  a.remove();
  window.setTimeout(() => URL.revokeObjectURL(url), 10_000);
}
