// Object models: start a model build with a live progress bar (the job polled from GET /jobs/{id}); per object
// its models and their views; a model's merged cloud with the grasps carried onto it, the best success rate
// highlighted.

import { h } from "../../dom";
import { call, client, messageOf, type Schemas } from "../client";
import { table, withProgress } from "../forms";
import { CloudViewer, fetchCloud, type GraspMark } from "../viewer/cloud-viewer";
import { errorLine, frameOfRecord, HIGHLIGHT_ROW, inlineField, JobProgress, pct, studyPicker, type Job } from "./data-common";

type ModelOut = Schemas["ModelOut"];
type ObjectOut = Schemas["ObjectOut"];

interface ModelGrasp {
  grasp_id?: string | number | null;
  position?: number[];
  quaternion_xyzw?: number[];
  attempts?: number;
  successes?: number;
  success_rate?: number;
}

const LAST_BUILD_KEY = "crowdgrasp.dash.last-build";

/** Best first: the highest success rate, then the most attempts (as the worker ranks them). */
export function rankGrasps<T extends ModelGrasp>(grasps: T[]): T[] {
  return [...grasps].sort((a, b) => (b.success_rate ?? 0) - (a.success_rate ?? 0) || (b.attempts ?? 0) - (a.attempts ?? 0));
}

/** The model's grasps as gripper marks: the best one (rankGrasps) highlighted, the rest faded. */
export function graspMarks(grasps: ModelGrasp[]): GraspMark[] {
  const valid = rankGrasps(grasps.filter((g) => Array.isArray(g.position) && g.position.length === 3
    && Array.isArray(g.quaternion_xyzw) && g.quaternion_xyzw.length === 4));
  return valid.map((g, i) => ({ position: g.position!, quaternion: g.quaternion_xyzw!, look: i === 0 ? "highlight" : "faded" }));
}

export async function mount(root: HTMLElement, args: string[]): Promise<() => void> {
  let studyId: number | null = null;
  let progress: JobProgress | null = null;
  let selected: number | null = args[0] ? Number(args[0]) : null;
  const objects: ObjectOut[] = await call(client.GET("/api/v1/objects"));
  const objectName = new Map(objects.map((o) => [o.id, o.name]));

  const picker = await studyPicker((id) => {
    studyId = id;
    void loadModels();
  });
  studyId = picker.value;

  const mode = h("select", { "data-testid": "field-mode" }, h("option", { value: "incremental" }, "incremental: merge new views into the models"),
    h("option", { value: "full" }, "full: rebuild from every view")) as HTMLSelectElement;
  const buildButton = h("button", { type: "button", class: "primary", "data-testid": "build-start" }, "Build models") as HTMLButtonElement;
  const buildStatus = h("div", { "data-testid": "build-status", role: "status" });
  const buildResult = h("div", { "data-testid": "build-result" });
  const list = h("div", { "data-testid": "models-list" });
  const viewerHost = h("div", { class: "viewer-host" });
  const viewer = new CloudViewer(viewerHost, "model-viewer");
  const modelInfo = h("div", { "data-testid": "model-detail" }, h("p", { class: "muted" }, "Pick a model to see its cloud and grasps."));

  async function followBuild(job: Job): Promise<void> {
    progress?.stop();
    progress = new JobProgress("build-progress");
    buildStatus.replaceChildren(progress.root);
    localStorage.setItem(LAST_BUILD_KEY, String(job.id));
    const done = await progress.follow(job);
    localStorage.removeItem(LAST_BUILD_KEY);
    if (done.status === "failed") {
      buildResult.replaceChildren(errorLine(`The build failed: ${done.error ?? done.message}`, "build-error"));
      return;
    }
    const r = (done.result ?? {}) as Record<string, unknown>;
    const skipped = Array.isArray(r.skipped) ? r.skipped as { view?: unknown; reason?: unknown }[] : [];
    buildResult.replaceChildren(h("div", { class: "card", "data-testid": "build-summary" },
      h("p", {}, `${r.models ?? 0} model${r.models === 1 ? "" : "s"} of ${Array.isArray(r.objects) ? r.objects.length : r.objects ?? "?"} object(s) from ${r.new_views ?? 0} new view(s); `,
        `${r.pairs_tested ?? 0} pairs tested, ${r.merges ?? 0} merged, in ${typeof r.seconds === "number" ? r.seconds.toFixed(1) : "?"} s.`),
      skipped.length ? h("details", {}, h("summary", {}, `${skipped.length} view(s) skipped`),
        h("ul", {}, ...skipped.slice(0, 50).map((s) => h("li", {}, `view ${String(s.view)}: ${String(s.reason)}`)))) : null));
    await loadModels();
  }

  buildButton.onclick = () => void withProgress(buildButton, "Building…", buildStatus, async () => {
    if (studyId === null) throw new Error("Pick a study first: researchers build models per study.");
    buildResult.replaceChildren();
    const job = await call(client.POST("/api/v1/model-builds", { body: { study_id: studyId, mode: mode.value as "incremental" | "full" } }));
    await followBuild(job);
  });

  async function showModel(model: ModelOut): Promise<void> {
    selected = model.id;
    for (const row of list.querySelectorAll<HTMLElement>("tr[data-testid^=models-row-]")) row.style.cssText = "";
    list.querySelector<HTMLElement>(`[data-testid="models-row-${model.id}"]`)?.setAttribute("style", HIGHLIGHT_ROW);
    const grasps = (model.grasps ?? []) as ModelGrasp[];
    const marks = graspMarks(grasps);
    viewer.clearClouds();
    viewer.setGrasps(marks);
    const ranked = rankGrasps(grasps);
    const { root: graspTable, body } = table("model-grasps-table", ["grasp (from record)", "successes / attempts", "rate"]);
    ranked.forEach((g, i) => body.append(h("tr", { ...(i === 0 ? { style: HIGHLIGHT_ROW } : {}) },
      h("td", {}, i === 0 ? "best, green " : `${i + 1} `, g.grasp_id ? h("a", { href: `#/dash/grasp/${g.grasp_id}` }, `(#${g.grasp_id})`) : ""),
      h("td", { class: "num" }, `${g.successes ?? 0} / ${g.attempts ?? 0}`),
      h("td", { class: "num" }, pct(g.success_rate, 0)))));
    const views = (model.views ?? []) as { view_id?: unknown }[];
    modelInfo.replaceChildren(
      h("h3", { "data-testid": "model-title" }, `Model #${model.id}: `, h("span", { class: "crowd-text" }, model.label)),
      h("p", { class: "small" }, `${model.points.toLocaleString()} points · ${views.length} view${views.length === 1 ? "" : "s"} · ${grasps.length} grasp${grasps.length === 1 ? "" : "s"} · `,
        h("a", { href: `/api/v1/models/${model.id}/cloud.ply`, download: `model-${model.id}.ply`, "data-testid": "model-download" }, "download PLY")),
      h("p", { class: "small" }, "Views: ", ...views.flatMap((v, i) => [i ? ", " : "", h("a", { href: `#/dash/grasp/${String(v.view_id)}` }, `#${String(v.view_id)}`)])),
      grasps.length ? graspTable : h("p", { class: "muted small" }, "No grasps were carried onto this model (its views have no gripper pose)."));
    try {
      // the model's frame is its first view's
      const [{ data }, frame] = await Promise.all([fetchCloud(`/api/v1/models/${model.id}/cloud.ply`),
        views[0]?.view_id !== undefined ? frameOfRecord(String(views[0].view_id)) : Promise.resolve("auto" as const)]);
      if (selected !== model.id) return;
      viewer.setFrame(frame);
      viewer.addCloud(data, "ply");
    } catch (error) {
      modelInfo.append(errorLine(messageOf(error), "model-cloud-error"));
    }
  }

  async function loadModels(): Promise<void> {
    try {
      const models = await call(client.GET("/api/v1/models", { params: { query: { study_id: studyId } } }));
      const byObject = new Map<string, ModelOut[]>();
      for (const m of models) {
        const key = m.object_id !== null ? objectName.get(m.object_id) ?? m.label : m.label;
        byObject.set(key, [...(byObject.get(key) ?? []), m]);
      }
      const { root: t, body } = table("models-table", ["object", "model", "views", "points", "grasps", "best success rate", ""]);
      for (const [name, group] of [...byObject.entries()].sort(([a], [b]) => a.localeCompare(b))) {
        group.forEach((m, i) => {
          const grasps = (m.grasps ?? []) as ModelGrasp[];
          const best = grasps.length ? Math.max(...grasps.map((g) => g.success_rate ?? 0)) : null;
          const open = h("button", { type: "button", "data-testid": `model-open-${m.id}` }, "Show") as HTMLButtonElement;
          open.onclick = () => void showModel(m);
          body.append(h("tr", { "data-testid": `models-row-${m.id}` },
            h("td", { class: "crowd-text" }, i === 0 ? `${name} (${group.length} model${group.length === 1 ? "" : "s"})` : ""),
            h("td", {}, `#${m.id}`), h("td", { class: "num" }, String((m.views ?? []).length)),
            h("td", { class: "num" }, m.points.toLocaleString()), h("td", { class: "num" }, String(grasps.length)),
            h("td", { class: "num" }, best === null ? "–" : pct(best, 0)), h("td", {}, open)));
        });
      }
      list.replaceChildren(models.length ? t : h("p", { class: "muted", "data-testid": "models-none" },
        "No models yet for this study. Build them above: every successful, labelled grasp record takes part."));
      const pick = models.find((m) => m.id === selected) ?? models[0];
      if (pick) await showModel(pick);
      else {
        viewer.clearClouds();
        viewer.setGrasps([]);
      }
    } catch (error) {
      list.replaceChildren(errorLine(messageOf(error)));
    }
  }

  root.replaceChildren(h("section", { "data-testid": "page-models" },
    h("h1", {}, "Object models"),
    h("p", { class: "muted" }, "A build merges each object's views into 3D models (Algorithm 1) and carries the grasps onto them. Recognition uses the active models."),
    h("div", { class: "card" }, h("div", { class: "row" }, picker.root, inlineField("Mode", mode, "auto"), buildButton), buildStatus, buildResult),
    h("section", {}, h("h2", {}, "Models per object"), list),
    h("section", { class: "dash-columns" }, h("div", {}, viewerHost,
      h("p", { class: "muted small" }, "The green gripper is the grasp with the best success rate; the others are faded.")), h("div", { class: "card" }, modelInfo))));

  // a build started earlier that was still running when the researcher left this page
  const lastBuild = Number(localStorage.getItem(LAST_BUILD_KEY));
  if (lastBuild > 0) {
    void call(client.GET("/api/v1/jobs/{job_id}", { params: { path: { job_id: lastBuild } } }))
      .then((job) => (job.status === "queued" || job.status === "running" ? followBuild(job) : localStorage.removeItem(LAST_BUILD_KEY)))
      .catch(() => localStorage.removeItem(LAST_BUILD_KEY));
  }
  await loadModels();
  return () => {
    progress?.stop();
    viewer.dispose();
  };
}
