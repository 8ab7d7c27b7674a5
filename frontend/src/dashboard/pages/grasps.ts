// Grasp records: every pickup of the researcher's studies in a table the server pages, filtered by study,
// session, label, object, success and date; each row opens the record (cloud, gripper, forces).

import { h } from "../../dom";
import { call, client, messageOf, type Schemas } from "../client";
import { Pager, table } from "../forms";
import { currentStudyId, errorLine, listStudies, setCurrentStudyId, yesNo } from "./data-common";

type ObjectOut = Schemas["ObjectOut"];

const PAGE_SIZE = 25;


function field(label: string, control: HTMLElement): HTMLElement {
  return h("div", { class: "field" }, h("label", {}, label), control);
}

/** A date input's day as the start (or, with `end`, the end) of that day in the browser's time zone, ISO. */
function dayBound(day: string, end = false): string | null {
  if (!day) return null;
  const date = new Date(`${day}T00:00:00`);
  if (end) date.setDate(date.getDate() + 1);
  return date.toISOString();
}

export async function mount(root: HTMLElement, _args: string[]): Promise<() => void> {
  const [studies, objects] = await Promise.all([
    listStudies(),
    call(client.GET("/api/v1/objects")) as Promise<ObjectOut[]>,
  ]);
  const objectName = new Map(objects.map((o) => [o.id, o.name]));
  const studyName = new Map(studies.map((s) => [s.id, s.name]));

  const controls = {
    study_id: h("select", { "data-testid": "field-study_id" }, h("option", { value: "" }, "All my studies"),
      ...studies.map((s) => h("option", { value: String(s.id) }, `${s.name} (#${s.id})`))) as HTMLSelectElement,
    session_id: h("input", { type: "number", min: "1", "data-testid": "field-session_id", placeholder: "any" }) as HTMLInputElement,
    label: h("input", { type: "text", "data-testid": "field-label", placeholder: "any" }) as HTMLInputElement,
    object_id: h("select", { "data-testid": "field-object_id" }, h("option", { value: "" }, "any"),
      // each study has objects of its own, so the same name may come once per study
      ...objects.map((o) => h("option", { value: String(o.id) },
        o.study_id === null ? o.name : `${o.name} (${studyName.get(o.study_id) ?? `study ${o.study_id}`})`))) as HTMLSelectElement,
    success: h("select", { "data-testid": "field-success" }, h("option", { value: "" }, "any"),
      h("option", { value: "true" }, "picked up"), h("option", { value: "false" }, "failed")) as HTMLSelectElement,
    since: h("input", { type: "date", "data-testid": "field-since" }) as HTMLInputElement,
    until: h("input", { type: "date", "data-testid": "field-until" }) as HTMLInputElement,
  };
  const study = currentStudyId();
  if (study !== null && studyName.has(study)) controls.study_id.value = String(study);

  const status = h("div", { "data-testid": "grasps-status", role: "status" });
  const { root: tableEl, body } = table("grasps-table",
    ["#", "captured", "study", "session", "label (participant's words)", "object", "picked up", "placement", "points"]);
  const pager = new Pager("grasps-pager", PAGE_SIZE, () => void load());
  let request = 0;

  const id = (value: string): number | null => (value ? Number(value) : null);

  function filters() {
    return {
      study_id: id(controls.study_id.value),
      session_id: id(controls.session_id.value),
      label: controls.label.value.trim() || null,
      object_id: id(controls.object_id.value),
      success: controls.success.value ? controls.success.value === "true" : null,
      since: dayBound(controls.since.value),
      until: dayBound(controls.until.value, true),
    };
  }

  async function load(): Promise<void> {
    const mine = ++request;
    status.replaceChildren(h("span", { class: "muted small busy" }, "Loading records"));
    try {
      const page = await call(client.GET("/api/v1/grasps", { params: { query: { ...filters(), limit: PAGE_SIZE, offset: pager.offset } } }));
      if (mine !== request) return;
      body.replaceChildren(...page.items.map((g) => h("tr", { "data-testid": `grasps-row-${g.id}` },
        h("td", {}, h("a", { href: `#/dash/grasp/${g.id}`, "data-testid": `grasp-link-${g.id}` }, `#${g.id}`)),
        h("td", {}, new Date(g.captured_at).toLocaleString()),
        h("td", {}, g.study_id === null ? "–" : studyName.get(g.study_id) ?? `#${g.study_id}`),
        h("td", {}, g.session_id === null ? "–" : `#${g.session_id}`),
        h("td", { class: "crowd-text" }, g.raw_label ?? "(none)"),
        h("td", {}, g.object_id === null ? "–" : objectName.get(g.object_id) ?? `#${g.object_id}`),
        h("td", {}, yesNo(g.success)),
        h("td", {}, g.placement_section === null ? "–" : `section ${g.placement_section}${g.placement_hit ? " (hit)" : ""}`),
        h("td", { class: "num" }, String(g.cloud_points)))));
      if (!page.items.length) body.append(h("tr", {}, h("td", { colspan: "9", class: "muted" }, "No records match these filters.")));
      pager.update(page.total, page.items.length);
      status.replaceChildren(h("span", { class: "muted small", "data-testid": "grasps-total" }, `${page.total} record${page.total === 1 ? "" : "s"}`));
    } catch (error) {
      if (mine === request) status.replaceChildren(errorLine(messageOf(error)));
    }
  }

  const apply = (): void => {
    pager.offset = 0;
    setCurrentStudyId(controls.study_id.value ? Number(controls.study_id.value) : null);
    void load();
  };
  for (const control of Object.values(controls)) control.addEventListener("change", apply);
  let typing = 0;
  controls.label.addEventListener("input", () => {
    window.clearTimeout(typing);
    typing = window.setTimeout(apply, 350);
  });

  root.replaceChildren(h("section", { "data-testid": "page-grasps" },
    h("h1", {}, "Grasp records"),
    h("p", { class: "muted" }, "Every pickup of your studies, newest first. Open one to see its point cloud with the gripper, the finger forces and the label."),
    h("div", { class: "filters dash-form", "data-testid": "grasps-filters" },
      field("Study", controls.study_id), field("Session", controls.session_id),
      field("Label (whole, any case)", controls.label), field("Object", controls.object_id),
      field("Pickup", controls.success), field("From", controls.since), field("To", controls.until)),
    status, tableEl, pager.root));
  await load();
  return () => {
    request += 1;
    window.clearTimeout(typing);
  };
}
