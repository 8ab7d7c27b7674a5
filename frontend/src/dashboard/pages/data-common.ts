// What the data pages (records, labels, merges, models, evaluations, recognition) share: the study they work
// on, a job's live progress bar, and small formatting helpers.

import { h } from "../../dom";
import { call, client, DashboardApiError, detailToFields, type Schemas } from "../client";
import type { FrameHint } from "../viewer/cloud-viewer";

export type Job = Schemas["JobOut"];
export type StudyOut = Schemas["StudyOut"];

/** POST a multipart form (a file upload); a 4xx throws DashboardApiError with the API's detail, as `call` does. */
export async function postForm<T>(path: string, form: FormData): Promise<T> {
  let response: Response;
  try {
    response = await fetch(path, { method: "POST", body: form, credentials: "same-origin" });
  } catch {
    throw new DashboardApiError(0, "The server could not be reached. Check your connection and try again.");
  }
  const text = await response.text();
  let data: unknown = null;
  try {
    data = text ? JSON.parse(text) : null;
  } catch {
    data = { detail: `${response.status} ${response.statusText}` };
  }
  if (!response.ok) {
    if (response.status === 401) location.hash = "#/login";
    const detail = (data as { detail?: unknown } | null)?.detail ?? response.statusText;
    const { message, fields } = detailToFields(detail);
    throw new DashboardApiError(response.status, message, fields, detail);
  }
  return data as T;
}

/** The frame a record's cloud is in: a robot's uploads are in its base frame (z up, as the API requires);
 * an imported cloud may be in any frame, so the viewer judges it. */
export async function frameOfRecord(id: number | string): Promise<FrameHint> {
  try {
    const grasp = await call(client.GET("/api/v1/grasps/{grasp_id}", { params: { path: { grasp_id: Number(id) } } }));
    return grasp.source === "import" ? "auto" : "z-up";
  } catch {
    return "auto";
  }
}

const STUDY_KEY = "crowdgrasp.dash.study";

/** The study the data pages work on (remembered across pages); null = every study the researcher sees. */
export function currentStudyId(): number | null {
  const stored = Number(localStorage.getItem(STUDY_KEY));
  return Number.isInteger(stored) && stored > 0 ? stored : null;
}

export function setCurrentStudyId(id: number | null): void {
  if (id === null) localStorage.removeItem(STUDY_KEY);
  else localStorage.setItem(STUDY_KEY, String(id));
}

export async function listStudies(): Promise<StudyOut[]> {
  return call(client.GET("/api/v1/studies", { params: { query: { include_past: true } } }));
}

/** A study picker: `allLabel` offers "every study" (null); without it the first study is chosen when none is. */
export async function studyPicker(onChange: (id: number | null) => void, allLabel?: string): Promise<{ root: HTMLElement; value: number | null; studies: StudyOut[] }> {
  const studies = await listStudies();
  const select = h("select", { "data-testid": "field-study_id", name: "study_id" }) as HTMLSelectElement;
  if (allLabel) select.append(h("option", { value: "" }, allLabel));
  for (const study of studies) select.append(h("option", { value: String(study.id) }, `${study.name} (#${study.id})`));
  let value = currentStudyId();
  if (value !== null && !studies.some((s) => s.id === value)) value = null;
  if (value === null && !allLabel && studies.length) value = studies[0].id;
  select.value = value === null ? "" : String(value);
  select.onchange = () => {
    const id = select.value ? Number(select.value) : null;
    setCurrentStudyId(id);
    onChange(id);
  };
  const root = h("label", { class: "study-picker" }, "Study ", select);
  if (!studies.length) root.append(h("span", { class: "muted small" }, " no study yet: create one under Studies & scheduling"));
  return { root, value, studies };
}

/** A job's progress bar, polled from `GET /jobs/{id}` until it finishes. */
export class JobProgress {
  readonly root: HTMLElement;
  private bar = h("div", { style: "width:0%" });
  private text = h("span", { class: "small", "data-testid": "" });
  private timer = 0;
  private stopped = false;

  constructor(readonly testid: string) {
    this.text.dataset.testid = `${testid}-message`;
    const track = h("div", { class: "progress", role: "progressbar", "aria-valuemin": "0", "aria-valuemax": "100", "data-testid": `${testid}-bar` }, this.bar);
    this.root = h("div", { class: "job-progress", "data-testid": testid }, track, this.text);
  }

  private show(job: Job): void {
    const pct = Math.round(Math.max(0, Math.min(1, job.progress)) * 100);
    this.bar.style.width = `${job.status === "succeeded" ? 100 : pct}%`;
    this.root.querySelector(".progress")?.setAttribute("aria-valuenow", String(pct));
    this.root.dataset.status = job.status;
    this.root.dataset.progress = String(pct);
    const what = job.status === "failed" ? `Failed: ${job.error ?? job.message}` : job.message || job.status;
    this.text.textContent = `${job.status === "succeeded" ? "Done" : `${pct}%`} · ${what}`;
  }

  /** Poll until the job succeeds or fails; resolves with its last state (throws if the page is left). */
  follow(job: Job, intervalMs = 600): Promise<Job> {
    this.show(job);
    return new Promise((resolve, reject) => {
      const tick = async (): Promise<void> => {
        if (this.stopped) return reject(new Error("left the page"));
        try {
          const now = await call(client.GET("/api/v1/jobs/{job_id}", { params: { path: { job_id: job.id } } }));
          this.show(now);
          if (now.status === "succeeded" || now.status === "failed") return resolve(now);
        } catch (error) {
          if (error instanceof DashboardApiError && error.status >= 400 && error.status < 500) return reject(error);
          // a network hiccup: keep polling
        }
        this.timer = window.setTimeout(() => void tick(), intervalMs);
      };
      this.timer = window.setTimeout(() => void tick(), intervalMs);
    });
  }

  stop(): void {
    this.stopped = true;
    window.clearTimeout(this.timer);
  }
}

export function pct(value: unknown, digits = 1): string {
  return typeof value === "number" && Number.isFinite(value) ? `${(value * 100).toFixed(digits)}%` : "–";
}

export function num(value: unknown, digits = 3): string {
  return typeof value === "number" && Number.isFinite(value) ? value.toFixed(digits) : "–";
}

export function yesNo(value: boolean | null | undefined): string {
  return value === null || value === undefined ? "–" : value ? "yes" : "no";
}

/** An inline error line for a page part. */
export function errorLine(message: string, testid = "error"): HTMLElement {
  return h("p", { class: "error", role: "alert", "data-testid": testid }, message);
}

/** A definition list of `[term, value]`; values are text (crowd-written ones included). */
export function facts(testid: string, rows: [string, string | Node][]): HTMLElement {
  const dl = h("dl", { class: "facts", "data-testid": testid, style: "display:grid;grid-template-columns:max-content 1fr;gap:0.35rem 1rem;margin:0" });
  for (const [term, value] of rows) dl.append(h("dt", {}, term), h("dd", {}, value));
  return dl;
}

/** A checkbox with its text on one line (the participant pages' labels are blocks over full-width inputs). */
export function checkboxLabel(input: HTMLInputElement, text: string): HTMLElement {
  input.style.cssText = "display:inline-block;width:auto;margin:0 0.4rem 0 0";
  return h("label", { style: "display:flex;align-items:center;font-weight:500;margin:0.4rem 0" }, input, text);
}

/** A small input inside a row of controls, with its label beside it. */
export function inlineField(label: string, control: HTMLElement, width = "7rem"): HTMLElement {
  control.style.cssText += `;display:inline-block;width:${width};margin:0 0 0 0.3rem`;
  return h("label", { style: "display:flex;align-items:center;margin:0.4rem 0.6rem 0.4rem 0" }, label, control);
}

/** Background of the highlighted row of a table (the best grasp, the recognised model, the active tree). */
export const HIGHLIGHT_ROW = "background:#e6f6ec";
