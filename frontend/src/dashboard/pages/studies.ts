// Studies: the researcher's own studies (and those they are a member of) with a form to create one.
// The form's fields are every RMS study setting; study.ts reuses them to edit a study.

import { h } from "../../dom";
import { call, client, type Schemas } from "../client";
import { Form, table, type FieldSpec, type FieldValue } from "../forms";

type Study = Schemas["StudyOut"];

/** "2026-12-15" for an ISO timestamp, in the browser's time zone. */
export function localDate(iso: string): string {
  const d = new Date(iso);
  return `${d.getFullYear()}-${String(d.getMonth() + 1).padStart(2, "0")}-${String(d.getDate()).padStart(2, "0")}`;
}

/** A date input's value as an ISO timestamp: the start or the end of that day in the browser's time zone. */
function dayBoundary(value: string, end: boolean): string | undefined {
  const m = /^(\d{4})-(\d{2})-(\d{2})$/.exec(value);
  if (!m) return undefined;
  const d = end ? new Date(+m[1], +m[2] - 1, +m[3], 23, 59, 59) : new Date(+m[1], +m[2] - 1, +m[3], 0, 0, 0);
  return d.toISOString();
}

export function studyFields(study?: Study): FieldSpec[] {
  const today = new Date();
  const inAMonth = new Date(today.getTime() + 30 * 86400_000);
  return [
    { name: "name", label: "Name", required: true, value: study?.name ?? "" },
    { name: "session_minutes", label: "Session length (minutes)", type: "number", min: "0", step: "1",
      value: study?.session_minutes ?? 20, hint: "0 = unlimited (on-the-fly sessions only, no slots)", aliases: ["session length"] },
    { name: "start_date", label: "First day", type: "date", value: localDate(study?.start_date ?? today.toISOString()), aliases: ["start date"] },
    { name: "end_date", label: "Last day", type: "date", value: localDate(study?.end_date ?? inAMonth.toISOString()), aliases: ["end date"] },
    { name: "description", label: "Description (participants read it)", type: "textarea", value: study?.description ?? "" },
    { name: "anonymous_allowed", label: "Guests without an account may take part", type: "checkbox", value: study?.anonymous_allowed ?? false },
    { name: "on_the_fly_allowed", label: "On-the-fly participation (join a queue, no booking)", type: "checkbox",
      value: study?.on_the_fly_allowed ?? false, aliases: ["on-the-fly"] },
    { name: "parallel_allowed", label: "Sessions on several robots at once", type: "checkbox", value: study?.parallel_allowed ?? false },
    { name: "repeatable", label: "A participant may take part more than once", type: "checkbox", value: study?.repeatable ?? false },
  ];
}

/** The form's values as the API's study body (unparseable numbers and dates are left for the API to name). */
export function studyBody(values: Record<string, FieldValue>): Schemas["StudyIn"] {
  const minutes = String(values.session_minutes).trim();
  return {
    name: String(values.name),
    description: String(values.description),
    start_date: dayBoundary(String(values.start_date), false) ?? String(values.start_date),
    end_date: dayBoundary(String(values.end_date), true) ?? String(values.end_date),
    session_minutes: (minutes === "" ? "" : Number(minutes)) as number,
    anonymous_allowed: Boolean(values.anonymous_allowed),
    on_the_fly_allowed: Boolean(values.on_the_fly_allowed),
    parallel_allowed: Boolean(values.parallel_allowed),
    repeatable: Boolean(values.repeatable),
  };
}

function dateRange(study: Study): string {
  const f = (iso: string) => new Date(iso).toLocaleDateString([], { dateStyle: "medium" });
  return `${f(study.start_date)} – ${f(study.end_date)}`;
}

export async function mount(root: HTMLElement): Promise<void> {
  const listBox = h("div", {}, h("p", { class: "muted" }, "Loading studies…"));
  const includePast = h("input", { type: "checkbox", "data-testid": "studies-include-past" }) as HTMLInputElement;
  includePast.style.width = "auto";
  includePast.style.display = "inline";

  async function refresh(): Promise<void> {
    const studies = await call(client.GET("/api/v1/studies", { params: { query: { include_past: includePast.checked } } }));
    if (studies.length === 0) {
      listBox.replaceChildren(h("p", { class: "muted", "data-testid": "studies-empty" }, "No studies yet: create the first one below."));
      return;
    }
    const t = table("studies-table", ["Study", "Dates", "Session", "Conditions", "Participation", ""]);
    for (const s of studies) {
      const ways = [s.on_the_fly_allowed ? "on the fly" : "", s.anonymous_allowed ? "guests" : "", s.parallel_allowed ? "parallel" : "",
        s.repeatable ? "repeatable" : ""].filter(Boolean).join(", ") || "booked slots";
      t.body.append(h("tr", { "data-testid": `studies-row-${s.id}` },
        h("td", {}, h("a", { href: `#/dash/study/${s.id}`, "data-testid": `open-study-${s.id}` }, s.name)),
        h("td", {}, dateRange(s)),
        h("td", {}, s.session_minutes ? `${s.session_minutes} min` : "unlimited"),
        h("td", {}, s.conditions.length ? s.conditions.map((c) => c.name).join(", ") : h("span", { class: "muted" }, "none yet")),
        h("td", {}, ways),
        h("td", {}, h("a", { href: `#/dash/study/${s.id}/schedule` }, "Schedule"))));
    }
    listBox.replaceChildren(t.root);
  }
  includePast.onchange = () => void refresh();

  const form = new Form("study-form", studyFields(), "Create study", async (values) => {
    const created = await call(client.POST("/api/v1/studies", { body: studyBody(values) }));
    location.hash = `#/dash/study/${created.id}/conditions`;
  }, "Creating…");

  root.replaceChildren(
    h("section", { "data-testid": "page-studies" },
      h("h1", {}, "Studies & scheduling"),
      h("p", { class: "muted" }, "Your studies and those you are a member of. Open one to add conditions, members and slots."),
      h("label", { class: "small" }, includePast, " Show studies that have ended"),
      listBox),
    h("section", { class: "card" },
      h("h2", {}, "New study"),
      h("p", { class: "muted small" }, "After creating it you add its conditions (interface × robot), then put slots on the calendar."),
      form.root));
  await refresh();
}
