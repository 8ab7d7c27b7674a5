// The study report: one study in figures, from its sessions to its recognition accuracy
// (`GET /studies/{id}/report`). `#/dash/report/<study id>`; without an id, the study the data pages work on.
// Object names and labels are crowd-written: they are set as text, and the charts escape them.

import { h, when } from "../../dom";
import { confusionChart, objectAgreementChart, ratesChart, type Chart } from "../charts";
import { call, client, messageOf, type Schemas } from "../client";
import { table } from "../forms";
import { errorLine, num, pct, setCurrentStudyId, studyPicker } from "./data-common";

type Report = Schemas["StudyReportOut"];

/** One headline figure: a big value, what it is, and a line of detail. */
function tile(testid: string, title: string, value: string, detail: string): HTMLElement {
  return h("div", { class: "card report-tile", "data-testid": `report-${testid}` },
    h("span", { class: "muted small" }, title),
    h("strong", { class: "report-value", "data-testid": `report-${testid}-value` }, value),
    h("span", { class: "muted small" }, detail));
}

function plural(n: number, one: string, many = `${one}s`): string {
  return `${n} ${n === 1 ? one : many}`;
}

function headline(r: Report): HTMLElement {
  const s = r.sessions;
  const g = r.grasps;
  const l = r.labels;
  const e = r.evaluation;
  return h("div", { class: "report-tiles", "data-testid": "report-headline" },
    tile("participants", "Participants", String(r.participants), "with at least one session"),
    tile("sessions", "Sessions", String(s.total),
      `${s.completed} completed · ${s.ended_early} ended early · ${s.running} running`),
    tile("hours", "Session hours", num(s.hours, 2), "from each session's start to its end"),
    tile("grasps", "Grasp records", String(g.total), `${g.in_sessions} in sessions · ${g.successes} picked up`),
    tile("per-hour", "Grasps per hour", num(g.per_hour, 1), "records in sessions per session hour"),
    tile("success", "Grasp success rate", pct(g.success_rate), `${g.successes} of ${plural(g.total, "record")}`),
    tile("placement", "Placement hits", pct(g.placement_hit_rate), `${g.placement_hits} of ${plural(g.placement_attempts, "placement")}`),
    tile("agreement", "Label agreement", `${pct(l.agreement_before)} → ${pct(l.agreement_after)}`,
      "before → after curation"),
    tile("models-per-object", "Models per object", num(r.models_per_object, 2), `${plural(r.models, "active model")}`),
    tile("accuracy", "Recognition accuracy", e && !e.no_accuracy_reason ? `${pct(e.accuracy_mean)} ± ${pct(e.accuracy_std)}` : "–",
      !e ? "no evaluation yet" : e.no_accuracy_reason ? `none from evaluation #${e.job_id}: see why under Recognition`
        : `evaluation #${e.job_id}, ${plural(e.iterations, "iteration")}`));
}

function sessionsTable(r: Report): HTMLElement {
  const s = r.sessions;
  const { root, body } = table("report-sessions-table", ["Sessions", "Count", "Share"]);
  for (const [name, n] of [["completed", s.completed], ["ended early", s.ended_early], ["running", s.running], ["all", s.total]] as [string, number][]) {
    body.append(h("tr", { "data-testid": `report-sessions-${name.replace(" ", "-")}` },
      h("th", {}, name), h("td", { class: "num" }, String(n)), h("td", { class: "num" }, pct(s.total ? n / s.total : null))));
  }
  return root;
}

function labelsFacts(r: Report): HTMLElement {
  const l = r.labels;
  const { root, body } = table("report-labels-table", ["Labels", "Value"]);
  const rows: [string, string][] = [
    ["labelled records", String(l.labelled_records)], ["unlabelled records", String(l.unlabelled_records)],
    ["distinct labels as typed", String(l.distinct_raw_labels)], ["canonical objects", String(l.objects)],
    ["labelled records on an object", String(l.labelled_records_on_objects)],
    ["agreement before curation (raw text)", pct(l.agreement_before)], ["agreement after curation", pct(l.agreement_after)],
  ];
  for (const [name, value] of rows) body.append(h("tr", {}, h("th", {}, name), h("td", { class: "num" }, value)));
  return root;
}

function objectsTable(r: Report): HTMLElement {
  const { root, body } = table("report-objects-table",
    ["Object", "Records", "Labelled", "Distinct labels", "Most used label", "Models", "Agreement before", "Agreement after"]);
  r.objects.forEach((o, i) => body.append(h("tr", { "data-testid": `report-objects-row-${i}`, "data-object-id": String(o.object_id) },
    h("td", { class: "crowd-text" }, o.name), h("td", { class: "num" }, String(o.records)),
    h("td", { class: "num" }, String(o.labelled_records)), h("td", { class: "num" }, String(o.distinct_labels)),
    h("td", { class: "crowd-text" }, o.top_label ?? "–"), h("td", { class: "num" }, String(o.models)),
    h("td", { class: "num" }, pct(o.agreement_before)), h("td", { class: "num" }, pct(o.agreement)))));
  if (!r.objects.length) body.append(h("tr", {}, h("td", { colspan: "8", class: "muted" },
    "No record is mapped onto an object yet: group the labels under Labels.")));
  return root;
}

function confusionTable(e: NonNullable<Report["evaluation"]>): HTMLElement {
  const { root, body } = table("report-confusion-table", ["actual \\ recognised as", ...e.confusion.predicted]);
  e.confusion.matrix.forEach((row, i) => body.append(h("tr", { "data-testid": `report-confusion-row-${i}` },
    h("th", { class: "crowd-text" }, e.confusion.labels[i] ?? ""), ...row.map((n) => h("td", { class: "num" }, String(n))))));
  return root;
}

/** The latest evaluation in words: its accuracy, or why it has none; and the objects it left out. */
function evaluationFacts(e: Report["evaluation"]): HTMLElement[] {
  if (!e) {
    return [h("p", { class: "muted", "data-testid": "report-evaluation" }, "No evaluation of this study has finished yet: run one under ",
      h("a", { href: "#/dash/evaluations" }, "Evaluation"), ".")];
  }
  const link = h("a", { href: `#/dash/evaluations/${e.job_id}` }, `evaluation #${e.job_id}`);
  const out: HTMLElement[] = [e.no_accuracy_reason
    ? h("p", { class: "report-notice", "data-testid": "report-evaluation", role: "note" }, "No recognition accuracy. ",
      h("span", { "data-testid": "report-evaluation-reason" }, e.no_accuracy_reason), " (", link, ").")
    : h("p", { "data-testid": "report-evaluation" }, "Accuracy ",
      h("strong", {}, `${pct(e.accuracy_mean)} ± ${pct(e.accuracy_std)}`),
      ` over ${plural(e.iterations, "iteration")}${e.test_views !== null && e.test_views !== undefined ? ` and ${plural(e.test_views, "test record")}` : ""} (`,
      link, `${e.finished_at ? `, ${when(e.finished_at)}` : ""}).`)];
  if (e.left_out?.length) {
    const { root, body } = table("report-left-out-table", ["Left out", "Records", "Needed"]);
    e.left_out.forEach((o, i) => body.append(h("tr", { "data-testid": `report-left-out-row-${i}` },
      h("td", { class: "crowd-text" }, o.object), h("td", { class: "num" }, String(o.records)), h("td", { class: "num" }, String(o.needed)))));
    out.push(h("p", { class: "muted small", "data-testid": "report-left-out" },
      `${plural(e.left_out.length, "object")} had too few labelled records of successful pickups to train and test, and ${e.left_out.length === 1 ? "was" : "were"} left out:`), root);
  }
  return out;
}

export async function mount(root: HTMLElement, args: string[]): Promise<() => void> {
  let charts: Chart[] = [];
  const requested = Number(args[0]);
  if (Number.isInteger(requested) && requested > 0) setCurrentStudyId(requested);
  const host = h("div", { "data-testid": "report-body" });
  const picker = await studyPicker((id) => {
    if (id === null) return;
    history.replaceState(null, "", `#/dash/report/${id}`);
    void show(id);
  });

  function clearCharts(): void {
    for (const c of charts) c.dispose();
    charts = [];
  }

  async function show(studyId: number): Promise<void> {
    clearCharts();
    host.replaceChildren(h("p", { class: "muted" }, "Loading…"));
    let r: Report;
    try {
      r = await call(client.GET("/api/v1/studies/{study_id}/report", { params: { path: { study_id: studyId } } }));
    } catch (error) {
      host.replaceChildren(errorLine(messageOf(error)));
      return;
    }
    const ratesHost = h("div", {});
    const objectsHost = h("div", {});
    const confusionHost = h("div", {});
    const e = r.evaluation;
    const measured = e !== null && e !== undefined && !e.no_accuracy_reason;  // an accuracy to show, with its matrix
    host.replaceChildren(
      h("p", { class: "muted small", "data-testid": "report-generated" },
        `${r.study_name} (#${r.study_id}), as of ${when(r.generated_at)}. `,
        h("a", { href: `#/dash/study/${r.study_id}` }, "The study's schedule and settings")),
      headline(r),
      h("div", { class: "dash-columns" },
        h("section", {}, h("h2", {}, "Rates"), ratesHost),
        h("section", {}, h("h2", {}, "Sessions"), sessionsTable(r), h("h2", {}, "Labels"), labelsFacts(r))),
      h("section", {}, h("h2", {}, "Objects"),
        h("p", { class: "muted small" }, "Per canonical object: its records, how many active models it has, and how much its labellers agree: "
          + "before curation, the share of its labelled records carrying its most used label exactly as typed; after, the share whose label, "
          + "case, punctuation and plurals aside, is its most common one."),
        objectsTable(r), objectsHost),
      h("section", {}, h("h2", {}, "Recognition"),
        ...evaluationFacts(e),
        confusionHost,
        measured && e.confusion.matrix.length ? h("details", {}, h("summary", {}, "The confusion matrix as a table"), confusionTable(e)) : ""));
    charts.push(ratesChart(ratesHost, [
      { name: "grasp success", value: r.grasps.success_rate },
      { name: "placement hits", value: r.grasps.placement_hit_rate },
      { name: "label agreement before", value: r.labels.agreement_before },
      { name: "label agreement after", value: r.labels.agreement_after },
      { name: "recognition accuracy", value: measured ? e.accuracy_mean : null },
    ]));
    if (r.objects.length) {
      charts.push(objectAgreementChart(objectsHost, r.objects.map((o) => ({
        name: o.name, before: o.agreement_before, after: o.agreement, models: o.models, records: o.records }))));
    }
    if (measured && e.confusion.labels.length && e.confusion.matrix.length) {
      charts.push(confusionChart(confusionHost, e.confusion.labels, e.confusion.predicted, e.confusion.matrix));
    }
  }

  root.replaceChildren(h("section", { "data-testid": "page-report" },
    h("h1", {}, "Study report"),
    h("p", { class: "muted" }, "A study in figures: who took part, how the sessions went, what the grasps achieved, how much the crowd's labels agree before and after curation, and how well the models recognise."),
    h("div", { class: "row" }, picker.root),
    host));
  if (picker.value !== null) await show(picker.value);
  else host.replaceChildren(h("p", { class: "muted" }, "No study yet: create one under Studies & scheduling."));
  return clearCharts;
}
