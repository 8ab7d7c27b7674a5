// The on-the-fly queue: position and estimated wait, pushed over server-sent events, and a call when it
// is the participant's turn (with the time left to start).

import { api, type QueueState, type Study } from "../api";
import { clock, h, roughMinutes } from "../dom";
import { beginSession } from "./start";
import { askNotificationPermission, notifyTurn } from "./notify";

let events: EventSource | null = null;
let countdown: number | undefined;

export function stopQueueUpdates(): void {
  events?.close();
  events = null;
  window.clearInterval(countdown);
}

export function showQueue(study: Study, state: QueueState, box: HTMLElement, rejoin: () => void): void {
  let wasReady = false;
  const render = (s: QueueState) => {
    window.clearInterval(countdown);
    if (s.status === "ready" && s.appointment) {
      const go = h("button", { class: "primary big", "data-testid": "begin" }, "Start my session");
      go.onclick = () => {
        stopQueueUpdates();
        void beginSession(s.appointment!, box);
      };
      const left = h("p", { class: "muted", "data-testid": "offer-countdown" });
      const tick = () => {
        if (!s.offer_expires_at) return;
        const seconds = (Date.parse(s.offer_expires_at) - Date.now()) / 1000;
        left.textContent = seconds > 0 ? `Please start within ${clock(seconds)}, or the robot goes to the next person.` : "";
      };
      tick();
      countdown = window.setInterval(tick, 1000);
      box.replaceChildren(h("div", { class: "card ready", "data-testid": "queue-ready" },
        h("h2", {}, "It's your turn!"), h("p", {}, "The robot is ready for you."), go, left));
      if (!wasReady) notifyTurn(study.name);
      wasReady = true;
    } else if (s.status === "waiting") {
      const leave = h("button", { class: "link", "data-testid": "leave-queue" }, "Leave the queue");
      leave.onclick = async () => {
        stopQueueUpdates();
        await api.leave(study.id).catch(() => undefined);
        render({ ...s, status: "left" });
      };
      box.replaceChildren(h("div", { class: "card waiting", "data-testid": "queue-waiting" },
        h("h2", {}, `You are number ${s.position} in line`),
        h("p", {}, `Estimated wait: ${roughMinutes(s.estimated_wait_seconds ?? 0)}.`),
        s.note ? h("p", { class: "muted" }, `Why the wait: ${s.note}.`) : null,
        h("p", { class: "muted" }, "Keep this page open: it updates by itself, and we will play a sound and notify you when it's your turn."),
        leave));
    } else if (s.status === "started") {
      box.replaceChildren(h("p", { "data-testid": "queue-started" }, "Your session has started in another tab."));
    } else {
      stopQueueUpdates();
      const again = h("button", { "data-testid": "join-again" }, "Join again");
      again.onclick = rejoin;
      box.replaceChildren(h("p", { "data-testid": `queue-${s.status}` }, s.status === "expired"
        ? "Your turn passed before you started. " : "You are no longer in the queue. ", again));
    }
  };
  render(state);
  stopQueueUpdates();
  if (state.status === "waiting" || state.status === "ready") {
    askNotificationPermission();
    events = new EventSource(`/api/v1/studies/${study.id}/queue/events`);
    events.addEventListener("queue", (event) => render(JSON.parse((event as MessageEvent).data) as QueueState));
  }
}
