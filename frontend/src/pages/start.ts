// Starting a session: the tutorial first for newcomers, then `begin`, then the teleoperation page.

import { api, type Appointment, type SessionStart } from "../api";
import { errorBox } from "../dom";
import { account } from "../state";
import { runTutorial } from "./tutorial";

/** The begin answer is kept for this tab so the teleop page connects without asking again. */
export function rememberStart(started: SessionStart): void {
  sessionStorage.setItem(`session-${started.session_id}`, JSON.stringify(started));
}

export function recalledStart(sessionId: number): SessionStart | null {
  const stored = sessionStorage.getItem(`session-${sessionId}`);
  return stored ? (JSON.parse(stored) as SessionStart) : null;
}

/** Resolve once the participant has done the tutorial (immediately for those who have). */
export async function tutorialFirst(app: HTMLElement): Promise<void> {
  if (!account.user || account.user.tutorial_done) return;
  await runTutorial(app);
  account.set(await api.updateMe({ tutorial_done: true }).catch(() => ({ ...account.user!, tutorial_done: true })));
}

export async function beginSession(appointment: Appointment, errorSlot: HTMLElement): Promise<void> {
  try {
    const started = await api.begin(appointment.id);
    rememberStart(started);
    location.hash = `#/session/${started.session_id}`;
  } catch (error) {
    errorSlot.replaceChildren(errorBox(error));
  }
}
