// Evaluation: the paper's protocol (per object a random train/test split, build from train, recognise test,
// repeated) on a study's records, as a job with progress; then accuracy ± std per iteration and the
// confusion matrix as a heatmap. `#/dash/evaluations/<job id>` opens an earlier one.

import { h } from "../../dom";
import { accuracyChart, confusionChart, type Chart } from "../charts";
import { call, client, messageOf } from "../client";
import { table, withProgress } from "../forms";
import { errorLine, inlineField, JobProgress, num, pct, studyPicker, type Job } from "./data-common";

interface EvaluationResult {
  accuracy_mean?: number;
  accuracy_std?: number;
  iterations?: { accuracy?: number }[];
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
        `Build ${num(timing.build_s, 1)} s; recognition p50 ${num(timing.recognize_ms_p50, 0)} ms, p95 ${num(timing.recognize_ms_p95, 0)} ms.`),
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
      else if (job.status === "failed") resultHost.replaceChildren(errorLine(`Evaluation #${id} failed: ${job.error ?? job.message}`));
      else await follow(job);
    } catch (error) {
      resultHost.replaceChildren(errorLine(messageOf(error)));
    }
  }

  async function follow(job: Job): Promise<void> {
    progress?.stop();
    progress = new JobProgress("evaluation-progress");
    runStatus.replaceChildren(progress.root);
    remember(job.id);
    showRecent();
    const done = await progress.follow(job);
    if (done.status === "failed") throw new Error(`The evaluation failed: ${done.error ?? done.message}`);
    await open(done.id);
  }

  runButton.onclick = () => void withProgress(runButton, "Evaluating…", runStatus, async () => {
    if (studyId === null) throw new Error("Pick a study first.");
    clearCharts();
    resultHost.replaceChildren();
    const job = await call(client.POST("/api/v1/evaluations", { body: {
      study_id: studyId, iterations: Number(iterations.value), train_fraction: Number(trainFraction.value), seed: Number(seed.value),
    } }));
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
