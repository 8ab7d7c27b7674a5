// One study: its settings, conditions (interface variant × robot), members, the slot calendar (drag to
// create, a weekly pattern, every request previewed with its conflicts before anything is stored, the
// bookings per slot) and on-the-fly participation with the live queue. `#/dash/study/<id>/<tab>`.

import { Calendar, type EventInput, type EventClickArg, type DateSelectArg } from "@fullcalendar/core";
import dayGridPlugin from "@fullcalendar/daygrid";
import interactionPlugin from "@fullcalendar/interaction";
import timeGridPlugin from "@fullcalendar/timegrid";
import { h, when } from "../../dom";
import { call, client, messageOf, type Schemas } from "../client";
import { Form, table, withProgress, type FieldValue } from "../forms";
import { studyBody, studyFields } from "./studies";

type Study = Schemas["StudyOut"];
type Slot = Schemas["SlotOut"];
type Preview = Schemas["SlotPreview"];
type SlotsIn = Schemas["SlotsIn"];

const TABS: [string, string][] = [
  ["schedule", "Schedule & bookings"], ["conditions", "Conditions"], ["queue", "On-the-fly & queue"],
  ["members", "Members"], ["settings", "Settings"],
];
const WEEKDAYS: [string, string][] = [["0", "Mon"], ["1", "Tue"], ["2", "Wed"], ["3", "Thu"], ["4", "Fri"], ["5", "Sat"], ["6", "Sun"]];

function isoDay(d: Date): string {
  return `${d.getFullYear()}-${String(d.getMonth() + 1).padStart(2, "0")}-${String(d.getDate()).padStart(2, "0")}`;
}

function timeRange(startIso: string, endIso: string | null | undefined): string {
  const start = new Date(startIso);
  const t = (d: Date) => d.toLocaleTimeString([], { hour: "2-digit", minute: "2-digit" });
  return `${start.toLocaleDateString([], { weekday: "short", day: "numeric", month: "short" })} ${t(start)}${endIso ? `–${t(new Date(endIso))}` : ""}`;
}

export async function mount(root: HTMLElement, args: string[]): Promise<() => void> {
  const studyId = Number(args[0]);
  const tab = TABS.some(([name]) => name === args[1]) ? args[1] : "schedule";
  const cleanups: (() => void)[] = [];
  let study: Study = await call(client.GET("/api/v1/studies/{study_id}", { params: { path: { study_id: studyId } } }));
  const robots = await call(client.GET("/api/v1/robots")).catch(() => [] as Schemas["RobotOut"][]);
  const robotName = (id: number) => robots.find((r) => r.id === id)?.name ?? `robot ${id}`;
  const conditionName = (id: number) => study.conditions.find((c) => c.id === id)?.name ?? `condition ${id}`;

  const heading = h("h1", { "data-testid": "study-name" }, study.name);
  const tabs = h("nav", { class: "tabs", "data-testid": "study-tabs" }, ...TABS.map(([name, title]) =>
    h("a", { href: `#/dash/study/${studyId}/${name}`, "data-testid": `study-tab-${name}`, ...(name === tab ? { class: "active" } : {}) }, title)));
  const body = h("div", { "data-testid": `study-${tab}` });
  root.replaceChildren(h("section", { "data-testid": "page-study", "data-study-id": String(studyId) },
    h("p", { class: "small" }, h("a", { href: "#/dash/studies" }, "‹ All studies")), heading,
    h("p", { class: "muted" }, study.description || "No description yet.",
      " ", h("a", { href: `#/dash/report/${studyId}`, "data-testid": "study-report-link" }, "Study report ›")), tabs, body));

  const reloadStudy = async () => {
    study = await call(client.GET("/api/v1/studies/{study_id}", { params: { path: { study_id: studyId } } }));
    heading.textContent = study.name;
  };

  // -- settings -------------------------------------------------------------------------------
  function settingsTab(): void {
    const form = new Form("study-form", studyFields(study), "Save changes", async (values) => {
      study = await call(client.PATCH("/api/v1/studies/{study_id}", { params: { path: { study_id: studyId } }, body: studyBody(values) }));
      heading.textContent = study.name;
      form.say("Saved.");
    });
    const status = h("div");
    const del = h("button", { type: "button", class: "danger", "data-testid": "delete-study" }, "Delete study") as HTMLButtonElement;
    del.onclick = () => {
      if (!window.confirm(`Delete the study "${study.name}"? Only a study without sessions can be deleted.`)) return;
      void withProgress(del, "Deleting…", status, async () => {
        await call(client.DELETE("/api/v1/studies/{study_id}", { params: { path: { study_id: studyId } } }));
        location.hash = "#/dash/studies";
      });
    };
    body.replaceChildren(h("div", { class: "card" }, form.root),
      h("div", { class: "card" }, h("h2", {}, "Delete"), h("p", { class: "muted small" },
        "A study that has recorded sessions cannot be deleted (its data stays); set its last day instead."), del, status));
  }

  // -- conditions -----------------------------------------------------------------------------
  function conditionsTab(): void {
    const list = h("div");
    const render = () => {
      if (!study.conditions.length) {
        list.replaceChildren(h("p", { class: "muted", "data-testid": "conditions-empty" }, "No conditions yet. A study needs at least one before it gets slots."));
        return;
      }
      const t = table("conditions-table", ["Condition", "Interface", "Robot", ""]);
      for (const c of study.conditions) {
        const status = h("span");
        const del = h("button", { type: "button", class: "danger", "data-testid": `delete-condition-${c.id}` }, "Remove") as HTMLButtonElement;
        del.onclick = () => void withProgress(del, "Removing…", status, async () => {
          await call(client.DELETE("/api/v1/studies/{study_id}/conditions/{condition_id}", { params: { path: { study_id: studyId, condition_id: c.id } } }));
          await reloadStudy();
          render();
        });
        t.body.append(h("tr", { "data-testid": `conditions-row-${c.id}` }, h("td", {}, c.name), h("td", {}, c.interface),
          h("td", {}, robotName(c.robot_id)), h("td", {}, del, status)));
      }
      list.replaceChildren(t.root);
    };
    render();
    const form = new Form("condition-form", [
      { name: "name", label: "Name", required: true, placeholder: "e.g. with grasp assist" },
      { name: "interface", label: "Interface variant", value: "teleop", hint: "What participants get: teleop, or a variant your pages know." },
      { name: "robot_id", label: "Robot", type: "select", options: robots.map((r) => [String(r.id), `${r.name} (${r.kind})`]),
        aliases: ["robot"] },
    ], "Add condition", async (values) => {
      await call(client.POST("/api/v1/studies/{study_id}/conditions", { params: { path: { study_id: studyId } },
        body: { name: String(values.name), interface: String(values.interface), robot_id: Number(values.robot_id) } }));
      await reloadStudy();
      render();
      form.setValue("name", "");
      form.say("Added. Add another, or go on to the schedule.");
    }, "Adding…");
    body.replaceChildren(h("p", { class: "muted" }, "A condition is this study × an interface variant × a robot: compare, say, the page with and without the grasp assist."),
      list, h("div", { class: "card" }, h("h2", {}, "Add a condition"),
        robots.length ? form.root : h("p", { class: "error" }, "No robots are registered yet: an admin adds them under Exports & admin.")));
  }

  // -- members --------------------------------------------------------------------------------
  async function membersTab(): Promise<void> {
    const list = h("div", {}, h("p", { class: "muted" }, "Loading…"));
    const render = (members: Schemas["MemberOut"][]) => {
      const t = table("members-table", ["Name", "Email", "Role", ""]);
      for (const m of members) {
        const status = h("span");
        const cell = h("td", {}, status);
        if (!m.owner && study.can_manage_members) {
          const del = h("button", { type: "button", class: "danger", "data-testid": `remove-member-${m.user_id}` }, "Remove") as HTMLButtonElement;
          del.onclick = () => void withProgress(del, "Removing…", status, async () =>
            render(await call(client.DELETE("/api/v1/studies/{study_id}/members/{user_id}", { params: { path: { study_id: studyId, user_id: m.user_id } } }))));
          cell.prepend(del);
        }
        t.body.append(h("tr", { "data-testid": `members-row-${m.user_id}` }, h("td", {}, m.display_name), h("td", {}, m.email ?? ""),
          h("td", {}, m.owner ? "owner" : m.role), cell));
      }
      list.replaceChildren(t.root);
    };
    const form = new Form("member-form", [{ name: "email", label: "Researcher's email", type: "email", required: true }], "Add member",
      async (values) => {
        render(await call(client.POST("/api/v1/studies/{study_id}/members", { params: { path: { study_id: studyId } }, body: { email: String(values.email) } })));
        form.setValue("email", "");
        form.say("Added: they now see this study and its data.");
      }, "Adding…");
    body.replaceChildren(h("p", { class: "muted" }, "Members are researchers who see and change this study and its sessions, grasps, models and exports."),
      list, study.can_manage_members ? h("div", { class: "card" }, h("h2", {}, "Add a member"), form.root)
        : h("p", { class: "muted small" }, "Only the study's owner (or an admin) adds and removes members."));
    try {
      render(await call(client.GET("/api/v1/studies/{study_id}/members", { params: { path: { study_id: studyId } } })));
    } catch (error) {
      list.replaceChildren(h("p", { class: "error" }, messageOf(error)));
    }
  }

  // -- on-the-fly and the queue ---------------------------------------------------------------
  function queueTab(): void {
    const state = h("p", { "data-testid": "on-the-fly-state" });
    const toggleStatus = h("span");
    const toggle = h("button", { type: "button", class: "primary", "data-testid": "toggle-on-the-fly" }) as HTMLButtonElement;
    const showState = () => {
      state.replaceChildren(study.on_the_fly_allowed
        ? h("span", { class: "good" }, "Open: participants can join the queue now and get the next free robot.")
        : h("span", { class: "muted" }, "Closed: only booked slots run."));
      toggle.textContent = study.on_the_fly_allowed ? "Close on-the-fly participation" : "Open on-the-fly participation";
    };
    toggle.onclick = () => void withProgress(toggle, "Saving…", toggleStatus, async () => {
      study = await call(client.PATCH("/api/v1/studies/{study_id}", { params: { path: { study_id: studyId } },
        body: { on_the_fly_allowed: !study.on_the_fly_allowed } }));
    }).then(showState);
    showState();
    const queueBox = h("div", { "data-testid": "queue" }, h("p", { class: "muted" }, "Loading the queue…"));
    const refresh = async () => {
      try {
        const entries = await call(client.GET("/api/v1/studies/{study_id}/queue", { params: { path: { study_id: studyId } } }));
        if (!entries.length) {
          queueBox.replaceChildren(h("p", { class: "muted", "data-testid": "queue-empty" }, "Nobody is waiting."));
          return;
        }
        const t = table("queue-table", ["Position", "Status", "Estimated wait", "Offer expires", "Note"]);
        entries.forEach((e, i) => t.body.append(h("tr", { "data-testid": `queue-row-${i}` },
          h("td", { class: "num" }, e.position == null ? "—" : String(e.position)), h("td", {}, e.status),
          h("td", {}, e.estimated_wait_seconds == null ? "—" : `${Math.round(e.estimated_wait_seconds / 60)} min`),
          h("td", {}, e.offer_expires_at ? when(e.offer_expires_at) : "—"), h("td", {}, e.note))));
        queueBox.replaceChildren(t.root, h("p", { class: "muted small" }, `Updated ${new Date().toLocaleTimeString()}; refreshes every 3 seconds.`));
      } catch (error) {
        queueBox.replaceChildren(h("p", { class: "error" }, messageOf(error)));
      }
    };
    void refresh();
    const timer = window.setInterval(() => void refresh(), 3000);
    cleanups.push(() => window.clearInterval(timer));
    body.replaceChildren(h("div", { class: "card" }, h("h2", {}, "On-the-fly participation"), state, toggle, toggleStatus),
      h("div", { class: "card" }, h("h2", {}, "The live queue"), queueBox));
  }

  // -- schedule -------------------------------------------------------------------------------
  async function scheduleTab(): Promise<void> {
    const minutes = study.session_minutes;
    if (!study.conditions.length) {
      body.replaceChildren(h("p", { class: "error", "data-testid": "schedule-needs-condition" }, "Add a condition first: every slot belongs to one. ",
        h("a", { href: `#/dash/study/${studyId}/conditions` }, "Add a condition")));
      return;
    }
    if (!minutes) {
      body.replaceChildren(h("p", { class: "muted", "data-testid": "schedule-unlimited" },
        "This study's sessions have no time limit, so it runs on-the-fly sessions only (no slots). ",
        h("a", { href: `#/dash/study/${studyId}/queue` }, "Open on-the-fly participation"), " or give it a session length under Settings."));
      return;
    }
    let slots: Slot[] = [];
    /** the request being previewed and what the API said about each would-be slot */
    let pending: { body: SlotsIn; items: Preview[] } | null = null;
    const calendarEl = h("div", { "data-testid": "calendar" });
    const details = h("div", { class: "card", "data-testid": "slot-details" }, h("p", { class: "muted" }, "Click a slot to see its bookings."));
    const previewBar = h("div", { class: "card", "data-testid": "slot-preview", hidden: "" });
    const bookingsBox = h("div");
    const loadStatus = h("div");
    const dragCondition = h("select", { "data-testid": "drag-condition" },
      ...study.conditions.map((c) => h("option", { value: String(c.id) }, `${c.name} (${robotName(c.robot_id)})`))) as HTMLSelectElement;
    dragCondition.style.width = "auto";
    dragCondition.style.display = "inline-block";

    const events = (): EventInput[] => {
      const out: EventInput[] = slots.map((s) => {
        const who = (s.bookings ?? []).filter((b) => b.status !== "cancelled");
        const title = `${conditionName(s.condition_id)}${s.on_the_fly ? " · on the fly" : ""}${who.length ? ` · ${who.map((b) => `${b.display_name} (${b.status})`).join(", ")}` : " · free"}`;
        return { id: `slot-${s.id}`, start: s.start, end: s.end ?? undefined, title,
          classNames: [s.on_the_fly ? "slot-onthefly" : who.length ? "slot-booked" : "slot-free"], extendedProps: { slot: s } };
      });
      pending?.items.forEach((p, i) => out.push({ id: `preview-${i}`, start: p.start, end: p.end,
        title: p.conflict ? `Conflict: ${p.conflict}` : `New: ${conditionName(p.condition_id)}`,
        classNames: [p.conflict ? "slot-conflict" : "slot-preview"], extendedProps: { preview: p } }));
      return out;
    };

    const calendar = new Calendar(calendarEl, {
      plugins: [timeGridPlugin, dayGridPlugin, interactionPlugin],
      initialView: "timeGridWeek",
      initialDate: new Date(Math.max(Date.now(), Date.parse(study.start_date))),
      firstDay: 1,
      nowIndicator: true,
      allDaySlot: false,
      // lanes as long as a session (10 to 30 minutes), so each slot reads as its own block
      slotDuration: { minutes: Math.min(30, Math.max(10, minutes)) },
      scrollTime: "08:00:00",
      slotMinTime: "07:00:00",
      slotMaxTime: "21:00:00",
      height: 620,
      headerToolbar: { left: "prev,next today", center: "title", right: "timeGridWeek,timeGridDay,dayGridMonth" },
      selectable: true,
      selectMirror: true,
      // a drag snaps to whole sessions
      snapDuration: { minutes },
      eventTimeFormat: { hour: "2-digit", minute: "2-digit", hour12: false },
      slotLabelFormat: { hour: "2-digit", minute: "2-digit", hour12: false },
      select: (info: DateSelectArg) => void dragged(info),
      eventClick: (info: EventClickArg) => showDetails(info),
      events: (_info, success) => success(events()),
    });

    function redraw(): void {
      calendar.refetchEvents();
      renderBookings();
    }

    async function loadSlots(): Promise<void> {
      slots = await call(client.GET("/api/v1/studies/{study_id}/slots", { params: { path: { study_id: studyId } } }));
      redraw();
    }

    /** Ask the API what the request would create (dry run) and draw it, conflicts in red. */
    async function preview(request: SlotsIn): Promise<Preview[]> {
      const items = await call(client.POST("/api/v1/studies/{study_id}/slots", {
        params: { path: { study_id: studyId }, query: { dry_run: true } }, body: request })) as Preview[];
      pending = { body: request, items };
      showPreview();
      redraw();
      if (items.length) calendar.gotoDate(items[0].start);
      return items;
    }

    function clearPreview(): void {
      pending = null;
      previewBar.hidden = true;
      previewBar.replaceChildren();
      redraw();
    }

    function showPreview(): void {
      if (!pending) return;
      const { items } = pending;
      const bad = items.filter((p) => p.conflict);
      const good = items.filter((p) => !p.conflict);
      const status = h("div");
      const createAll = h("button", { type: "button", class: "primary", "data-testid": "create-slots" },
        bad.length ? `Create the ${good.length} without conflicts` : `Create ${good.length} slot${good.length === 1 ? "" : "s"}`) as HTMLButtonElement;
      createAll.disabled = good.length === 0;
      createAll.onclick = () => void withProgress(createAll, "Creating…", status, async () => {
        const request: SlotsIn = bad.length || !pending ? { condition_id: good[0].condition_id, starts: good.map((p) => p.start) } : pending.body;
        const created = await call(client.POST("/api/v1/studies/{study_id}/slots", { params: { path: { study_id: studyId } }, body: request })) as Slot[];
        clearPreview();
        await loadSlots();
        loadStatus.replaceChildren(h("p", { class: "good", "data-testid": "slots-created" }, `Created ${created.length} slot${created.length === 1 ? "" : "s"}.`));
      });
      const discard = h("button", { type: "button", "data-testid": "discard-preview" }, "Discard") as HTMLButtonElement;
      discard.onclick = clearPreview;
      const conflicts = bad.length ? h("ul", { class: "small preview-conflicts", "data-testid": "preview-conflicts" },
        ...bad.slice(0, 40).map((p) => h("li", { class: "error" }, `${timeRange(p.start, p.end)}: ${p.conflict}`)),
        bad.length > 40 ? h("li", { class: "muted" }, `…and ${bad.length - 40} more`) : null) : null;
      previewBar.hidden = false;
      previewBar.replaceChildren(h("h2", {}, "Preview: nothing is stored yet"),
        h("p", { "data-testid": "preview-summary" }, `${items.length} slot${items.length === 1 ? "" : "s"} requested: ${good.length} free of conflicts`,
          bad.length ? `, ${bad.length} refused (red on the calendar):` : "."),
        ...(conflicts ? [conflicts] : []), h("div", { class: "row" }, createAll, discard), status);
    }

    /** A drag over the calendar: as many back-to-back sessions as fit in the dragged time. */
    async function dragged(info: DateSelectArg): Promise<void> {
      calendar.unselect();
      const starts: string[] = [];
      const length = minutes * 60_000;
      for (let t = info.start.getTime(); t + length <= info.end.getTime(); t += length) starts.push(new Date(t).toISOString());
      if (!starts.length) starts.push(info.start.toISOString());
      try {
        await preview({ condition_id: Number(dragCondition.value), starts });
      } catch (error) {
        loadStatus.replaceChildren(h("p", { class: "error", "data-testid": "drag-error" }, messageOf(error)));
      }
    }

    function showDetails(info: EventClickArg): void {
      const previewItem = info.event.extendedProps.preview as Preview | undefined;
      if (previewItem) {
        details.replaceChildren(h("h2", {}, "Not created yet"), h("p", {}, timeRange(previewItem.start, previewItem.end)),
          h("p", { class: previewItem.conflict ? "error" : "good" }, previewItem.conflict ?? "No conflict: it will be created with the others."));
        return;
      }
      const slot = info.event.extendedProps.slot as Slot;
      const status = h("div");
      const bookings = slot.bookings ?? [];
      const t = table("slot-bookings-table", ["Participant", "Email", "Status"]);
      for (const b of bookings) t.body.append(h("tr", { "data-testid": `slot-bookings-row-${b.appointment_id}` },
        h("td", {}, b.display_name), h("td", {}, b.email ?? ""), h("td", {}, h("span", { class: `pill booking-${b.status}` }, b.status))));
      const del = h("button", { type: "button", class: "danger", "data-testid": "delete-slot" }, "Delete slot") as HTMLButtonElement;
      del.onclick = () => void withProgress(del, "Deleting…", status, async () => {
        await call(client.DELETE("/api/v1/slots/{slot_id}", { params: { path: { slot_id: slot.id } } }));
        details.replaceChildren(h("p", { class: "muted" }, "Slot deleted."));
        await loadSlots();
      });
      details.replaceChildren(h("h2", {}, `Slot ${slot.id}`), h("p", {}, timeRange(slot.start, slot.end)),
        h("p", { class: "muted small" }, `${conditionName(slot.condition_id)} on ${robotName(slot.robot_id)}${slot.on_the_fly ? " · created on the fly" : ""}`),
        bookings.length ? t.root : h("p", { class: "muted", "data-testid": "slot-no-bookings" }, "Nobody has booked it."),
        ...(bookings.length ? [] : [del]), status);
    }

    function renderBookings(): void {
      const rows = slots.flatMap((s) => (s.bookings ?? []).map((b) => ({ s, b })));
      if (!rows.length) {
        bookingsBox.replaceChildren(h("p", { class: "muted", "data-testid": "bookings-empty" }, "No bookings yet."));
        return;
      }
      const t = table("bookings-table", ["Slot", "Condition", "Participant", "Email", "Status"]);
      for (const { s, b } of rows) t.body.append(h("tr", { "data-testid": `bookings-row-${b.appointment_id}` },
        h("td", {}, timeRange(s.start, s.end)), h("td", {}, conditionName(s.condition_id)), h("td", {}, b.display_name),
        h("td", {}, b.email ?? ""), h("td", {}, h("span", { class: `pill booking-${b.status}` }, b.status))));
      bookingsBox.replaceChildren(t.root);
    }

    const today = new Date();
    const twoWeeks = new Date(today.getTime() + 13 * 86400_000);
    const patternForm = new Form("pattern-form", [
      { name: "condition_id", label: "Condition", type: "select", options: study.conditions.map((c) => [String(c.id), c.name]), aliases: ["condition"] },
      { name: "from_date", label: "From", type: "date", value: isoDay(today), aliases: ["from date"] },
      { name: "to_date", label: "To", type: "date", value: isoDay(twoWeeks), aliases: ["to date"] },
      { name: "weekdays", label: "Days", type: "checkboxes", options: WEEKDAYS, value: ["0", "1", "2", "3", "4"] },
      { name: "day_start", label: "Each day from", type: "time", value: "09:00", aliases: ["day start"] },
      { name: "day_end", label: "until", type: "time", value: "17:00", aliases: ["day end"] },
      { name: "gap_minutes", label: "Break between slots (minutes)", type: "number", min: "0", value: 0, aliases: ["gap"] },
    ], "Preview slots", async (values: Record<string, FieldValue>) => {
      const weekdays = String(values.weekdays).split(",").filter(Boolean).map(Number);
      const items = await preview({ condition_id: Number(values.condition_id), pattern: {
        from_date: String(values.from_date), to_date: String(values.to_date), weekdays,
        day_start: String(values.day_start), day_end: String(values.day_end),
        timezone: Intl.DateTimeFormat().resolvedOptions().timeZone || "UTC",
        gap_minutes: (String(values.gap_minutes).trim() === "" ? "" : Number(values.gap_minutes)) as number } });
      patternForm.say(`${items.length} slot${items.length === 1 ? "" : "s"} drawn on the calendar: check them, then create them.`, "muted");
    }, "Working it out…");

    body.replaceChildren(
      h("p", { class: "muted" }, `Each slot is one ${minutes}-minute session on one condition's robot. `,
        "Drag over the calendar to add slots there, or fill in a weekly pattern. Every request is previewed first, with what would be refused."),
      h("div", { class: "legend" }, ...([["#2e6fd8", "free"], ["#2e9d5b", "booked"], ["#f0b429", "on the fly"], ["#9fc0f0", "preview"], ["#f5c2c7", "conflict"]] as const)
        .map(([c, label]) => { const el = h("span", {}, label); el.style.setProperty("--c", c); return el; })),
      h("div", { class: "dash-columns" },
        h("div", {}, h("div", { class: "row" }, h("span", { class: "small" }, "Dragged slots are for"), dragCondition),
          h("div", { class: "calendar-card" }, calendarEl), loadStatus),
        h("div", {}, previewBar, details, h("div", { class: "card" }, h("h2", {}, "Weekly pattern"),
          h("p", { class: "muted small" }, `e.g. weekdays 9–17 for two weeks. Times are in your time zone (${Intl.DateTimeFormat().resolvedOptions().timeZone}).`),
          patternForm.root))),
      h("section", {}, h("h2", {}, "Bookings"), bookingsBox));
    calendar.render();
    cleanups.push(() => calendar.destroy());
    await loadSlots();
    const poll = window.setInterval(() => void loadSlots().catch(() => undefined), 15000);
    cleanups.push(() => window.clearInterval(poll));
  }

  if (tab === "settings") settingsTab();
  else if (tab === "conditions") conditionsTab();
  else if (tab === "members") await membersTab();
  else if (tab === "queue") queueTab();
  else await scheduleTab();
  return () => cleanups.forEach((c) => c());
}
