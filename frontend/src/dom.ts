// Tiny DOM helpers shared by every page.

import { ApiError } from "./api";

type Child = Node | string | null | undefined | false;

/** Create an element with attributes and children; falsy children are skipped. */
export function h(tag: string, attrs: Record<string, string> = {}, ...children: Child[]): HTMLElement {
  const el = document.createElement(tag);
  for (const [key, value] of Object.entries(attrs)) el.setAttribute(key, value);
  for (const child of children) if (child) el.append(child);
  return el;
}

export function button(label: string, testid: string, onClick: () => void, cls = ""): HTMLButtonElement {
  const el = h("button", { type: "button", "data-testid": testid, ...(cls ? { class: cls } : {}) }, label) as HTMLButtonElement;
  el.addEventListener("click", onClick);
  return el;
}

export function when(iso: string): string {
  return new Date(iso).toLocaleString([], { dateStyle: "medium", timeStyle: "short" });
}

export function roughMinutes(seconds: number): string {
  if (seconds < 60) return "less than a minute";
  const m = Math.round(seconds / 60);
  return m === 1 ? "about a minute" : `about ${m} minutes`;
}

export function clock(seconds: number): string {
  const s = Math.max(0, Math.floor(seconds));
  return `${Math.floor(s / 60)}:${String(s % 60).padStart(2, "0")}`;
}

export function errorMessage(error: unknown): string {
  return error instanceof ApiError ? error.message : "Something went wrong. Check your connection and try again.";
}

export function errorBox(error: unknown): HTMLElement {
  return h("p", { class: "error", role: "alert", "data-testid": "error" }, errorMessage(error));
}
