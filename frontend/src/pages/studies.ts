// The studies open to the participant, and one study's page: join on the fly or book a time.

import { api, type Study } from "../api";
import { errorBox, h, when } from "../dom";
import { showQueue } from "./queue";
import { primeSound } from "./notify";
import { tutorialFirst } from "./start";

export async function studiesPage(app: HTMLElement): Promise<void> {
  const studies = await api.studies();
  const list = h("div", { class: "grid", "data-testid": "studies" });
  for (const study of studies) {
    list.append(h("a", { class: "card study", href: `#/study/${study.id}`, "data-testid": `study-${study.id}` },
      h("h2", {}, study.name), h("p", {}, study.description || ""),
      h("p", { class: "muted" }, study.session_minutes ? `${study.session_minutes}-minute sessions` : "Sessions without a time limit",
        study.on_the_fly_allowed ? " · join any time" : " · book a time")));
  }
  if (!studies.length) list.append(h("p", { class: "muted" }, "No studies are open right now. Please come back later."));
  app.replaceChildren(h("h1", {}, "Studies you can take part in"),
    h("p", { class: "muted" }, "Pick a study. In each session you drive a robot arm from this page, pick up objects and tell us what they are."),
    list);
}

export async function studyPage(app: HTMLElement, id: number): Promise<void> {
  const study: Study = await api.study(id);
  const status = h("div", { "data-testid": "study-status" });
  const page = h("section", {}, h("h1", {}, study.name), h("p", {}, study.description),
    h("p", { class: "muted" }, study.session_minutes ? `Each session lasts ${study.session_minutes} minutes.` : ""), status);
  const join = async () => {
    try {
      await tutorialFirst(app);
      app.replaceChildren(page);
      showQueue(study, await api.join(study.id), status, join);
    } catch (error) {
      app.replaceChildren(page);
      status.replaceChildren(errorBox(error));
    }
  };
  if (study.on_the_fly_allowed) {
    const joinButton = h("button", { class: "primary big", "data-testid": "join" }, "Join now");
    joinButton.onclick = () => {
      primeSound();
      void join();
    };
    status.append(joinButton, h("p", { class: "muted" }, "You wait in line here; the page tells you when the robot is free."));
  }
  const slots = await api.slots(id).catch(() => []);
  const free = slots.filter((s) => !s.booked && !s.on_the_fly);
  if (free.length) {
    const table = h("ul", { class: "slots", "data-testid": "slots" });
    for (const slot of free) {
      const book = h("button", { "data-testid": `book-${slot.id}` }, "Book");
      book.onclick = async () => {
        try {
          await api.book(slot.id);
          location.hash = "#/appointments";
        } catch (error) {
          status.replaceChildren(errorBox(error));
        }
      };
      table.append(h("li", {}, h("span", {}, when(slot.start)), book));
    }
    page.append(h("h2", {}, study.on_the_fly_allowed ? "Or book a time" : "Book a time"), table);
  }
  app.replaceChildren(page);
}
