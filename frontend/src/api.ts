// A thin client for the CrowdGrasp REST API. The session travels in the HttpOnly cookie.

export interface User {
  id: number;
  email: string | null;
  display_name: string;
  role: "participant" | "researcher" | "admin";
  is_anonymous: boolean;
  tutorial_done: boolean;
}

export interface Study {
  id: number;
  name: string;
  description: string;
  start_date: string;
  end_date: string;
  session_minutes: number;
  on_the_fly_allowed: boolean;
  anonymous_allowed: boolean;
  conditions: { id: number; name: string; interface: string; robot_id: number }[];
}

export interface Slot {
  id: number;
  start: string;
  end: string | null;
  booked: boolean;
  on_the_fly: boolean;
}

export interface Appointment {
  id: number;
  study_id: number;
  status: string;
  slot: Slot;
}

export interface QueueState {
  study_id: number;
  status: "waiting" | "ready" | "started" | "left" | "expired";
  position: number | null;
  estimated_wait_seconds: number | null;
  appointment: Appointment | null;
  offer_expires_at: string | null;
  note: string;
}

/** The rosbridge `auth` op's fields (rosauth MAC), as `POST /appointments/{id}/begin` hands them out. */
export interface RobotAuth {
  mac: string;
  client: string;
  dest: string;
  rand: string;
  t: number;
  level: string;
  end: number;
}

export interface SessionStart {
  session_id: number;
  robot_url: string;
  robot_id: number;
  interface: string;
  ends_at: string | null;
  auth: RobotAuth;
}

export interface GraspSummary {
  id: number;
  raw_label: string | null;
  object_id: number | null;
  success: boolean;
  placement_section: number | null;
  placement_hit: boolean | null;
  bonus_points?: number;
  captured_at: string;
}

export interface Session {
  id: number;
  appointment_id: number;
  study_id: number;
  status: "live" | "ended";
  started_at: string;
  ends_at: string | null;
  ended_at: string | null;
  end_reason: string | null;
  score: number;
  grasps: GraspSummary[];
}

/** An object the database needs most (`GET /studies/{id}/wanted`). */
export interface WantedObject {
  object_id: number;
  name: string;
  views: number;
  bonus_points: number;
}

export class ApiError extends Error {
  constructor(public status: number, message: string) {
    super(message);
  }
}

async function request<T>(method: string, path: string, body?: unknown): Promise<T> {
  const response = await fetch(`/api/v1${path}`, {
    method,
    credentials: "same-origin",
    headers: body === undefined ? {} : { "Content-Type": "application/json" },
    body: body === undefined ? undefined : JSON.stringify(body),
  });
  const text = await response.text();
  let data: { detail?: unknown } | null = null;
  try {
    data = text ? JSON.parse(text) : null;
  } catch {
    data = { detail: response.statusText };
  }
  if (!response.ok) {
    const detail = data?.detail;
    const message = Array.isArray(detail)
      ? detail.map((d: { loc: string[]; msg: string }) => `${d.loc.slice(1).join(".")}: ${d.msg}`).join("; ")
      : String(detail ?? response.statusText);
    throw new ApiError(response.status, message);
  }
  return data as T;
}

export const api = {
  me: () => request<User>("GET", "/users/me"),
  updateMe: (fields: { display_name?: string; tutorial_done?: boolean }) => request<User>("PATCH", "/users/me", fields),
  login: (email: string, password: string) => request<{ user: User }>("POST", "/auth/login", { email, password }),
  register: (email: string, password: string, display_name: string) =>
    request<{ user: User }>("POST", "/auth/register", { email, password, display_name }),
  guest: () => request<{ user: User }>("POST", "/auth/guest"),
  logout: () => request("POST", "/auth/logout"),
  studies: () => request<Study[]>("GET", "/studies"),
  study: (id: number) => request<Study>("GET", `/studies/${id}`),
  slots: (id: number) => request<Slot[]>("GET", `/studies/${id}/slots?upcoming_only=true`),
  wanted: (studyId: number) => request<WantedObject[]>("GET", `/studies/${studyId}/wanted`),
  book: (slotId: number) => request<Appointment>("POST", `/slots/${slotId}/book`),
  appointments: () => request<Appointment[]>("GET", "/appointments"),
  cancel: (id: number) => request("DELETE", `/appointments/${id}`),
  join: (studyId: number) => request<QueueState>("POST", `/studies/${studyId}/join`),
  leave: (studyId: number) => request("DELETE", `/studies/${studyId}/queue/me`),
  begin: (appointmentId: number) => request<SessionStart>("POST", `/appointments/${appointmentId}/begin`),
  session: (sessionId: number) => request<Session>("GET", `/sessions/${sessionId}`),
  endSession: (sessionId: number) => request("POST", `/sessions/${sessionId}/end`),
  log: (sessionId: number, type: "string" | "numeric" | "json", label: string, entry: unknown) =>
    request("POST", `/sessions/${sessionId}/logs`, { type, label, entry }),
};
