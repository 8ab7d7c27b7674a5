// Exports (every researcher, for their studies): session logs CSV, the dataset zip, model PLYs. Admin
// (admins only): users and roles, paged on the server; robots with their bridge URL, added or with their
// secret and token rotated, both shown once. `#/dash/admin/<tab>`.

import { h, when } from "../../dom";
import { account } from "../../state";
import { call, client, fetchBlob, messageOf, type Schemas } from "../client";
import { Form, Pager, saveBlob, table, withProgress } from "../forms";

const USERS_PER_PAGE = 25;
const ROLES: [string, string][] = [["participant", "participant"], ["researcher", "researcher"], ["admin", "admin"]];

function megabytes(bytes: number): string {
  return bytes < 1024 * 1024 ? `${Math.round(bytes / 1024)} kB` : `${(bytes / 1024 / 1024).toFixed(1)} MB`;
}

/** A download with a progress line (a dataset zip can take a while to pack and fetch). */
function downloadButton(label: string, testid: string, path: string, filename: string, status: HTMLElement): HTMLButtonElement {
  const b = h("button", { type: "button", "data-testid": testid }, label) as HTMLButtonElement;
  b.onclick = () => void withProgress(b, "Preparing…", status, async () => {
    const progress = h("div", { class: "progress", "data-testid": `${testid}-progress` }, h("div", { style: "width: 0%" }));
    const text = h("span", { class: "muted small" }, "Waiting for the server to pack it…");
    status.replaceChildren(text, progress);
    const blob = await fetchBlob(path, (loaded, total) => {
      text.textContent = total ? `${megabytes(loaded)} of ${megabytes(total)}` : `${megabytes(loaded)} so far`;
      (progress.firstElementChild as HTMLElement).style.width = total ? `${Math.round((loaded / total) * 100)}%` : "50%";
    });
    saveBlob(blob, filename);
    status.replaceChildren(h("p", { class: "good", "data-testid": `${testid}-done` }, `Downloaded ${filename} (${megabytes(blob.size)}).`));
  });
  return b;
}

async function exportsTab(body: HTMLElement, initialStudy: number | null): Promise<void> {
  const studies = await call(client.GET("/api/v1/studies", { params: { query: { include_past: true } } }));
  if (!studies.length) {
    body.replaceChildren(h("p", { class: "muted" }, "No studies to export yet."));
    return;
  }
  const pick = h("select", { "data-testid": "export-study" }, ...studies.map((s) => h("option", { value: String(s.id) }, s.name))) as HTMLSelectElement;
  pick.style.width = "auto";
  pick.style.display = "inline-block";
  if (initialStudy && studies.some((s) => s.id === initialStudy)) pick.value = String(initialStudy);
  const area = h("div");
  const render = async () => {
    const study = studies.find((s) => s.id === Number(pick.value))!;
    const slug = study.name.toLowerCase().replace(/[^a-z0-9]+/g, "-").replace(/^-|-$/g, "") || `study-${study.id}`;
    const csvStatus = h("div", { "data-testid": "export-csv-status" });
    const zipStatus = h("div", { "data-testid": "export-zip-status" });
    const models = h("div", {}, h("p", { class: "muted" }, "Loading models…"));
    area.replaceChildren(
      h("div", { class: "card" }, h("h2", {}, "Session logs"),
        h("p", { class: "muted small" }, "Every session's log entries, one row each, with the participant's account number, condition, robot, times and end reason, as CSV."),
        downloadButton("Download session logs (CSV)", "export-csv", `/api/v1/studies/${study.id}/export.csv`, `${slug}-sessions.csv`, csvStatus), csvStatus),
      h("div", { class: "card" }, h("h2", {}, "Dataset"),
        h("p", { class: "muted small" }, "The grasp records as a dataset folder (manifest.csv and the clouds), zipped. ",
          "Load it elsewhere with ", h("code", {}, "crowdgrasp dataset import DIR"), " after unzipping."),
        downloadButton("Download dataset (zip)", "export-zip", `/api/v1/studies/${study.id}/dataset.zip`, `${slug}-dataset.zip`, zipStatus), zipStatus),
      h("div", { class: "card" }, h("h2", {}, "Object models"), models));
    try {
      const list = await call(client.GET("/api/v1/models", { params: { query: { study_id: study.id } } }));
      if (!list.length) {
        models.replaceChildren(h("p", { class: "muted", "data-testid": "export-models-empty" }, "No models built for this study yet (Models, in the nav, builds them)."));
        return;
      }
      const t = table("export-models-table", ["Model", "Object label", "Points", "Views", "Built", ""]);
      for (const m of list) {
        const status = h("div");
        t.body.append(h("tr", { "data-testid": `export-models-row-${m.id}` }, h("td", {}, `#${m.id}`), h("td", {}, m.label ?? "—"),
          h("td", { class: "num" }, String(m.points)), h("td", { class: "num" }, String(Array.isArray(m.views) ? m.views.length : m.views ?? "")),
          h("td", {}, when(m.created_at)),
          h("td", {}, downloadButton("PLY", `export-model-${m.id}`, `/api/v1/models/${m.id}/cloud.ply`, `model-${m.id}-${(m.label ?? "object").replace(/[^A-Za-z0-9]+/g, "-")}.ply`, status), status)));
      }
      models.replaceChildren(t.root);
    } catch (error) {
      models.replaceChildren(h("p", { class: "error" }, messageOf(error)));
    }
  };
  pick.onchange = () => void render();
  body.replaceChildren(h("div", { class: "row" }, h("span", { class: "small" }, "Study"), pick), area);
  await render();
}

async function usersTab(body: HTMLElement): Promise<void> {
  const search = h("input", { type: "search", placeholder: "Search name or email", "data-testid": "users-search" }) as HTMLInputElement;
  search.style.maxWidth = "320px";
  const roleFilter = h("select", { "data-testid": "users-role" }, h("option", { value: "" }, "Every role"),
    ...ROLES.map(([v, l]) => h("option", { value: v }, l))) as HTMLSelectElement;
  roleFilter.style.width = "auto";
  const listBox = h("div", {}, h("p", { class: "muted" }, "Loading…"));
  const pager = new Pager("users-pager", USERS_PER_PAGE, () => void load());
  const status = h("div");

  async function load(): Promise<void> {
    listBox.setAttribute("aria-busy", "true");
    try {
      const page = await call(client.GET("/api/v1/users", { params: { query: {
        limit: USERS_PER_PAGE, offset: pager.offset, ...(search.value.trim() ? { q: search.value.trim() } : {}),
        ...(roleFilter.value ? { role: roleFilter.value as Schemas["UserOut"]["role"] } : {}) } } }));
      const t = table("users-table", ["Name", "Email", "Role", "Active", "Joined"]);
      for (const u of page.items) {
        const rowStatus = h("span", { class: "small" });
        const role = h("select", { "data-testid": `user-role-${u.id}` }, ...ROLES.map(([v, l]) => h("option", { value: v }, l))) as HTMLSelectElement;
        role.value = u.role;
        const active = h("input", { type: "checkbox", "data-testid": `user-active-${u.id}` }) as HTMLInputElement;
        active.checked = u.is_active;
        active.style.width = "auto";
        const self = u.id === account.user?.id;
        if (self) { role.disabled = true; active.disabled = true; }
        const save = async (change: Schemas["UserUpdate"]) => {
          rowStatus.textContent = "Saving…";
          try {
            const updated = await call(client.PATCH("/api/v1/users/{user_id}", { params: { path: { user_id: u.id } }, body: change }));
            role.value = updated.role;
            active.checked = updated.is_active;
            rowStatus.textContent = "Saved.";
            rowStatus.className = "small good";
          } catch (error) {
            role.value = u.role;
            active.checked = u.is_active;
            rowStatus.textContent = messageOf(error);
            rowStatus.className = "small error";
          }
        };
        role.onchange = () => void save({ role: role.value as Schemas["UserOut"]["role"] });
        active.onchange = () => void save({ is_active: active.checked });
        t.body.append(h("tr", { "data-testid": `users-row-${u.id}` },
          h("td", {}, u.display_name, u.is_anonymous ? h("span", { class: "muted small" }, " (guest)") : null),
          h("td", {}, u.email ?? ""), h("td", {}, role, self ? h("span", { class: "muted small" }, " (you)") : null),
          h("td", {}, active), h("td", {}, when(u.created_at), " ", rowStatus)));
      }
      listBox.replaceChildren(page.items.length ? t.root : h("p", { class: "muted" }, "Nobody matches."));
      pager.update(page.total, page.items.length);
    } catch (error) {
      status.replaceChildren(h("p", { class: "error" }, messageOf(error)));
    } finally {
      listBox.removeAttribute("aria-busy");
    }
  }

  let typing: number | undefined;
  search.oninput = () => {
    window.clearTimeout(typing);
    typing = window.setTimeout(() => { pager.offset = 0; void load(); }, 300);
  };
  roleFilter.onchange = () => { pager.offset = 0; void load(); };
  body.replaceChildren(h("p", { class: "muted" }, "Make an account a researcher (they then see the dashboard) or an admin; deactivate one to stop its logins."),
    h("div", { class: "row" }, search, roleFilter), listBox, pager.root, status);
  await load();
}

/** The one moment a robot's secret and token are visible: say so, and offer to copy them. */
function credentialsBox(c: Schemas["RobotCredentials"]): HTMLElement {
  const line = (label: string, value: string, testid: string) => {
    const copy = h("button", { type: "button", class: "link" }, "copy") as HTMLButtonElement;
    copy.onclick = () => void navigator.clipboard?.writeText(value).then(() => { copy.textContent = "copied"; }).catch(() => undefined);
    return h("p", {}, h("strong", {}, `${label}: `), h("span", { class: "secret", "data-testid": testid }, value), " ", copy);
  };
  return h("div", { class: "card", "data-testid": "robot-credentials" },
    h("h2", {}, `Credentials of ${c.name}`),
    h("p", { class: "banner warning" }, "Shown once: copy them to the robot's bridge now (CROWDGRASP_ROBOT_TOKEN and CROWDGRASP_ROBOT_SECRET). ",
      "Leaving this page forgets them; rotating again issues new ones and the old ones stop working."),
    line("Token", c.token, "robot-token"), line("Secret", c.secret, "robot-secret"));
}

async function robotsTab(body: HTMLElement): Promise<void> {
  const listBox = h("div");
  const shown = h("div");
  const render = async () => {
    const robots = await call(client.GET("/api/v1/robots"));
    const t = table("robots-table", ["Robot", "Kind", "Bridge URL", "Description", ""]);
    for (const r of robots) {
      const status = h("span", { class: "small" });
      const url = h("input", { value: r.bridge_url, "data-testid": `robot-url-${r.id}` }) as HTMLInputElement;
      const saveUrl = h("button", { type: "button", "data-testid": `robot-save-${r.id}` }, "Save URL") as HTMLButtonElement;
      saveUrl.onclick = () => void withProgress(saveUrl, "Saving…", null, async () => {
        try {
          await call(client.PATCH("/api/v1/robots/{robot_id}", { params: { path: { robot_id: r.id } }, body: { bridge_url: url.value.trim() } }));
          status.textContent = "Saved.";
          status.className = "small good";
          url.removeAttribute("aria-invalid");
        } catch (error) {
          status.textContent = messageOf(error);
          status.className = "small error";
          url.setAttribute("aria-invalid", "true");
        }
      });
      const rotate = h("button", { type: "button", class: "danger", "data-testid": `robot-rotate-${r.id}` }, "Rotate secret and token") as HTMLButtonElement;
      rotate.onclick = () => {
        if (!window.confirm(`Issue new credentials for ${r.name}? Its bridge stops working until it gets them.`)) return;
        void withProgress(rotate, "Rotating…", status, async () => {
          shown.replaceChildren(credentialsBox(await call(client.POST("/api/v1/robots/{robot_id}/credentials", { params: { path: { robot_id: r.id } } }))));
          shown.scrollIntoView({ block: "nearest" });
        });
      };
      t.body.append(h("tr", { "data-testid": `robots-row-${r.id}` }, h("td", {}, r.name), h("td", {}, r.kind),
        h("td", {}, h("div", { class: "row" }, url, saveUrl), status), h("td", { class: "small" }, r.description), h("td", {}, rotate)));
    }
    listBox.replaceChildren(robots.length ? t.root : h("p", { class: "muted" }, "No robots yet."));
  };
  const form = new Form("robot-form", [
    { name: "name", label: "Name", required: true, placeholder: "e.g. lab-pr2" },
    { name: "kind", label: "Kind", type: "select", options: [["ros", "real robot (ROS)"], ["sim", "simulated"]] },
    { name: "bridge_url", label: "Bridge URL", required: true, placeholder: "wss://robot.example.org:9090", hint: "Where browsers reach the robot's bridge (ws:// or wss://).",
      aliases: ["bridge url", "url"] },
    { name: "description", label: "Description", type: "textarea" },
  ], "Add robot", async (values) => {
    const created = await call(client.POST("/api/v1/robots", { body: {
      name: String(values.name), kind: String(values.kind) as Schemas["RobotIn"]["kind"], bridge_url: String(values.bridge_url).trim(),
      description: String(values.description) } }));
    shown.replaceChildren(credentialsBox(created));
    form.setValue("name", "");
    form.setValue("bridge_url", "");
    form.setValue("description", "");
    await render();
  }, "Adding…");
  body.replaceChildren(h("p", { class: "muted" }, "Each robot runs a bridge (crowdgrasp bridge) that browsers connect to with the backend's pass."),
    shown, listBox, h("div", { class: "card" }, h("h2", {}, "Add a robot"), form.root));
  await render();
}

export async function mount(root: HTMLElement, args: string[]): Promise<void> {
  const admin = account.user?.role === "admin";
  const tabs: [string, string][] = [["exports", "Exports"], ...(admin ? [["users", "Users & roles"], ["robots", "Robots"]] as [string, string][] : [])];
  const tab = tabs.some(([n]) => n === args[0]) ? args[0] : "exports";
  const body = h("div", { "data-testid": `admin-${tab}` }, h("p", { class: "muted" }, "Loading…"));
  root.replaceChildren(h("section", { "data-testid": "page-admin" },
    h("h1", {}, admin ? "Exports & admin" : "Exports"),
    h("nav", { class: "tabs", "data-testid": "admin-tabs" }, ...tabs.map(([name, title]) =>
      h("a", { href: `#/dash/admin/${name}`, "data-testid": `admin-tab-${name}`, ...(name === tab ? { class: "active" } : {}) }, title))),
    admin ? null : h("p", { class: "muted small" }, "Users and robots are managed by admins."),
    body));
  if (tab === "users") await usersTab(body);
  else if (tab === "robots") await robotsTab(body);
  else await exportsTab(body, args[0] === "exports" && args[1] ? Number(args[1]) : null);
}
