// The robot link: plain rosbridge v2 through roslibjs, so the same page drives the simulated PR2 or a real
// robot's rosbridge_server behind the bridge. It owns reconnection: each attempt gets a fresh grant (the
// backend's `begin` answer), opens a new socket, sends `auth` first and then re-applies every subscription
// and advertisement the page registered, with exponential backoff between attempts.

import { Ros, Service, Topic } from "roslib";
import type { SessionStart } from "../api";
import { browserTransport } from "./transport";

export type LinkState =
  | { kind: "connecting"; attempt: number }
  | { kind: "live" }
  | { kind: "lost"; retryInSeconds: number; attempt: number }
  | { kind: "ended"; message: string }
  | { kind: "refused"; message: string }
  | { kind: "busy"; message: string };

/** A grant can be refused for good (session over, someone else's): then the link stops trying. */
export class GrantRefused extends Error {
  constructor(public kind: "ended" | "refused" | "busy", message: string) {
    super(message);
  }
}

interface Subscription {
  name: string;
  type: string;
  throttleMs: number;
  queueLength: number;
  onMessage: (message: never) => void;
  topic: Topic<unknown> | null;
}

const BACKOFF_START_MS = 500;
const BACKOFF_MAX_MS = 8000;

/** What the bridge says of the robot behind it: gone from its graph (a ROS 2 robot's process died), or back. */
export type RobotNews = { answering: false; message: string } | { answering: true };

/** A `status` op about the robot itself rather than this link (the ROS 2 bridge's "not on the ROS 2 graph"). */
export function classifyRobotStatus(message: string): RobotNews | null {
  if (/is back on the ROS 2 graph/i.test(message)) return { answering: true };
  if (/not on the ROS 2 graph|robot is not answering/i.test(message)) return { answering: false, message };
  return null;
}

/** What a `status` op from the bridge means for the participant. */
function classifyStatus(message: string): LinkState | null {
  if (/session ended|session has ended|revoked/i.test(message)) return { kind: "ended", message };
  if (/robot busy/i.test(message)) return { kind: "busy", message: "Someone else is controlling it right now." };
  if (/taken over by a newer connection/i.test(message)) return { kind: "busy", message: "This session was opened in another tab or window." };
  if (/^auth:/i.test(message)) return { kind: "refused", message };
  return null;
}

export class RobotLink {
  private ros: Ros | null = null;
  private subscriptions = new Set<Subscription>();
  private publishers = new Map<string, Topic<unknown>>();
  private attempt = 0;
  private retryTimer: number | undefined;
  private stopped = false;
  private finalState: LinkState | null = null;
  private sawTraffic = false;
  private refusals = 0;
  /** performance.now() of the latest publish on each topic (read by the benchmark). */
  readonly lastPublishAt = new Map<string, number>();
  url = "";

  constructor(
    private readonly grant: (attempt: number) => Promise<SessionStart>,
    private readonly onState: (state: LinkState) => void,
    private readonly onRobot: (news: RobotNews) => void = () => undefined,
  ) {}

  start(): void {
    void this.connect();
  }

  stop(): void {
    this.stopped = true;
    window.clearTimeout(this.retryTimer);
    this.ros?.close();
    this.ros = null;
  }

  get live(): boolean {
    return this.ros !== null && this.ros.isConnected && this.sawTraffic;
  }

  /** Stay subscribed across reconnects; returns an unsubscribe function. */
  subscribe<T>(name: string, type: string, onMessage: (message: T) => void, throttleMs = 0, queueLength = 1): () => void {
    const sub: Subscription = { name, type, throttleMs, queueLength, onMessage: onMessage as (m: never) => void, topic: null };
    this.subscriptions.add(sub);
    if (this.ros) this.attach(this.ros, sub);
    return () => {
      sub.topic?.unsubscribe();
      this.subscriptions.delete(sub);
    };
  }

  /** Publish when live; while the link is down, commands are dropped (stale goals must not replay later). */
  publish(name: string, type: string, message: object): boolean {
    if (!this.ros || !this.ros.isConnected) return false;
    let topic = this.publishers.get(name);
    if (!topic) {
      topic = new Topic({ ros: this.ros, name, messageType: type, reconnect_on_close: false });
      this.publishers.set(name, topic);
    }
    topic.publish(message);
    this.lastPublishAt.set(name, performance.now());
    return true;
  }

  call<T>(name: string, type: string, args: object, timeoutMs = 8000): Promise<T> {
    return new Promise((resolve, reject) => {
      if (!this.ros || !this.ros.isConnected) return reject(new Error("the robot link is down"));
      const service = new Service({ ros: this.ros, name, serviceType: type });
      const timer = window.setTimeout(() => reject(new Error(`${name} did not answer`)), timeoutMs);
      service.callService(args, (answer) => {
        window.clearTimeout(timer);
        resolve(answer as T);
      }, (error) => {
        window.clearTimeout(timer);
        reject(new Error(String(error || `${name} failed`)));
      });
    });
  }

  private attach(ros: Ros, sub: Subscription): void {
    const topic = new Topic<unknown>({ ros, name: sub.name, messageType: sub.type, throttle_rate: sub.throttleMs,
      queue_length: sub.queueLength, reconnect_on_close: false });
    topic.subscribe((message) => {
      if (ros !== this.ros) return;
      if (!this.sawTraffic) {
        // rosbridge says nothing on a good auth: the first message is the proof the link works
        this.sawTraffic = true;
        this.attempt = 0;
        this.refusals = 0;
        performance.mark("robot-first-message");
        this.onState({ kind: "live" });
      }
      sub.onMessage(message as never);
    });
    sub.topic = topic;
  }

  private async connect(): Promise<void> {
    if (this.stopped) return;
    this.attempt += 1;
    this.onState({ kind: "connecting", attempt: this.attempt });
    let started: SessionStart;
    try {
      performance.mark("robot-grant-asked");
      started = await this.grant(this.attempt);
      performance.mark("robot-grant-received");
    } catch (error) {
      if (error instanceof GrantRefused) return this.finish({ kind: error.kind, message: error.message });
      return this.retry();
    }
    if (this.stopped) return;
    this.url = started.robot_url;
    const ros = new Ros({ transportFactory: browserTransport });
    this.ros = ros;
    this.sawTraffic = false;
    this.publishers.clear();
    this.finalState = null;
    const a = started.auth;
    ros.authenticate(a.mac, a.client, a.dest, a.rand, a.t, a.level, a.end);  // queued: sent first on open
    for (const sub of this.subscriptions) this.attach(ros, sub);
    ros.on("status", (status) => {
      const text = String((status as { msg?: string }).msg ?? "");
      const state = classifyStatus(text);
      if (state) this.finalState = state;
      const news = classifyRobotStatus(text);
      if (news && ros === this.ros) this.onRobot(news);
    });
    ros.on("close", () => {
      if (ros !== this.ros) return;
      this.ros = null;
      this.sawTraffic = false;
      if (this.finalState && this.finalState.kind !== "refused") return this.finish(this.finalState);
      // a refused MAC may only be stale: retry once with a fresh grant before giving up
      if (this.finalState?.kind === "refused" && ++this.refusals >= 2) return this.finish(this.finalState);
      this.retry();
    });
    ros.on("error", () => undefined);  // a "close" always follows
    ros.on("connection", () => performance.mark("robot-socket-open"));
    try {
      await ros.connect(started.robot_url);
    } catch {
      if (ros === this.ros) {
        this.ros = null;
        this.retry();
      }
    }
  }

  private retry(): void {
    if (this.stopped) return;
    const delay = Math.min(BACKOFF_START_MS * 2 ** Math.max(this.attempt - 1, 0), BACKOFF_MAX_MS);
    this.onState({ kind: "lost", retryInSeconds: Math.ceil(delay / 1000), attempt: this.attempt });
    window.clearTimeout(this.retryTimer);
    this.retryTimer = window.setTimeout(() => void this.connect(), delay);
  }

  /** Try again now (the "Reconnect now" button). */
  reconnectNow(): void {
    if (this.stopped || this.ros) return;
    window.clearTimeout(this.retryTimer);
    void this.connect();
  }

  /** Start over after a final state (e.g. the robot was busy and the participant tries again). */
  restart(): void {
    this.stop();
    this.stopped = false;
    this.attempt = 0;
    this.refusals = 0;
    void this.connect();
  }

  private finish(state: LinkState): void {
    this.stopped = true;
    this.ros = null;
    this.onState(state);
  }
}
