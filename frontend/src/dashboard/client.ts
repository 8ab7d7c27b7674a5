// The dashboard's REST client: openapi-fetch over the types generated from the backend's OpenAPI spec
// (`npm run gen:api` writes schema.d.ts; tests/backend/test_openapi_client.py fails when it is stale).
// The login travels in the HttpOnly cookie, so every call is same-origin with credentials.

import createClient from "openapi-fetch";
import type { components, paths } from "./schema";

export type { components, paths };
export type Schemas = components["schemas"];

export const client = createClient<paths>({ baseUrl: "", credentials: "same-origin" });

/** One entry of FastAPI's 422 `detail` list. */
interface ValidationIssue {
  loc: (string | number)[];
  msg: string;
  type?: string;
}

/** A refused request: the HTTP status, the whole message, and the messages per field where the API named one. */
export class DashboardApiError extends Error {
  constructor(
    public readonly status: number,
    message: string,
    /** field name → message, from a 422's `loc` (the last name in it) */
    public readonly fields: Record<string, string> = {},
    public readonly detail: unknown = null,
  ) {
    super(message);
  }
}

/** A 422's `loc` ends with the field's name (after "body", "query" or "path" and any list index). */
function fieldOf(loc: (string | number)[]): string | null {
  const names = loc.filter((part): part is string => typeof part === "string" && !["body", "query", "path", "header", "cookie"].includes(part));
  return names.length ? names[names.length - 1] : null;
}

/** Turn an error body's `detail` into a message and `{field → message}` (for forms). */
export function detailToFields(detail: unknown): { message: string; fields: Record<string, string> } {
  if (Array.isArray(detail)) {
    const fields: Record<string, string> = {};
    const lines: string[] = [];
    for (const issue of detail as ValidationIssue[]) {
      const field = fieldOf(issue.loc ?? []);
      const msg = String(issue.msg ?? "is not valid").replace(/^Value error, /, "");
      if (field && !(field in fields)) fields[field] = msg;
      lines.push(field ? `${field.replace(/_/g, " ")}: ${msg}` : msg);
    }
    return { message: lines.join("; ") || "The request was not valid.", fields };
  }
  if (typeof detail === "string") return { message: detail, fields: {} };
  if (detail && typeof detail === "object") return { message: JSON.stringify(detail), fields: {} };
  return { message: "The request was refused.", fields: {} };
}

/** What openapi-fetch returns from every call. */
interface FetchResult<T> {
  data?: T;
  error?: unknown;
  response: Response;
}

/** The data of a successful call; a refused one throws DashboardApiError with the API's own words. */
export async function call<T>(pending: Promise<FetchResult<T>>): Promise<T> {
  let result: FetchResult<T>;
  try {
    result = await pending;
  } catch {
    throw new DashboardApiError(0, "The server could not be reached. Check your connection and try again.");
  }
  const { data, error, response } = result;
  if (response.ok) return data as T;
  if (response.status === 401) {
    // the login expired: back to the login form, which brings the researcher back here afterwards
    location.hash = "#/login";
  }
  const detail = (error as { detail?: unknown } | undefined)?.detail ?? error ?? response.statusText;
  const { message, fields } = detailToFields(detail);
  throw new DashboardApiError(response.status, message || `${response.status} ${response.statusText}`, fields, detail);
}

/** A call to an endpoint by path, for the few the generated types do not describe (streams, new endpoints). */
export async function rawCall<T>(method: "GET" | "POST" | "PUT" | "PATCH" | "DELETE", path: string,
  options: { query?: Record<string, string | number | boolean | undefined | null>; body?: unknown } = {}): Promise<T> {
  const params = new URLSearchParams();
  for (const [key, value] of Object.entries(options.query ?? {})) if (value !== undefined && value !== null && value !== "") params.set(key, String(value));
  const url = `/api/v1${path}${params.size ? `?${params}` : ""}`;
  const pending = fetch(url, {
    method,
    credentials: "same-origin",
    headers: options.body === undefined ? {} : { "Content-Type": "application/json" },
    body: options.body === undefined ? undefined : JSON.stringify(options.body),
  }).then(async (response) => {
    const text = await response.text();
    let parsed: unknown = null;
    try {
      parsed = text ? JSON.parse(text) : null;
    } catch {
      parsed = { detail: text || response.statusText };
    }
    return response.ok ? { data: parsed as T, response } : { error: parsed, response };
  });
  return call<T>(pending);
}

/** GET a non-JSON resource (CSV, zip, PLY) as a Blob, with the same error handling. */
export async function fetchBlob(path: string, onProgress?: (loaded: number, total: number | null) => void): Promise<Blob> {
  let response: Response;
  try {
    response = await fetch(path, { credentials: "same-origin" });
  } catch {
    throw new DashboardApiError(0, "The server could not be reached. Check your connection and try again.");
  }
  if (!response.ok) {
    const body = await response.json().catch(() => ({ detail: response.statusText }));
    const { message, fields } = detailToFields((body as { detail?: unknown }).detail);
    throw new DashboardApiError(response.status, message, fields, body);
  }
  if (!onProgress || !response.body) return response.blob();
  const total = Number(response.headers.get("content-length")) || null;
  const reader = response.body.getReader();
  const chunks: BlobPart[] = [];
  let loaded = 0;
  for (;;) {
    const { done, value } = await reader.read();
    if (done) break;
    chunks.push(value);
    loaded += value.length;
    onProgress(loaded, total);
  }
  return new Blob(chunks, { type: response.headers.get("content-type") ?? "application/octet-stream" });
}

/** Any error as one sentence for the page. */
export function messageOf(error: unknown): string {
  if (error instanceof DashboardApiError) return error.message;
  if (error instanceof Error && error.message) return error.message;
  return "Something went wrong. Check your connection and try again.";
}
