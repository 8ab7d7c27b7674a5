// Researcher dashboard: watch (being built; see the dashboard's nav for the other tasks).

import { h } from "../../dom";

export async function mount(root: HTMLElement, _args: string[]): Promise<void> {
  root.replaceChildren(h("section", { "data-testid": "page-watch" }, h("h1", {}, "watch")));
}
