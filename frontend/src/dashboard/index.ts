// The researcher dashboard: its own chunk, loaded by the participant router only for staff. A side nav
// with every task and a section router that loads each page module on demand (`#/dash/<section>/<args…>`).

import css from "./dashboard.css?inline";
import { h } from "../dom";
import { account } from "../state";
import { messageOf } from "./client";

type Teardown = (() => void) | void;
interface PageModule {
  mount(root: HTMLElement, args: string[]): Promise<Teardown>;
}

interface Section {
  name: string;
  title: string;
  /** one line on the home page saying what the section is for */
  blurb: string;
  load: () => Promise<PageModule>;
  adminOnly?: boolean;
  /** not in the nav: opened from another page (a study, a record, a session) */
  hidden?: boolean;
}

export const SECTIONS: Section[] = [
  { name: "home", title: "Overview", blurb: "Start here: every task of a study, in order.", load: () => import("./pages/home") },
  { name: "studies", title: "Studies & scheduling", blurb: "Create a study, its conditions and members; put slots on the calendar; see bookings and the queue.",
    load: () => import("./pages/studies") },
  { name: "study", title: "Study", blurb: "", load: () => import("./pages/study"), hidden: true },
  { name: "live", title: "Live sessions", blurb: "Who is driving a robot now; watch a session; end it; robot health.",
    load: () => import("./pages/live") },
  { name: "watch", title: "Watch a session", blurb: "", load: () => import("./pages/watch"), hidden: true },
  { name: "grasps", title: "Grasp records", blurb: "Every pickup: its point cloud, gripper pose, finger forces and label.",
    load: () => import("./pages/grasps") },
  { name: "grasp", title: "Grasp record", blurb: "", load: () => import("./pages/grasp"), hidden: true },
  { name: "labels", title: "Labels", blurb: "Group the crowd's labels onto objects; see how much labellers agree.",
    load: () => import("./pages/labels") },
  { name: "merges", title: "Merges", blurb: "Judge candidate merges and retrain the merge classifier.", load: () => import("./pages/merges") },
  { name: "models", title: "Models", blurb: "Build object models and look at them with their grasps.", load: () => import("./pages/models") },
  { name: "evaluations", title: "Evaluation", blurb: "Run the recognition protocol; accuracy per iteration and the confusion matrix.",
    load: () => import("./pages/evaluations") },
  { name: "report", title: "Study report", blurb: "A study in figures: sessions, grasps per hour, success and placement rates, label agreement, models, accuracy.",
    load: () => import("./pages/report") },
  { name: "recognize", title: "Recognition", blurb: "Upload a cloud or pick a record and see what it is recognised as.",
    load: () => import("./pages/recognize") },
  { name: "admin", title: "Exports & admin", blurb: "Download session logs, datasets and model clouds; users, roles and robots (admins).",
    load: () => import("./pages/admin") },
];

function sectionNamed(name: string): Section {
  return SECTIONS.find((s) => s.name === name) ?? SECTIONS[0];
}

/** The sections a user's nav shows, in order. */
export function visibleSections(): Section[] {
  const admin = account.user?.role === "admin";
  return SECTIONS.filter((s) => !s.hidden && (admin || !s.adminOnly));
}

/** Where a page opened from another belongs in the nav. */
const PARENT: Record<string, string> = { study: "studies", watch: "live", grasp: "grasps" };

let generation = 0;

/** The dashboard's styles, added once (inline, so the participant chunk carries no stylesheet reference for it). */
function addStyles(): void {
  if (document.getElementById("dashboard-css")) return;
  const style = document.createElement("style");
  style.id = "dashboard-css";
  style.textContent = css;
  document.head.append(style);
}

export async function dashboardPage(app: HTMLElement, sectionName: string, args: string[]): Promise<() => void> {
  const role = account.user?.role;
  if (role !== "researcher" && role !== "admin") {
    app.replaceChildren(h("p", { class: "error", role: "alert", "data-testid": "error" },
      "The dashboard is for researchers. Ask an admin to make your account a researcher's."));
    return () => undefined;
  }
  addStyles();
  const section = sectionNamed(sectionName || "home");
  const current = PARENT[section.name] ?? section.name;
  const nav = h("nav", { class: "dash-nav", "data-testid": "dash-nav", "aria-label": "Dashboard" },
    ...visibleSections().map((s) => h("a", {
      href: s.name === "home" ? "#/dash" : `#/dash/${s.name}`,
      "data-testid": `dash-nav-${s.name}`,
      ...(s.name === current ? { class: "active", "aria-current": "page" } : {}),
    }, s.title)));
  const content = h("div", { class: "dash-content", "data-testid": "dash-content", "data-section": section.name },
    h("p", { class: "muted", "data-testid": "dash-loading" }, "Loading…"));
  app.replaceChildren(h("div", { class: "dash", "data-testid": "dashboard" }, nav, content));
  document.title = `${section.title} · CrowdGrasp dashboard`;

  const mine = ++generation;
  let teardown: Teardown;
  try {
    const page = await section.load();
    if (mine !== generation) return () => undefined;  // the researcher moved on while the chunk loaded
    teardown = await page.mount(content, args);
  } catch (error) {
    content.replaceChildren(h("p", { class: "error", role: "alert", "data-testid": "error" }, messageOf(error)));
  }
  return () => {
    generation += 1;
    if (typeof teardown === "function") teardown();
  };
}
