// Log in, sign up, or continue as a guest.

import { api } from "../api";
import { errorBox, h } from "../dom";
import { account } from "../state";

export function authPage(app: HTMLElement, mode: "login" | "register"): void {
  const form = h("form", { class: "card narrow", "data-testid": `${mode}-form` }) as HTMLFormElement;
  const status = h("div");
  form.append(...[
    h("h1", {}, mode === "login" ? "Log in" : "Create an account"),
    h("p", { class: "muted" }, "Drive a real or simulated robot from your browser, pick up household objects and tell it what they are."),
    mode === "register" ? h("label", {}, "Name", h("input", { name: "display_name", autocomplete: "nickname", "data-testid": "name" })) : null,
    h("label", {}, "Email", h("input", { name: "email", type: "email", required: "", autocomplete: "email", "data-testid": "email" })),
    h("label", {}, "Password", h("input", { name: "password", type: "password", required: "", minlength: mode === "register" ? "8" : "1",
      autocomplete: mode === "login" ? "current-password" : "new-password", "data-testid": "password" })),
    mode === "register" ? h("p", { class: "muted small" }, "At least 8 characters.") : null,
    h("button", { type: "submit", class: "primary", "data-testid": "submit" }, mode === "login" ? "Log in" : "Sign up"),
    status,
  ].filter((el): el is HTMLElement => el !== null));
  const guest = h("button", { type: "button", class: "link", "data-testid": "guest" }, "Continue without an account");
  guest.onclick = async () => {
    try {
      account.set((await api.guest()).user);
      location.hash = "#/studies";
    } catch (error) {
      status.replaceChildren(errorBox(error));
    }
  };
  form.append(h("p", { class: "muted" }, mode === "login" ? "New here? " : "Have an account? ",
    h("a", { href: mode === "login" ? "#/register" : "#/login" }, mode === "login" ? "Sign up" : "Log in"), " · ", guest));
  form.onsubmit = async (event) => {
    event.preventDefault();
    const data = new FormData(form);
    try {
      const result = mode === "login"
        ? await api.login(String(data.get("email")), String(data.get("password")))
        : await api.register(String(data.get("email")), String(data.get("password")), String(data.get("display_name") ?? ""));
      account.set(result.user);
      location.hash = result.user.role === "participant" ? "#/studies" : "#/dash";
    } catch (error) {
      status.replaceChildren(errorBox(error));
    }
  };
  app.replaceChildren(form);
}
