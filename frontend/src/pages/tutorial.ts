// A short, hands-on tutorial before a participant's first session: each step asks for the real gesture
// the teleoperation page uses (click in the camera image, drag an arrow or press a key, close, label).

import { button, h } from "../dom";

const SVG = "http://www.w3.org/2000/svg";

function svg(tag: string, attrs: Record<string, string | number>): SVGElement {
  const el = document.createElementNS(SVG, tag);
  for (const [k, v] of Object.entries(attrs)) el.setAttribute(k, String(v));
  return el;
}

interface Step {
  title: string;
  text: string;
  /** Builds the practice area; calls `done()` when the participant has performed the gesture. */
  practice(done: () => void): HTMLElement | SVGElement;
}

/** A drawing of the table seen from the head camera, with one orange and a gripper. */
function tableDrawing(): { root: SVGElement; orange: SVGElement; gripper: SVGElement; section: SVGElement } {
  const root = svg("svg", { viewBox: "0 0 320 200", class: "tutorial-drawing", "data-testid": "tutorial-drawing" });
  root.append(svg("polygon", { points: "40,70 280,70 315,190 5,190", fill: "#d9cfb8", stroke: "#5a4632", "stroke-width": 3 }));
  const section = svg("polygon", { points: "200,130 297,130 315,190 212,190", fill: "#48c774", opacity: 0 });
  root.append(section);
  root.append(svg("line", { x1: 120, y1: 70, x2: 108, y2: 190, stroke: "#5a4632", "stroke-width": 3 }),
    svg("line", { x1: 200, y1: 70, x2: 212, y2: 190, stroke: "#5a4632", "stroke-width": 3 }),
    svg("line", { x1: 22, y1: 130, x2: 297, y2: 130, stroke: "#5a4632", "stroke-width": 3 }));
  const orange = svg("circle", { cx: 150, cy: 150, r: 14, fill: "#f08a24", class: "tutorial-target", "data-testid": "tutorial-orange" });
  root.append(orange);
  const gripper = svg("g", { transform: "translate(250,20)", class: "tutorial-gripper" });
  gripper.append(svg("rect", { x: -14, y: -6, width: 28, height: 8, fill: "#2e6fd8" }),
    svg("rect", { x: -14, y: 0, width: 5, height: 22, fill: "#2e6fd8", class: "finger-left" }),
    svg("rect", { x: 9, y: 0, width: 5, height: 22, fill: "#2e6fd8", class: "finger-right" }));
  root.append(gripper);
  return { root, orange, gripper, section };
}

export function runTutorial(app: HTMLElement): Promise<void> {
  const drawing = tableDrawing();
  let gripperY = 95;
  const place = (x: number, y: number) => drawing.gripper.setAttribute("transform", `translate(${x},${y})`);

  const steps: Step[] = [
    {
      title: "1 · Bring a gripper to an object",
      text: "This is the robot's head camera. With \"Bring gripper here\" selected, click an object: the robot moves its gripper above it, pointing down. Try it: click the orange.",
      practice: (done) => {
        drawing.orange.addEventListener("click", () => { place(150, gripperY); done(); }, { once: true });
        return drawing.root;
      },
    },
    {
      title: "2 · Lower it",
      text: "In the 3D view each gripper has handles: drag an arrow to move along it, drag a ring to turn. Or use the keyboard: R / F up and down, W / S forward and back, A / D left and right. Press F (or click the arrow) until the gripper is around the orange.",
      practice: (done) => {
        const down = button("↓ Lower (F)", "tutorial-lower", () => lower());
        const lower = () => {
          gripperY = Math.min(gripperY + 12, 131);
          place(150, gripperY);
          if (gripperY >= 131) { done(); window.removeEventListener("keydown", onKey); }
        };
        const onKey = (e: KeyboardEvent) => { if (e.key.toLowerCase() === "f") lower(); };
        window.addEventListener("keydown", onKey);
        return h("div", {}, drawing.root, h("p", {}, down));
      },
    },
    {
      title: "3 · Close the gripper and lift",
      text: "Press C (or the Close button) to grip. Then lift the object a little with R: the robot takes a 3D picture of it. That pickup earns points.",
      practice: (done) => {
        const close = button("Close gripper (C)", "tutorial-close", () => grip());
        const grip = () => {
          drawing.gripper.querySelector(".finger-left")!.setAttribute("x", "-9");
          drawing.gripper.querySelector(".finger-right")!.setAttribute("x", "4");
          drawing.orange.setAttribute("cy", "138");
          place(150, 118);
          window.removeEventListener("keydown", onKey);
          done();
        };
        const onKey = (e: KeyboardEvent) => { if (e.key.toLowerCase() === "c") grip(); };
        window.addEventListener("keydown", onKey);
        return h("div", {}, drawing.root, h("p", {}, close));
      },
    },
    {
      title: "4 · Say what it is, then place it",
      text: "After a pickup we ask what the object is: use your own words. Then a table section lights up green: put the object down there (open with O) for bonus points. Objects marked \"wanted\" are worth extra.",
      practice: (done) => {
        const input = h("input", { placeholder: "What is it?", "data-testid": "tutorial-label" }) as HTMLInputElement;
        input.addEventListener("input", () => {
          if (input.value.trim().length >= 2) { drawing.section.setAttribute("opacity", "0.7"); done(); }
        });
        return h("div", {}, drawing.root, h("label", {}, "Label", input));
      },
    },
  ];

  return new Promise((resolve) => {
    let index = 0;
    const show = () => {
      const step = steps[index];
      const next = button(index === steps.length - 1 ? "I'm ready: start" : "Next", "tutorial-next", () => {
        index += 1;
        if (index < steps.length) show();
        else resolve();
      }, "primary");
      next.disabled = true;
      const hint = h("p", { class: "muted", "data-testid": "tutorial-hint" }, "Try it to continue.");
      const practice = step.practice(() => {
        next.disabled = false;
        hint.textContent = "Well done!";
        hint.className = "good";
      });
      app.replaceChildren(h("section", { class: "card tutorial", "data-testid": "tutorial" },
        h("p", { class: "muted" }, `Quick tutorial · step ${index + 1} of ${steps.length} · about a minute`),
        h("h1", { "data-testid": `tutorial-step-${index + 1}` }, step.title),
        h("p", {}, step.text),
        h("div", { class: "tutorial-practice", "data-testid": "tutorial-task" }, practice),
        hint, next));
    };
    show();
  });
}
