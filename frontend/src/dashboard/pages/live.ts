// Live monitoring: the sessions running now in the researcher's studies (participant, condition, robot,
// time left, score, grasps so far), refreshed every few seconds, each with a watch-only view and a way
// to end it with a reason; below, every robot's health (bridge reachable, simulation rate, spool, last grasp).

import { clock, h, when } from "../../dom";
import { call, client, messageOf, type Schemas } from "../client";
import { Form, table } from "../forms";

type LiveSession = Schemas["SessionOut"];
type Health = Schemas["RobotHealthOut"];

const SESSIONS_EVERY_MS = 3000;
const HEALTH_EVERY_MS = 10000;

function ago(iso: string | null | undefined): string {
  if (!iso) return "never";
  const s = Math.max(0, (Date.now() - Date.parse(iso)) / 1000);
  if (s < 90) return `${Math.round(s)} s ago`;
  if (s < 5400) return `${Math.round(s / 60)} min ago`;
  return when(iso);
}

export async function mount(root: HTMLElement): Promise<() => void> {
  const timers: number[] = [];
  const studies = await call(client.GET("/api/v1/studies", { params: { query: { include_past: true } } }));
  const studyName = (id: number) => studies.find((s) => s.id === id)?.name ?? `study ${id}`;
  const studyFilter = h("select", { "data-testid": "live-study-filter" }, h("option", { value: "" }, "All my studies"),
    ...studies.map((s) => h("option", { value: String(s.id) }, s.name))) as HTMLSelectElement;
  studyFilter.style.width = "auto";
  studyFilter.style.display = "inline-block";
  const sessionsBox = h("div", { "data-testid": "live-sessions" }, h("p", { class: "muted" }, "Loading…"));
  const sessionsNote = h("p", { class: "muted small", "data-testid": "live-updated" });
  const healthBox = h("div", { "data-testid": "robot-health" }, h("p", { class: "muted" }, "Checking the robots…"));
  /** a session whose end form is open is not redrawn under the researcher's typing */
  const ending = new Map<number, HTMLElement>();
  let shown: LiveSession[] = [];
  let fetchedAt = Date.now();

  function endForm(session: LiveSession, row: HTMLElement): HTMLElement {
    const cell = h("td", { colspan: "9" });
    const form = new Form(`end-form-${session.id}`, [
      { name: "reason", label: `Why end ${session.participant ?? "this participant"}'s session?`, placeholder: "e.g. the robot is stuck; the participant asked",
        hint: "Stored with the session (end_reason) and shown in the session log export." },
    ], "End session now", async (values) => {
      const reason = String(values.reason).trim();
      await call(client.POST("/api/v1/sessions/{session_id}/end", { params: { path: { session_id: session.id } },
        body: reason ? { reason } : null }));
      ending.delete(session.id);
      cell.parentElement?.remove();
      row.remove();
      await refreshSessions();
    }, "Ending…");
    const cancel = h("button", { type: "button", "data-testid": `end-cancel-${session.id}` }, "Keep it running");
    cancel.onclick = () => {
      ending.delete(session.id);
      cell.parentElement?.remove();
    };
    form.root.querySelector(".row")?.append(cancel);
    cell.append(form.root);
    return h("tr", { class: "end-row", "data-testid": `end-row-${session.id}` }, cell);
  }

  function renderSessions(): void {
    if (!shown.length) {
      sessionsBox.replaceChildren(h("p", { class: "muted", "data-testid": "live-empty" }, "No session is running right now."));
      return;
    }
    const t = table("live-table", ["Session", "Participant", "Study", "Condition", "Robot", "Time left", "Score", "Grasps", ""]);
    for (const s of shown) {
      const watch = h("a", { class: "button primary", href: `#/dash/watch/${s.id}`, "data-testid": `watch-${s.id}` }, "Watch");
      const end = h("button", { type: "button", class: "danger", "data-testid": `end-${s.id}` }, "End…") as HTMLButtonElement;
      const left = s.seconds_left == null ? "unlimited" : clock(s.seconds_left - (Date.now() - fetchedAt) / 1000);
      const row = h("tr", { "data-testid": `live-row-${s.id}` },
        h("td", {}, `#${s.id}`), h("td", {}, s.participant ?? "—"), h("td", {}, studyName(s.study_id)), h("td", {}, s.condition ?? "—"),
        h("td", {}, s.robot ?? `robot ${s.robot_id}`), h("td", { class: "num", "data-testid": `time-left-${s.id}` }, left),
        h("td", { class: "num", "data-testid": `score-${s.id}` }, String(s.score)),
        h("td", { class: "num", "data-testid": `grasps-${s.id}` }, String(s.grasp_count)),
        h("td", {}, h("div", { class: "row" }, watch, end)));
      t.body.append(row);
      const open = ending.get(s.id);
      if (open) t.body.append(open);
      end.onclick = () => {
        if (ending.has(s.id)) return;
        const formRow = endForm(s, row);
        ending.set(s.id, formRow);
        row.after(formRow);
        (formRow.querySelector("[data-testid=field-reason]") as HTMLInputElement | null)?.focus();
      };
    }
    sessionsBox.replaceChildren(t.root);
  }

  async function refreshSessions(): Promise<void> {
    try {
      shown = await call(client.GET("/api/v1/sessions", { params: { query: {
        status: "live", ...(studyFilter.value ? { study_id: Number(studyFilter.value) } : {}) } } }));
      fetchedAt = Date.now();
      for (const id of [...ending.keys()]) if (!shown.some((s) => s.id === id)) ending.delete(id);
      renderSessions();
      sessionsNote.textContent = `Updated ${new Date().toLocaleTimeString()}; refreshes every ${SESSIONS_EVERY_MS / 1000} seconds.`;
    } catch (error) {
      sessionsNote.replaceChildren(h("span", { class: "error" }, messageOf(error)));
    }
  }

  function renderHealth(rows: Health[]): void {
    if (!rows.length) {
      healthBox.replaceChildren(h("p", { class: "muted" }, "No robots are registered."));
      return;
    }
    const t = table("health-table", ["Robot", "Bridge", "Reachable", "Simulation", "Spooled records", "Clients", "Last heartbeat", "Last grasp"]);
    for (const r of rows) t.body.append(h("tr", { "data-testid": `health-row-${r.robot_id}`, "data-reachable": String(r.reachable) },
      h("td", {}, `${r.name} (${r.kind})`), h("td", { class: "small" }, r.bridge_url),
      h("td", {}, h("span", { class: `status-dot${r.reachable ? " ok" : ""}` }), r.reachable ? "yes" : `no${r.reachable_detail ? `: ${r.reachable_detail}` : ""}`),
      h("td", { class: "num" }, r.sim_rate_hz == null ? (r.kind === "sim" ? "—" : "real robot") : `${Math.round(r.sim_rate_hz)} Hz`),
      h("td", { class: "num" }, r.spooled_records == null ? "—" : String(r.spooled_records)),
      h("td", { class: "num" }, r.connected_clients == null ? "—" : String(r.connected_clients)),
      h("td", {}, ago(r.last_heartbeat_at)), h("td", {}, ago(r.last_grasp_at))));
    healthBox.replaceChildren(t.root, h("p", { class: "muted small" }, `Checked ${new Date().toLocaleTimeString()}; every ${HEALTH_EVERY_MS / 1000} seconds.`));
  }

  async function refreshHealth(): Promise<void> {
    try {
      renderHealth(await call(client.GET("/api/v1/robots/health")));
    } catch (error) {
      healthBox.replaceChildren(h("p", { class: "error" }, messageOf(error)));
    }
  }

  studyFilter.onchange = () => void refreshSessions();
  root.replaceChildren(
    h("section", { "data-testid": "page-live" },
      h("h1", {}, "Live sessions"),
      h("p", { class: "muted" }, "Everyone driving a robot in your studies right now. Watch shows their camera and the robot without taking control."),
      h("div", { class: "row" }, h("span", { class: "small" }, "Study"), studyFilter), sessionsBox, sessionsNote),
    h("section", {}, h("h2", {}, "Robot health"), healthBox));
  await Promise.all([refreshSessions(), refreshHealth()]);
  timers.push(window.setInterval(() => void refreshSessions(), SESSIONS_EVERY_MS));
  timers.push(window.setInterval(() => void refreshHealth(), HEALTH_EVERY_MS));
  // the clock ticks between refreshes
  timers.push(window.setInterval(() => {
    for (const s of shown) {
      const cell = sessionsBox.querySelector(`[data-testid=time-left-${s.id}]`);
      if (cell && s.seconds_left != null) cell.textContent = clock(s.seconds_left - (Date.now() - fetchedAt) / 1000);
    }
  }, 1000));
  return () => timers.forEach((t) => window.clearInterval(t));
}
