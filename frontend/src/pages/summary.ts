// After a session: the score, what was picked, and thanks.

import { api } from "../api";
import { h } from "../dom";

const REASONS: Record<string, string> = {
  time_up: "Time's up: your session has ended.",
  ended_by_participant: "You ended the session.",
  ended_by_researcher: "The researcher ended the session.",
};

export async function summaryPage(app: HTMLElement, sessionId: number): Promise<void> {
  const session = await api.session(sessionId);
  const picked = session.grasps.filter((g) => g.success);
  const list = h("ul", { class: "picked", "data-testid": "summary-grasps" });
  for (const g of picked) {
    const extras = [g.placement_hit ? "placed in the green section" : "", g.bonus_points ? `wanted object, +${g.bonus_points}` : ""].filter(Boolean);
    list.append(h("li", {}, h("strong", {}, g.raw_label || "an unlabelled object"), extras.length ? ` · ${extras.join(" · ")}` : ""));
  }
  if (!picked.length) list.append(h("li", { class: "muted" }, "No pickups this time. It gets easier with practice!"));
  app.replaceChildren(h("section", { class: "card summary", "data-testid": "summary" },
    h("p", { class: "muted", "data-testid": "summary-reason" }, REASONS[session.end_reason ?? ""] ?? "Your session has ended."),
    h("h1", {}, "Thank you!"),
    h("p", {}, "Every object you picked and labelled teaches robots to recognise things in our homes."),
    h("p", { class: "score-big" }, "Your score: ", h("strong", { "data-testid": "summary-score" }, String(session.score))),
    h("h2", {}, `Objects you picked (${picked.length})`), list,
    h("p", {}, h("a", { href: "#/studies", class: "button primary", "data-testid": "back-to-studies" }, "Back to studies"))));
}
