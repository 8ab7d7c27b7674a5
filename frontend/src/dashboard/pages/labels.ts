// Label curation: a study's free-text labels grouped onto canonical objects, with the API's suggestions
// (spelling: case, plurals, typos; clouds: records sitting in the same built model), accepted one by one or
// assigned in bulk (tick labels, then an object or a new one); per object its records and how much the
// labellers agree. Every label is crowd-written: shown as text only.

import { h } from "../../dom";
import type { Chart } from "../charts";
import { call, client, messageOf, type Schemas } from "../client";
import { table, withProgress } from "../forms";
import { errorLine, pct, studyPicker } from "./data-common";

type ObjectOut = Schemas["ObjectOut"];
type Suggestion = Schemas["LabelSuggestion"];
type LabelGroup = Schemas["LabelGroupOut"];
/** `agreement` null: none of its records is labelled */
type Agreement = Schemas["ObjectAgreementOut"];

type Target = { object_id: number } | { new_object_name: string };

const REASONS: Record<string, string> = { spelling: "spelling", clouds: "same model" };

export async function mount(root: HTMLElement, _args: string[]): Promise<() => void> {
  let studyId: number | null = null;
  let chart: Chart | null = null;
  let labels: LabelGroup[] = [];
  const ticked = new Set<string>();
  let objects: ObjectOut[] = [];

  const picker = await studyPicker((id) => {
    studyId = id;
    ticked.clear();
    void load();
  });
  studyId = picker.value;

  const status = h("div", { "data-testid": "labels-status", role: "status" });
  const groups = h("div", { "data-testid": "labels-groups" });
  const agreementHost = h("div", { "data-testid": "agreement" });
  const objectSelect = h("select", { "data-testid": "field-object_id", style: "display:inline-block;width:auto;max-width:16rem" }) as HTMLSelectElement;
  const newName = h("input", { type: "text", placeholder: "or a new object's name", "data-testid": "field-new_object_name", maxlength: "200",
    style: "display:inline-block;width:16rem;margin:0" }) as HTMLInputElement;
  const assignButton = h("button", { type: "button", class: "primary", "data-testid": "labels-assign" }, "Assign the ticked labels") as HTMLButtonElement;
  const acceptButton = h("button", { type: "button", "data-testid": "labels-accept-suggestions" }, "Accept the first suggestion of each ticked label") as HTMLButtonElement;
  const tickedCount = h("span", { class: "muted small", "data-testid": "labels-ticked" });

  function showTicked(): void {
    tickedCount.textContent = `${ticked.size} label${ticked.size === 1 ? "" : "s"} ticked`;
    assignButton.disabled = acceptButton.disabled = ticked.size === 0;
  }

  async function assign(rawLabels: string[], target: Target): Promise<void> {
    if (studyId === null) throw new Error("Pick a study first.");
    const out = await call(client.POST("/api/v1/studies/{study_id}/labels/assign", {
      params: { path: { study_id: studyId } }, body: { raw_labels: rawLabels, ...target } }));
    for (const label of rawLabels) ticked.delete(label);
    newName.value = "";
    await load();
    status.replaceChildren(h("span", { class: "ok small", "data-testid": "labels-assigned" },
      `${out.updated} record${out.updated === 1 ? "" : "s"} now map to `, h("span", { class: "crowd-text" }, out.object?.name ?? "the object"), "."));
  }

  function targetOf(s: Suggestion): Target {
    return s.object_id !== null ? { object_id: s.object_id } : { new_object_name: s.name };
  }

  function labelRow(g: LabelGroup, index: number): HTMLElement {
    const box = h("input", { type: "checkbox", "data-testid": `label-tick-${index}`, "aria-label": "tick" }) as HTMLInputElement;
    box.checked = ticked.has(g.raw_label);
    box.onchange = () => {
      if (box.checked) ticked.add(g.raw_label);
      else ticked.delete(g.raw_label);
      showTicked();
    };
    const suggestionCell = h("td", {});
    g.suggestions.forEach((s, i) => {
      const accept = h("button", { type: "button", class: "chip", "data-testid": `label-suggestion-${index}-${i}`, title: s.detail ?? "" },
        `→ `, s.name, ` (${REASONS[s.reason] ?? s.reason}${s.object_id === null ? ", new object" : ""})`) as HTMLButtonElement;
      accept.onclick = () => void withProgress(accept, "Assigning…", status, () => assign([g.raw_label], targetOf(s)));
      suggestionCell.append(accept, s.detail ? h("span", { class: "muted small" }, ` ${s.detail} `) : "", h("br"));
    });
    if (!g.suggestions.length) suggestionCell.append(h("span", { class: "muted small" }, "–"));
    return h("tr", { "data-testid": `labels-row-${index}`, "data-label": g.raw_label },
      h("td", {}, box), h("td", { class: "crowd-text", "data-testid": `label-text-${index}` }, g.raw_label),
      h("td", { class: "num" }, String(g.records)), suggestionCell);
  }

  function render(): void {
    const byObject = new Map<string, { name: string | null; rows: [LabelGroup, number][] }>();
    labels.forEach((g, i) => {
      const key = g.object_id === null ? "none" : String(g.object_id);
      const entry = byObject.get(key) ?? { name: g.object_id === null ? null : g.object_name ?? `#${g.object_id}`, rows: [] };
      entry.rows.push([g, i]);
      byObject.set(key, entry);
    });
    // unmapped labels first: they are what needs curating
    const ordered = [...byObject.entries()].sort(([a, x], [b, y]) =>
      a === "none" ? -1 : b === "none" ? 1 : (x.name ?? "").localeCompare(y.name ?? ""));
    const { root: t, body } = table("labels-table", ["", "label (participants' words)", "records", "suggestions (click to accept)"]);
    for (const [key, group] of ordered) {
      const all = h("input", { type: "checkbox", "aria-label": "tick the group", "data-testid": `label-group-tick-${key}` }) as HTMLInputElement;
      all.onchange = () => {
        for (const [g] of group.rows) (all.checked ? ticked.add(g.raw_label) : ticked.delete(g.raw_label));
        render();
      };
      const records = group.rows.reduce((n, [g]) => n + g.records, 0);
      body.append(h("tr", { class: "group-row", "data-testid": `labels-group-${key}` },
        h("th", {}, all), h("th", { colspan: "3" }, group.name === null ? "Not mapped to an object yet" : h("span", {}, "Object: ", h("span", { class: "crowd-text" }, group.name)),
          h("span", { class: "muted small" }, ` · ${group.rows.length} label${group.rows.length === 1 ? "" : "s"}, ${records} record${records === 1 ? "" : "s"}`))));
      for (const [g, i] of group.rows) body.append(labelRow(g, i));
    }
    groups.replaceChildren(labels.length ? t : h("p", { class: "muted", "data-testid": "labels-none" }, "This study has no labelled records yet."));
    showTicked();
  }

  async function loadAgreement(): Promise<void> {
    chart?.dispose();
    chart = null;
    if (studyId === null) return;
    try {
      const rows = await call(client.GET("/api/v1/studies/{study_id}/objects/agreement", { params: { path: { study_id: studyId } } }));
      const { root: t, body } = table("agreement-table", ["object", "records", "labels used", "agreement"]);
      for (const row of rows) body.append(h("tr", { "data-testid": `agreement-row-${row.object_id}` },
        h("td", { class: "crowd-text" }, row.name), h("td", { class: "num" }, String(row.records)),
        h("td", { class: "crowd-text" }, row.labels.map((l) => `${l.raw_label} ×${l.count}`).join(", ")),
        h("td", { class: "num" }, pct(row.agreement, 0))));
      const chartHost = h("div", {});
      agreementHost.replaceChildren(rows.length ? t : h("p", { class: "muted" }, "No record maps to an object yet."), chartHost);
      const charted = rows.filter((r): r is Agreement & { agreement: number } => r.agreement !== null);
      if (charted.length) {
        const { agreementChart } = await import("../charts");
        if (chartHost.isConnected) chart = agreementChart(chartHost, charted);
      }
    } catch (error) {
      agreementHost.replaceChildren(errorLine(messageOf(error)));
    }
  }

  async function load(): Promise<void> {
    if (studyId === null) {
      groups.replaceChildren(h("p", { class: "muted" }, "Pick a study."));
      return;
    }
    try {
      const [found, objs] = await Promise.all([
        call(client.GET("/api/v1/studies/{study_id}/labels", { params: { path: { study_id: studyId } } })),
        // only this study's objects: its labels map onto nothing else
        call(client.GET("/api/v1/objects", { params: { query: { study_id: studyId } } })) as Promise<ObjectOut[]>,
      ]);
      labels = found;
      objects = objs;
      const keep = objectSelect.value;
      objectSelect.replaceChildren(h("option", { value: "" }, "an existing object…"),
        ...objects.map((o) => h("option", { value: String(o.id) }, o.name)));
      objectSelect.value = objects.some((o) => String(o.id) === keep) ? keep : "";
      for (const label of [...ticked]) if (!labels.some((g) => g.raw_label === label)) ticked.delete(label);
      render();
    } catch (error) {
      groups.replaceChildren(errorLine(messageOf(error)));
    }
    await loadAgreement();
  }

  assignButton.onclick = () => void withProgress(assignButton, "Assigning…", status, async () => {
    const name = newName.value.trim();
    if (!ticked.size) throw new Error("Tick at least one label first.");
    if (!name && !objectSelect.value) throw new Error("object: pick an object or type a new object's name.");
    await assign([...ticked], name ? { new_object_name: name } : { object_id: Number(objectSelect.value) });
  });
  acceptButton.onclick = () => void withProgress(acceptButton, "Accepting…", status, async () => {
    if (!ticked.size) throw new Error("Tick at least one label first.");
    // one call per suggested target, so each label goes where its own first suggestion points
    const plans = new Map<string, { target: Target; labels: string[] }>();
    const without: string[] = [];
    for (const g of labels.filter((x) => ticked.has(x.raw_label))) {
      const s = g.suggestions[0];
      if (!s) {
        without.push(g.raw_label);
        continue;
      }
      const key = s.object_id !== null ? `id:${s.object_id}` : `new:${s.name.toLowerCase()}`;
      const plan = plans.get(key) ?? { target: targetOf(s), labels: [] };
      plan.labels.push(g.raw_label);
      plans.set(key, plan);
    }
    for (const plan of plans.values()) await assign(plan.labels, plan.target);
    if (without.length) status.append(h("p", { class: "muted small" }, `${without.length} ticked label(s) had no suggestion and were left as they are.`));
  });

  root.replaceChildren(h("section", { "data-testid": "page-labels" },
    h("h1", {}, "Label curation"),
    h("p", { class: "muted" }, "Participants name what they picked up in their own words. Map their labels onto canonical objects: models and recognition then treat them as one object."),
    h("div", { class: "row" }, picker.root),
    h("div", { class: "card sticky-actions" }, h("div", { class: "row" }, tickedCount, h("span", {}, "→"), objectSelect, newName, assignButton, acceptButton), status),
    groups,
    h("section", {}, h("h2", {}, "Objects and labellers' agreement"),
      h("p", { class: "muted small" }, "Agreement: the share of an object's records whose label (case and plurals aside) is the most common one."),
      agreementHost)));
  await load();
  return () => chart?.dispose();
}
