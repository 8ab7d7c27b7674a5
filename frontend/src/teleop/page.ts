// The teleoperation page: View (camera) and Control (3D scene with interactive markers) side by side, the
// session clock, score and feedback above them, the label prompt after a pickup, and plain messages for
// every way the robot link can fail. Returns a function that tears it all down.

import { Matrix4, Quaternion, Vector3 } from "three";
import { api, ApiError, type Session, type SessionStart, type WantedObject } from "../api";
import { button, h } from "../dom";
import { recalledStart, rememberStart } from "../pages/start";
import { CAMERAS, pixelDirection, pixelToPlane, type CameraId, type CameraSpec } from "./cameras";
import { ARM_NAMES, GRIPPER_CLOSED, GRIPPER_OPEN, POINTING_DOWN, RobotCommands, type Arm } from "./commands";
import { bindKeys, SHORTCUTS } from "./keys";
import { LabelPrompt } from "./label";
import { GrantRefused, RobotLink, type LinkState, type RobotNews } from "./link";
import { ControlScene } from "./scene";
import { ScoreBoard } from "./score";
import { SECTION_NAMES, TABLE } from "./table";
import { TfBuffer, type TransformStamped } from "./tf";
import { SessionTimer } from "./timer";
import { CameraView, type ClickMode } from "./view";

/** The assist puts the tool frame this high above the table: clear of every object, ready to descend. */
const ASSIST_HEIGHT = 0.15;
/** A click on an object hits its upper half: aim at the plane through a typical object's middle. */
const OBJECT_MID_HEIGHT = 0.03;

interface GraspEvent {
  type: "grasped" | "dropped" | "captured" | "capture_failed" | "labelled" | "placed";
  arm?: string;
  grasp_id?: string;
  success?: boolean;
  label?: string;
  highlighted_section?: number;
  section?: number | null;
  hit?: boolean;
}

interface JointState {
  name: string[];
  position: number[];
}

/** The backend's refusals of a fresh grant, in the participant's terms. */
function grantError(error: unknown): Error {
  if (!(error instanceof ApiError)) return error as Error;
  if (error.status === 401) return new GrantRefused("refused", "Your login has expired. Log in again and start a new session.");
  if (error.status === 403) return new GrantRefused("refused", "This session belongs to another account.");
  if (error.status === 409 && /busy/i.test(error.message)) return new GrantRefused("busy", error.message);
  if (error.status === 409) return new GrantRefused("ended", error.message);
  return error;
}

export async function teleopPage(app: HTMLElement, sessionId: number): Promise<() => void> {
  performance.mark("teleop-code-loaded");
  const session: Session = await api.session(sessionId);
  if (session.status === "ended") {
    location.hash = `#/summary/${sessionId}`;
    return () => undefined;
  }
  const endsAt = session.ends_at ? Date.parse(session.ends_at) : null;
  const cleanups: (() => void)[] = [];
  let disposed = false;

  // -- robot state ----------------------------------------------------------------------------
  const tf = new TfBuffer();
  const joints = new Map<string, number>();
  let arm: Arm = "l";
  let highlighted = 0;
  let wanted: WantedObject[] | null = null;
  const holding: Record<Arm, boolean> = { l: false, r: false };

  const grant = async (attempt: number): Promise<SessionStart> => {
    const recalled = attempt === 1 ? recalledStart(sessionId) : null;
    if (recalled && recalled.auth.end * 1000 > Date.now() + 5000) return recalled;
    try {
      const fresh = await api.begin(session.appointment_id);
      rememberStart(fresh);
      return fresh;
    } catch (error) {
      throw grantError(error);
    }
  };

  // -- page skeleton ------------------------------------------------------------------------------
  const board = new ScoreBoard();
  const timer = new SessionTimer(endsAt, () => finish("Time's up! Saving your session…"));
  cleanups.push(() => timer.dispose());
  const linkPill = h("span", { class: "pill", "data-testid": "link-status" }, "Connecting…");
  const robotInfo = h("span", { class: "muted small", "data-testid": "robot-url" });
  const banner = h("div", { class: "banner", "data-testid": "link-banner", hidden: "", role: "alert" });
  // the link can be up while the robot behind the bridge is not (a ROS 2 robot's process died)
  const robotBanner = h("div", { class: "banner", "data-testid": "robot-banner", hidden: "", role: "alert" });
  let robotAnswering = true;
  const endButton = button("End session", "end-session", () => void endSession(), "danger");

  const link = new RobotLink(grant, (state) => showLinkState(state), (news) => showRobotNews(news));
  const commands = new RobotCommands(link);

  const toolPose = (a: Arm): Matrix4 | null => tf.lookup(`${a}_gripper_tool_frame`) ?? scene.linkPose(`${a}_gripper_tool_frame`);
  const currentGoal = (a: Arm): { position: Vector3; orientation: Quaternion } | null => {
    if (commands.goals[a]) return commands.goals[a];
    const m = toolPose(a);
    if (!m) return null;
    const position = new Vector3(), orientation = new Quaternion(), scale = new Vector3();
    m.decompose(position, orientation, scale);
    return { position, orientation };
  };


  const cameraPose = (spec: CameraSpec): Matrix4 | null => tf.lookup(spec.opticalFrame) ?? scene.linkPose(spec.opticalFrame);
  let cameraUnsubscribe: (() => void) | null = null;
  const watchCamera = (id: CameraId) => {
    cameraUnsubscribe?.();
    cameraUnsubscribe = link.subscribe(CAMERAS[id].topic, "sensor_msgs/CompressedImage",
      (m: { format: string; data: string }) => view.showFrame(m), 0, 1);
  };
  const view = new CameraView(cameraPose, watchCamera, (mode, spec, u, v, w, hgt) => clickImage(mode, spec, u, v, w, hgt),
    (pan, tilt) => stepHead(pan, tilt));
  // connect before building the 3D view: the camera picture is what the participant waits for
  watchCamera(view.camera);
  link.start();

  const scene = new ControlScene(
    (goal) => {
      selectArm(goal.arm);
      commands.goal(goal.arm, goal.position, goal.orientation, goal.causedAt);
      board.setStep(joints.get(`${goal.arm}_gripper_joint`) !== undefined && (joints.get(`${goal.arm}_gripper_joint`) ?? 1) < 0.02 ? "lift" : "grip");
    },
    () => scene.placeMarkers(arm),
    currentGoal,
  );
  cleanups.push(() => scene.dispose());

  const label = new LabelPrompt(async (text, graspId) => {
    const answer = await link.call<{ success: boolean; message: string; highlighted_section: number }>(
      "/crowdgrasp/label_grasp", "crowdgrasp/LabelGrasp", { label: text, grasp_id: graspId });
    if (!answer.success) throw new Error(answer.message || "the robot did not accept it");
    setHighlight(answer.highlighted_section);
    board.setStep("place");
    board.say(`Thanks! Now put the ${text} down in the green section ${answer.highlighted_section} (${SECTION_NAMES[answer.highlighted_section - 1] ?? ""}) and open the gripper (O).`, "good");
    void api.log(sessionId, "json", "label", { grasp_id: graspId, label: text }).catch(() => undefined);
    refreshScore();
  });

  const armButtons: Record<Arm, HTMLButtonElement> = {
    l: button("Left arm (1)", "arm-left", () => selectArm("l")),
    r: button("Right arm (2)", "arm-right", () => selectArm("r")),
  };
  const gripperState = h("span", { class: "muted small", "data-testid": "gripper-state" }, "");
  const help = h("details", { class: "shortcuts", "data-testid": "shortcuts" }, h("summary", {}, "Keyboard shortcuts"),
    h("dl", {}, ...SHORTCUTS.flatMap(([k, d]) => [h("dt", {}, k), h("dd", {}, d)])));
  const controlPanel = h("section", { class: "panel control-panel", "data-testid": "control-panel" },
    h("div", { class: "panel-head" }, h("h2", {}, "Control"), h("div", { class: "segmented" }, armButtons.l, armButtons.r)),
    scene.available ? scene.canvas : h("p", { class: "error", "data-testid": "no-webgl" },
      "Your browser cannot draw the 3D view (WebGL is off). You can still drive with the camera picture and the keyboard."),
    h("p", { class: "muted small hint" }, "Drag an arrow to move the gripper along it, a ring to turn it. Drag the background to look around."),
    h("div", { class: "row" }, button("Open gripper (O)", "gripper-open", () => gripper(true)),
      button("Close gripper (C)", "gripper-close", () => gripper(false)), gripperState),
    help);

  app.replaceChildren(h("div", { class: "teleop", "data-testid": "session" },
    h("header", { class: "teleop-bar" },
      timer.root, board.score,
      h("div", { class: "link-info" }, linkPill, robotInfo),
      endButton),
    banner, robotBanner, timer.warning, board.feedback,
    h("div", { class: "teleop-main" }, view.root, controlPanel),
    board.steps,
    label.root));

  // -- behaviour ------------------------------------------------------------------------------------
  function selectArm(a: Arm): void {
    arm = a;
    armButtons.l.classList.toggle("selected", a === "l");
    armButtons.r.classList.toggle("selected", a === "r");
    scene.placeMarkers(arm);
  }
  selectArm("l");

  function gripper(open: boolean | "toggle"): void {
    const gap = joints.get(`${arm}_gripper_joint`) ?? GRIPPER_OPEN;
    const wantOpen = open === "toggle" ? gap < 0.045 : open;
    commands.gripper(arm, wantOpen ? GRIPPER_OPEN : GRIPPER_CLOSED);
    if (!wantOpen) board.say(`Closing the ${ARM_NAMES[arm]} gripper…`);
  }

  function moveBy(delta: Vector3): void {
    const goal = currentGoal(arm);
    if (!goal) return;
    commands.goal(arm, goal.position.clone().add(delta), goal.orientation);
    scene.placeMarkers(arm);
  }

  function rotateBy(axis: Vector3, angle: number): void {
    const goal = currentGoal(arm);
    if (!goal) return;
    commands.goal(arm, goal.position, new Quaternion().setFromAxisAngle(axis, angle).multiply(goal.orientation));
  }

  function stepHead(pan: number, tilt: number): void {
    const p = (joints.get("head_pan_joint") ?? 0) + pan;
    const t = Math.max(-0.47, Math.min(1.39, (joints.get("head_tilt_joint") ?? 0.8) + tilt));
    commands.head(p, t);
  }

  function clickImage(mode: ClickMode, spec: CameraSpec, u: number, v: number, w: number, hgt: number): void {
    if (!robotAnswering) return board.say("The robot is not answering yet; wait for it to come back.", "bad");
    const pose = cameraPose(spec);
    if (!pose) return board.say("The robot's position is not known yet; try again in a moment.", "bad");
    if (mode === "look") {
      // the camera sits close to the head's axes: aim the head along the clicked ray
      const d = pixelDirection(spec, pose, u, v, w, hgt);
      commands.head(Math.atan2(d.y, d.x), Math.max(-0.47, Math.min(1.39, Math.atan2(-d.z, Math.hypot(d.x, d.y)))));
      return;
    }
    const target = pixelToPlane(spec, pose, u, v, w, hgt, TABLE.topZ + OBJECT_MID_HEIGHT);
    if (!target || target.x < TABLE.xNear - 0.05 || target.x > TABLE.xNear + TABLE.depth + 0.05 || Math.abs(target.y - TABLE.centreY) > TABLE.width / 2 + 0.05) {
      return board.say("That's not on the table. Click an object lying on the table.", "bad");
    }
    // the gripper is left as it is: closing and opening stay the participant's own moves
    const goal = new Vector3(target.x, target.y, TABLE.topZ + ASSIST_HEIGHT);
    commands.goal(arm, goal, POINTING_DOWN);
    scene.placeMarkers(arm);
    if (holding[arm]) {
      board.say("Carrying it there. Lower it with F until it almost touches the table, then open the gripper (O).");
    } else {
      board.setStep("grip");
      const closed = (joints.get(`${arm}_gripper_joint`) ?? GRIPPER_OPEN) < 0.06;
      // the arm on the object's side reaches it best: suggest it rather than switching by surprise
      const otherSide = (arm === "l" && target.y < -0.25) || (arm === "r" && target.y > 0.25);
      board.say(`Moving the ${ARM_NAMES[arm]} gripper above it. ` + (closed ? "Open the gripper first (O). " : "")
        + "Then lower it with F (or drag the blue arrow down) until the fingers are around the object, and close with C."
        + (otherSide ? ` Tip: the ${arm === "l" ? "right" : "left"} arm (${arm === "l" ? "2" : "1"}) is closer to that one.` : ""));
    }
    void api.log(sessionId, "json", "assist", { arm, x: target.x, y: target.y }).catch(() => undefined);
  }

  function setHighlight(section: number): void {
    highlighted = section;
    view.setHighlighted(section);
    scene.highlight(section);
    app.querySelector("[data-testid=session]")?.setAttribute("data-highlighted", String(section));
  }

  let scoreTimers: number[] = [];
  function refreshScore(): void {
    // grasp records reach the backend a moment after the robot reports them: look a few times
    scoreTimers.forEach((t) => window.clearTimeout(t));
    scoreTimers = [0, 1000, 2500, 5000, 9000].map((ms) => window.setTimeout(async () => {
      const s = await api.session(sessionId).catch(() => null);
      if (s && !disposed) board.setScore(s.score);
    }, ms));
  }
  const scorePoll = window.setInterval(refreshScore, 20000);
  cleanups.push(() => { window.clearInterval(scorePoll); scoreTimers.forEach((t) => window.clearTimeout(t)); });
  refreshScore();

  async function loadWanted(): Promise<void> {
    try {
      wanted = await api.wanted(session.study_id);
    } catch {
      wanted = null;  // not offered by this backend: no wanted list
    }
    view.setWanted(wanted);
  }
  void loadWanted();

  function onGraspEvent(e: GraspEvent): void {
    const eventArm: Arm | null = e.arm === "left" ? "l" : e.arm === "right" ? "r" : null;
    if (eventArm && e.type === "grasped") holding[eventArm] = true;
    if (eventArm && e.type === "dropped") holding[eventArm] = false;
    if (e.type === "placed") holding.l = holding.r = false;
    switch (e.type) {
      case "grasped":
        board.setStep("lift");
        board.say("You've got it! Now lift it a little: press R or drag the blue arrow up.", "good");
        break;
      case "dropped":
        if (board.steps.dataset.step === "place" || board.steps.dataset.step === "label") {
          board.say("Let go: checking where it landed… Lift the gripper clear (R) so the robot can see.");
        } else {
          board.setStep("grip");
          board.say("Oops, it slipped. No problem: open (O), line up again and close (C).", "bad");
        }
        break;
      case "captured":
        if (e.success && e.grasp_id) {
          board.setStep("label");
          board.say("Great pickup! The robot took a 3D picture of it.", "good");
          label.ask(e.grasp_id);
          refreshScore();
        } else {
          board.say("It slipped out while the robot was looking. Try again: a firm grip near the middle works best.", "bad");
        }
        break;
      case "capture_failed":
        board.say("The robot could not see that one clearly. Hold it up and still for a second, or try another object.", "bad");
        break;
      case "labelled":
        if (e.highlighted_section) setHighlight(e.highlighted_section);
        break;
      case "placed":
        board.setStep("approach");
        if (e.hit) board.say("Perfect placement, right in the green section! Bonus points. Pick another one!", "good");
        else board.say(`Placed${e.section ? ` in section ${e.section}` : ""}. Next time aim for the green section for bonus points. Pick another one!`);
        refreshScore();
        void loadWanted();
        break;
    }
  }

  function showLinkState(state: LinkState): void {
    if (disposed) return;
    linkPill.className = `pill ${state.kind}`;
    robotInfo.textContent = link.url ? `Robot: ${link.url}` : "";
    banner.hidden = state.kind === "live" || (state.kind === "connecting" && state.attempt === 1);
    app.querySelector("[data-testid=session]")?.setAttribute("data-link", state.kind);
    switch (state.kind) {
      case "connecting":
        linkPill.textContent = "Connecting…";
        banner.replaceChildren("Reconnecting to the robot…");
        break;
      case "live":
        linkPill.textContent = "Connected";
        void fetchModel();
        break;
      case "lost":
        linkPill.textContent = "Link lost";
        view.showNoPicture("No picture: the link to the robot is down.");
        banner.replaceChildren(h("strong", {}, "Lost the link to the robot. "),
          `Trying again in ${state.retryInSeconds} s (attempt ${state.attempt}). Your session time keeps running; nothing you did is lost. `,
          button("Reconnect now", "reconnect-now", () => link.reconnectNow()));
        break;
      case "ended":
        linkPill.textContent = "Session over";
        finish("Your session has ended.");
        break;
      case "refused":
        linkPill.textContent = "Refused";
        view.showNoPicture("No picture: the robot refused the connection.");
        banner.replaceChildren(h("strong", {}, "The robot refused this session's pass. "), `(${state.message}) `,
          "Go back to the studies and start again; if it happens again, please tell the researcher. ",
          h("a", { href: "#/studies", "data-testid": "back-to-studies" }, "Back to studies"));
        break;
      case "busy":
        linkPill.textContent = "Robot busy";
        view.showNoPicture("No picture while the robot is busy.");
        banner.replaceChildren(h("strong", {}, "The robot is busy. "), `${state.message.replace(/\.?$/, ".")} Wait a minute, then try again. `,
          button("Try again", "retry-link", () => link.restart()));
        break;
    }
  }

  /** The bridge says the robot left its graph, or came back: tell the participant and switch the controls. */
  function showRobotNews(news: RobotNews): void {
    if (disposed || finishing || news.answering === robotAnswering) return;
    robotAnswering = news.answering;
    commands.enabled = news.answering;
    // every button that moves the robot: the control panel's and the head pad (camera choice still works)
    for (const control of [...controlPanel.querySelectorAll("button"), ...view.root.querySelectorAll(".head-pad button")]) {
      (control as HTMLButtonElement).disabled = !news.answering;
    }
    controlPanel.toggleAttribute("data-robot-lost", !news.answering);
    app.querySelector("[data-testid=session]")?.setAttribute("data-robot", news.answering ? "answering" : "lost");
    robotBanner.hidden = news.answering;
    if (news.answering) {
      robotBanner.replaceChildren();
      board.say("The robot is back. Carry on where you left off.", "good");
      return;
    }
    view.showNoPicture("No picture: the robot is not answering.");
    robotBanner.replaceChildren(h("strong", {}, "The robot is not answering. "),
      "Its controls are off until it is back; this page will carry on by itself. Your session time keeps running "
      + "and nothing you did is lost.");
    void api.log(sessionId, "string", "robot", `not answering: ${news.message}`).catch(() => undefined);
  }

  let finishing = false;
  function finish(message: string): void {
    if (finishing || disposed) return;
    finishing = true;
    banner.hidden = false;
    banner.className = "banner warning";
    banner.replaceChildren(h("strong", { "data-testid": "session-over" }, message), " Taking you to your summary…");
    link.stop();
    label.hide();
    // the server ends the session at its time; wait for that before showing the summary
    const go = async (tries: number) => {
      const s = await api.session(sessionId).catch(() => null);
      if (disposed) return;
      if (s?.status === "ended" || tries <= 0) location.hash = `#/summary/${sessionId}`;
      else window.setTimeout(() => void go(tries - 1), 1000);
    };
    window.setTimeout(() => void go(10), 1200);
  }

  async function endSession(): Promise<void> {
    endButton.setAttribute("disabled", "");
    link.stop();
    await api.endSession(sessionId).catch(() => undefined);
    location.hash = `#/summary/${sessionId}`;
  }

  // -- subscriptions (kept across reconnects by the link) ---------------------------------------
  link.subscribe("/tf_static", "tf2_msgs/TFMessage", (m: { transforms: TransformStamped[] }) => tf.add(m.transforms), 0, 1);
  link.subscribe("/tf", "tf2_msgs/TFMessage", (m: { transforms: TransformStamped[] }) => {
    tf.add(m.transforms);
    if (!scene.dragging) scene.placeMarkers(arm);
  }, 50, 1);
  link.subscribe("/joint_states", "sensor_msgs/JointState", (m: JointState) => {
    m.name.forEach((n, i) => joints.set(n, m.position[i]));
    scene.setJoints(m.name, m.position);
    const gap = joints.get(`${arm}_gripper_joint`);
    if (gap !== undefined) gripperState.textContent = `${ARM_NAMES[arm]} gripper ${gap > 0.08 ? "open" : gap < 0.003 ? "closed" : `${Math.round(gap * 100)} cm apart`}`;
  }, 50, 1);
  link.subscribe("/crowdgrasp/grasp_events", "std_msgs/String", (m: { data: string }) => {
    try {
      onGraspEvent(JSON.parse(m.data) as GraspEvent);
    } catch {
      /* not ours */
    }
  }, 0, 10);
  link.subscribe("/crowdgrasp/highlighted_section", "std_msgs/Int32", (m: { data: number }) => setHighlight(m.data), 0, 1);
  link.subscribe("/crowdgrasp/goal_status", "std_msgs/String", (m: { data: string }) => {
    try {
      const status = JSON.parse(m.data) as { arm?: string; state: string };
      if (status.state === "robot_lost") showRobotNews({ answering: false, message: "robot_lost" });
      if (status.state === "robot_back") showRobotNews({ answering: true });
      if (status.state === "unreachable") {
        const a: Arm = status.arm?.startsWith("r") ? "r" : "l";
        commands.goals[a] = null;  // the marker returns to where the gripper really is
        scene.placeMarkers(arm);
        board.say(`The ${ARM_NAMES[a]} arm can't reach there. Try a point closer to it, or the other arm.`, "bad");
      }
    } catch {
      /* ignore */
    }
  }, 0, 4);

  // the robot model: asked for once the link is up (and again after a reconnect if it failed)
  const loadModel = window.setInterval(() => void fetchModel(), 700);
  /** The simulated robot serves its URDF; a real ROS 1 robot has it as the `robot_description` parameter. */
  async function robotDescription(): Promise<string> {
    try {
      return (await link.call<{ urdf: string }>("/crowdgrasp/robot_description", "crowdgrasp/GetRobotDescription", {})).urdf;
    } catch (error) {
      const answer = await link.call<{ value: string }>("/rosapi/get_param", "rosapi/GetParam", { name: "/robot_description", default: "" })
        .catch(() => { throw error; });
      const urdf = answer.value ? JSON.parse(answer.value) as string : "";
      if (!urdf) throw error;
      return urdf;
    }
  }
  let modelRequested = false;
  let modelFailures = 0;
  async function fetchModel(): Promise<void> {
    if (scene.hasRobot || modelRequested || modelFailures >= 5 || !link.live) return;
    modelRequested = true;
    try {
      const urdf = await robotDescription();
      if (!scene.hasRobot) scene.loadRobot(urdf);
      scene.setJoints([...joints.keys()], [...joints.values()]);
    } catch {
      modelFailures += 1;  // a real robot may not offer it: the markers and table still work
    } finally {
      modelRequested = false;
    }
  }
  cleanups.push(() => window.clearInterval(loadModel));

  cleanups.push(bindKeys({
    move: moveBy, rotate: rotateBy, gripper, selectArm, head: stepHead, cycleCamera: () => view.cycleCamera(),
  }));

  // automation probe: lets scripted participants and the benchmark find things on screen
  const probe = {
    project: (x: number, y: number, z: number) => view.projectToScreen(new Vector3(x, y, z)),
    handle: (a: Arm, name: string) => {
      const point = scene.markers[a].handlePoint(name);
      return point ? scene.toScreen(point) : null;
    },
    toolPosition: (a: Arm) => { const m = toolPose(a); return m ? new Vector3().setFromMatrixPosition(m).toArray() : null; },
    goal: (a: Arm) => { const g = commands.goals[a]; return g ? [...g.position.toArray(), ...g.orientation.toArray()] : null; },
    goalLatencyMs: () => commands.lastGoalLatencyMs,
    goalLatenciesMs: () => [...commands.recentLatenciesMs],
    firstFrameAt: () => view.firstFrameAt,
    highlighted: () => highlighted,
    joints: () => Object.fromEntries(joints),
  };
  (window as unknown as { crowdgraspTeleop?: typeof probe }).crowdgraspTeleop = probe;

  void api.log(sessionId, "string", "page", "teleop opened").catch(() => undefined);
  return () => {
    disposed = true;
    link.stop();
    cleanups.forEach((c) => c());
    delete (window as unknown as { crowdgraspTeleop?: typeof probe }).crowdgraspTeleop;
  };
}
