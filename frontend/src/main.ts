// CrowdGrasp participant pages: sign in, studies, booking, the on-the-fly queue and appointments.
// The teleoperation page itself is built on top of this shell.

import "./style.css";
import { api, ApiError, type Appointment, type QueueState, type Study, type User } from "./api";

const app = document.getElementById("app")!;
const nav = document.getElementById("nav")!;
let me: User | null = null;

function h(tag: string, attrs: Record<string, string> = {}, ...children: (Node | string)[]): HTMLElement {
  const el = document.createElement(tag);
  for (const [key, value] of Object.entries(attrs)) el.setAttribute(key, value);
  el.append(...children);
  return el;
}

function when(iso: string): string {
  return new Date(iso).toLocaleString([], { dateStyle: "medium", timeStyle: "short" });
}

function minutes(seconds: number): string {
  if (seconds < 60) return "less than a minute";
  const m = Math.round(seconds / 60);
  return m === 1 ? "about a minute" : `about ${m} minutes`;
}

function errorBox(error: unknown): HTMLElement {
  const message = error instanceof ApiError ? error.message : "Something went wrong. Check your connection and try again.";
  return h("p", { class: "error", role: "alert", "data-testid": "error" }, message);
}

function renderNav(): void {
  nav.replaceChildren();
  if (!me) {
    nav.append(h("a", { href: "#/login" }, "Log in"), h("a", { href: "#/register" }, "Sign up"));
    return;
  }
  const logout = h("button", { class: "link", "data-testid": "logout" }, "Log out");
  logout.onclick = async () => {
    await api.logout().catch(() => undefined);
    me = null;
    location.hash = "#/login";
  };
  nav.append(h("a", { href: "#/studies" }, "Studies"), h("a", { href: "#/appointments" }, "My appointments"),
    h("span", { class: "who", "data-testid": "who" }, me.display_name), logout);
}

function authPage(mode: "login" | "register"): void {
  const form = h("form", { class: "card narrow", "data-testid": `${mode}-form` }) as HTMLFormElement;
  const status = h("div");
  form.append(
    h("h1", {}, mode === "login" ? "Log in" : "Create an account"),
    ...(mode === "register" ? [h("label", {}, "Name", h("input", { name: "display_name", autocomplete: "nickname", "data-testid": "name" }))] : []),
    h("label", {}, "Email", h("input", { name: "email", type: "email", required: "", autocomplete: "email", "data-testid": "email" })),
    h("label", {}, "Password", h("input", { name: "password", type: "password", required: "", minlength: mode === "register" ? "8" : "1",
      autocomplete: mode === "login" ? "current-password" : "new-password", "data-testid": "password" })),
    h("button", { type: "submit", class: "primary", "data-testid": "submit" }, mode === "login" ? "Log in" : "Sign up"),
    status,
  );
  const guest = h("button", { type: "button", class: "link", "data-testid": "guest" }, "Continue without an account");
  guest.onclick = async () => {
    try {
      me = (await api.guest()).user;
      location.hash = "#/studies";
    } catch (error) {
      status.replaceChildren(errorBox(error));
    }
  };
  form.append(h("p", { class: "muted" }, mode === "login" ? "New here? " : "Have an account? ",
    h("a", { href: mode === "login" ? "#/register" : "#/login" }, mode === "login" ? "Sign up" : "Log in"), " · ", guest));
  form.onsubmit = async (event) => {
    event.preventDefault();
    const data = new FormData(form);
    try {
      const result = mode === "login"
        ? await api.login(String(data.get("email")), String(data.get("password")))
        : await api.register(String(data.get("email")), String(data.get("password")), String(data.get("display_name") ?? ""));
      me = result.user;
      location.hash = "#/studies";
    } catch (error) {
      status.replaceChildren(errorBox(error));
    }
  };
  app.replaceChildren(form);
}

async function studiesPage(): Promise<void> {
  const studies = await api.studies();
  const list = h("div", { class: "grid", "data-testid": "studies" });
  for (const study of studies) {
    list.append(h("a", { class: "card study", href: `#/study/${study.id}`, "data-testid": `study-${study.id}` },
      h("h2", {}, study.name), h("p", {}, study.description || ""),
      h("p", { class: "muted" }, study.session_minutes ? `${study.session_minutes}-minute sessions` : "Sessions without a time limit",
        study.on_the_fly_allowed ? " · join any time" : " · book a time")));
  }
  if (!studies.length) list.append(h("p", { class: "muted" }, "No studies are open right now. Please come back later."));
  app.replaceChildren(h("h1", {}, "Studies you can take part in"), list);
}

async function studyPage(id: number): Promise<void> {
  const study: Study = await api.study(id);
  const status = h("div", { "data-testid": "study-status" });
  const page = h("section", {}, h("h1", {}, study.name), h("p", {}, study.description), status);
  if (study.on_the_fly_allowed) {
    const join = h("button", { class: "primary", "data-testid": "join" }, "Join now");
    join.onclick = async () => {
      try {
        showQueue(study, await api.join(study.id), status);
      } catch (error) {
        status.replaceChildren(errorBox(error));
      }
    };
    status.append(join);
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
      table.append(h("li", {}, h("span", {}, `${when(slot.start)}`), book));
    }
    page.append(h("h2", {}, "Or book a time"), table);
  }
  app.replaceChildren(page);
}

let queueEvents: EventSource | null = null;

function showQueue(study: Study, state: QueueState, box: HTMLElement): void {
  const render = (s: QueueState) => {
    if (s.status === "ready" && s.appointment) {
      const go = h("button", { class: "primary", "data-testid": "begin" }, "Start my session");
      go.onclick = () => beginSession(s.appointment!, box);
      box.replaceChildren(h("div", { class: "card ready", "data-testid": "queue-ready" },
        h("h2", {}, "It's your turn!"), h("p", {}, "The robot is ready for you."), go));
      if (document.hidden && "Notification" in window && Notification.permission === "granted") {
        new Notification("CrowdGrasp: it's your turn", { body: study.name });
      }
    } else if (s.status === "waiting") {
      box.replaceChildren(h("div", { class: "card", "data-testid": "queue-waiting" },
        h("h2", {}, `You are number ${s.position} in line`),
        h("p", {}, `Estimated wait: ${minutes(s.estimated_wait_seconds ?? 0)}.`),
        h("p", { class: "muted" }, s.note ? `Why the wait: ${s.note}.` : ""),
        h("p", { class: "muted" }, "Keep this page open: it updates by itself and we will call you.")));
    } else {
      const again = h("a", { href: `#/study/${study.id}`, "data-testid": "join-again" }, "Join again");
      again.onclick = () => void studyPage(study.id);
      box.replaceChildren(h("p", { "data-testid": `queue-${s.status}` }, s.status === "expired"
        ? "Your turn passed before you started. " : "You are no longer in the queue. ", again));
    }
  };
  render(state);
  queueEvents?.close();
  if (state.status === "waiting" || state.status === "ready") {
    if ("Notification" in window && Notification.permission === "default") Notification.requestPermission().catch(() => undefined);
    queueEvents = new EventSource(`/api/v1/studies/${study.id}/queue/events`);
    queueEvents.addEventListener("queue", (event) => render(JSON.parse((event as MessageEvent).data)));
  }
}

async function beginSession(appointment: Appointment, box: HTMLElement): Promise<void> {
  try {
    const started = await api.begin(appointment.id);
    queueEvents?.close();
    sessionStorage.setItem(`session-${started.session_id}`, JSON.stringify(started));
    location.hash = `#/session/${started.session_id}`;
  } catch (error) {
    box.replaceChildren(errorBox(error));
  }
}

async function appointmentsPage(): Promise<void> {
  const appointments = await api.appointments();
  const list = h("ul", { class: "slots", "data-testid": "appointments" });
  for (const a of appointments.filter((x) => x.status === "booked" || x.status === "active")) {
    const row = h("li", {}, h("span", {}, `${when(a.slot.start)} · study ${a.study_id} · ${a.status}`));
    const begin = h("button", { class: "primary", "data-testid": `begin-${a.id}` }, "Start");
    begin.onclick = () => beginSession(a, list);
    const cancel = h("button", { "data-testid": `cancel-${a.id}` }, "Cancel");
    cancel.onclick = async () => {
      await api.cancel(a.id).catch((error) => list.append(errorBox(error)));
      appointmentsPage();
    };
    row.append(begin, ...(a.status === "booked" ? [cancel] : []));
    list.append(row);
  }
  if (!list.children.length) list.append(h("li", { class: "muted" }, "No upcoming appointments."));
  app.replaceChildren(h("h1", {}, "My appointments"), list);
}

function sessionPage(id: number): void {
  const stored = sessionStorage.getItem(`session-${id}`);
  const info = stored ? JSON.parse(stored) : null;
  const end = h("button", { "data-testid": "end-session" }, "End session");
  end.onclick = async () => {
    await api.endSession(id).catch(() => undefined);
    location.hash = "#/studies";
  };
  app.replaceChildren(h("section", { class: "card", "data-testid": "session" },
    h("h1", {}, `Session ${id}`),
    h("p", {}, info ? `Robot: ${info.robot_url}` : "Session details are not available in this tab."),
    info?.ends_at ? h("p", { "data-testid": "ends-at" }, `Ends at ${when(info.ends_at)}`) : "",
    end));
}

async function route(): Promise<void> {
  const [, page, arg] = location.hash.split("/");
  if (me === null) me = await api.me().catch(() => null);
  renderNav();
  try {
    if (!me && page !== "register") return authPage("login");
    if (page === "register") return authPage("register");
    if (page === "study" && arg) return await studyPage(Number(arg));
    if (page === "appointments") return await appointmentsPage();
    if (page === "session" && arg) return sessionPage(Number(arg));
    return await studiesPage();
  } catch (error) {
    if (error instanceof ApiError && error.status === 401) {
      me = null;
      return route();
    }
    app.replaceChildren(errorBox(error));
  }
}

window.addEventListener("hashchange", () => void route());
void route();
