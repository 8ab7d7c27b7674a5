// One grasp record: its segmented cloud in 3D with the gripper drawn at the recorded pose, the finger forces
// over the grasp, the participant's label, pickup and placement, and the researcher's fixes to them.

import { h } from "../../dom";
import type { Chart } from "../charts";
import { call, client, messageOf, type Schemas } from "../client";
import { withProgress } from "../forms";
import { CloudViewer, fetchCloud } from "../viewer/cloud-viewer";
import { errorLine, facts, num, yesNo } from "./data-common";

type Grasp = Schemas["GraspOut"];
type ObjectOut = Schemas["ObjectOut"];

interface PoseRecord {
  frame?: string;
  position?: number[];
  orientation?: number[];
}

/** The finger-force series the record holds: `{finger: [[t, f], …]}` with at least one sample. */
function forceSeries(grasp: Grasp): Record<string, number[][]> {
  const out: Record<string, number[][]> = {};
  for (const [finger, series] of Object.entries(grasp.finger_forces ?? {})) {
    if (!Array.isArray(series)) continue;
    const samples = series.filter((s): s is number[] => Array.isArray(s) && s.length >= 2 && s.every((v) => typeof v === "number"));
    if (samples.length) out[finger] = samples;
  }
  return out;
}

function validPose(pose: PoseRecord | null | undefined): pose is Required<Pick<PoseRecord, "position" | "orientation">> & PoseRecord {
  return !!pose && Array.isArray(pose.position) && pose.position.length === 3 && Array.isArray(pose.orientation) && pose.orientation.length === 4;
}

export async function mount(root: HTMLElement, args: string[]): Promise<() => void> {
  const id = Number(args[0]);
  if (!Number.isInteger(id) || id < 1) {
    root.replaceChildren(errorLine("No such record: the address should end in the record's number, e.g. #/dash/grasp/12."));
    return () => undefined;
  }
  const [grasp, objects] = await Promise.all([
    call(client.GET("/api/v1/grasps/{grasp_id}", { params: { path: { grasp_id: id } } })),
    call(client.GET("/api/v1/objects")) as Promise<ObjectOut[]>,
  ]);
  const objectName = new Map(objects.map((o) => [o.id, o.name]));
  let chart: Chart | null = null;

  const viewerHost = h("div", { class: "viewer-host" });
  const viewer = new CloudViewer(viewerHost, "grasp-viewer");
  viewer.setFrame(grasp.source === "import" ? "auto" : "z-up");
  const cloudNote = h("p", { class: "muted small", "data-testid": "grasp-cloud-note" }, "Loading the point cloud…");
  const pose = grasp.gripper_pose as PoseRecord | null;
  if (validPose(pose)) viewer.setGrasps([{ position: pose.position, quaternion: pose.orientation, look: "highlight" }]);
  void fetchCloud(`/api/v1/grasps/${id}/cloud.ply`).then(({ data }) => {
    const n = viewer.addCloud(data, "ply");
    cloudNote.textContent = `${n.toLocaleString()} points${grasp.cloud_has_color ? " with colour" : ""}, frame ${pose?.frame ?? grasp.sensor_frame ?? "base_link"}. `
      + (validPose(pose) ? "The gripper (green) is drawn at the recorded tool-frame pose." : "This record has no gripper pose.");
  }).catch((error) => cloudNote.replaceChildren(errorLine(messageOf(error), "grasp-cloud-error")));

  const forces = forceSeries(grasp);
  const forcesHost = h("div", { "data-testid": "grasp-forces" });
  // ECharts is fetched only for a record that has forces to plot
  if (Object.keys(forces).length) {
    void import("../charts").then(({ forceChart }) => {
      if (forcesHost.isConnected) chart = forceChart(forcesHost, forces);
    }).catch((error) => forcesHost.replaceChildren(errorLine(messageOf(error))));
  } else forcesHost.append(h("p", { class: "muted", "data-testid": "grasp-no-forces" }, "No finger forces were recorded with this grasp (imported records carry none)."));

  // the researcher's corrections: the label and the canonical object
  const labelInput = h("input", { type: "text", "data-testid": "field-raw_label", value: grasp.raw_label ?? "" }) as HTMLInputElement;
  const objectSelect = h("select", { "data-testid": "field-object_id" }, h("option", { value: "" }, "(not mapped)"),
    ...objects.map((o) => h("option", { value: String(o.id) }, o.name))) as HTMLSelectElement;
  objectSelect.value = grasp.object_id === null ? "" : String(grasp.object_id);
  const saveStatus = h("div", { "data-testid": "grasp-save-status", role: "status" });
  const save = h("button", { type: "button", class: "primary", "data-testid": "grasp-save" }, "Save label and object") as HTMLButtonElement;
  save.onclick = () => void withProgress(save, "Saving…", saveStatus, async () => {
    const body: { raw_label?: string; object_id?: number } = {};
    if (labelInput.value.trim() && labelInput.value !== (grasp.raw_label ?? "")) body.raw_label = labelInput.value.trim();
    if (objectSelect.value && Number(objectSelect.value) !== grasp.object_id) body.object_id = Number(objectSelect.value);
    if (!Object.keys(body).length) {
      saveStatus.replaceChildren(h("span", { class: "muted small" }, "Nothing changed."));
      return;
    }
    const updated = await call(client.PATCH("/api/v1/grasps/{grasp_id}", { params: { path: { grasp_id: id } }, body }));
    Object.assign(grasp, updated);
    saveStatus.replaceChildren(h("span", { class: "ok small", "data-testid": "grasp-saved" }, "Saved."));
  });

  const position = validPose(pose) ? pose.position.map((v) => num(v, 3)).join(", ") : "–";
  const orientation = validPose(pose) ? pose.orientation.map((v) => num(v, 3)).join(", ") : "–";
  root.replaceChildren(h("section", { "data-testid": "page-grasp", "data-grasp-id": String(id) },
    h("p", {}, h("a", { href: "#/dash/grasps", "data-testid": "grasp-back" }, "‹ All records")),
    h("h1", {}, `Grasp record #${id}`),
    h("div", { class: "dash-columns", style: "grid-template-columns:minmax(0,3fr) minmax(0,2fr)" },
      h("div", {}, viewerHost, cloudNote),
      h("div", { class: "card" },
        facts("grasp-facts", [
          ["Label (participant's words)", h("span", { class: "crowd-text", "data-testid": "grasp-raw-label" }, grasp.raw_label ?? "(none)")],
          ["Object", grasp.object_id === null ? "not mapped yet" : objectName.get(grasp.object_id) ?? `#${grasp.object_id}`],
          ["Picked up", h("span", { "data-testid": "grasp-success" }, yesNo(grasp.success))],
          ["Lift height", grasp.lift_height === null ? "–" : `${num(grasp.lift_height, 3)} m`],
          ["Placement", grasp.placement_section === null ? "not placed" : `section ${grasp.placement_section}, ${grasp.placement_hit ? "hit the highlighted one" : "missed the highlighted one"}`],
          ["Arm", grasp.arm ?? "–"],
          ["Gripper position (m)", position],
          ["Gripper orientation (x, y, z, w)", orientation],
          ["Captured", new Date(grasp.captured_at).toLocaleString()],
          ["Session", grasp.session_id === null ? `none (${grasp.source})` : h("span", {}, `#${grasp.session_id}`)],
          ["Study", grasp.study_id === null ? "none" : h("a", { href: `#/dash/study/${grasp.study_id}` }, `#${grasp.study_id}`)],
          ["Cloud", `${grasp.cloud_points} points, ${grasp.cloud_format.toUpperCase()}, sha256 ${grasp.cloud_sha256.slice(0, 12)}…`],
        ]),
        h("p", {},
          h("a", { href: `/api/v1/grasps/${id}/cloud.pcd`, download: `grasp-${id}.pcd`, "data-testid": "grasp-download-pcd" }, "Download PCD"), " · ",
          h("a", { href: `/api/v1/grasps/${id}/cloud.ply`, download: `grasp-${id}.ply` }, "PLY"), " · ",
          h("a", { href: `#/dash/recognize/${id}`, "data-testid": "grasp-recognize" }, "Recognise this record")))),
    h("section", {}, h("h2", {}, "Finger forces over the grasp"), forcesHost),
    h("section", { class: "card" }, h("h2", {}, "Correct the label"),
      h("div", { class: "dash-form" },
        h("div", { class: "field" }, h("label", {}, "Label"), labelInput),
        h("div", { class: "field" }, h("label", {}, "Object"), objectSelect),
        h("div", { class: "row" }, save), saveStatus))));
  return () => {
    chart?.dispose();
    viewer.dispose();
  };
}
