// Researcher dashboard: admin (being built; see the dashboard's nav for the other tasks).

import { h } from "../../dom";

export async function mount(root: HTMLElement, _args: string[]): Promise<void> {
  root.replaceChildren(h("section", { "data-testid": "page-admin" }, h("h1", {}, "admin")));
}
