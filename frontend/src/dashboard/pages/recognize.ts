// Recognition playground: upload a PCD or PLY, or pick a stored record (its cloud.pcd is downloaded and
// uploaded), and see the answer ("unknown" with its reason when the cloud resembles no model), the ranked
// candidates, and the grasps the API planned for it drawn on the query cloud (the first, the one a robot
// executes first, highlighted), with why each considered grasp was kept or dropped. `#/dash/recognize/<record id>`.

import { h } from "../../dom";
import { messageOf } from "../client";
import { table, withProgress } from "../forms";
import { CloudViewer, fetchCloud, type CloudFormat, type FrameHint } from "../viewer/cloud-viewer";
import type { GraspMark } from "../viewer/cloud-viewer";
import { checkboxLabel, frameOfRecord, HIGHLIGHT_ROW, num, pct, postForm, studyPicker } from "./data-common";

interface Candidate {
  label?: string;
  model_id?: number | string | null;
  score?: number | null;
  s_err?: number | null;
  d_err?: number | null;
  c_err?: number | null;
  overlap?: number | null;
}

interface Recognition {
  label?: string | null;
  reason?: string | null;
  model_id?: number | null;
  score?: number | null;
  candidates?: Candidate[];
  grasps?: PlannedGrasp[];
  grasp_planning?: Planning | null;
  ms?: number;
}

interface PlannedGrasp {
  grasp_id?: string | null;
  model_id?: number | string | null;
  position?: number[];
  quaternion_xyzw?: number[];
  success_rate?: number;
  attempts?: number;
  successes?: number;
  corrections?: string[];
  rest_pose?: { as_query?: boolean; stood_up?: boolean; registration_tilt_deg?: number } | null;
}

interface Planning {
  planned?: boolean;
  up?: string | null;
  skipped_corrections?: string[];
  grasps?: { grasp_id?: string | null; model_id?: number | string; kept?: boolean; why?: string; corrections?: string[] }[];
}

/** The planned grasps in the API's order (best first): the first is the one a robot tries first. */
function plannedMarks(grasps: PlannedGrasp[]): GraspMark[] {
  return grasps.filter((g) => g.position?.length === 3 && g.quaternion_xyzw?.length === 4)
    .map((g, i) => ({ position: g.position!, quaternion: g.quaternion_xyzw!, look: i === 0 ? "highlight" : "faded" }));
}

/** PLY files start with "ply"; anything else is taken as PCD (the API checks it either way). */
function formatOf(data: ArrayBuffer, name: string): CloudFormat {
  const head = new TextDecoder().decode(data.slice(0, 3));
  return head === "ply" || /\.ply$/i.test(name) ? "ply" : "pcd";
}

export async function mount(root: HTMLElement, args: string[]): Promise<() => void> {
  let studyId: number | null = null;
  const picker = await studyPicker((id) => { studyId = id; }, "The global models");
  studyId = picker.value;

  const fileInput = h("input", { type: "file", accept: ".pcd,.ply", "data-testid": "field-cloud", style: "display:inline-block;width:auto;margin:0" }) as HTMLInputElement;
  const recordInput = h("input", { type: "number", min: "1", placeholder: "record #", "data-testid": "field-record", value: args[0] ?? "", style: "display:inline-block;width:8rem;margin:0" }) as HTMLInputElement;
  const openSet = h("input", { type: "checkbox", checked: "", "data-testid": "field-open_set" }) as HTMLInputElement;
  const supportPlane = h("input", { type: "text", placeholder: "table height, or a b c d", "data-testid": "field-support_plane",
    title: "The plane the object rests on, in the cloud's frame: a table height (+z up) or a x + b y + c z + d = 0. Grasps are planned clear of it.",
    style: "display:inline-block;width:12rem;margin:0" }) as HTMLInputElement;
  const uploadButton = h("button", { type: "button", class: "primary", "data-testid": "recognize-upload" }, "Recognise the file") as HTMLButtonElement;
  const recordButton = h("button", { type: "button", "data-testid": "recognize-record" }, "Recognise the record") as HTMLButtonElement;
  const status = h("div", { "data-testid": "recognize-status", role: "status" });
  const answer = h("div", { "data-testid": "recognize-answer" });
  const candidatesHost = h("section", { "data-testid": "recognize-candidates" });
  const graspsHost = h("section", { "data-testid": "recognize-grasps" });
  const viewerHost = h("div", { class: "viewer-host" });
  const viewer = new CloudViewer(viewerHost, "recognize-viewer");

  async function recognise(data: ArrayBuffer, name: string, frame: FrameHint = "auto"): Promise<void> {
    answer.replaceChildren();
    candidatesHost.replaceChildren();
    graspsHost.replaceChildren();
    viewer.clearClouds();
    viewer.setGrasps([]);
    viewer.setFrame(frame);
    try {
      viewer.addCloud(data, formatOf(data, name));
    } catch (error) {
      // the API gives the authoritative answer about a bad file; the preview only shows what it can
      status.replaceChildren(h("span", { class: "muted small" }, `No preview: ${messageOf(error)}`));
    }
    const form = new FormData();
    form.append("cloud", new Blob([data]), name);
    if (studyId !== null) form.append("study_id", String(studyId));
    form.append("open_set", String(openSet.checked));
    if (supportPlane.value.trim()) form.append("support_plane", supportPlane.value.trim());
    const started = performance.now();
    show(await postForm<Recognition>("/api/v1/recognitions", form), name, performance.now() - started);
  }

  function show(r: Recognition, name: string, wallMs: number): void {
    const unknown = !r.label || r.label === "unknown";
    const candidates = [...(r.candidates ?? [])];
    const { root: t, body } = table("candidates-table", ["rank", "label", "model", "s_err", "distance error", "colour error", "overlap", "score"]);
    candidates.forEach((c, i) => body.append(h("tr", { "data-testid": `candidates-row-${i}`, ...(!unknown && c.model_id === r.model_id ? { style: HIGHLIGHT_ROW } : {}) },
      h("td", {}, String(i + 1)), h("td", { class: "crowd-text" }, c.label ?? ""),
      h("td", {}, c.model_id === null || c.model_id === undefined ? "–" : h("a", { href: `#/dash/models/${c.model_id}` }, `#${c.model_id}`)),
      h("td", { class: "num" }, num(c.s_err, 3)), h("td", { class: "num" }, num(c.d_err, 4)), h("td", { class: "num" }, num(c.c_err, 3)),
      h("td", { class: "num" }, pct(c.overlap, 0)), h("td", { class: "num" }, num(c.score, 3)))));
    const marks = plannedMarks(r.grasps ?? []);
    viewer.setGrasps(marks);
    showGrasps(r);
    answer.replaceChildren(
      h("div", { class: "card" },
        h("p", { class: "big" }, `${name} is `, h("strong", { class: "crowd-text", "data-testid": "recognize-label" }, unknown ? "unknown" : r.label ?? ""),
          unknown ? "" : ` (model #${r.model_id}, score ${num(r.score, 3)})`),
        unknown ? h("p", { "data-testid": "recognize-reason" }, r.reason ?? "It resembles no model closely enough.") : null,
        h("p", { class: "muted small" }, `${marks.length} planned grasp${marks.length === 1 ? "" : "s"} drawn on the cloud (green: the first a robot tries) · worker ${num(r.ms, 0)} ms, round trip ${wallMs.toFixed(0)} ms`)));
    candidatesHost.replaceChildren(h("h2", {}, "Candidates, best first"),
      h("p", { class: "muted small" }, "s_err = α·norm(distance error) + (1 − α)·norm(colour error), α = 0.5: lowest wins."),
      candidates.length ? t : h("p", { class: "muted" }, "No candidates."));
  }

  function showGrasps(r: Recognition): void {
    const planning = r.grasp_planning;
    const considered = planning?.grasps ?? [];
    const { root: t, body } = table("planned-grasps-table", ["rank", "model", "grasp", "kept", "why", "corrections"]);
    considered.forEach((g, i) => body.append(h("tr", { "data-testid": `planned-grasps-row-${i}`, ...(g.kept ? {} : { class: "muted" }) },
      h("td", {}, String(i + 1)), h("td", {}, g.model_id === undefined ? "–" : h("a", { href: `#/dash/models/${g.model_id}` }, `#${g.model_id}`)),
      h("td", {}, g.grasp_id ?? "–"), h("td", {}, g.kept ? "yes" : "no"), h("td", {}, g.why ?? ""),
      h("td", { class: "small" }, (g.corrections ?? []).join(", ")))));
    const skipped = planning?.skipped_corrections ?? [];
    const note = skipped.length ? h("p", { class: "muted small", "data-testid": "planned-grasps-skipped" },
      `Not applied: ${skipped.join("; ")}. Up was taken as ${planning?.up ?? "+z"}. Give a support plane to plan the grasps clear of the table.`) : "";
    graspsHost.replaceChildren(h("h2", {}, "Grasps considered, in ranking order"), note,
      considered.length ? t : h("p", { class: "muted" }, "No grasps."));
  }

  uploadButton.onclick = () => void withProgress(uploadButton, "Recognising…", status, async () => {
    const file = fileInput.files?.[0];
    if (!file) throw new Error("cloud: choose a PCD or PLY file first.");
    await recognise(await file.arrayBuffer(), file.name);
  });
  recordButton.onclick = () => void withProgress(recordButton, "Recognising…", status, async () => {
    const id = Number(recordInput.value);
    if (!Number.isInteger(id) || id < 1) throw new Error("record: give a grasp record's number.");
    const [{ data }, frame] = await Promise.all([fetchCloud(`/api/v1/grasps/${id}/cloud.pcd`), frameOfRecord(id)]);
    await recognise(data, `record #${id}`, frame);
  });

  root.replaceChildren(h("section", { "data-testid": "page-recognize" },
    h("h1", {}, "Recognition playground"),
    h("p", { class: "muted" }, "What would a robot make of this cloud? Upload a segmented object cloud (PCD or PLY, metres) or pick a stored record."),
    h("div", { class: "card" },
      h("div", { class: "row" }, picker.root, checkboxLabel(openSet, "answer \"unknown\" when nothing fits"),
        h("label", { class: "muted" }, "support plane ", supportPlane)),
      h("div", { class: "row" }, fileInput, uploadButton, h("span", { class: "muted" }, "or"), recordInput, recordButton), status),
    h("div", { class: "dash-columns" }, viewerHost, answer), candidatesHost, graspsHost));
  if (args[0]) recordButton.click();
  return () => viewer.dispose();
}
