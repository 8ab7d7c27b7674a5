// The dashboard's first page: every task of a study, in the order a study runs, each one click away.

import { h } from "../../dom";
import { account } from "../../state";
import { visibleSections } from "../index";

const ORDER_NOTE: Record<string, string> = {
  studies: "1", live: "2", grasps: "3", labels: "4", merges: "5", models: "6", evaluations: "7", report: "8", recognize: "9", admin: "10",
};

export async function mount(root: HTMLElement): Promise<void> {
  const me = account.user;
  const cards = visibleSections().filter((s) => s.name !== "home").map((s) =>
    h("a", { class: "card dash-task", href: `#/dash/${s.name}`, "data-testid": `home-task-${s.name}` },
      h("span", { class: "dash-step" }, ORDER_NOTE[s.name] ?? ""),
      h("strong", {}, s.title),
      h("span", { class: "muted small" }, s.blurb)));
  root.replaceChildren(h("section", { "data-testid": "page-home" },
    h("h1", {}, "Researcher dashboard"),
    h("p", { class: "muted" }, `Signed in as ${me?.display_name ?? ""} (${me?.role ?? ""}). `,
      "A study runs top to bottom: schedule it, watch the sessions, then turn the grasp records into a recognition database."),
    h("div", { class: "dash-tasks" }, ...cards)));
}
