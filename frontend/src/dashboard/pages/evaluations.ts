// Evaluation: the paper's protocol (per object a random train/test split, build from train, recognise test,
// repeated) on a study's records, as a job with progress; then accuracy ± std per iteration and the
// confusion matrix as a heatmap. `#/dash/evaluations/<job id>` opens an earlier one.

import { h } from "../../dom";
import { accuracyChart, confusionChart, type Chart } from "../charts";
import { call, client, DashboardApiError, messageOf } from "../client";
import { table, withProgress } from "../forms";
import { errorLine, inlineField, JobProgress, num, pct, studyPicker, type Job } from "./data-common";

interface LeftOut {
  object?: string;
  views?: number;
  needed?: number;
  reason?: string;
}

interface EvaluationResult {
  accuracy_mean?: number;
  accuracy_std?: number;
  iterations?: { accuracy?: number; test_views?: number }[];
  test_views?: number;
  left_out?: LeftOut[];
  refused?: string;
  confusion?: { labels?: string[]; predicted?: string[]; matrix?: number[][] };
  models_per_object?: Record<string, number> | number;
  timing?: { build_s?: number; recognize_ms_p50?: number; recognize_ms_p95?: number };
}

const RECENT_KEY = "crowdgrasp.dash.evaluations";

function recentIds(): number[] {
  try {
    const ids = JSON.parse(localStorage.getItem(RECENT_KEY) ?? "[]");
    return Array.isArray(ids) ? ids.filter((v): v is number => Number.isInteger(v) && v > 0).slice(0, 10) : [];
  } catch {
    return [];
  }
}

function remember(id: number): void {
  localStorage.setItem(RECENT_KEY, JSON.stringify([id, ...recentIds().filter((v) => v !== id)].slice(0, 10)));
}

/** Test views the evaluation recognised: its own count, else its iterations' or its matrix's (older results). */
function testViews(r: EvaluationResult): number | null {
  if (typeof r.test_views === "number") return r.test_views;
  const its = r.iterations ?? [];
  if (its.length && its.every((it) => typeof it.test_views === "number")) return its.reduce((n, it) => n + (it.test_views ?? 0), 0);
  const matrix = r.confusion?.matrix;
  return matrix?.length ? matrix.flat().reduce((n, v) => n + v, 0) : null;
}

/** The objects left out for too few records, as a table (crowd-written names set as text). */
function leftOutTable(leftOut: LeftOut[]): HTMLElement {
  const { root, body } = table("evaluation-left-out-table", ["Object", "Usable records", "Needed", "Why"]);
  leftOut.forEach((o, i) => body.append(h("tr", { "data-testid": `evaluation-left-out-row-${i}` },
    h("td", { class: "crowd-text" }, o.object ?? ""), h("td", { class: "num" }, String(o.views ?? "–")),
    h("td", { class: "num" }, String(o.needed ?? "–")), h("td", { class: "crowd-text" }, o.reason ?? ""))));
  return root;
}

/** Why there is no accuracy to show: a refused evaluation, or one with no test view. */
function refusalCard(title: string, reason: string, leftOut: LeftOut[] = []): HTMLElement {
  return h("div", { class: "card refusal", "data-testid": "evaluation-refused", role: "alert" },
    h("h2", {}, title),
    h("p", { "data-testid": "evaluation-refused-reason" }, reason),
    h("p", { class: "muted small" }, "Each object needs at least 2 labelled records of successful pickups: one to train its models on, one to recognise. "
      + "Record more pickups of these objects, or put records of the same object under one name on the Labels page, then run the evaluation again."),
    leftOut.length ? leftOutTable(leftOut) : "");
}

export async function mount(root: HTMLElement, args: string[]): Promise<() => void> {
  let studyId: number | null = null;
  let progress: JobProgress | null = null;
  let charts: Chart[] = [];
  const picker = await studyPicker((id) => { studyId = id; });
  studyId = picker.value;

  const iterations = h("input", { type: "number", min: "1", max: "50", value: "5", "data-testid": "field-iterations" }) as HTMLInputElement;
  const trainFraction = h("input", { type: "number", min: "0.05", max: "0.95", step: "0.05", value: "0.5", "data-testid": "field-train_fraction" }) as HTMLInputElement;
  const seed = h("input", { type: "number", min: "0", value: "0", "data-testid": "field-seed" }) as HTMLInputElement;
  const runButton = h("button", { type: "button", class: "primary", "data-testid": "evaluation-start" }, "Run the evaluation") as HTMLButtonElement;
  const runStatus = h("div", { "data-testid": "evaluation-status", role: "status" });
  const resultHost = h("div", { "data-testid": "evaluation-result" });
  const recent = h("p", { class: "small", "data-testid": "evaluation-recent" });

  function clearCharts(): void {
    for (const c of charts) c.dispose();
    charts = [];
  }

  function showRecent(): void {
    const ids = recentIds();
    recent.replaceChildren(...(ids.length ? ["Earlier runs: ", ...ids.flatMap((id, i) => [i ? ", " : "",
      h("a", { href: `#/dash/evaluations/${id}`, "data-testid": `evaluation-link-${id}` }, `#${id}`)])] : []));
  }

  function showResult(job: Job): void {
    clearCharts();
    const r = (job.result ?? {}) as EvaluationResult;
    if (testViews(r) === 0) {  // stored before evaluations refused: its 0% is no accuracy
      resultHost.replaceChildren(refusalCard(`Evaluation #${job.id} has no accuracy`,
        "It recognised no test view: no object had a record left to test after training, so there is nothing to measure.", r.left_out ?? []));
      return;
    }
    const leftOut = r.left_out ?? [];
    const accuracies = (r.iterations ?? []).map((it) => it.accuracy ?? 0);
    const params = job.params as Record<string, unknown>;
    const confusion = r.confusion ?? {};
    const labels = confusion.labels ?? [];
    const predicted = confusion.predicted ?? labels;
    const matrix = confusion.matrix ?? [];
    const accuracyHost = h("div", {});
    const confusionHost = h("div", {});
    const { root: matrixTable, body } = table("confusion-table", ["actual \\ recognised as", ...predicted]);
    matrix.forEach((row, i) => body.append(h("tr", { "data-testid": `confusion-row-${i}` },
      h("th", { class: "crowd-text" }, labels[i] ?? ""), ...row.map((n) => h("td", { class: "num" }, String(n))))));
    const timing = r.timing ?? {};
    resultHost.replaceChildren(
      h("h2", {}, `Evaluation #${job.id}`),
      h("p", { "data-testid": "evaluation-summary" }, "Recognition accuracy ",
        h("strong", { "data-testid": "evaluation-accuracy" }, `${pct(r.accuracy_mean)} ± ${pct(r.accuracy_std)}`),
        ` over ${accuracies.length} iteration${accuracies.length === 1 ? "" : "s"} (study #${String(params.study_id ?? "?")}, train fraction ${String(params.train_fraction ?? "?")}, seed ${String(params.seed ?? "?")}). `,
        `${testViews(r) ?? "?"} test records recognised. Build ${num(timing.build_s, 1)} s; recognition p50 ${num(timing.recognize_ms_p50, 0)} ms, p95 ${num(timing.recognize_ms_p95, 0)} ms.`),
      leftOut.length ? h("div", { class: "card", "data-testid": "evaluation-left-out" },
        h("p", {}, `Left out: ${leftOut.length} object${leftOut.length === 1 ? "" : "s"} with too few records to train and test (not in the accuracy or the matrix).`),
        leftOutTable(leftOut)) : "",
      h("section", {}, h("h3", {}, "Accuracy per iteration"), accuracyHost),
      h("section", {}, h("h3", {}, "Confusion matrix (test views, all iterations)"), confusionHost,
        h("details", {}, h("summary", {}, "As a table"), matrixTable)));
    if (accuracies.length) charts.push(accuracyChart(accuracyHost, accuracies, r.accuracy_mean ?? 0, r.accuracy_std ?? 0));
    if (labels.length && matrix.length) charts.push(confusionChart(confusionHost, labels, predicted, matrix));
    else confusionHost.append(h("p", { class: "muted" }, "No test views were recognised."));
  }

  async function open(id: number): Promise<void> {
    try {
      const job = await call(client.GET("/api/v1/evaluations/{job_id}", { params: { path: { job_id: id } } }));
      if (job.status === "succeeded") showResult(job);
      else if (job.status === "failed") showFailure(job);
      else await follow(job);
    } catch (error) {
      resultHost.replaceChildren(errorLine(messageOf(error)));
    }
  }

  function showFailure(job: Job): void {
    const r = (job.result ?? {}) as EvaluationResult;
    resultHost.replaceChildren(r.refused
      ? refusalCard(`Evaluation #${job.id} was refused`, r.refused, r.left_out ?? [])
      : errorLine(`Evaluation #${job.id} failed: ${job.error ?? job.message}`));
  }

  async function follow(job: Job): Promise<void> {
    progress?.stop();
    progress = new JobProgress("evaluation-progress");
    runStatus.replaceChildren(progress.root);
    remember(job.id);
    showRecent();
    const done = await progress.follow(job);
    await open(done.id);  // a failure (a refusal among them) is shown with its reason there
  }

  runButton.onclick = () => void withProgress(runButton, "Evaluating…", runStatus, async () => {
    if (studyId === null) throw new Error("Pick a study first.");
    clearCharts();
    resultHost.replaceChildren();
    let job: Job;
    try {
      job = await call(client.POST("/api/v1/evaluations", { body: {
        study_id: studyId, iterations: Number(iterations.value), train_fraction: Number(trainFraction.value), seed: Number(seed.value),
      } }));
    } catch (error) {
      // 409: the study has no object with a training and a test record; the API names them
      if (error instanceof DashboardApiError && error.status === 409) {
        resultHost.replaceChildren(refusalCard("Nothing to evaluate yet", error.message));
        return;
      }
      throw error;
    }
    history.replaceState(null, "", `#/dash/evaluations/${job.id}`);
    await follow(job);
  });

  root.replaceChildren(h("section", { "data-testid": "page-evaluations" },
    h("h1", {}, "Evaluation"),
    h("p", { class: "muted" }, "The paper's protocol: per object, a random share of its records trains the models and the rest are recognised; repeated with fresh splits. The paper reached 88.7% ± 5.1% on 10 objects."),
    h("div", { class: "card" },
      h("div", { class: "row" }, picker.root,
        inlineField("Iterations", iterations, "5rem"), inlineField("Train fraction", trainFraction, "5rem"), inlineField("Seed", seed, "6rem"), runButton),
      runStatus, recent),
    resultHost));
  showRecent();
  const requested = Number(args[0]);
  if (Number.isInteger(requested) && requested > 0) await open(requested);
  return () => {
    progress?.stop();
    clearCharts();
  };
}
