// Merges: the candidate merges of the model builds, least certain first, each shown in 3D with its two sides
// tinted (base blue, registered target orange) and judged with one key (m merge, r reject, s skip); then the
// merge classifier is retrained from the verdicts (a job with progress), its cross-validated figures and
// rules shown, and it or the shipped tree made the active one.

import { h } from "../../dom";
import { call, client, messageOf, type Schemas } from "../client";
import { table, withProgress } from "../forms";
import { BASE_TINT, CloudViewer, fetchCloud, TARGET_TINT } from "../viewer/cloud-viewer";
import { checkboxLabel, errorLine, frameOfRecord, HIGHLIGHT_ROW, inlineField, JobProgress, num, pct, studyPicker } from "./data-common";

type Candidate = Schemas["MergeCandidateOut"];
type ClassifierList = Schemas["MergeClassifierList"];
type ClassifierOut = Schemas["MergeClassifierOut"];
type ClassifierDetail = Schemas["MergeClassifierDetail"];

const BATCH = 100;
const METRICS: [string, string][] = [
  ["overlap", "overlap (eq. 1)"], ["d_err", "distance error (eq. 2)"], ["c_err", "colour error (eq. 3)"],
  ["c_avg", "average colour difference (eq. 4)"], ["c_dev", "colour deviation difference (eq. 5)"],
  ["size", "size difference (eq. 6)"], ["spread", "spread difference (eq. 7)"],
];

function hex(colour: number): string {
  return `#${colour.toString(16).padStart(6, "0")}`;
}

export async function mount(root: HTMLElement, _args: string[]): Promise<() => void> {
  let studyId: number | null = null;
  let queue: Candidate[] = [];
  let index = 0;
  let pendingTotal = 0;
  let judgedHere = 0;
  let busy = false;
  let training: JobProgress | null = null;

  const picker = await studyPicker((id) => {
    studyId = id;
    void loadQueue();
    void loadClassifiers();
  }, "Every study I see");
  studyId = picker.value;

  // only verdicts on upright registrations retrain the classifier; free ones are judged for the record
  const registration = h("select", { "data-testid": "field-registration" },
    h("option", { value: "upright" }, "upright pairs (these retrain the classifier)"),
    h("option", { value: "free" }, "free pairs (six degrees of freedom)"), h("option", { value: "" }, "all pairs")) as HTMLSelectElement;
  registration.onchange = () => void loadQueue();
  const viewerHost = h("div", { class: "viewer-host" });
  const viewer = new CloudViewer(viewerHost, "merge-viewer");
  const progressText = h("p", { "data-testid": "merge-progress" });
  const progressBar = h("div", { style: "width:0%" });
  const detail = h("div", { "data-testid": "merge-detail" });
  const judgeStatus = h("div", { "data-testid": "merge-status", role: "status" });
  const legend = h("div", { class: "legend" },
    h("span", { style: `--c:${hex(BASE_TINT)}` }, "base side"), h("span", { style: `--c:${hex(TARGET_TINT)}` }, "target side, registered onto the base"));

  const judgeButtons = {
    merge: h("button", { type: "button", class: "primary", "data-testid": "merge-accept", title: "key m" }, "Merge (m)") as HTMLButtonElement,
    reject: h("button", { type: "button", "data-testid": "merge-reject", title: "key r" }, "Reject (r)") as HTMLButtonElement,
    skip: h("button", { type: "button", "data-testid": "merge-skip", title: "key s" }, "Skip (s)") as HTMLButtonElement,
  };
  judgeButtons.merge.onclick = () => void judge(true);
  judgeButtons.reject.onclick = () => void judge(false);
  judgeButtons.skip.onclick = () => void judge(null);
  /** the last verdict given here, so a slip of the key can be taken back */
  let lastJudged: { candidate: Candidate; at: number } | null = null;
  const undoButton = h("button", { type: "button", class: "link", "data-testid": "merge-undo", title: "key u" }, "Undo the last verdict (u)") as HTMLButtonElement;
  undoButton.onclick = () => void undo();

  function current(): Candidate | null {
    return queue[index] ?? null;
  }

  function showProgress(): void {
    const n = queue.length;
    progressText.textContent = n === 0
      ? "No candidate merges wait for a verdict. A model build records one for every pair it tests."
      : `Candidate ${Math.min(index + 1, n)} of ${n} in this batch · ${judgedHere} judged here · ${pendingTotal} still pending in all`;
    progressBar.style.width = `${n ? Math.round((index / n) * 100) : 100}%`;
    for (const b of Object.values(judgeButtons)) b.disabled = busy || !current();
    undoButton.hidden = !lastJudged;
  }

  async function showCandidate(): Promise<void> {
    showProgress();
    viewer.clearClouds();
    const candidate = current();
    if (!candidate) {
      detail.replaceChildren(h("p", { class: "muted", "data-testid": "merge-none" }, queue.length ? "You have been through this batch." : "Nothing to judge."));
      return;
    }
    detail.replaceChildren(
      h("h3", { "data-testid": "merge-label" }, `#${candidate.id}: `, h("span", { class: "crowd-text" }, candidate.label)),
      h("p", { class: "small" },
        `${candidate.base_view_ids.length} base view${candidate.base_view_ids.length === 1 ? "" : "s"} + ${candidate.target_view_ids.length} target view${candidate.target_view_ids.length === 1 ? "" : "s"} · `,
        `${candidate.registration ?? "upright"} registration · P(merge) ${num(candidate.p_success, 2)} against threshold ${num(candidate.accept_threshold, 2)} · `,
        `the classifier ${candidate.accepted ? "accepted" : "rejected"} it`),
      (() => {
        const { root: t, body } = table("merge-metrics", ["metric", "value"]);
        for (const [key, name] of METRICS) body.append(h("tr", {}, h("td", {}, name), h("td", { class: "num" }, num(candidate.metrics[key], 4))));
        body.append(h("tr", {}, h("td", {}, "registration fitness"), h("td", { class: "num" }, num(candidate.fitness, 3))));
        return t;
      })());
    try {
      const [{ data, headers }, frame] = await Promise.all([
        fetchCloud(`/api/v1/merges/${candidate.id}/cloud.ply`), frameOfRecord(candidate.base_view_ids[0])]);
      if (current() !== candidate) return;
      viewer.setFrame(frame);
      const basePoints = Number(headers.get("X-Base-Points") ?? "0");
      viewer.addCloud(data, "ply", { tints: [
        { from: 0, to: basePoints, colour: BASE_TINT, amount: 0.55 },
        { from: basePoints, to: Number.MAX_SAFE_INTEGER, colour: TARGET_TINT, amount: 0.55 },
      ] });
    } catch (error) {
      detail.append(errorLine(messageOf(error), "merge-cloud-error"));
    }
  }

  async function loadQueue(): Promise<void> {
    judgeStatus.replaceChildren();
    try {
      const page = await call(client.GET("/api/v1/merges", { params: { query: {
        verdict: "pending", order: "uncertain", study_id: studyId, limit: BATCH,
        registration: (registration.value || null) as "upright" | "free" | null,
      } } }));
      queue = page.items;
      lastJudged = null;
      pendingTotal = page.total;
      index = 0;
      await showCandidate();
    } catch (error) {
      judgeStatus.replaceChildren(errorLine(messageOf(error)));
    }
  }

  async function judge(merge: boolean | null): Promise<void> {
    const candidate = current();
    if (!candidate || busy) return;
    busy = true;
    showProgress();
    try {
      if (merge !== null) {
        await call(client.PUT("/api/v1/merges/{candidate_id}/verdict", { params: { path: { candidate_id: candidate.id } }, body: { merge } }));
        judgedHere += 1;
        pendingTotal = Math.max(0, pendingTotal - 1);
        lastJudged = { candidate, at: index };
        judgeStatus.replaceChildren(h("span", { class: "small", "data-testid": "merge-last-verdict" },
          `#${candidate.id}: ${merge ? "merge" : "reject"} saved.`));
      } else {
        judgeStatus.replaceChildren(h("span", { class: "small muted", "data-testid": "merge-last-verdict" }, `#${candidate.id} skipped.`));
      }
      index += 1;
    } catch (error) {
      judgeStatus.replaceChildren(errorLine(messageOf(error)));
    } finally {
      busy = false;
    }
    await showCandidate();
  }

  async function undo(): Promise<void> {
    if (!lastJudged || busy) return;
    const { candidate, at } = lastJudged;
    busy = true;
    try {
      await call(client.DELETE("/api/v1/merges/{candidate_id}/verdict", { params: { path: { candidate_id: candidate.id } } }));
      judgedHere = Math.max(0, judgedHere - 1);
      pendingTotal += 1;
      index = at;
      lastJudged = null;
      judgeStatus.replaceChildren(h("span", { class: "small muted", "data-testid": "merge-last-verdict" }, `#${candidate.id}: verdict taken back, pending again.`));
    } catch (error) {
      judgeStatus.replaceChildren(errorLine(messageOf(error)));
    } finally {
      busy = false;
    }
    await showCandidate();
  }

  const onKey = (event: KeyboardEvent): void => {
    const target = event.target as HTMLElement | null;
    if (event.ctrlKey || event.metaKey || event.altKey || (target && /^(INPUT|TEXTAREA|SELECT)$/.test(target.tagName))) return;
    const key = event.key.toLowerCase();
    if (key === "m") void judge(true);
    else if (key === "r") void judge(false);
    else if (key === "s") void judge(null);
    else if (key === "u") void undo();
    else return;
    event.preventDefault();
  };
  document.addEventListener("keydown", onKey);

  // --- the merge classifier -------------------------------------------------------------------
  const maxFpr = h("input", { type: "number", min: "0", max: "1", step: "0.01", value: "0.03", "data-testid": "field-max_fpr" }) as HTMLInputElement;
  const activate = h("input", { type: "checkbox", checked: "", "data-testid": "field-activate" }) as HTMLInputElement;
  const trainButton = h("button", { type: "button", class: "primary", "data-testid": "retrain" }, "Retrain from the verdicts") as HTMLButtonElement;
  const trainStatus = h("div", { "data-testid": "retrain-status", role: "status" });
  const trainResult = h("div", { "data-testid": "retrain-result" });
  const classifiers = h("div", { "data-testid": "classifiers" });
  const rules = h("pre", { class: "rules", "data-testid": "classifier-rules", style: "max-height:320px;overflow:auto;background:#f6f8fb;padding:0.7rem;border-radius:6px;font-size:0.8rem" });
  const rulesTitle = h("h3", {}, "Rules");
  const tree = h("pre", { "data-testid": "classifier-tree", style: "max-height:320px;overflow:auto;font-size:0.8rem" });

  async function showRules(id: number | null): Promise<void> {
    try {
      const detailOut = id === null
        ? await call(client.GET("/api/v1/merge-classifiers/default"))
        : await call(client.GET("/api/v1/merge-classifiers/{classifier_id}", { params: { path: { classifier_id: id } } }));
      const d: ClassifierDetail = detailOut;
      rulesTitle.textContent = `Rules of ${id === null ? "the shipped tree" : `classifier #${id}`} (depth ${d.depth}, ${d.rules.length} leaves)`;
      rules.textContent = d.rules.join("\n");
      tree.textContent = d.tree;
    } catch (error) {
      rules.textContent = messageOf(error);
    }
  }

  function classifierRow(c: ClassifierOut): HTMLElement {
    const name = c.id === null ? "shipped tree" : `#${c.id} (v${c.version ?? "?"})`;
    const use = h("button", { type: "button", "data-testid": `classifier-activate-${c.id ?? "default"}` }, c.active ? "Active" : "Activate") as HTMLButtonElement;
    use.disabled = c.active;
    const status = h("span", {});
    use.onclick = () => void withProgress(use, "Activating…", status, async () => {
      if (c.id === null) await call(client.POST("/api/v1/merge-classifiers/default/activate"));
      else await call(client.POST("/api/v1/merge-classifiers/{classifier_id}/activate", { params: { path: { classifier_id: c.id } } }));
      await loadClassifiers();
    });
    const show = h("button", { type: "button", "data-testid": `classifier-rules-${c.id ?? "default"}` }, "Rules") as HTMLButtonElement;
    show.onclick = () => void showRules(c.id ?? null);
    const cv = c.cv as Record<string, unknown>;
    return h("tr", { "data-testid": `classifiers-row-${c.id ?? "default"}`, ...(c.active ? { style: HIGHLIGHT_ROW } : {}) },
      h("td", {}, name, c.active ? " ✓" : ""), h("td", { class: "num" }, pct(cv.accuracy)), h("td", { class: "num" }, pct(cv.fpr)),
      h("td", { class: "num" }, String(c.n_pairs)), h("td", { class: "num" }, String(c.n_verdicts)),
      h("td", {}, c.created_at ? new Date(c.created_at).toLocaleString() : "shipped"), h("td", {}, use, " ", show, status));
  }

  async function loadClassifiers(): Promise<void> {
    try {
      const list: ClassifierList = await call(client.GET("/api/v1/merge-classifiers"));
      const { root: t, body } = table("classifiers-table", ["classifier", "CV accuracy", "CV false positives", "pairs", "verdicts", "trained", ""]);
      body.append(classifierRow(list.default), ...list.items.map(classifierRow));
      classifiers.replaceChildren(h("p", { "data-testid": "classifier-active" },
        `Model builds use ${list.active_id === null ? "the shipped tree" : `classifier #${list.active_id}`}.`), t);
      await showRules(list.active_id);
    } catch (error) {
      classifiers.replaceChildren(errorLine(messageOf(error)));
    }
  }

  trainButton.onclick = () => void withProgress(trainButton, "Training…", trainStatus, async () => {
    trainResult.replaceChildren();
    const body = { study_id: studyId, max_fpr: Number(maxFpr.value), activate: activate.checked };
    const job = await call(client.POST("/api/v1/merge-classifiers", { body }));
    training?.stop();
    training = new JobProgress("retrain-progress");
    trainStatus.replaceChildren(training.root);
    const done = await training.follow(job);
    if (done.status === "failed") throw new Error(`Retraining failed: ${done.error ?? done.message}`);
    const r = (done.result ?? {}) as Record<string, unknown>;
    trainResult.replaceChildren(h("div", { class: "card", "data-testid": "retrain-figures" },
      h("p", {}, h("strong", {}, `Classifier #${r.classifier_id}`), ` from ${r.n_pairs} pairs (${r.n_verdicts} of them verdicts), tree depth ${r.depth}.`),
      h("p", {}, "Cross-validated (folds by object): accuracy ", h("strong", { "data-testid": "retrain-accuracy" }, pct(r.accuracy)),
        ", false-positive rate ", h("strong", { "data-testid": "retrain-fpr" }, pct(r.fpr)), `, true-positive rate ${pct(r.tpr)}.`),
      h("p", { "data-testid": "retrain-activated" }, r.activated ? "It is now the active classifier."
        : `Not activated${r.not_activated_because ? `: ${String(r.not_activated_because)}` : "."}`)));
    await loadClassifiers();
    if (typeof r.classifier_id === "number") await showRules(r.classifier_id);
  });

  root.replaceChildren(h("section", { "data-testid": "page-merges" },
    h("h1", {}, "Merges"),
    h("p", { class: "muted" }, "Each model build tests pairs of views and decides whether to merge them. Judge the pairs it was least sure about, then retrain the classifier from your verdicts."),
    h("div", { class: "row" }, picker.root, inlineField("Show", registration, "auto")),
    h("div", { class: "progress", "data-testid": "merge-progress-bar" }, progressBar), progressText,
    h("div", { class: "dash-columns" },
      h("div", {}, viewerHost, legend),
      h("div", { class: "card" }, detail, h("div", { class: "row" }, judgeButtons.merge, judgeButtons.reject, judgeButtons.skip),
        h("p", { class: "muted small" }, "Keys: m merge, r reject, s skip, u undo."), judgeStatus, undoButton)),
    h("section", { class: "card" },
      h("h2", {}, "Merge classifier"),
      h("div", { class: "row" },
        inlineField("Bound on cross-validated false positives", maxFpr, "5rem"),
        checkboxLabel(activate, "activate it if within the bound"), trainButton),
      trainStatus, trainResult, classifiers, rulesTitle, rules,
      h("details", {}, h("summary", {}, "The same tree, indented"), tree))));
  await Promise.all([loadQueue(), loadClassifiers()]);
  return () => {
    document.removeEventListener("keydown", onKey);
    training?.stop();
    viewer.dispose();
  };
}
