// Watch a live session without controlling it: the robot's camera feed and the 3D robot, over rosbridge
// with the `watch`-level MAC the backend issues to staff (the bridge refuses control ops to watchers).
// Reuses the teleop page's link (reconnection, auth), camera list and 3D scene, with none of its controls.

import { clock, h } from "../../dom";
import type { SessionStart } from "../../api";
import { CAMERAS, type CameraId } from "../../teleop/cameras";
import { GrantRefused, RobotLink, type LinkState } from "../../teleop/link";
import { ControlScene } from "../../teleop/scene";
import { call, client, DashboardApiError, type Schemas } from "../client";
import { Form } from "../forms";

interface CompressedImage {
  format: string;
  data: string;
}

interface JointState {
  name: string[];
  position: number[];
}

export async function mount(root: HTMLElement, args: string[]): Promise<() => void> {
  const sessionId = Number(args[0]);
  const cleanups: (() => void)[] = [];
  let session: Schemas["SessionOut"] = await call(client.GET("/api/v1/sessions/{session_id}", { params: { path: { session_id: sessionId } } }));

  const back = h("p", { class: "small" }, h("a", { href: "#/dash/live" }, "‹ Live sessions"));
  if (session.status !== "live") {
    root.replaceChildren(h("section", { "data-testid": "page-watch" }, back, h("h1", {}, `Session #${sessionId}`),
      h("p", { class: "muted", "data-testid": "watch-ended" }, `This session has ended${session.end_reason ? ` (${session.end_reason})` : ""}.`)));
    return () => undefined;
  }

  // -- the robot link, with watch-level grants ------------------------------------------------
  const grant = async (): Promise<SessionStart> => {
    try {
      const w = await call(client.POST("/api/v1/sessions/{session_id}/watch", { params: { path: { session_id: sessionId } } }));
      return { session_id: w.session_id, robot_url: w.robot_url, robot_id: w.robot_id, interface: "watch", ends_at: w.ends_at ?? null, auth: w.auth };
    } catch (error) {
      if (error instanceof DashboardApiError && error.status === 409) throw new GrantRefused("ended", error.message);
      if (error instanceof DashboardApiError && (error.status === 403 || error.status === 404)) throw new GrantRefused("refused", error.message);
      throw error;
    }
  };
  const linkPill = h("span", { class: "pill", "data-testid": "watch-link" }, "Connecting…");
  const link = new RobotLink(grant, (state) => showState(state));
  cleanups.push(() => link.stop());

  // -- camera ----------------------------------------------------------------------------------
  let camera: CameraId = "head";
  let frames = 0;
  const image = h("img", { class: "camera-image", alt: "Live picture from the robot's camera", "data-testid": "watch-camera-image" }) as HTMLImageElement;
  const waiting = h("div", { class: "camera-waiting", "data-testid": "watch-camera-waiting" }, "Waiting for the camera…");
  const stage = h("div", { class: "camera-stage", "data-testid": "watch-camera" }, image, waiting);
  stage.style.cursor = "default";
  const cameraButtons = new Map<CameraId, HTMLButtonElement>();
  const cameraBar = h("div", { class: "segmented", role: "group", "aria-label": "Camera" });
  let unsubscribeCamera: (() => void) | null = null;
  const watchCamera = (id: CameraId) => {
    camera = id;
    unsubscribeCamera?.();
    waiting.hidden = false;
    waiting.textContent = "Waiting for the camera…";
    for (const [cid, b] of cameraButtons) b.classList.toggle("selected", cid === id);
    unsubscribeCamera = link.subscribe(CAMERAS[id].topic, "sensor_msgs/CompressedImage", (m: CompressedImage) => {
      image.src = `data:image/${m.format.includes("png") ? "png" : "jpeg"};base64,${m.data}`;
      frames += 1;
      stage.dataset.frames = String(frames);
      waiting.hidden = true;
    }, 0, 1);
  };
  for (const spec of Object.values(CAMERAS)) {
    const b = h("button", { type: "button", "data-testid": `watch-camera-${spec.id}` }, spec.label) as HTMLButtonElement;
    b.onclick = () => { if (spec.id !== camera) watchCamera(spec.id); };
    cameraButtons.set(spec.id, b);
    cameraBar.append(b);
  }
  watchCamera("head");

  // -- the 3D robot (no markers: nothing here sends goals) --------------------------------------
  const scene = new ControlScene(() => undefined, () => undefined, () => null);
  cleanups.push(() => scene.dispose());
  const joints = new Map<string, number>();
  link.subscribe("/joint_states", "sensor_msgs/JointState", (m: JointState) => {
    m.name.forEach((n, i) => joints.set(n, m.position[i]));
    scene.setJoints(m.name, m.position);
  }, 100, 1);
  link.subscribe("/crowdgrasp/highlighted_section", "std_msgs/Int32", (m: { data: number }) => scene.highlight(m.data), 0, 1);
  const events = h("ol", { class: "small", "data-testid": "watch-events", reversed: "" });
  link.subscribe("/crowdgrasp/grasp_events", "std_msgs/String", (m: { data: string }) => {
    try {
      const e = JSON.parse(m.data) as { type: string; arm?: string; label?: string; success?: boolean; section?: number | null; hit?: boolean };
      const text = `${new Date().toLocaleTimeString()} ${e.type}${e.arm ? ` (${e.arm} arm)` : ""}${e.label ? `: ${e.label}` : ""}`
        + `${e.success === false ? ", failed" : ""}${e.section ? `, section ${e.section}${e.hit ? " (hit)" : ""}` : ""}`;
      events.prepend(h("li", {}, text));  // crowd-written labels stay text
      while (events.children.length > 30) events.lastElementChild?.remove();
      void refreshSession();
    } catch {
      /* not a grasp event */
    }
  }, 0, 10);
  let modelTries = 0;
  const modelTimer = window.setInterval(async () => {
    if (scene.hasRobot || modelTries >= 5 || !link.live) return;
    modelTries += 1;
    try {
      const answer = await link.call<{ urdf: string }>("/crowdgrasp/robot_description", "crowdgrasp/GetRobotDescription", {});
      if (!scene.hasRobot && answer.urdf) {
        scene.loadRobot(answer.urdf);
        scene.setJoints([...joints.keys()], [...joints.values()]);
      }
    } catch {
      /* a real robot may not offer it: the table still shows */
    }
  }, 1000);
  cleanups.push(() => window.clearInterval(modelTimer));

  // -- the session's numbers and ending it --------------------------------------------------------
  const timeLeft = h("strong", { "data-testid": "watch-time-left" });
  const score = h("strong", { "data-testid": "watch-score" }, String(session.score));
  const grasps = h("strong", { "data-testid": "watch-grasps" }, String(session.grasp_count));
  const ended = h("div", { class: "banner warning", "data-testid": "watch-over", hidden: "" });
  const endsAt = session.ends_at ? Date.parse(session.ends_at) : null;
  const tick = () => { timeLeft.textContent = endsAt === null ? "unlimited" : clock((endsAt - Date.now()) / 1000); };
  tick();
  const tickTimer = window.setInterval(tick, 1000);
  cleanups.push(() => window.clearInterval(tickTimer));
  async function refreshSession(): Promise<void> {
    try {
      session = await call(client.GET("/api/v1/sessions/{session_id}", { params: { path: { session_id: sessionId } } }));
    } catch {
      return;
    }
    score.textContent = String(session.score);
    grasps.textContent = String(session.grasp_count);
    if (session.status !== "live") over(`The session has ended${session.end_reason ? ` (${session.end_reason})` : ""}.`);
  }
  const sessionTimer = window.setInterval(() => void refreshSession(), 4000);
  cleanups.push(() => window.clearInterval(sessionTimer));

  function over(message: string): void {
    ended.hidden = false;
    ended.textContent = message;
    link.stop();
    waiting.hidden = false;
    waiting.textContent = "The session is over.";
    endForm.root.hidden = true;
  }

  const endForm = new Form("watch-end-form", [
    { name: "reason", label: "End this session", placeholder: "Why? (stored with the session)", hint: "The participant is told their session has ended." },
  ], "End session now", async (values) => {
    const reason = String(values.reason).trim();
    session = await call(client.POST("/api/v1/sessions/{session_id}/end", { params: { path: { session_id: sessionId } }, body: reason ? { reason } : null }));
    over(`You ended the session${session.end_reason ? ` (${session.end_reason})` : ""}.`);
  }, "Ending…");

  function showState(state: LinkState): void {
    linkPill.className = `pill ${state.kind}`;
    root.querySelector("[data-testid=page-watch]")?.setAttribute("data-link", state.kind);
    switch (state.kind) {
      case "connecting": linkPill.textContent = "Connecting…"; break;
      case "live": linkPill.textContent = "Watching"; break;
      case "lost":
        linkPill.textContent = `Link lost: retrying in ${state.retryInSeconds} s`;
        waiting.hidden = false;
        waiting.textContent = "No picture: the link to the robot is down.";
        break;
      case "ended": linkPill.textContent = "Session over"; void refreshSession(); over(state.message); break;
      case "refused": linkPill.textContent = "Refused"; waiting.hidden = false; waiting.textContent = `The robot refused to let us watch: ${state.message}`; break;
      case "busy": linkPill.textContent = "Busy"; waiting.hidden = false; waiting.textContent = state.message; break;
    }
  }

  root.replaceChildren(h("section", { "data-testid": "page-watch", "data-session-id": String(sessionId) }, back,
    h("h1", {}, `Watching session #${sessionId}`),
    h("div", { class: "teleop-bar" },
      h("div", { class: "timer" }, h("span", { class: "muted small" }, "Time left"), timeLeft),
      h("div", { class: "score" }, h("span", { class: "muted small" }, "Score"), score),
      h("div", { class: "score" }, h("span", { class: "muted small" }, "Grasps"), grasps),
      h("div", { class: "link-info" }, h("span", { class: "small" }, `${session.participant ?? "participant"} · ${session.condition ?? ""} · ${session.robot ?? ""}`), linkPill)),
    ended,
    h("div", { class: "watch-grid" },
      h("section", { class: "panel" }, h("div", { class: "panel-head" }, h("h2", {}, "Camera"), cameraBar), stage),
      h("section", { class: "panel" }, h("div", { class: "panel-head" }, h("h2", {}, "Robot")),
        scene.available ? scene.canvas : h("p", { class: "muted" }, "This browser cannot draw the 3D view (WebGL is off)."))),
    h("div", { class: "dash-columns" },
      h("section", { class: "panel" }, h("h2", {}, "What happened"), events),
      h("section", { class: "panel" }, endForm.root))));
  link.start();
  return () => cleanups.forEach((c) => c());
}
