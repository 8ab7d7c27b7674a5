// A thin client for the CrowdGrasp REST API. The session travels in the HttpOnly cookie.

export interface User {
  id: number;
  email: string | null;
  display_name: string;
  role: "participant" | "researcher" | "admin";
  is_anonymous: boolean;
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

export interface SessionStart {
  session_id: number;
  robot_url: string;
  interface: string;
  ends_at: string | null;
  auth: Record<string, string | number>;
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
  const data = text ? JSON.parse(text) : null;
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
  login: (email: string, password: string) => request<{ user: User }>("POST", "/auth/login", { email, password }),
  register: (email: string, password: string, display_name: string) =>
    request<{ user: User }>("POST", "/auth/register", { email, password, display_name }),
  guest: () => request<{ user: User }>("POST", "/auth/guest"),
  logout: () => request("POST", "/auth/logout"),
  studies: () => request<Study[]>("GET", "/studies"),
  study: (id: number) => request<Study>("GET", `/studies/${id}`),
  slots: (id: number) => request<Slot[]>("GET", `/studies/${id}/slots?upcoming_only=true`),
  book: (slotId: number) => request<Appointment>("POST", `/slots/${slotId}/book`),
  appointments: () => request<Appointment[]>("GET", "/appointments"),
  cancel: (id: number) => request("DELETE", `/appointments/${id}`),
  join: (studyId: number) => request<QueueState>("POST", `/studies/${studyId}/join`),
  leave: (studyId: number) => request("DELETE", `/studies/${studyId}/queue/me`),
  begin: (appointmentId: number) => request<SessionStart>("POST", `/appointments/${appointmentId}/begin`),
  endSession: (sessionId: number) => request("POST", `/sessions/${sessionId}/end`),
};
