// The participant's booked and running appointments.

import { api } from "../api";
import { errorBox, h, when } from "../dom";
import { beginSession, tutorialFirst } from "./start";

export async function appointmentsPage(app: HTMLElement): Promise<void> {
  const [appointments, studies] = await Promise.all([api.appointments(), api.studies().catch(() => [])]);
  const names = new Map(studies.map((s) => [s.id, s.name]));
  const list = h("ul", { class: "slots", "data-testid": "appointments" });
  for (const a of appointments.filter((x) => x.status === "booked" || x.status === "active")) {
    const row = h("li", {}, h("span", {}, `${when(a.slot.start)} · ${names.get(a.study_id) ?? `study ${a.study_id}`} · ${a.status}`));
    const begin = h("button", { class: "primary", "data-testid": `begin-${a.id}` }, "Start");
    begin.onclick = async () => {
      await tutorialFirst(app);
      app.replaceChildren(h("h1", {}, "My appointments"), list);
      await beginSession(a, list);
    };
    const cancel = h("button", { "data-testid": `cancel-${a.id}` }, "Cancel");
    cancel.onclick = async () => {
      await api.cancel(a.id).catch((error) => list.append(errorBox(error)));
      void appointmentsPage(app);
    };
    row.append(begin, ...(a.status === "booked" ? [cancel] : []));
    list.append(row);
  }
  if (!list.children.length) list.append(h("li", { class: "muted" }, "No upcoming appointments."));
  app.replaceChildren(h("h1", {}, "My appointments"),
    h("p", { class: "muted" }, "Start a booked session at its time; you can begin a few minutes early."), list);
}
