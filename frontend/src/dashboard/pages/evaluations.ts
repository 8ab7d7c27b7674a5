// Evaluations (researcher dashboard).

import { h } from "../../dom";

export async function mount(root: HTMLElement, _args: string[]): Promise<(() => void) | void> {
  root.replaceChildren(h("section", { "data-testid": "page-evaluations" }, h("h1", {}, "Evaluations")));
}
