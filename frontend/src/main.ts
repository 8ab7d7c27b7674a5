// CrowdGrasp participant pages: a hash router over small page modules. The teleoperation page (three.js,
// roslibjs) is loaded only when a session opens, so the other pages stay light.

import "./style.css";
import { api, ApiError } from "./api";
import { errorBox, h } from "./dom";
import { account } from "./state";
import { authPage } from "./pages/auth";
import { studiesPage, studyPage } from "./pages/studies";
import { appointmentsPage } from "./pages/appointments";
import { summaryPage } from "./pages/summary";
import { stopQueueUpdates } from "./pages/queue";

const app = document.getElementById("app")!;
const nav = document.getElementById("nav")!;
/** Tears down the page on screen (the teleop page closes its robot link and render loop). */
let leavePage: (() => void) | null = null;

function renderNav(): void {
  nav.replaceChildren();
  const me = account.user;
  if (!me) {
    nav.append(h("a", { href: "#/login" }, "Log in"), h("a", { href: "#/register" }, "Sign up"));
    return;
  }
  const logout = h("button", { class: "link", "data-testid": "logout" }, "Log out");
  logout.onclick = async () => {
    await api.logout().catch(() => undefined);
    account.set(null);
    location.hash = "#/login";
  };
  nav.append(...(me.role !== "participant" ? [h("a", { href: "#/dash", "data-testid": "nav-dashboard" }, "Dashboard")] : []),
    h("a", { href: "#/studies" }, "Studies"), h("a", { href: "#/appointments" }, "My appointments"),
    h("span", { class: "who", "data-testid": "who" }, me.display_name), logout);
}

async function route(): Promise<void> {
  leavePage?.();
  leavePage = null;
  stopQueueUpdates();
  const [, page, arg, ...rest] = location.hash.split("/");
  // fetch the teleop code while the login is checked: it is most of what the session page waits for
  const teleop = page === "session" ? import("./teleop/page") : null;
  if (account.user === null) account.set(await api.me().catch(() => null));
  renderNav();
  document.body.classList.toggle("wide", page === "session");
  document.body.classList.toggle("dash-wide", page === "dash");
  try {
    if (!account.user && page !== "register") return authPage(app, "login");
    if (page === "register") return authPage(app, "register");
    // the dashboard is its own chunk (it refuses participants itself): the participant pages never load it
    if (page === "dash") return void (leavePage = await (await import("./dashboard/index")).dashboardPage(app, arg ?? "", rest));
    if (page === "study" && arg) return await studyPage(app, Number(arg));
    if (page === "appointments") return await appointmentsPage(app);
    if (page === "summary" && arg) return await summaryPage(app, Number(arg));
    if (page === "session" && arg) {
      app.replaceChildren(h("p", { class: "muted", "data-testid": "loading" }, "Connecting to the robot…"));
      const { teleopPage } = await teleop!;
      leavePage = await teleopPage(app, Number(arg));
      return;
    }
    return await studiesPage(app);
  } catch (error) {
    if (error instanceof ApiError && error.status === 401) {
      account.set(null);
      return route();
    }
    app.replaceChildren(errorBox(error));
  }
}

window.addEventListener("hashchange", () => void route());
void route();
