// Merges (researcher dashboard).

import { h } from "../../dom";

export async function mount(root: HTMLElement, _args: string[]): Promise<(() => void) | void> {
  root.replaceChildren(h("section", { "data-testid": "page-merges" }, h("h1", {}, "Merges")));
}
